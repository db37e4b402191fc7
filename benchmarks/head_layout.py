"""The head in channels-last layout: the same labels, and how much faster, on this CPU.

    python benchmarks/head_layout.py artifacts/cm3_int8/model.int8.onnx [--frames 8]
        [--iterations 100] [--runtime onnxruntime|openvino] [--form resize|argmax]
        [--out rewritten.onnx] [--json OUT.json]

The ``head_layout`` step's channels-last head (cmsnet_export/steps/head_layout.py), measured on
any file ending in Resize → ArgMax: ``--form resize`` (the default) transposes the logits at the
classifier's stride and resizes over axes 1–2, ``--form argmax`` transposes the full-size resize
output before the argmax. It checks the copy's labels against the file's on every pixel of
generated frames and times both side by side (interleaved in blocks, the reports' harness), in
ONNX Runtime with the median kernel time of their Resize and ArgMax nodes from its profiler (an
added Transpose counts in the wall time only), or with ``--runtime openvino`` in OpenVINO (no
kernel profile there).

"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any, cast

import numpy as np
import onnx

from cmsnet_export.bench import cpu_isa, cpu_name, kernel_profiles
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.errors import RecipeError
from cmsnet_export.latency import time_predictors
from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.runtimes import OpenVinoPredictor, OrtPredictor
from cmsnet_export.steps.head_layout import channels_last_head


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("artefact", type=Path, help="an ONNX file ending in Resize → ArgMax")
    parser.add_argument("--frames", type=int, default=8, help="generated frames for the labels")
    parser.add_argument("--iterations", type=int, default=100, help="timed runs of each")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runtime", choices=["onnxruntime", "openvino"], default="onnxruntime")
    parser.add_argument(
        "--form", choices=["resize", "argmax"], default="resize", help="the head_layout step's"
    )
    parser.add_argument("--out", type=Path, default=None, help="where to write the copy")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not args.artefact.is_file():
        parser.error(f"no such file: {args.artefact}")
    quiet_onnxruntime()
    with tempfile.TemporaryDirectory(prefix="cmsnet-head-") as tmp:
        rewritten = args.out or Path(tmp) / "nhwc_head.onnx"
        try:
            onnx.save(channels_last_head(onnx.load(str(args.artefact)), args.form), str(rewritten))
        except RecipeError as exc:
            parser.error(f"{args.artefact}: {exc.message}")
        result = _measure(args.artefact, rewritten, args)
    print(json.dumps(result["labels"]))
    print("\n| head | b1 median ms | std % | × vs the file's [95 %] | Resize + ArgMax kernels ms |")
    print("|---|---|---|---|---|")
    for name, row in result["timing"].items():
        iv = row["interval"]
        bracket = f" [{iv[0]:.2f}, {iv[1]:.2f}]" if iv else ""
        print(
            f"| {name} | {row['p50_ms']:.1f} | {row['std_pct']:.0f} | ×{row['vs_first']:.2f}"
            f"{bracket} | {_ms(row['resize_argmax_ms'])} |"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


def _ms(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def _measure(original: Path, rewritten: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Labels of both on the generated frames, then both timed and profiled side by side."""
    files = {"nchw (the file's)": original, "nhwc": rewritten}
    kind = OrtPredictor if args.runtime == "onnxruntime" else OpenVinoPredictor
    predictors = {n: kind(p, threads=args.threads) for n, p in files.items()}
    size = predictors["nhwc"].input_size() or (483, 769)
    with tempfile.TemporaryDirectory() as tmp:
        root = generate(Path(tmp) / "scenes", frames=args.frames, seed=0, size=size, progress=False)
        _, images, _ = load_frames(scan_kamino(root).frames, size)
    labels = {
        n: np.concatenate([p(images[i : i + 1]) for i in range(len(images))])
        for n, p in predictors.items()
    }
    same = float((labels["nhwc"] == labels["nchw (the file's)"]).mean())
    setup = (
        f"{args.runtime}, {cpu_name()} (ISA {cpu_isa()['class']}), {args.threads} threads, batch 1, "
        f"{args.iterations} interleaved runs of each, input {size[0]}×{size[1]}"
    )
    print(setup)
    frame = images[:1]
    timed = time_predictors(predictors, frame, args.iterations, 10, args.threads)
    profiles = None
    if args.runtime == "onnxruntime":
        ort_predictors = cast(dict[str, OrtPredictor], predictors)
        feeds = {n: (files[n], {p.input_name: p.prepare(frame)}) for n, p in ort_predictors.items()}
        profiles = kernel_profiles(feeds, args.threads, args.iterations, warmup_s=1.0)
    timing = {}
    for n in files:
        speedup = timed.speedups.get(n)
        head = (
            [sum(ms for op, ms in run if op in ("Resize", "ArgMax")) for run in profiles[n]]
            if profiles
            else None
        )
        timing[n] = {
            "p50_ms": timed.stats[n]["p50_ms"],
            "std_pct": timed.stats[n]["std_pct"],
            "vs_first": speedup["estimate"] if speedup else 1.0,
            "interval": speedup["interval"] if speedup else None,
            "resize_argmax_ms": float(np.median(head)) if head else None,
        }
    return {
        "setup": setup,
        "labels": {"frames": len(images), "pixels": int(labels["nhwc"].size), "identical": same},
        "timing": timing,
    }


if __name__ == "__main__":
    main()
