"""Static int8 QDQ quantization with onnxruntime, per-target presets and an accuracy budget.

The float graph is pre-processed (shape inference, basic fusions), optionally equalized (CLE)
and bias-corrected, calibrated once on stratified train frames, then quantized in QDQ format.
QDQ rather than QOperator because every consumer reads it: onnxruntime fuses it into int8
kernels, TensorRT and OpenVINO take explicit Q/DQ as their quantization recipe. What the targets
need differs, hence presets (``quantization.presets``): onnxruntime, tensorrt, openvino.

The int8 graph is always scored against the float ONNX graph (not the PyTorch reference: the
question is what quantization itself cost). With ``accuracy`` set, while the budget is missed on
frames of ``accuracy.split`` (val) the most sensitive nodes are kept in float, a batch at a time,
and the step fails with the numbers if ``max_excluded`` nodes are not enough. The search is
fitted on val and the result then scored on the eval split, which no search saw: a budget chosen
and judged on the same frames reports the frames' luck, not the quantization's cost. Node names (for
``exclude`` too) are those of the graph after ``quant_pre_process``, i.e. the export's names.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import onnx
from onnxruntime.quantization import QuantType
from onnxruntime.quantization.shape_inference import quant_pre_process
from pydantic import Field, field_validator, model_validator

from ..artefact_metadata import Calibration, update_metadata
from ..data.kamino import spread
from ..errors import RecipeError
from ..metrics import HEADLINE_CLASSES, ConfusionMatrix, scores
from ..quantization.bias_correction import (
    measure_bias_corrections,
)
from ..quantization.calibration import (
    FrameReader,
    select_calibration_frames,
    tag_counts,
)
from ..quantization.equalize import equalize as cross_layer_equalize
from ..quantization.presets import TargetPreset, resolve_preset
from ..quantization.qdq_graph import (
    drop_unused_opsets,
    match_nodes,
    opset_version,
    qdq_summary,
    stem_convs,
)
from ..quantization.quantizer import QdqQuantizer
from ..quantization.sensitivity import (
    SQNR_FRAMES,
    activation_sqnr,
    rank_nodes,
    weight_sqnr,
    worst_tensors,
)
from ..quantization.tensorrt import (
    tensor_amax,
    trtexec_shapes,
    write_dynamic_range,
    write_tensorrt_cache,
)
from ..runtimes import OrtPredictor
from .base import StepConfig, StepContext, StepResult


class CalibrationConfig(StepConfig):
    frames: int = Field(32, ge=1, description="how many calibration frames to use")
    split: str = Field("train", description="split to draw them from (never the eval split)")
    stratify: Literal["condition", "none"] = Field(
        "condition", description="condition: equal share per day/evening/night/rain/dusty/unpaved"
    )
    seed: int = 0
    method: Literal["minmax", "entropy", "percentile"] = "minmax"
    percentile: float = Field(
        99.999, gt=0.0, le=100.0, description="kept range for method: percentile"
    )


class AccuracyConfig(StepConfig):
    max_miou_drop: float = Field(
        ge=0.0, description="allowed mIoU drop vs the float ONNX, in percentage points"
    )
    max_excluded: int = Field(20, ge=0, description="most nodes kept in float before giving up")
    split: str = Field(
        "val", description="split the fallback search is fitted on (never the eval split)"
    )
    frames: int | None = Field(
        None, ge=1, description="frames of that split measured on, spread over it (default: all)"
    )
    method: Literal["sqnr", "drop_one"] = Field(
        "sqnr", description="sqnr: rank by per-tensor SQNR; drop_one: measure each candidate"
    )
    batch: int = Field(2, ge=1, description="nodes kept in float per round")
    max_condition_drop: float | None = Field(
        None, ge=0.0, description="allowed mIoU drop of any one condition (day, rain, dusty…), pp"
    )
    min_pixel_agreement: float | None = Field(
        None, ge=0.0, le=1.0, description="least share of pixels labelled as the float model does"
    )


class QuantizeConfig(StepConfig):
    calibration: CalibrationConfig = Field(
        default_factory=lambda: CalibrationConfig.model_validate({})
    )
    per_channel: bool = True
    activation_type: Literal["int8", "uint8"] | None = Field(
        None,
        description="None: the target's default: uint8 for onnxruntime/openvino (x86's U8S8 VNNI "
        "kernels, measured 2× faster than int8 activations on this CPU), int8 for tensorrt",
    )
    activation_symmetric: bool | None = Field(None, description="None: the target's default")
    weight_symmetric: bool | None = Field(None, description="None: the target's default")
    exclude: list[str] = Field(
        default_factory=list, description="node names or fnmatch patterns kept in float"
    )
    float_stem: bool | None = Field(
        None,
        description="keep convs reading ≤ 4 channels (the stem on the RGB image) in float. None: "
        "the target's default: yes for onnxruntime (its int8 kernel on 3 input channels took "
        "3.1 ms vs 1.6 ms float for CM3's stem on this CPU), no for tensorrt/openvino",
    )
    target: Literal["onnxruntime", "tensorrt", "openvino"] = "onnxruntime"
    accuracy: AccuracyConfig | None = None
    equalize: bool = Field(False, description="cross-layer equalization before calibration")
    bias_correction: bool = Field(False, description="correct conv biases for weight rounding")
    tensorrt_calibration_cache: bool = Field(
        False, description="also write a native TensorRT calibration.cache for the FP32 ONNX"
    )
    tensorrt_version: str = Field("8.6.1", description="TensorRT version named in the cache")

    @field_validator("tensorrt_version")
    @classmethod
    def _version(cls, value: str) -> str:
        if not re.fullmatch(r"\d+\.\d+\.\d+(\.\d+)?", value):
            raise ValueError(f"expected a TensorRT version such as 8.6.1, got {value!r}")
        return value

    @model_validator(mode="after")
    def _tensorrt_is_symmetric_int8(self) -> QuantizeConfig:
        if self.target == "tensorrt":
            if self.activation_type == "uint8":
                raise ValueError(
                    "target tensorrt needs activation_type int8 (no uint8 in TensorRT)"
                )
            if self.activation_symmetric is False or self.weight_symmetric is False:
                raise ValueError("target tensorrt needs symmetric quantization (zero points 0)")
        return self


# ------------------------------------------------------------------ accuracy


@dataclass
class _Measurement:
    """One model's scores on the eval frames, overall and per condition, and its labels."""

    overall: Any
    per_condition: dict[str, Any]
    predictions: list[np.ndarray]

    @property
    def miou(self) -> float | None:
        return self.overall.miou

    @property
    def miou_headline(self) -> float | None:
        return self.overall.miou_headline


