"""The timing harness: warm-up, interleaved runs, and the thesis's statistics.

Reference and artefact are timed in the same loop, alternating which goes first, so drift of this
noisy machine (other processes, turbo, thermal) hits both alike; the ratio of their means is what
the report calls speedup.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .bench import stats

Runner = Callable[[np.ndarray], object]


def time_interleaved(
    runners: Mapping[str, tuple[Runner, str]],
    inputs: Mapping[str, np.ndarray],
    batch: int,
    iterations: int,
    warmup: int,
    threads: int,
    block: int = 10,
) -> dict[str, dict[str, Any]]:
    """Time every runner on its prepared input, alternating between them in short blocks.

    ``runners`` maps a name to (callable, runtime name); ``inputs`` holds each runner's batch,
    already in its own layout, so only inference is timed. Alternating run by run would let one
    runtime's thread pool, still spinning after its last call, steal cores from the other (seen
    here: ONNX Runtime 45 → 58 ms right after a PyTorch call); blocks of ``block`` runs, each led
    by one untimed run, keep drift shared while each runtime is timed on a quiet machine.
    """
    from .progress import progress_bar  # rich: keep this module importable without it

    names = list(runners)
    samples: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(warmup):
        for n in names:
            runners[n][0](inputs[n])
    with progress_bar() as bar:
        task = bar.add_task(f"timing batch {batch}", total=iterations, info=", ".join(names))
        rounds = 0
        while len(samples[names[0]]) < iterations:
            count = min(block, iterations - len(samples[names[0]]))
            for n in names if rounds % 2 == 0 else names[::-1]:
                run, x = runners[n][0], inputs[n]
                run(x)  # untimed: lets the other runtime's threads go quiet
                for _ in range(count):
                    start = time.perf_counter()
                    run(x)
                    samples[n].append((time.perf_counter() - start) * 1000)
            rounds += 1
            bar.advance(task, count)
    return {n: stats(samples[n], batch, runners[n][1], threads) for n in names}


def rss_mb() -> float:
    """Current resident set size (Linux /proc), in MiB."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return 0.0


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
