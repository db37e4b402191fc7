"""The timing phase: reference and artefact interleaved until the recipe's stop rule holds, the
artefact's memory in a fresh process, then the report."""

from __future__ import annotations

import time

import numpy as np
import torch

from ..bench import fresh_process_memory_mb
from ..latency import cpu_seconds, time_interleaved
from .accuracy import Predictors
from .build import Built, Log
from .publish import write_report


def measure_latency(built: Built, predictors: Predictors, log: Log) -> None:
    """Latency, interleaved, same inputs and threads, until the recipe's stop rule holds; then
    the artefact's memory in a fresh process. Nothing else should run on the machine meanwhile.

    The speedup is the ratio of the medians, the reference's median time over the artefact's,
    with a percentile bootstrap interval over blocks (:class:`~cmsnet_export.bench.StopRule`
    says why); the means stay in the latency table.
    """
    report, lat = built.report, built.recipe.report.latency
    ref_predictor, art_predictor = predictors.reference, predictors.artifact
    rule = lat.stop
    log(
        "timing reference and artefact (interleaved), "
        + (
            f"until the speedup's {100 * rule.ci:g} % interval is within "
            f"±{100 * rule.rel_halfwidth:g} % "
            f"(at most {lat.iterations} runs of each)"
            if rule
            else f"{lat.iterations} runs of each"
        )
    )
    report["latency"] = {"artifact": {}, "reference": {}, "speedup": {}}
    for batch in lat.batches:
        if isinstance(art_predictor.batch_dim, int) and art_predictor.batch_dim != batch:
            report["notes"].append(f"batch {batch} not timed: the graph has a static batch of 1")
            continue
        frames_batch = np.stack([built.images[i % len(built.images)] for i in range(batch)])
        timed = time_interleaved(
            {
                "reference": (ref_predictor.raw, f"pytorch {torch.__version__} eager"),
                "artifact": (art_predictor.raw, art_predictor.runtime),
            },
            {
                "reference": ref_predictor.prepare(frames_batch),
                "artifact": art_predictor.prepare(frames_batch),
            },
            batch=batch,
            iterations=lat.iterations if batch == 1 else (lat.iterations_batched or lat.iterations),
            warmup=lat.warmup,
            threads=lat.threads,
            stop=lat.stop,
        )
        for who in ("artifact", "reference"):
            report["latency"][who][str(batch)] = timed.stats[who]
        report["latency"]["speedup"][str(batch)] = timed.speedups["artifact"]
    b1 = report["latency"]["speedup"].get("1")
    report["speedup"] = b1["estimate"] if b1 else None
    report["memory"] = {
        "runtime_mb": fresh_process_memory_mb(built.artifact, lat.providers, lat.threads),
        "peak_rss_mb": 0.0,
    }


def time_and_write(built: Built, predictors: Predictors, log: Log) -> None:
    """The last phases, latency then the report; the run's seconds leave out any wait between
    :func:`build` and this (a sweep queues variants for the timing machine)."""
    started, cpu_started = time.time(), cpu_seconds()
    measure_latency(built, predictors, log)
    built.report["cpu_seconds"] = round(
        built.report.get("cpu_seconds", 0.0) + cpu_seconds() - cpu_started, 1
    )
    write_report(built, built.seconds + time.time() - started)