def _scores(
    predictor: OrtPredictor,
    frames: list[Any],
    images: np.ndarray,
    labels: np.ndarray,
    names: list[str],
) -> _Measurement:
    cm = ConfusionMatrix(len(names))
    by_tag: dict[str, ConfusionMatrix] = {}
    predictions = []
    for i, frame in enumerate(frames):
        pred = predictor(images[i : i + 1])[0]
        cm.update(labels[i], pred)
        for tag in frame.tags:
            by_tag.setdefault(tag, ConfusionMatrix(len(names))).update(labels[i], pred)
        predictions.append(pred.astype(np.uint8))
    return _Measurement(
        overall=scores(cm, names, HEADLINE_CLASSES),
        per_condition={t: scores(m, names, HEADLINE_CLASSES) for t, m in sorted(by_tag.items())},
        predictions=predictions,
    )


def _agreement(reference: _Measurement, candidate: _Measurement) -> float:
    same = sum(
        int((a == b).sum())
        for a, b in zip(reference.predictions, candidate.predictions, strict=True)
    )
    return same / max(1, sum(p.size for p in reference.predictions))


def _worst_condition(reference: _Measurement, candidate: _Measurement) -> tuple[str, float]:
    drops = [
        (tag, 100.0 * (ref.miou - candidate.per_condition[tag].miou))
        for tag, ref in reference.per_condition.items()
        if ref.miou is not None and candidate.per_condition[tag].miou is not None
    ]
    return max(drops, key=lambda d: d[1], default=("none", 0.0))


