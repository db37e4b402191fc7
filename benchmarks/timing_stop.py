"""The stop rule against a fixed count, side by side on the same artefacts, in one run.

    python benchmarks/timing_stop.py artifacts/cm3_int8 [--rounds 2] [--iterations 500]
                                     [--threads 2] [--json out.json]

Why this exists: the report's timing stops once the speedup's interval is tight
(`report.latency.stop`, docs/timing.md) instead of timing a fixed 500 runs as the thesis did; the
claim is that the speedup it reports is the one the 500 runs give, within 5 %, in a fraction of
the time. The artefact folder's report.json names the reference checkpoint, the artefact and the
rule (the default rule if the report has none). In one process, each round times the reference
and the artefact interleaved twice, once under the rule (at most --iterations runs) and once
for exactly --iterations runs, alternating which goes first; same input (one random camera-like
frame: timing does not depend on the pixels), same threads. Prints a Markdown table: each run's
speedup (ratio of medians, with its interval, and the thesis's ratio of means), its runs
and seconds, and each rule run's distance from the fixed runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cmsnet_export.bench import StopRule, cpu_name
from cmsnet_export.latency import time_interleaved
from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.pipeline.build import load_model
from cmsnet_export.recipe import ModelRef
from cmsnet_export.runtimes import OrtPredictor, TorchPredictor


def timed(
    predictors: tuple[TorchPredictor, OrtPredictor],
    frame: np.ndarray,
    iterations: int,
    warmup: int,
    threads: int,
    stop: StopRule | None,
) -> dict[str, Any]:
    reference, artefact = predictors
    started = time.perf_counter()
    result = time_interleaved(
        {"reference": (reference.raw, "pytorch"), "artifact": (artefact.raw, artefact.runtime)},
        {"reference": reference.prepare(frame), "artifact": artefact.prepare(frame)},
        batch=1,
        iterations=iterations,
        warmup=warmup,
        threads=threads,
        stop=stop,
    )
    speedup = result.speedups["artifact"]
    means = result.stats["reference"]["mean_ms"] / result.stats["artifact"]["mean_ms"]
    return {**speedup, "ratio_of_means": means, "seconds": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("folder", type=Path, help="an artefact folder (report.json inside)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=None, help="default: the report's")
    parser.add_argument("--threads", type=int, default=None, help="default: the report's")
    parser.add_argument("--json", type=Path, default=None, help="write every run's record")
    args = parser.parse_args()
    quiet_onnxruntime()
    report = json.loads((args.folder / "report.json").read_text())
    latency = report["recipe"]["report"]["latency"]
    rule = StopRule(**latency["stop"]) if latency.get("stop") else StopRule()
    threads = args.threads or latency["threads"]
    warmup = latency["warmup"] if args.warmup is None else args.warmup
    reference = load_model(ModelRef(**report["recipe"]["model"])).model
    predictors = (
        TorchPredictor(reference, threads=threads),
        OrtPredictor(args.folder / report["artifact"], threads=threads),
    )
    h, w = report["model"]["input_shape"][2:]
    frame = np.random.default_rng(0).integers(0, 256, (1, h, w, 3), dtype=np.uint8)
    runs: list[dict[str, Any]] = []
    for r in range(args.rounds):
        order = [("rule", rule), ("fixed", None)]
        for kind, stop in order if r % 2 == 0 else order[::-1]:
            print(f"round {r + 1}/{args.rounds}: {kind}", file=sys.stderr)
            record = timed(predictors, frame, args.iterations, warmup, threads, stop)
            runs.append({"round": r + 1, "kind": kind, **record})
    fixed = float(np.mean([x["estimate"] for x in runs if x["kind"] == "fixed"]))
    print(f"{report['name']} ({report['artifact']}) on {cpu_name()}, {threads} threads, batch 1")
    print(
        f"rule: {rule.ci:.0%} interval within ±{rule.rel_halfwidth:.0%}, at least "
        f"{rule.min_runs} runs, at most {args.iterations}\n"
    )
    print(
        "| round | timing | runs | seconds | speedup (ratio of medians) | interval "
        "| ratio of means | vs the fixed runs' mean |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for x in runs:
        low, high = x["interval"] or (float("nan"), float("nan"))
        print(
            f"| {x['round']} | {x['kind']} ({x['stopped_by']}) | {x['runs']} | {x['seconds']:.1f} "
            f"| ×{x['estimate']:.3f} | [{low:.3f}, {high:.3f}] | ×{x['ratio_of_means']:.3f} "
            f"| {100 * (x['estimate'] / fixed - 1):+.1f} % |"
        )
    worst = max(abs(x["estimate"] / fixed - 1) for x in runs if x["kind"] == "rule")
    seconds = {
        k: np.mean([x["seconds"] for x in runs if x["kind"] == k]) for k in ("rule", "fixed")
    }
    print(
        f"\nworst rule run vs the fixed runs' mean: {100 * worst:.1f} % (target ≤ 5 %); "
        f"mean seconds: rule {seconds['rule']:.1f}, fixed {seconds['fixed']:.1f}"
    )
    if args.json:
        args.json.write_text(json.dumps({"report": str(args.folder), "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
