"""Two or more artefacts timed against each other in one run, interleaved, on one frame.

    python benchmarks/side_by_side.py artifacts/cm3_int8/model.int8.onnx \
        artifacts/cm3_pruned_int8/model.int8.onnx [--iterations 200] [--runtimes onnxruntime,openvino]

Each report times its artefact against PyTorch, in its own run: two reports' milliseconds come
from different moments of a noisy machine, and their ratio carries both runs' drift. Here every
artefact runs in the same loop, alternating in short blocks (the reports' own harness,
:func:`~cmsnet_export.latency.time_interleaved`), so the ratio to the first artefact is measured,
with its interval. The frame is a generated scene at the first artefact's input size, each
artefact fed as its metadata says. Prints a Markdown table per runtime; ``--json`` keeps it.

``--profile N`` adds where each file's time goes in ONNX Runtime: N more runs of each under its
profiler, interleaved like the timing, each kernel's time summed by op type in a run (of the
graph ONNX Runtime optimised: QLinearConv, ReorderOutput, the head's Resize and ArgMax), the
median over the runs in ms and as a share of their sum. What pruning cannot shrink shows there beside what it did.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cmsnet_export.bench import cpu_isa, cpu_name, kernel_profiles
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.latency import time_predictors
from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.runtimes import OpenVinoPredictor, OrtPredictor


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("artefacts", type=Path, nargs="+", help="ONNX files; the first is the base")
    parser.add_argument("--iterations", type=int, default=200, help="runs of each")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runtimes", default="onnxruntime", help="onnxruntime,openvino")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--profile",
        type=int,
        default=0,
        metavar="N",
        help="N profiled ONNX Runtime runs of each: kernel time by op type (0: none)",
    )
    args = parser.parse_args()
    if len(args.artefacts) < 2:
        parser.error("give at least two artefacts")
    if missing := [str(p) for p in args.artefacts if not p.is_file()]:
        parser.error(f"no such file: {', '.join(missing)}")
    quiet_onnxruntime()
    names = _names(args.artefacts)
    size = OrtPredictor(args.artefacts[0], threads=args.threads).input_size() or (483, 769)
    frame = _frame(size)
    setup = (
        f"{cpu_name()} (ISA {cpu_isa()['class']}), {args.threads} threads, batch 1, "
        f"{args.iterations} interleaved runs of each at most, input {size[0]}×{size[1]}"
    )
    print(setup)
    out: dict[str, Any] = {
        "setup": setup,
        "artefacts": dict(zip(names, map(str, args.artefacts), strict=True)),
    }
    for runtime in filter(None, args.runtimes.split(",")):
        predictors = {
            n: _predictor(runtime, p, args.threads)
            for n, p in zip(names, args.artefacts, strict=True)
        }
        timed = time_predictors(predictors, frame, args.iterations, args.warmup, args.threads)
        rows = {
            n: {"p50_ms": timed.stats[n]["p50_ms"], "std_pct": timed.stats[n]["std_pct"]}
            | _ratio(timed.speedups.get(n))
            for n in names
        }
        out[runtime] = rows
        _print(runtime, names, rows)
    if args.profile:
        models = {}
        for n, path in zip(names, args.artefacts, strict=True):
            ort = OrtPredictor(path, threads=args.threads)
            models[n] = (path, {ort.input_name: ort.prepare(frame)})
        profiles = kernel_profiles(models, args.threads, args.profile, warmup_s=1.0)
        out["profile"] = {n: _by_op(runs) for n, runs in profiles.items()}
        _print_profile(names, out["profile"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


def _names(paths: list[Path]) -> list[str]:
    """Each file by its folder (``cm3_int8/model.int8.onnx``), unique."""
    names = [f"{p.parent.name}/{p.name}" for p in paths]
    if len(set(names)) < len(names):
        names = [str(p) for p in paths]
    return names


def _frame(size: tuple[int, int]) -> np.ndarray:
    """One generated scene at ``size``, as the runtimes take frames (uint8 RGB, batch of 1)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = generate(Path(tmp) / "scene", frames=1, seed=0, size=size, progress=False)
        _, images, _ = load_frames(scan_kamino(root).frames, size)
    return images[:1]


def _predictor(runtime: str, path: Path, threads: int) -> OrtPredictor | OpenVinoPredictor:
    ort = OrtPredictor(path, threads=threads)
    if runtime == "onnxruntime":
        return ort
    if runtime == "openvino":
        return OpenVinoPredictor(path, threads=threads, metadata=ort.metadata)
    raise SystemExit(f"unknown runtime {runtime!r}: onnxruntime or openvino")


def _ratio(record: dict[str, Any] | None) -> dict[str, Any]:
    """The first artefact's median time over this one's (> 1: this one is faster)."""
    if record is None:
        return {"vs_first": 1.0, "interval": None}
    return {"vs_first": record["estimate"], "interval": record["interval"]}


def _print(runtime: str, names: list[str], rows: dict[str, dict[str, Any]]) -> None:
    print(f"\n{runtime}\n\n| artefact | b1 median ms | std % | × vs {names[0]} [95 %] |")
    print("|---|---|---|---|")
    for n in names:
        r = rows[n]
        iv = r["interval"]
        bracket = f" [{iv[0]:.2f}, {iv[1]:.2f}]" if iv else ""
        print(f"| {n} | {r['p50_ms']:.1f} | {r['std_pct']:.0f} | ×{r['vs_first']:.2f}{bracket} |")


def _by_op(runs: list[list[tuple[str, float]]]) -> dict[str, float]:
    """Each op type's median over the runs of its summed kernel time in a run (ms), largest
    first: a run the machine slowed moves a median less than a mean."""
    per_run: dict[str, list[float]] = {}
    for i, run in enumerate(runs):
        for op, ms in run:
            times = per_run.setdefault(op, [0.0] * len(runs))
            times[i] += ms
    medians = {op: float(np.median(times)) for op, times in per_run.items()}
    return dict(sorted(medians.items(), key=lambda kv: -kv[1]))


def _print_profile(names: list[str], profile: dict[str, dict[str, float]]) -> None:
    ops = list(dict.fromkeys(op for n in names for op in profile[n]))
    print("\nONNX Runtime kernel time by op type, median ms per run (share of the column's sum)\n")
    print("| op type | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    sums = {n: sum(profile[n].values()) for n in names}
    for op in ops:
        cells = [
            f"{profile[n][op]:.2f} ({100 * profile[n][op] / sums[n]:.1f} %)"
            if op in profile[n]
            else "–"
            for n in names
        ]
        print(f"| {op} | " + " | ".join(cells) + " |")
    print("| sum | " + " | ".join(f"{sums[n]:.2f}" for n in names) + " |")


if __name__ == "__main__":
    main()