def _violations(acc: AccuracyConfig, reference: _Measurement, current: _Measurement) -> list[str]:
    """Every part of the accuracy budget the quantized model misses, worded for the user."""
    out = []
    drop = _drop_pp(reference, current)
    if drop > acc.max_miou_drop:
        out.append(f"mIoU drop {drop:.3f} pp > {acc.max_miou_drop} pp")
    if acc.max_condition_drop is not None:
        tag, worst = _worst_condition(reference, current)
        if worst > acc.max_condition_drop:
            out.append(f"{tag} drop {worst:.3f} pp > {acc.max_condition_drop} pp")
    if acc.min_pixel_agreement is not None:
        agreement = _agreement(reference, current)
        if agreement < acc.min_pixel_agreement:
            out.append(f"pixel agreement {agreement:.4%} < {acc.min_pixel_agreement:.2%}")
    return out


def _round_record(excluded: int, reference: _Measurement, current: _Measurement) -> dict[str, Any]:
    tag, worst = _worst_condition(reference, current)
    return {
        "excluded": excluded,
        "miou_drop_pp": _drop_pp(reference, current),
        "worst_condition": tag,
        "worst_condition_drop_pp": worst,
        "pixel_agreement": _agreement(reference, current),
    }


def _drop_pp(reference: Any, candidate: Any) -> float:
    if reference.miou is None or candidate.miou is None:
        raise RecipeError("quantize.accuracy: no class present in the eval frames; no mIoU")
    return (reference.miou - candidate.miou) * 100.0


# ------------------------------------------------------------------ the step


