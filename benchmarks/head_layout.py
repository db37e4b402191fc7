"""The head in channels-last layout: the same labels, and how much faster, on this CPU.

    python benchmarks/head_layout.py artifacts/cm3_int8/model.int8.onnx [--frames 8]
        [--iterations 100] [--out rewritten.onnx] [--json OUT.json]

A CMSNet file ends in Resize (the classifier's logits, linear, to the input size) → ArgMax over
the classes (axis 1). In NCHW ONNX Runtime's ArgMax reads each pixel's classes a whole plane
apart, and its linear Resize walks each class plane alone. This writes a copy whose logits are
transposed to NHWC first (at the classifier's stride: 31×49×10 values for CM3) and then resized
over axes 1–2 and reduced over the last axis: the same arithmetic, in another order. It checks
the copy's labels against the file's on every pixel of generated frames and times both side by
side (interleaved in blocks, the reports' harness), with the median kernel time of their Resize
and ArgMax nodes from ONNX Runtime's profiler (the added Transpose runs at the classifier's
stride and counts in the wall time only).

Only the measurement: no recipe writes this head yet (docs/pruning.md, where the time goes).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import helper, numpy_helper

from cmsnet_export.bench import cpu_isa, cpu_name, kernel_profiles
from cmsnet_export.data.kamino import load_frames, scan_kamino
from cmsnet_export.data.synth import generate
from cmsnet_export.latency import time_predictors
from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.runtimes import OrtPredictor

#: NCHW → NHWC, and the same permutation of a 4-element sizes or scales vector
TO_NHWC = [0, 2, 3, 1]


def channels_last_head(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of ``model`` whose final Resize → ArgMax(axis 1) runs on NHWC logits."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    producer = {o: n for n in graph.node for o in n.output}
    argmax = producer.get(graph.output[0].name)
    resize = producer.get(argmax.input[0]) if argmax is not None else None
    if argmax is None or argmax.op_type != "ArgMax" or resize is None or resize.op_type != "Resize":
        raise SystemExit("the file does not end in Resize → ArgMax (a labels head)")
    attrs = {a.name: helper.get_attribute_value(a) for a in argmax.attribute}
    if attrs.get("axis", 0) != 1:
        raise SystemExit(f"its ArgMax reduces axis {attrs.get('axis', 0)}, not the classes (1)")
    logits, roi, scales, sizes = [*resize.input, "", "", ""][:4]
    index = "head_layout_to_nhwc"
    graph.initializer.append(numpy_helper.from_array(np.array(TO_NHWC, np.int64), index))
    nodes = [helper.make_node("Transpose", [logits], ["logits_nhwc"], perm=TO_NHWC)]
    inputs = ["logits_nhwc", roi]
    for name, tensor in (("scales", scales), ("sizes", sizes)):
        if tensor:
            nodes.append(helper.make_node("Gather", [tensor, index], [f"{name}_nhwc"], axis=0))
            inputs.append(f"{name}_nhwc")
        else:
            inputs.append("")
    resized = helper.make_node("Resize", inputs, ["resized_nhwc"], name=resize.name)
    resized.attribute.extend(resize.attribute)
    reduced = helper.make_node("ArgMax", ["resized_nhwc"], list(argmax.output), name=argmax.name)
    reduced.attribute.extend(a for a in argmax.attribute if a.name != "axis")
    reduced.attribute.append(helper.make_attribute("axis", 3))
    kept = [n for n in graph.node if n is not resize and n is not argmax]
    del graph.node[:]
    graph.node.extend([*kept, *nodes, resized, reduced])
    onnx.checker.check_model(out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("artefact", type=Path, help="an ONNX file ending in Resize → ArgMax")
    parser.add_argument("--frames", type=int, default=8, help="generated frames for the labels")
    parser.add_argument("--iterations", type=int, default=100, help="timed runs of each")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="where to write the copy")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not args.artefact.is_file():
        parser.error(f"no such file: {args.artefact}")
    quiet_onnxruntime()
    with tempfile.TemporaryDirectory(prefix="cmsnet-head-") as tmp:
        rewritten = args.out or Path(tmp) / "nhwc_head.onnx"
        onnx.save(channels_last_head(onnx.load(str(args.artefact))), str(rewritten))
        result = _measure(args.artefact, rewritten, args)
    print(json.dumps(result["labels"]))
    print("\n| head | b1 median ms | std % | × vs the file's [95 %] | Resize + ArgMax kernels ms |")
    print("|---|---|---|---|---|")
    for name, row in result["timing"].items():
        iv = row["interval"]
        bracket = f" [{iv[0]:.2f}, {iv[1]:.2f}]" if iv else ""
        print(
            f"| {name} | {row['p50_ms']:.1f} | {row['std_pct']:.0f} | ×{row['vs_first']:.2f}"
            f"{bracket} | {row['resize_argmax_ms']:.2f} |"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


def _measure(original: Path, rewritten: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Labels of both on the generated frames, then both timed and profiled side by side."""
    files = {"nchw (the file's)": original, "nhwc": rewritten}
    predictors = {n: OrtPredictor(p, threads=args.threads) for n, p in files.items()}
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
        f"{cpu_name()} (ISA {cpu_isa()['class']}), {args.threads} threads, batch 1, "
        f"{args.iterations} interleaved runs of each, input {size[0]}×{size[1]}"
    )
    print(setup)
    frame = images[:1]
    timed = time_predictors(predictors, frame, args.iterations, 10, args.threads)
    feeds = {n: (files[n], {p.input_name: p.prepare(frame)}) for n, p in predictors.items()}
    profiles = kernel_profiles(feeds, args.threads, args.iterations, warmup_s=1.0)
    timing = {}
    for n in files:
        speedup = timed.speedups.get(n)
        head = [sum(ms for op, ms in run if op in ("Resize", "ArgMax")) for run in profiles[n]]
        timing[n] = {
            "p50_ms": timed.stats[n]["p50_ms"],
            "std_pct": timed.stats[n]["std_pct"],
            "vs_first": speedup["estimate"] if speedup else 1.0,
            "interval": speedup["interval"] if speedup else None,
            "resize_argmax_ms": float(np.median(head)),
        }
    return {
        "setup": setup,
        "labels": {"frames": len(images), "pixels": int(labels["nhwc"].size), "identical": same},
        "timing": timing,
    }


if __name__ == "__main__":
    main()
