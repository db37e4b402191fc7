"""Our INT8 recipe side by side with plain `quantize_static` and a naive export, in one run.

    python benchmarks/quantization.py recipes/cm3_int8.yaml [--data ROOT] [--iterations 100]

Variants, all from the same checkpoint, calibration frames and eval frames:
  naive          softmax kept in the export, `quantize_static` defaults (QDQ, per-tensor, MinMax)
  plain          our exact removals + BN fusion, then `quantize_static` defaults
  ours           the recipe's own `quantize` step (per-channel, stratified calibration, budget)
  ours + cle     the same with cross-layer equalization
  ours, bc ...   the same with the recipe's bias_correction setting flipped
plus the FP32 export. Accuracy is against the PyTorch FP32 reference; latency is ONNX Runtime,
all variants timed interleaved in one loop so machine drift hits them alike. Prints a Markdown
table (the README's comes from here).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from pathlib import Path

from onnxruntime.quantization import QuantFormat, quantize_static

from cmsnet_export.cli import quiet_onnxruntime
from cmsnet_export.errors import RecipeError
from cmsnet_export.latency import time_interleaved
from cmsnet_export.pipeline import build_context
from cmsnet_export.recipe import load_recipe
from cmsnet_export.runtimes import OrtPredictor, TorchPredictor
from cmsnet_export.scoring import evaluate
from cmsnet_export.steps import STEPS
from cmsnet_export.steps.calibration import FrameReader, select_calibration_frames


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("recipe", type=Path)
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    quiet_onnxruntime()
    recipe, _ = load_recipe(args.recipe)
    if args.data is not None:
        recipe.data.root = args.data.resolve()
    steps = {s.name: s.config for s in recipe.steps}
    quant_cfg = steps["quantize"]
    work = Path(tempfile.mkdtemp(prefix="cmsnet-bench-"))
    base = build_context(recipe, work)
    eval_frames, images, labels = base.load(base.eval_frames)

    def export(name: str, remove_cfg: object) -> Path:
        ctx = copy.copy(base)
        ctx.model = copy.deepcopy(base.reference)
        ctx.workdir = work / name
        ctx.workdir.mkdir()
        STEPS["remove"].apply(remove_cfg, ctx)
        STEPS["fuse_bn"].apply(steps["fuse_bn"], ctx)
        STEPS["export"].apply(steps["export"], ctx)
        assert ctx.onnx_path is not None
        return ctx.onnx_path

    naive_fp32 = export("naive", STEPS["remove"].config(softmax="keep", dropout=True))
    fp32 = export("exact", steps["remove"])
    calib = select_calibration_frames(base.data.frames, base.eval_frames, quant_cfg.calibration)
    _, calib_images, _ = base.load(calib)

    def plain(source: Path, name: str) -> Path:
        out = work / f"{name}.int8.onnx"
        quantize_static(
            str(source),
            str(out),
            FrameReader(str(source), calib_images),
            quant_format=QuantFormat.QDQ,
        )
        return out

    failed: dict[str, str] = {}  # variant → why its accuracy budget could not be met

    def ours(name: str, **change: object) -> Path | None:
        ctx = copy.copy(base)
        ctx.workdir = work / name.replace(" ", "_")
        ctx.workdir.mkdir()
        ctx.onnx_path = ctx.float_onnx_path = fp32
        ctx.notes = []
        try:
            STEPS["quantize"].apply(quant_cfg.model_copy(update=change), ctx)
        except RecipeError as exc:
            failed[name] = str(exc).split(" (measured")[0]
            return None
        assert ctx.onnx_path is not None
        return ctx.onnx_path

    # the recipe's own bias_correction setting, and the other one
    toggled = f"ours, bias_correction {'off' if quant_cfg.bias_correction else 'on'}"
    built = {
        "fp32 (argmax)": fp32,
        "naive int8 (softmax kept, quantize_static defaults)": plain(naive_fp32, "naive"),
        "plain int8 (our export, quantize_static defaults)": plain(fp32, "plain"),
        "ours": ours("ours"),
        "ours + equalize": ours("ours + equalize", equalize=True),
        toggled: ours(toggled, bias_correction=not quant_cfg.bias_correction),
    }
    variants = {name: path for name, path in built.items() if path is not None}
    predictors = {"reference": TorchPredictor(base.reference, threads=args.threads)}
    predictors |= {
        name: OrtPredictor(path, threads=args.threads) for name, path in variants.items()
    }
    results = evaluate(predictors, eval_frames, images, labels, base.class_names)
    timed = time_interleaved(
        {"reference": (predictors["reference"].raw, "pytorch")}
        | {n: (predictors[n].raw, "onnxruntime") for n in variants},
        {n: p.prepare(images[:1]) for n, p in predictors.items()},  # type: ignore[attr-defined]
        batch=1,
        iterations=args.iterations,
        warmup=5,
        threads=args.threads,
    )
    ref = results["reference"].overall
    print(
        f"\n{recipe.model.arrangement or ''} on {base.data.source}, {len(eval_frames)} eval frames, "
        f"{len(calib)} calibration frames, {args.iterations} interleaved runs, {args.threads} threads\n"
    )
    print(
        "| variant | mIoU % | drop pp | headline drop pp | worst condition drop pp | pixel agreement % | mean ms | speedup vs PyTorch |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, ev in results.items():
        s = ev.overall
        worst = max(
            (
                100 * ((ref_c.miou or 0) - (ev.per_condition[tag].miou or 0))
                for tag, ref_c in results["reference"].per_condition.items()
            ),
            default=0.0,
        )
        print(
            f"| {name} | {100 * (s.miou or 0):.2f} | {100 * ((ref.miou or 0) - (s.miou or 0)):.2f} | "
            f"{100 * ((ref.miou_headline or 0) - (s.miou_headline or 0)):.2f} | {worst:.2f} | "
            f"{100 * (ev.agreement or 0):.2f} | {timed[name]['mean_ms']:.1f} | "
            f"{timed['reference']['mean_ms'] / timed[name]['mean_ms']:.2f} |"
        )
    for name, why in failed.items():
        print(f"| {name} | budget not met: {why} | | | | | | |")


if __name__ == "__main__":
    main()
