"""INT8 for one recipe, every way we know, side by side in one run.

    python benchmarks/quantization.py recipes/cm3_int8.yaml [--data ROOT] [--iterations 30]
        [--skip qat,nncf-ac] [--qat-epochs 3] [--json out.json] [--plot out.png]

All variants start from the recipe's own FP32 export and use the recipe's calibration frames;
all but "float head" and the recipe quantize the head too, as the preset did before it kept it
float:

  previous recipe   8-bit weights, percentile 99.99, bias correction (the shipped preset until
                    the ISA fix: it saturates on CPUs without VNNI)
  half float        the previous recipe with what its budget kept in float when issue 23 was
                    filed (the stem, blocks 0–13's expansion and projection, the classifier)
  7-bit             7-bit weights (exact on every x86-64), percentile 99.99, bias correction
  7-bit mse         + per-tensor MSE range search instead of one global percentile
  7-bit mse head    + the classifier, its upsample and the ArgMax in float (the preset's default
                    since: 8-bit logits tie at class boundaries)
  7-bit mse adaround  + AdaRound weight rounding (no bias correction: the rounding replaces it)
  7-bit mse qat     + quantization-aware fine-tuning (Adam, ``--qat-epochs`` on the train split)
  nncf ptq          NNCF's default post-training INT8 of the same ONNX graph
  nncf ac           NNCF's accuracy-controlled PTQ, the recipe's mIoU bound on the val split
  the recipe        the recipe's own quantize step, accuracy budget included

Each variant is scored against the FP32 ONNX on the val split (the columns to choose by) and on
the eval split (what the chosen row delivers): mIoU drop over the classes present, the worst
condition, pixel agreement; convs left in float; whether this CPU computes its int8 convs exactly;
CPU minutes to build; batch-1 latency in ONNX Runtime and in OpenVINO, each runtime's variants
timed interleaved in one loop. Prints a Markdown table (docs/quantization.md's comes from here).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from cmsnet_export.bench import cpu_isa, cpu_name
from cmsnet_export.describe import conv_precisions
from cmsnet_export.errors import RecipeError
from cmsnet_export.latency import time_predictors
from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.quantization import FrameReader, select_calibration_frames
from cmsnet_export.quantization.config import QuantizeConfig
from cmsnet_export.quantization.exactness import check_int8_exactness
from cmsnet_export.report.format import pct_interval, pp_interval
from cmsnet_export.runtimes import OpenVinoPredictor, OrtPredictor
from cmsnet_export.scoring import Evaluation, evaluate
from cmsnet_export.steps import STEPS
from cmsnet_export.variants import RecipeVariants, completed_change, row_figures

PERCENTILE = {"method": "percentile", "percentile": 99.99}
#: What the budget kept in float when issue 23 was filed: the stem, blocks 0–13's expansion and
#: projection convs, the classifier (block 0 has no expansion: its conv.0 is the depthwise)
HALF_FLOAT = [
    "/model/backbone/stem/*",
    "/model/backbone/blocks.0/conv/conv.1/*",
    "/model/backbone/blocks.[1-9]/conv/conv.[02]/*",
    "/model/backbone/blocks.1[0-3]/conv/conv.[02]/*",
    "/model/classifier/Conv",
]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("recipe", type=Path)
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--qat-epochs", type=int, default=3)
    parser.add_argument("--skip", default="", help="comma-separated variant keys to leave out")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument(
        "--from-json", type=Path, default=None, help="print the table and plot of a saved run"
    )
    parser.add_argument("--brief", action="store_true", help="the README's columns")
    parser.add_argument(
        "--variants",
        type=json.loads,
        default=None,
        help='instead of the rows above, JSON {"key": change to the recipe\'s quantize config}, '
        'e.g. \'{"32 frames": {"calibration": {"frames": 32}}}\' (no budget unless the change '
        "sets accuracy, merged into the recipe's)",
    )
    args = parser.parse_args()
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        print(f"{saved['setup']}\n")
        _print_table(saved["rows"], args.brief)
        if args.plot:
            _plot(saved["rows"], args.plot)
        return
    quiet_onnxruntime()
    with RecipeVariants.opened(args.recipe, args.data, "cmsnet-quant-bench-") as v:
        _run(v, args)


def _variants(recipe: QuantizeConfig, qat_epochs: int) -> dict[str, dict[str, Any]]:
    """key → (label, change to the recipe's quantize config); ``None`` change: not ours."""
    calibration = recipe.calibration
    pct, mse = (calibration.model_copy(update=u) for u in (PERCENTILE, {"method": "mse"}))
    fixed: dict[str, Any] = {"accuracy": None, "exclude": [], "float_head": False}
    qat = {
        "epochs": qat_epochs,
        "optimizer": "adam",
        "lr": 2e-5,
        "val": {"split": "val", "count": 8},
        "keep_best": True,
    }
    return {
        "previous": {
            "label": "previous recipe (8-bit, percentile, bias corr.)",
            "change": {**fixed, "weight_bits": 8, "calibration": pct, "bias_correction": True},
        },
        "issue23": {
            "label": "half float (issue 23's artefact: 29 convs in float)",
            "change": {
                **fixed,
                "weight_bits": 8,
                "calibration": pct,
                "bias_correction": True,
                "exclude": HALF_FLOAT,
            },
        },
        "7bit": {
            "label": "7-bit, percentile, bias corr.",
            "change": {**fixed, "weight_bits": 7, "calibration": pct, "bias_correction": True},
        },
        "mse": {
            "label": "7-bit, mse, bias corr.",
            "change": {**fixed, "weight_bits": 7, "calibration": mse, "bias_correction": True},
        },
        "head": {
            "label": "7-bit, mse, bias corr., float head",
            "change": {
                **fixed,
                "weight_bits": 7,
                "calibration": mse,
                "bias_correction": True,
                "float_head": True,
            },
        },
        "adaround": {
            "label": "7-bit, mse, AdaRound",
            "change": {
                **fixed,
                "weight_bits": 7,
                "calibration": mse,
                "bias_correction": False,
                "adaround": {},
            },
        },
        "qat": {
            "label": f"7-bit, mse, bias corr., QAT ({qat_epochs} epochs)",
            "change": {
                **fixed,
                "weight_bits": 7,
                "calibration": mse,
                "bias_correction": True,
                "qat": qat,
            },
        },
        "nncf-ptq": {"label": "NNCF default PTQ", "change": None},
        "nncf-ac": {"label": "NNCF accuracy-controlled PTQ", "change": None},
        "recipe": {"label": "the recipe (with its budget)", "change": {}},
    }


def _custom(recipe: QuantizeConfig, changes: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``--variants``: each change merged into the recipe's quantize config one level deep
    (``calibration`` and ``accuracy`` keep the recipe's other fields); no budget unless set."""
    out = {}
    for key, change in changes.items():
        merged = {"accuracy": None} | completed_change(recipe, change, ("calibration", "accuracy"))
        out[key] = {"label": key, "change": merged}
    return out


def _run(v: RecipeVariants, args: argparse.Namespace) -> None:
    base = v.base
    recipe_cfg = v.steps["quantize"]
    assert isinstance(recipe_cfg, QuantizeConfig)
    ctx = v.fork(base)
    STEPS["remove"].apply(v.steps["remove"], ctx)
    fp32 = v.export_fp32(ctx, "fp32")
    calib = select_calibration_frames(base.data.frames, base.eval_frames, recipe_cfg.calibration)
    _, calib_images, _ = base.load(calib)
    val = base.load(base.data.split("val"))
    skip = set(filter(None, args.skip.split(",")))
    header = (
        f"{v.recipe.model.arrangement or ''} on {base.data.source}: {len(val[0])} val / "
        f"{len(v.frames)} test frames, {len(calib)} calibration frames; {cpu_name()} "
        f"(ISA {cpu_isa()['class']}), {args.threads} threads, {args.iterations} interleaved runs"
    )
    built: dict[str, Path] = {}
    rows: dict[str, dict[str, Any]] = {}
    variants = (
        _custom(recipe_cfg, args.variants)
        if args.variants
        else _variants(recipe_cfg, args.qat_epochs)
    )
    for key, spec in variants.items():
        if key in skip:
            continue
        started = time.process_time()
        try:
            if spec["change"] is None:
                path = _nncf(key, v.work, fp32, calib_images, val, base.class_names, recipe_cfg)
            else:
                config = QuantizeConfig.model_validate(
                    recipe_cfg.model_dump()
                    | {
                        k: c.model_dump() if hasattr(c, "model_dump") else c
                        for k, c in spec["change"].items()
                    }
                )
                path = _ours(v, fp32, key, config)
        except RecipeError as exc:
            rows[key] = {"label": spec["label"], "failed": str(exc).split(" (measured")[0]}
            continue
        built[key] = path
        graph = onnx.load(str(path))
        rows[key] = {
            "label": spec["label"],
            "cpu_min": (time.process_time() - started) / 60,
            "convs_in_float": list(conv_precisions(graph).values()).count("float island"),
            "exact_here": check_int8_exactness(
                path, FrameReader(graph, calib_images[:1]).batch(0), args.threads
            )["exact"],
        }
        print(f"built {key} in {rows[key]['cpu_min']:.1f} CPU min", flush=True)
        _save(args.json, header, rows)  # an hour's run keeps what it has if it dies later
    for split, frames in (("val", val), ("test", v.base.load(base.eval_frames))):
        scored = _score(fp32, built, frames, base.class_names, args.threads)
        for key, evaluation in scored.items():
            rows[key][split] = evaluation
        _save(args.json, header, rows)
    rows_ok = {k: r for k, r in rows.items() if "failed" not in r}
    frame = calib_images[:1]
    for runtime, make in (("ort_ms", _ort), ("ov_ms", _openvino)):
        predictors = {"fp32": make(fp32, args.threads)} | {
            k: make(built[k], args.threads) for k in rows_ok
        }
        timed = time_predictors(predictors, frame, args.iterations, 3, args.threads)
        for key in rows_ok:
            rows[key][runtime] = timed.stats[key]["p50_ms"]
        rows.setdefault("fp32", {"label": "FP32 (the export)"})[runtime] = timed.stats["fp32"][
            "p50_ms"
        ]
    print(f"\n{header}\n")
    _print_table(rows)
    _save(args.json, header, rows)
    if args.plot:
        _plot(rows, args.plot)


def _save(path: Path | None, header: str, rows: dict[str, dict[str, Any]]) -> None:
    if path is not None:
        tmp = path.with_suffix(".part")
        tmp.write_text(json.dumps({"setup": header, "rows": rows}, indent=2))
        tmp.replace(path)


def _ours(v: RecipeVariants, fp32: Path, key: str, config: QuantizeConfig) -> Path:
    ctx = v.fork(v.base, key)
    ctx.onnx_path = ctx.float_onnx_path = fp32
    if config.accuracy is None:
        ctx.eval_frames = []  # scored below, alike for every variant
    STEPS["quantize"].apply(config, ctx)
    assert ctx.onnx_path is not None
    return ctx.onnx_path


def _nncf(
    key: str,
    work: Path,
    fp32: Path,
    calib_images: np.ndarray,
    val: tuple[Any, np.ndarray, np.ndarray],
    class_names: list[str],
    recipe: QuantizeConfig,
) -> Path:
    """NNCF's PTQ (or its accuracy-controlled PTQ, fitted on val) of the same ONNX graph."""
    try:
        import nncf  # an optional peer for this benchmark only
    except ImportError:
        raise RecipeError("nncf is not installed (pip install nncf)") from None

    model = onnx.load(str(fp32))
    reader = FrameReader(model, calib_images)
    calibration = nncf.Dataset(list(range(len(calib_images))), reader.batch)
    out = work / f"{key}.int8.onnx"
    if key == "nncf-ptq":
        quantized = nncf.quantize(model, calibration, subset_size=len(calib_images))
    else:
        frames, images, labels = val

        def validate(candidate: onnx.ModelProto, indices: Any) -> float:
            """mIoU (classes present) on the val frames NNCF asks for."""
            picked = list(indices)
            path = work / "nncf-ac-candidate.onnx"
            onnx.save(candidate, str(path))
            score = evaluate(
                {"q": _ort(path, 2, fp32)},
                [frames[i] for i in picked],
                images[picked],
                labels[picked],
                class_names,
                progress=False,
            )
            return float(score["q"].overall.miou or 0.0)

        bound = recipe.accuracy.max_miou_drop / 100 if recipe.accuracy else 0.003
        quantized = nncf.quantize_with_accuracy_control(
            model,
            calibration,
            nncf.Dataset(list(range(len(frames)))),
            validation_fn=validate,
            max_drop=bound,
            subset_size=len(calib_images),
        )
    onnx.save(quantized, str(out))
    return out


def _ort(path: Path, threads: int, metadata_from: Path | None = None) -> OrtPredictor:
    from cmsnet_export.artefact_metadata import read_metadata

    # the variant's own metadata first: its target says how it is scored (a TensorRT file as
    # the engine computes it); NNCF's files carry none, and take the FP32 export's
    meta = read_metadata(path) or (read_metadata(metadata_from) if metadata_from else None)
    return OrtPredictor(path, threads=threads, metadata=meta)


def _openvino(path: Path, threads: int) -> OpenVinoPredictor:
    return OpenVinoPredictor(path, threads=threads, metadata=_ort(path, threads).metadata)


def _score(
    fp32: Path,
    built: dict[str, Path],
    frames: tuple[Any, np.ndarray, np.ndarray],
    class_names: list[str],
    threads: int,
) -> dict[str, dict[str, Any]]:
    """Each variant against the FP32 ONNX on the same frames."""
    predictors: dict[str, Any] = {"fp32": _ort(fp32, threads)} | {
        key: _ort(path, threads, fp32) for key, path in built.items()
    }
    results: dict[str, Evaluation] = evaluate(predictors, *frames, class_names)
    first = next(iter(built), None)
    out = {}
    for key in built:
        f = row_figures(results, key, class_names, baseline=first, reference="fp32")
        out[key] = {
            "miou_drop_pp": f.drop,
            "miou_drop_pp_interval": f.drop_interval,
            "worst_condition": f.worst_condition,
            "worst_drop_pp": f.worst_drop,
            "pixel_agreement": f.agreement,
            "pixel_agreement_interval": f.agreement_interval,
            "agreement_per_condition": results[key].agreement_per_condition,
            # this row's agreement minus the first row's, resampled together (pp)
            "versus_first_pp": f.versus_baseline,
        }
    return out


Columns = Callable[[dict[str, Any]], str]


def _print_table(rows: dict[str, dict[str, Any]], brief: bool = False) -> None:
    """The Markdown table; ``brief``: the columns the README shows (choose on val, read test)."""

    def split(r: dict[str, Any], name: str) -> list[str]:
        s = r.get(name)
        if not s:
            return ["–"] * 5
        per_tag = s.get("agreement_per_condition")  # runs before 2026-12-22's second: none
        lowest = min(per_tag, key=per_tag.get) if per_tag else None
        versus = s.get("versus_first_pp")  # runs before 2026-12-24's seventh session: none
        return [
            f"{s['miou_drop_pp']:.2f}",
            f"{s['worst_condition']} {s['worst_drop_pp']:.2f}",
            pct_interval(s["pixel_agreement"] or 0, s.get("pixel_agreement_interval")),
            f"{lowest} {100 * per_tag[lowest]:.2f}" if lowest else "–",
            pp_interval(*versus) if versus else "–",
        ]

    def cells(r: dict[str, Any]) -> list[str]:
        return [
            r["label"],
            *split(r, "val"),
            *split(r, "test"),
            str(r.get("convs_in_float", "–")),
            ("yes" if r["exact_here"] else "no") if "exact_here" in r else "–",
            f"{r['ort_ms']:.1f}" if "ort_ms" in r else "–",
            f"{r['ov_ms']:.1f}" if "ov_ms" in r else "–",
            f"{r['cpu_min']:.1f}" if "cpu_min" in r else "–",
        ]

    header = [
        "variant", "val drop pp", "val worst condition pp", "val agreement %",
        "val lowest condition agreement %", "val agreement vs the first row", "test drop pp",
        "test worst condition pp", "test agreement %", "test lowest condition agreement %",
        "test agreement vs the first row", "convs in float", "exact here", "ORT ms",
        "OpenVINO ms", "CPU min",
    ]  # fmt: skip
    keep = [0, 3, 6, 7, 8, 11, 12, 13, 15] if brief else list(range(len(header)))
    print("| " + " | ".join(header[i] for i in keep) + " |")
    print("|" + "---|" * len(keep))
    for r in rows.values():
        if "failed" in r:
            print(f"| {r['label']} | failed: {r['failed']} |" + " |" * (len(keep) - 2))
            continue
        row = cells(r)
        print("| " + " | ".join(row[i] for i in keep) + " |")


def _plot(rows: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    markers = "osD^v<>Pp*hX"
    for i, r in enumerate(r for r in rows.values() if "test" in r and "ort_ms" in r):
        ax.scatter(r["ort_ms"], 100 * r["test"]["pixel_agreement"], marker=markers[i % 12],
                   s=60, label=r["label"])  # fmt: skip
    if "ort_ms" in rows.get("fp32", {}):
        ax.axvline(rows["fp32"]["ort_ms"], color="grey", linestyle="--", label="FP32 ONNX (ms)")
    ax.set_xlabel("ONNX Runtime batch-1 median ms (interleaved)")
    ax.set_ylabel("test pixel agreement with FP32 %")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
