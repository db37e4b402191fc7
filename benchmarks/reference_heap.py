"""PyTorch's eager reference with glibc's default heap vs the heap the timing harness keeps.

    python benchmarks/reference_heap.py [--checkpoint artifacts/checkpoints/cm3.safetensors]
                                        [--rounds 4] [--runs 25]

Why this exists: the reference's latency decides every report's `speedup`, and PyTorch's eager
CPU time for CM3 depends on how glibc hands memory back (see `latency.keep_heap_mapped`). Each
round starts two fresh processes, one after the other, alternating which goes first: one with
glibc's defaults (what a plain PyTorch script gets), one with the harness's thresholds. Each
times `--runs` forward passes (softmax output, one 483×769 frame, 2 threads) after 3 untimed
ones. Prints a Markdown table of both and their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def worker(checkpoint: Path, runs: int, mapped: bool, threads: int) -> list[float]:
    from cmsnet_export.bench import time_runs
    from cmsnet_export.checkpoint import load_checkpoint
    from cmsnet_export.latency import keep_heap_mapped
    from cmsnet_export.runtimes import TorchPredictor

    if mapped and not keep_heap_mapped():
        raise SystemExit("glibc did not take the thresholds (not a glibc system?)")
    loaded = load_checkpoint(checkpoint)
    predictor = TorchPredictor(loaded.model, threads=threads)
    h, w = loaded.config.input_size
    frame = np.random.default_rng(0).integers(0, 256, (1, h, w, 3), dtype=np.uint8)
    return time_runs(predictor.raw, predictor.prepare(frame), runs, warmup=3)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "--checkpoint", type=Path, default=ROOT / "artifacts/checkpoints/cm3.safetensors"
    )
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--runs", type=int, default=25)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--worker", choices=["default", "mapped"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.checkpoint, args.runs, args.worker == "mapped", args.threads)))
        return
    from cmsnet_export.bench import stats

    samples: dict[str, list[float]] = {"default": [], "mapped": []}
    for r in range(args.rounds):
        for mode in ("default", "mapped") if r % 2 == 0 else ("mapped", "default"):
            command = [sys.executable, __file__, "--worker", mode]
            command += ["--checkpoint", str(args.checkpoint), "--runs", str(args.runs)]
            command += ["--threads", str(args.threads)]
            out = subprocess.run(
                command,
                check=True,
                capture_output=True,
                text=True,
            )
            samples[mode] += json.loads(out.stdout.strip().splitlines()[-1])
            print(f"round {r + 1}/{args.rounds}: {mode} done", file=sys.stderr)
    rows = {m: stats(s, 1, "pytorch eager", args.threads) for m, s in samples.items()}
    label = {
        "default": "glibc defaults (a plain PyTorch script)",
        "mapped": "heap kept mapped (the timing harness)",
    }
    print("| heap | runs | mean ms | std % | p50 ms | min ms |")
    print("|---|---|---|---|---|---|")
    for mode, row in rows.items():
        print(
            f"| {label[mode]} | {row['iterations']} | {row['mean_ms']:.1f} | "
            f"{row['std_pct']:.0f} | {row['p50_ms']:.1f} | {row['min_ms']:.1f} |"
        )
    print(f"\ndefault / mapped mean: {rows['default']['mean_ms'] / rows['mapped']['mean_ms']:.2f}")


if __name__ == "__main__":
    main()
