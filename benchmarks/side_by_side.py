"""Two or more artefacts timed against each other in one run, interleaved, on one frame.

    python benchmarks/side_by_side.py artifacts/cm3_int8/model.int8.onnx \
        artifacts/cm3_pruned_int8/model.int8.onnx [--iterations 200] [--runtimes onnxruntime,openvino]

Each report times its artefact against PyTorch, in its own run: two reports' milliseconds come
from different moments of a noisy machine, and their ratio carries both runs' drift. Here every
artefact runs in the same loop, alternating in short blocks (the reports' own harness,
:func:`~cmsnet_export.latency.time_interleaved`), so the ratio to the first artefact is measured,
with its interval. The frame is a generated scene at the first artefact's input size, each
artefact fed as its metadata says. Prints a Markdown table per runtime; ``--json`` keeps it.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cmsnet_export.bench import cpu_isa, cpu_name
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.latency import time_interleaved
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
        timed = time_interleaved(
            {n: (p.raw, p.runtime) for n, p in predictors.items()},
            {n: p.prepare(frame) for n, p in predictors.items()},
            batch=1,
            iterations=args.iterations,
            warmup=args.warmup,
            threads=args.threads,
        )
        rows = {
            n: {"p50_ms": timed.stats[n]["p50_ms"], "std_pct": timed.stats[n]["std_pct"]}
            | _ratio(timed.speedups.get(n))
            for n in names
        }
        out[runtime] = rows
        _print(runtime, names, rows)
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


if __name__ == "__main__":
    main()
