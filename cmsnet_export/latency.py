"""The timing harness: warm-up, interleaved runs, and the thesis's statistics.

Reference and artefact are timed in the same loop, alternating which goes first, so drift of this
noisy machine (other processes, turbo, thermal) hits both alike; the ratio of their means is what
the report calls speedup.
"""

from __future__ import annotations

import ctypes
import resource
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .bench import stats

Runner = Callable[[np.ndarray], object]


def keep_heap_mapped(threshold: int = 1 << 30) -> bool:
    """Stop glibc from handing large freed blocks back to the kernel between runs.

    PyTorch's eager CPU path mallocs every activation. With glibc's defaults, blocks over the
    mmap threshold (dynamic, at most 32 MiB) get a fresh mmap and the heap top is trimmed after
    each run, so the next run page-faults its activations back in: CM3 at 483×769 took 181 ms
    per run that way here against 112 ms without (benchmarks/reference_heap.py), and which of the
    two a recipe run saw depended on the process's heap history (103–121 ms after evaluation).
    Raising both thresholds times the reference at its best, reproducibly: the speedup is a
    conservative one.
    ONNX Runtime allocates from its own arena and is unaffected. Returns whether glibc took it.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: nothing to tune
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(libc.mallopt(m_mmap_threshold, threshold)) and bool(
        libc.mallopt(m_trim_threshold, 2 * threshold)
    )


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

    keep_heap_mapped()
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


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