def apply(config: QuantizeConfig, ctx: StepContext) -> StepResult:
    if ctx.onnx_path is None:
        raise RecipeError("quantize must come after export (there is no ONNX graph yet)")
    if ctx.precision != "fp32":
        raise RecipeError(f"quantize needs an FP32 graph, but the current one is {ctx.precision}")
    source = ctx.onnx_path
    tmp = ctx.workdir / "quantize.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        return _apply(config, ctx, source, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _apply(config: QuantizeConfig, ctx: StepContext, source: Path, tmp: Path) -> StepResult:
    checks: dict[str, Any] = {"target": config.target}
    preset = resolve_preset(config, opset_version(onnx.load(str(source), load_external_data=False)))

    # 1. calibration and fitting frames (selected before any heavy work: a bad split fails fast)
    all_frames = ctx.data.frames if ctx.data is not None else []
    fit_frames = _fit_frames(config.accuracy, ctx)
    selected = select_calibration_frames(
        all_frames, [*ctx.eval_frames, *fit_frames], config.calibration
    )
    calib_frames, calib_images, _ = ctx.load(selected)
    if len(calib_frames) < config.calibration.frames:
        ctx.log(
            f"quantize: {len(calib_frames)} calibration frame(s) available, "
            f"{config.calibration.frames} requested"
        )
    checks["calibration"] = {
        "frames": [f.rel for f in calib_frames],
        "tags": tag_counts(calib_frames),
        "split": config.calibration.split,
        "stratify": config.calibration.stratify,
        "seed": config.calibration.seed,
        "method": config.calibration.method,
        **(
            {"percentile": config.calibration.percentile}
            if config.calibration.method == "percentile"
            else {}
        ),
    }

    # 2. pre-processing (+ CLE, + bias correction)
    pre = tmp / "preprocessed.onnx"
    quant_pre_process(str(source), str(pre))
    model = onnx.load(str(pre))
    reader = FrameReader(model, calib_images)
    if config.equalize:
        model, report = cross_layer_equalize(model)
        checks["equalization"] = {k: v for k, v in report.to_dict().items() if k != "details"}
    node_names = [n.name for n in model.graph.node]
    user_excluded, unused = match_nodes(config.exclude, node_names)
    if unused:
        raise RecipeError(
            f"quantize.exclude: {', '.join(map(repr, unused))} match(es) no node of the graph "
            f"(node names look like {node_names[0]!r})"
        )
    stem = [n for n in stem_convs(model) if n not in user_excluded] if preset.float_stem else []
    user_excluded += stem
    quantized_nodes = [
        n for n in model.graph.node if n.op_type in preset.op_types and n.name not in user_excluded
    ]
    corrections: dict[str, np.ndarray] = {}
    if config.bias_correction:
        ctx.log(f"quantize: bias correction of {len(quantized_nodes)} node(s)")
        corrections = measure_bias_corrections(
            model,
            reader,
            [n.name for n in quantized_nodes if n.op_type == "Conv"],
            per_channel=config.per_channel,
            symmetric=preset.weight_symmetric,
            threads=ctx.threads,
        )
        shifts = [float(np.abs(v).max()) for v in corrections.values()]
        checks["bias_correction"] = {
            "convs": len(corrections),
            "max_abs_shift": max(shifts) if shifts else None,
            "median_max_abs_shift": float(np.median(shifts)) if shifts else None,
        }

    out = ctx.workdir / "model.int8.onnx"
    run = QdqQuantizer(model, corrections, reader, preset, config, tmp, out)
    ctx.log(
        f"quantize: {config.calibration.method} calibration on {len(calib_frames)} frame(s), "
        "then int8 QDQ"
    )
    run.quantize(user_excluded)

    # 3. per-tensor SQNR (always reported; the ranking for the fallback)
    ctx.log(
        f"quantize: SQNR of every quantized tensor on {min(SQNR_FRAMES, len(calib_frames))} frame(s)"
    )
    act = activation_sqnr(run.float_input, out, reader, tmp, SQNR_FRAMES)
    wts = weight_sqnr(model, quantized_nodes, config.per_channel, preset.weight_symmetric)
    checks["worst_tensors_sqnr"] = _rounded(worst_tensors(act, wts))
    checks["sqnr_frames"] = min(SQNR_FRAMES, len(calib_frames))

    # 4. accuracy budget
    excluded = list(user_excluded)
    auto: list[dict[str, Any]] = []
    if config.accuracy is not None or ctx.eval_frames:
        auto, accuracy = _fallback(
            config.accuracy,
            ctx,
            fit_frames,
            run,
            source,
            model,
            quantized_nodes,
            act,
            wts,
            excluded,
        )
        checks["accuracy"] = accuracy
        excluded += [a["node"] for a in auto]

    checks["excluded"] = (
        [
            {
                "pattern": p,
                "nodes": match_nodes([p], node_names)[0],
                "reason": "listed in quantize.exclude",
            }
            for p in config.exclude
        ]
        + [
            {"node": n, "op": "Conv", "reason": f"float_stem ({config.target} preset)"}
            for n in stem
        ]
        + [
            {
                "node": a["node"],
                "op": a["op"],
                "reason": a["reason"],
                "sqnr_db": _r(a.get("sqnr_db")),
                "worst_tensor": a.get("worst"),
                **({"drop_pp_alone": _r(a["drop_pp_alone"])} if "drop_pp_alone" in a else {}),
            }
            for a in auto
        ]
    )
    int8_model = onnx.load(str(out))
    drop_unused_opsets(int8_model)
    update_metadata(
        int8_model,
        precision="int8",
        target=config.target,
        calibration=Calibration(
            method=config.calibration.method,
            frames=len(calib_frames),
            split=config.calibration.split,
        ),
    )
    onnx.save(int8_model, str(out))
    checks["qdq"] = qdq_summary(int8_model)
    checks["op_types_quantized"] = sorted({n.op_type for n in quantized_nodes})
    checks["bytes_float"] = source.stat().st_size
    checks["bytes_int8"] = out.stat().st_size
    checks["size_ratio"] = out.stat().st_size / source.stat().st_size

    # 5. TensorRT's own calibration cache for the FP32 graph
    float_onnx = ctx.float_onnx_path or source
    if config.tensorrt_calibration_cache:
        amax = tensor_amax(float_onnx, reader, config.calibration, tmp)
        cache = write_tensorrt_cache(
            amax, ctx.workdir / "calibration.cache", config.tensorrt_version
        )
        ranges = write_dynamic_range(amax, ctx.workdir / "dynamic_range.txt")
        ctx.extra_files["calibration.cache"] = cache
        ctx.extra_files["dynamic_range.txt"] = ranges
        checks["tensorrt_calibration_cache"] = {
            "tensors": len(amax),
            "header": cache.read_text().splitlines()[0],
            "for": float_onnx.name,
        }

    ctx.onnx_path = out
    ctx.precision = "int8"
    ctx.notes.extend(_notes(config, preset, out, float_onnx, checks))
    kept = len(excluded)
    summary = (
        f"int8 QDQ for {config.target} ({config.calibration.method} calibration on "
        f"{len(calib_frames)} frames), file {checks['size_ratio']:.0%} of float"
        + (f", {kept} node(s) kept in float" if kept else "")
    )
    if "accuracy" in checks:
        fitted, reported = checks["accuracy"]["fitted"], checks["accuracy"]["reported"]
        if fitted is not None:
            summary += (
                f", budget fitted on {fitted['split']} ({len(fitted['frames'])} frames): mIoU drop "
                f"{fitted['miou_drop_pp']:.2f} pp"
            )
        summary += (
            f", on {reported['split']} ({len(reported['frames'])} frames): mIoU drop "
            f"{reported['miou_drop_pp']:.2f} pp vs float ONNX"
        )
        if reported["holds"] is False:
            summary += f"; BUDGET MISSED on {reported['split']}: {'; '.join(reported['missed'])}"
    return StepResult(summary=summary, checks=checks)


