"""The timing harness: warm-up, interleaved runs, and the thesis's statistics.

Reference and artefact are timed in the same loop, in short blocks alternating which goes first,
so drift of this noisy machine (other processes, turbo, thermal) hits both alike; the ratio of
their median times over every run is what the report calls speedup, and timing stops once its
bootstrap interval over blocks is tight (:class:`~cmsnet_export.bench.StopRule`,
:func:`~cmsnet_export.bench.time_blocks`).
"""

from __future__ import annotations

import ctypes
import functools
import resource
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .bench import StopRule, stats, time_blocks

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


@dataclass
class Interleaved:
    """What :func:`time_interleaved` measured: each runner's statistics (:func:`stats`), and for
    each runner after the first its speedup record: the first's median time over its own (the
    ratio of medians), with the interval, the stop rule and the runs it took (:func:`time_blocks`)."""

    stats: dict[str, dict[str, Any]]
    speedups: dict[str, dict[str, Any]]


def time_interleaved(
    runners: Mapping[str, tuple[Runner, str]],
    inputs: Mapping[str, np.ndarray],
    batch: int,
    iterations: int,
    warmup: int,
    threads: int,
    stop: StopRule | None = None,
) -> Interleaved:
    """Time every runner on its prepared input, alternating between them in short blocks.

    ``runners`` maps a name to (callable, runtime name); ``inputs`` holds each runner's batch,
    already in its own layout, so only inference is timed. ``iterations`` runs of each, or fewer
    once ``stop`` holds for every ratio to the first runner (the reference).
    """
    from .progress import progress_bar  # rich: keep this module importable without it

    keep_heap_mapped()
    names = list(runners)
    calls = [functools.partial(runners[n][0], inputs[n]) for n in names]
    with progress_bar() as bar:
        task = bar.add_task(f"timing batch {batch}", total=iterations, info=", ".join(names))
        samples, records = time_blocks(
            calls, iterations, warmup, stop, on_block=lambda count: bar.advance(task, count)
        )
        bar.update(task, total=len(samples[0]))  # the rule may have stopped it early
    return Interleaved(
        {n: stats(samples[i], batch, runners[n][1], threads) for i, n in enumerate(names)},
        dict(zip(names[1:], records, strict=False)),
    )


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def cpu_seconds() -> float:
    """User + system CPU seconds of this process (every thread) and of its finished children:
    what a budget in CPU minutes is charged, and what ``/usr/bin/time`` would add up."""
    own, children = (
        resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def time_predictors(
    predictors: Mapping[str, Any], frame: np.ndarray, iterations: int, warmup: int, threads: int
) -> Interleaved:
    """:func:`time_interleaved` for predictors (``raw``, ``runtime``, ``prepare``: the
    :mod:`~cmsnet_export.runtimes` ones) on one batch of frames, each fed in its own layout."""
    return time_interleaved(
        {n: (p.raw, p.runtime) for n, p in predictors.items()},
        {n: p.prepare(frame) for n, p in predictors.items()},
        batch=len(frame),
        iterations=iterations,
        warmup=warmup,
        threads=threads,
    )