def _fit_frames(acc: AccuracyConfig | None, ctx: StepContext) -> list[Any]:
    """The frames the budget's search is fitted on: ``acc.split``, never an eval frame."""
    if acc is None:
        return []
    eval_splits = sorted({f.split for f in ctx.eval_frames})
    if acc.split in eval_splits:
        raise RecipeError(
            f"quantize.accuracy.split is {acc.split!r}, the eval split; a budget fitted on the "
            "frames it is reported on reports their luck: fit it on val"
        )
    frames = [f for f in (ctx.data.frames if ctx.data is not None else []) if f.split == acc.split]
    if not frames:
        raise RecipeError(
            f"quantize.accuracy: split {acc.split!r} has no frames to fit the budget on"
        )
    eval_keys = {f.rel for f in ctx.eval_frames}
    leaked = sorted(f.rel for f in frames if f.rel in eval_keys)
    if leaked:
        raise RecipeError(
            f"quantize.accuracy: {len(leaked)} frame(s) of split {acc.split!r} are also eval "
            f"frames ({', '.join(leaked[:5])}); fitting and reporting must be disjoint"
        )
    return spread(frames, acc.frames) if acc.frames else frames


def _fallback(
    acc: AccuracyConfig | None,
    ctx: StepContext,
    fit_frames: list[Any],
    run: QdqQuantizer,
    float_onnx: Path,
    model: onnx.ModelProto,
    quantized_nodes: list[onnx.NodeProto],
    act: dict[str, dict[str, float]],
    wts: dict[str, float],
    excluded: list[str],
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """With a budget, keep the most sensitive nodes in float until it holds on ``fit_frames``;
    then (and without a budget, alone) score the result on the eval frames.
    """
    if not ctx.eval_frames:
        raise RecipeError("quantize.accuracy: there are no eval frames to measure the drop on")
    names = list(ctx.class_names)

    def on(frames: list[Any]) -> Any:
        frames, images, labels = ctx.load(frames)
        reference = _scores(
            OrtPredictor(float_onnx, threads=ctx.threads, name="float"),
            frames,
            images,
            labels,
            names,
        )

        def measure() -> _Measurement:
            int8 = OrtPredictor(run.out, threads=ctx.threads, name="int8")
            return _scores(int8, frames, images, labels, names)

        return frames, reference, measure

    auto: list[dict[str, Any]] = []
    fitted = None
    if acc is not None:
        ctx.log(f"quantize: fitting the budget on {len(fit_frames)} {acc.split} frame(s)")
        frames, reference, measure = on(fit_frames)
        current = measure()
        history = [_round_record(0, reference, current)]
        _log_round(ctx, 0, history[-1], 0)
        ranking = rank_nodes(
            model, [n for n in quantized_nodes if n.name not in excluded], act, wts
        )
        reason = "lowest SQNR"
        if acc.method == "drop_one" and _violations(acc, reference, current):
            ranking, reason = (
                _drop_one(acc, run, excluded, ranking, measure, reference),
                "drop-one gain",
            )
        while missed := _violations(acc, reference, current):
            if len(auto) >= acc.max_excluded or len(auto) >= len(ranking):
                limit = (
                    f"max_excluded {acc.max_excluded}"
                    if len(auto) >= acc.max_excluded
                    else "no quantized node left to keep in float"
                )
                raise RecipeError(
                    f"quantize.accuracy: {'; '.join(missed)} after keeping {len(auto)} node(s) "
                    f"in float ({limit}) (measured on {len(frames)} {acc.split} frames against "
                    f"the float ONNX; int8 mIoU {current.miou * 100:.2f} %, float "
                    f"{reference.miou * 100:.2f} %); kept in float: "
                    + (", ".join(a["node"] for a in auto) or "none")
                )
            take = min(acc.batch, acc.max_excluded - len(auto))
            for entry in ranking[len(auto) : len(auto) + take]:
                auto.append(
                    {**entry, "reason": f"accuracy budget ({reason}, fitted on {acc.split})"}
                )
            run.quantize(excluded + [a["node"] for a in auto])
            current = measure()
            history.append(_round_record(len(auto), reference, current))
            _log_round(ctx, len(history) - 1, history[-1], take)
        fitted = {
            **_split_record(acc.split, frames, reference, current, acc),
            "rounds": _rounded(history),
        }
    ctx.log(f"quantize: measuring int8 against float on {len(ctx.eval_frames)} eval frame(s)")
    frames, reference, measure = on(ctx.eval_frames)
    reported = _split_record(frames[0].split, frames, reference, measure(), acc)
    return auto, {
        "reference": "float ONNX",
        "budget": acc.model_dump() if acc is not None else None,
        "method": acc.method if acc is not None else None,
        "fitted": fitted,
        "reported": reported,
    }


def _log_round(ctx: StepContext, i: int, record: dict[str, Any], added: int) -> None:
    """One line per budget round, so a long fallback shows what it tried and what it measured."""
    ctx.log(
        f"quantize: budget round {i}: {record['excluded']} node(s) kept in float (+{added}), "
        f"mIoU drop {record['miou_drop_pp']:.3f} pp, worst condition "
        f"{record['worst_condition']} {record['worst_condition_drop_pp']:.3f} pp, "
        f"pixel agreement {100 * record['pixel_agreement']:.3f} %"
    )


def _split_record(
    split: str,
    frames: list[Any],
    reference: _Measurement,
    current: _Measurement,
    acc: AccuracyConfig | None,
) -> dict[str, Any]:
    """One split's scores of the final int8 graph against the float ONNX, and the budget's
    verdict on them (``holds`` is None without a budget)."""
    missed = _violations(acc, reference, current) if acc is not None else []
    headline_drop = (
        (reference.miou_headline - current.miou_headline) * 100.0
        if reference.miou_headline is not None and current.miou_headline is not None
        else None
    )
    return {
        "split": split,
        "frames": [f.rel for f in frames],
        "miou_float": reference.miou,
        "miou_int8": current.miou,
        "miou_drop_pp": _drop_pp(reference, current),
        "miou_headline_float": reference.miou_headline,
        "miou_headline_int8": current.miou_headline,
        "miou_headline_drop_pp": headline_drop,
        "per_condition_drop_pp": {
            tag: _r(100.0 * (ref.miou - current.per_condition[tag].miou))
            for tag, ref in reference.per_condition.items()
            if ref.miou is not None and current.per_condition[tag].miou is not None
        },
        "worst_condition": dict(
            zip(("condition", "drop_pp"), _worst_condition(reference, current), strict=True)
        ),
        "pixel_agreement": _agreement(reference, current),
        "holds": None if acc is None else not missed,
        "missed": missed,
    }


def _drop_one(
    acc: AccuracyConfig,
    run: QdqQuantizer,
    excluded: list[str],
    ranking: list[dict[str, Any]],
    measure: Any,
    reference: Any,
) -> list[dict[str, Any]]:
    """Re-rank the SQNR shortlist by the measured mIoU gain of keeping each node alone in float.

    Each candidate costs one quantization and one evaluation, so only the 3 × max_excluded
    lowest-SQNR nodes are measured; the rest keep their SQNR order behind them.
    """
    shortlist = ranking[: max(3 * acc.max_excluded, acc.batch)]
    measured = []
    for entry in shortlist:
        run.quantize([*excluded, entry["node"]])
        measured.append({**entry, "drop_pp_alone": _drop_pp(reference, measure())})
    measured.sort(key=lambda e: e["drop_pp_alone"])
    return measured + ranking[len(shortlist) :]


def _notes(
    config: QuantizeConfig,
    preset: TargetPreset,
    out: Path,
    float_onnx: Path,
    checks: dict[str, Any],
) -> list[str]:
    notes = [
        f"int8 ({config.target} preset): {out.name} is a QDQ graph calibrated with "
        f"{config.calibration.method} on {len(checks['calibration']['frames'])} "
        f"{config.calibration.split} frames."
    ]
    if config.target == "tensorrt":
        notes.append(
            "TensorRT preset: symmetric int8 (zero points 0), weights kept in float with Q/DQ "
            "pairs, one Q/DQ pair per consumer, residual Add inputs quantized, Softmax/ArgMax "
            "left in float."
        )
        notes.append(
            f"TensorRT engine from the QDQ graph: trtexec --onnx={out.name} --int8 --fp16 "
            f"--saveEngine={out.stem}.plan{trtexec_shapes(out)}"
        )
    if config.tensorrt_calibration_cache:
        notes.append(
            f"TensorRT engine from the FP32 graph with the calibration cache (implicit "
            f"quantization, TensorRT {config.tensorrt_version}): trtexec --onnx={float_onnx.name} "
            f"--int8 --calib=calibration.cache --saveEngine={float_onnx.stem}.calibrated-int8.plan"
            f"{trtexec_shapes(float_onnx)} "
            "(the cache is tied to the TensorRT version in its header)"
        )
    if config.target == "openvino":
        notes.append("OpenVINO reads the QDQ graph directly: ov.convert_model('model.int8.onnx').")
    if config.target != "tensorrt":
        kind = "int8" if preset.activation_type == QuantType.QInt8 else "uint8"
        sym = "symmetric" if preset.activation_symmetric else "asymmetric"
        notes.append(
            f"activations: {sym} {kind}, weights: int8 (per-channel: {config.per_channel})."
        )
    return notes


def _r(value: float | None) -> float | None:
    return None if value is None else round(float(value), 3)


def _rounded(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: (_r(v) if isinstance(v, float) else v) for k, v in row.items()} for row in rows]
