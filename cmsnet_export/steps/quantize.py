"""Static int8 QDQ quantization with onnxruntime, per-target presets and an accuracy budget.

The float graph is pre-processed (shape inference, basic fusions), optionally equalized (CLE)
and bias-corrected, calibrated once on stratified train frames, then quantized in QDQ format.
QDQ rather than QOperator because every consumer reads it: onnxruntime fuses it into int8
kernels, TensorRT and OpenVINO take explicit Q/DQ as their quantization recipe. What the targets
need differs, hence presets (``quantization.presets``). The int8 graph is scored against the
float ONNX graph; with ``accuracy`` set, the budget (``quantization.budget``), fitted on val and
reported on the eval split, keeps the most sensitive nodes in float until it holds. Node names
(for ``exclude`` too) are those of the graph after ``quant_pre_process``, i.e. the export's names.

This module is the recipe's side: the config and the order of the phases. The mechanisms live in
``cmsnet_export.quantization``.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import version_converter
from onnxruntime.quantization import QuantType
from onnxruntime.quantization.shape_inference import quant_pre_process

from ..artefact_metadata import (
    Calibration,
    Int8Arithmetic,
    Isa,
    metadata_of,
    prepare_input,
    read_metadata,
    update_metadata,
)
from ..bench import cpu_isa, cpu_name
from ..data.kamino import Frame
from ..deploy.targets import explicit_int8_build
from ..describe import conv_precisions
from ..errors import RecipeError
from ..latency import time_predictors
from ..quantization.adaround import adaround
from ..quantization.bias_correction import measure_bias_corrections
from ..quantization.budget import fit_frames, keep_nodes_in_float, score_on_eval
from ..quantization.calibration import FrameReader, select_calibration_frames, tag_counts
from ..quantization.config import QuantizeConfig
from ..quantization.equalize import equalize as cross_layer_equalize
from ..quantization.exactness import check_int8_exactness
from ..quantization.layer_program import quantize_program
from ..quantization.notes import exclusion_list, rounded_rows, step_notes, summary_line
from ..quantization.presets import TargetPreset, resolve_preset
from ..quantization.qat import quantization_aware_training
from ..quantization.qdq_graph import (
    drop_unused_opsets,
    head_nodes,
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
from ..quantization.tensorrt import tensor_amax, write_dynamic_range, write_tensorrt_cache
from ..quantization.tensorrt_standin import precision_note, precision_report
from ..runtimes import OrtPredictor
from .base import StepContext, StepResult

#: Q/DQ with per-channel weights needs DequantizeLinear's ``axis`` (opset 13).
QDQ_OPSET = 13


def apply(config: QuantizeConfig, ctx: StepContext) -> StepResult:
    source = ctx.fp32_graph("quantize")
    tmp = ctx.workdir / "quantize.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        return _apply(config, ctx, _qdq_opset(source, tmp), tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _qdq_opset(source: Path, tmp: Path) -> Path:
    """The float graph to quantize: ``source``, or an opset-13 copy of an older one (a TensorRT 5
    target's legacy form, which deploys itself with the calibration cache; its Q/DQ graph is the
    stand-in measured here, with the same network)."""
    model = onnx.load(str(source))
    if opset_version(model) >= QDQ_OPSET:
        return source
    upgraded = tmp / f"{source.stem}.opset{QDQ_OPSET}.onnx"
    onnx.save(version_converter.convert_version(model, QDQ_OPSET), str(upgraded))
    return upgraded


def _apply(config: QuantizeConfig, ctx: StepContext, source: Path, tmp: Path) -> StepResult:
    """The phases in order; each adds its checks in the order report.json lists them."""
    checks: dict[str, Any] = {"target": config.target}
    preset = resolve_preset(config, opset_version(onnx.load(str(source), load_external_data=False)))
    fit = fit_frames(config.accuracy, ctx)  # before any heavy work: a bad split fails fast
    calib_frames, calib_images = _calibration_frames(config, ctx, fit, checks)
    if ctx.target is not None and ctx.target.layer_program:
        return _layer_program(config, ctx, source, tmp, calib_frames, calib_images, checks)
    graph = _prepare(config, ctx, source, tmp, preset, calib_images, checks)
    out = ctx.workdir / "model.int8.onnx"
    quantizer = QdqQuantizer(graph.model, graph.corrections, graph.reader, preset, config, tmp, out)
    ctx.log(
        f"quantize: {config.calibration.method} calibration on {len(calib_frames)} frame(s), "
        "then int8 QDQ"
    )
    quantizer.quantize(graph.excluded)
    if config.adaround is not None:
        frames = graph.reader.images[: config.adaround.frames]
        graph.model, checks["adaround"] = adaround(
            config.adaround,
            quantizer,
            prepare_input(frames, graph.reader.spec),
            ctx.input_size,
            ctx.log,
        )
        quantizer.model, quantizer.corrections = graph.model, {}
        graph.corrections = {}
        quantizer.quantize(graph.excluded)
    if config.qat is not None:
        graph.model, checks["qat"] = quantization_aware_training(
            config.qat, ctx, quantizer, graph.excluded
        )
        graph.corrections = {}
    act, wts = _sensitivity(config, ctx, graph, quantizer, checks)
    auto = _accuracy(config, ctx, source, fit, graph, quantizer, act, wts, checks)
    checks["excluded"] = exclusion_list(config, graph.node_names, graph.preset_float, auto)
    _finish(config, ctx, out, source, len(calib_frames), graph, preset, checks)
    by_preset = {k["node"] for k in graph.preset_float}
    kept_nodes = [n for n in graph.excluded if n not in by_preset] + [a["node"] for a in auto]
    if kept_nodes:
        checks["float_island_cost"] = _island_cost(ctx, graph, quantizer, out, kept_nodes)
    float_onnx = ctx.float_onnx_path or source
    if config.tensorrt_calibration_cache:
        _tensorrt_files(config, ctx, float_onnx, graph.reader, tmp, checks)
    ctx.onnx_path = out
    ctx.precision = "int8"
    ctx.notes.extend(step_notes(config, preset, out, float_onnx, checks))
    if "tensorrt_precisions" in checks:
        ctx.notes.append(precision_note(checks["tensorrt_precisions"]))
    kept = len(graph.excluded) + len(auto)
    return StepResult(summary=summary_line(config, len(calib_frames), kept, checks), checks=checks)


def _layer_program(
    config: QuantizeConfig,
    ctx: StepContext,
    source: Path,
    tmp: Path,
    calib_frames: list[Frame],
    calib_images: np.ndarray,
    checks: dict[str, Any],
) -> StepResult:
    """A board that builds from the layer program: its ranges and the interpreter's INT8 as the
    stand-in (``quantization.layer_program``); the cache for trtexec's path beside them."""
    out = quantize_program(config, ctx, calib_frames, calib_images, checks)
    float_onnx = ctx.float_onnx_path or source
    if config.tensorrt_calibration_cache:
        reader = FrameReader(onnx.load(str(source)), calib_images)
        _tensorrt_files(config, ctx, float_onnx, reader, tmp, checks)
    ctx.onnx_path = out
    ctx.precision = "int8"
    program = checks["layer_program_int8"]
    ctx.notes.append(
        f"INT8 as the board's builder sets it up: {program['ranged_tensors']} dynamic ranges "
        f"({config.calibration.method}, {len(calib_frames)} frames) in network.ranges, "
        f"{program['weights'].replace('_', '-')} symmetric weights"
        + (", biases corrected for the weights' rounding" if config.bias_correction else "")
        + f"; {out.name} is the interpreter's INT8 stand-in, the head in FP32."
    )
    per_tensor = program.get("per_tensor_weights")
    if per_tensor:
        ctx.notes.append(
            "With per-tensor weights (TensorRT 5 does not document its grid) the stand-in agrees "
            f"with the PyTorch network on {100 * per_tensor['pixel_agreement']:.2f} % of pixels, "
            f"mIoU drop {per_tensor['miou_drop_pp']:+.2f} pp, worst condition "
            f"{per_tensor['worst_condition']} {per_tensor['worst_condition_drop_pp']:.2f} pp "
            f"({per_tensor['frames']} eval frames)."
        )
    return StepResult(
        summary=f"int8 for the layer program: {program['ranged_tensors']} ranges, "
        f"{program['weights']} weights, stand-in {out.name}",
        checks=checks,
    )


def _calibration_frames(
    config: QuantizeConfig, ctx: StepContext, fit: list[Frame], checks: dict[str, Any]
) -> tuple[list[Frame], np.ndarray]:
    """The calibration frames and their images: never an eval frame nor one the budget fits on."""
    all_frames = ctx.data.frames if ctx.data is not None else []
    selected = select_calibration_frames(all_frames, [*ctx.eval_frames, *fit], config.calibration)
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
    return calib_frames, calib_images


@dataclass
class _FloatGraph:
    """The float graph the quantizer starts from, and what the recipe keeps out of int8."""

    model: onnx.ModelProto  # pre-processed (+ equalized)
    reader: FrameReader
    node_names: list[str]
    preset_float: list[dict[str, str]]  # node, op, reason: kept in float by the preset
    excluded: list[str]  # quantize.exclude's nodes, then the preset's
    quantized_nodes: list[onnx.NodeProto]
    corrections: dict[str, np.ndarray] = field(default_factory=dict)


def _prepare(
    config: QuantizeConfig,
    ctx: StepContext,
    source: Path,
    tmp: Path,
    preset: TargetPreset,
    calib_images: np.ndarray,
    checks: dict[str, Any],
) -> _FloatGraph:
    """Pre-processing, CLE, the recipe's exclusions (checked against the graph), bias correction."""
    pre = tmp / "preprocessed.onnx"
    quant_pre_process(str(source), str(pre))
    model = onnx.load(str(pre))
    if config.target == "tensorrt" and metadata_of(model) is not None:
        # every attempt written from it is then scored as the engine computes it (runtimes)
        update_metadata(model, target=_artefact_target(config, ctx))
    reader = FrameReader(model, calib_images)
    if config.equalize:
        model, report = cross_layer_equalize(model)
        checks["equalization"] = {k: v for k, v in report.to_dict().items() if k != "details"}
    node_names = [n.name for n in model.graph.node]
    excluded, unused = match_nodes(config.exclude, node_names)
    if unused:
        raise RecipeError(
            f"quantize.exclude: {', '.join(map(repr, unused))} match(es) no node of the graph "
            f"(node names look like {node_names[0]!r})"
        )
    preset_float = [
        {"node": n, "op": op, "reason": f"{option} ({config.target} preset)"}
        for option, on, nodes in (
            ("float_stem", preset.float_stem, [(n, "Conv") for n in stem_convs(model)]),
            ("float_head", preset.float_head, head_nodes(model)),
        )
        if on
        for n, op in nodes
        if n not in excluded and op in preset.op_types
    ]
    excluded += [k["node"] for k in preset_float]
    quantized_nodes = [
        n for n in model.graph.node if n.op_type in preset.op_types and n.name not in excluded
    ]
    graph = _FloatGraph(model, reader, node_names, preset_float, excluded, quantized_nodes)
    if config.bias_correction:
        graph.corrections = _bias_corrections(config, ctx, graph, preset, checks)
    return graph


def _bias_corrections(
    config: QuantizeConfig,
    ctx: StepContext,
    graph: _FloatGraph,
    preset: TargetPreset,
    checks: dict[str, Any],
) -> dict[str, np.ndarray]:
    """The output shift each quantized conv's weight rounding causes, measured once on the
    calibration frames; the quantizer applies them per attempt, skipping nodes kept in float."""
    ctx.log(f"quantize: bias correction of {len(graph.quantized_nodes)} node(s)")
    corrections = measure_bias_corrections(
        graph.model,
        graph.reader,
        [n.name for n in graph.quantized_nodes if n.op_type == "Conv"],
        preset.weight_grid,
        threads=ctx.threads,
    )
    shifts = [float(np.abs(v).max()) for v in corrections.values()]
    checks["bias_correction"] = {
        "convs": len(corrections),
        "max_abs_shift": max(shifts) if shifts else None,
        "median_max_abs_shift": float(np.median(shifts)) if shifts else None,
    }
    return corrections


def _sensitivity(
    config: QuantizeConfig,
    ctx: StepContext,
    graph: _FloatGraph,
    quantizer: QdqQuantizer,
    checks: dict[str, Any],
) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """Per-tensor SQNR: always reported, and the ranking the budget keeps nodes in float by."""
    frames = min(SQNR_FRAMES, len(graph.reader))
    ctx.log(f"quantize: SQNR of every quantized tensor on {frames} frame(s)")
    act = activation_sqnr(
        quantizer.float_input, quantizer.out, graph.reader, quantizer.tmp, SQNR_FRAMES
    )
    wts = weight_sqnr(graph.model, graph.quantized_nodes, quantizer.preset.weight_grid)
    checks["worst_tensors_sqnr"] = rounded_rows(worst_tensors(act, wts))
    checks["sqnr_frames"] = frames
    return act, wts


def _accuracy(
    config: QuantizeConfig,
    ctx: StepContext,
    source: Path,
    fit: list[Frame],
    graph: _FloatGraph,
    quantizer: QdqQuantizer,
    act: dict[str, dict[str, float]],
    wts: dict[str, float],
    checks: dict[str, Any],
) -> list[dict[str, Any]]:
    """With a budget, the search on the fitted split; with eval frames, the int8 graph scored
    there (budget or not). Returns the nodes the budget kept in float."""
    acc = config.accuracy
    if acc is None and not ctx.eval_frames:
        return []
    if not ctx.eval_frames:
        raise RecipeError("quantize.accuracy: there are no eval frames to measure the drop on")
    auto: list[dict[str, Any]] = []
    fitted = None
    if acc is not None:
        ranking = rank_nodes(graph.model, graph.quantized_nodes, act, wts)
        auto, fitted = keep_nodes_in_float(
            acc, ctx, fit, source, quantizer, ranking, graph.excluded
        )
    checks["accuracy"] = {
        "reference": "float ONNX",
        "budget": acc.model_dump() if acc is not None else None,
        "method": acc.method if acc is not None else None,
        "fitted": fitted,
        "reported": score_on_eval(acc, ctx, source, quantizer.out),
    }
    return auto


def _arithmetic(
    ctx: StepContext, out: Path, graph: _FloatGraph, preset: TargetPreset, checks: dict[str, Any]
) -> Int8Arithmetic:
    """What the int8 file's integer arithmetic needs of a CPU, and whether this one computes it
    exactly (every int8 conv recomputed in integers on one calibration frame)."""
    exactness = check_int8_exactness(out, graph.reader.batch(0), ctx.threads)
    isa = cpu_isa()
    checks["int8_arithmetic"] = {
        "weight_bits": preset.weight_bits,
        "isa": isa,
        **exactness,
    }
    if not exactness["exact"]:
        ctx.log(
            f"quantize: warning: on this CPU ({isa['class']}) {len(exactness['off_convs'])} of "
            f"{exactness['convs']} int8 conv(s) do not compute the QDQ graph (up to "
            f"{exactness['worst_lsb']} steps off in {exactness['worst_node']}): "
            + (
                "8-bit weights saturate without VNNI; use quantize.weight_bits: 7"
                if preset.weight_bits == 8
                else "the runtime's int8 kernels are not exact here"
            )
        )
    signed = preset.activation_type == QuantType.QInt8
    return Int8Arithmetic(
        weight_bits=preset.weight_bits,
        activation_type="int8" if signed else "uint8",
        # only u8×s8 with 8-bit weights saturates (vpmaddubsw); int8×int8 takes another kernel,
        # measured exact here on CM3 at full size, as 7-bit weights are
        exact_on="any" if preset.weight_bits <= 7 or signed else "vnni",
        built_on=Isa(cpu=cpu_name(), isa_class=isa["class"], flags=isa["flags"]),
        exact_there=bool(exactness["exact"]),
    )


def _artefact_target(config: QuantizeConfig, ctx: StepContext) -> str:
    """The target the int8 file names: the recipe's for a TensorRT preset (which TensorRT build
    reads it sets how the CPU scores it), else the preset's."""
    if config.target == "tensorrt" and ctx.target is not None:
        return ctx.target.name
    return config.target


def _finish(
    config: QuantizeConfig,
    ctx: StepContext,
    out: Path,
    source: Path,
    calibration_frames: int,
    graph: _FloatGraph,
    preset: TargetPreset,
    checks: dict[str, Any],
) -> None:
    """The int8 file as shipped: only the opsets it uses, the artefact metadata; its facts."""
    int8_model = onnx.load(str(out))
    drop_unused_opsets(int8_model)
    update_metadata(
        int8_model,
        precision="int8",
        target=_artefact_target(config, ctx),
        calibration=Calibration(
            method=config.calibration.method,
            frames=calibration_frames,
            split=config.calibration.split,
        ),
        int8=_arithmetic(ctx, out, graph, preset, checks),
    )
    onnx.save(int8_model, str(out))
    checks["qdq"] = qdq_summary(int8_model)
    fp16 = explicit_int8_build(_artefact_target(config, ctx))
    if fp16 is not None:
        checks["tensorrt_precisions"] = precision_report(int8_model, fp16)
    checks["op_types_quantized"] = sorted({n.op_type for n in graph.quantized_nodes})
    checks["bytes_float"] = source.stat().st_size
    checks["bytes_int8"] = out.stat().st_size
    checks["size_ratio"] = out.stat().st_size / source.stat().st_size


#: interleaved batch-1 runs that price the float islands (a ratio, not the report's latency)
ISLAND_TIMING_RUNS = 30


def _island_cost(
    ctx: StepContext, graph: _FloatGraph, quantizer: QdqQuantizer, out: Path, kept: list[str]
) -> dict[str, Any]:
    """What keeping ``kept`` in float costs: the artefact against the same graph fully int8
    (the preset's own float parts only), timed interleaved in one loop on one calibration frame.

    On a CPU every float island is a float kernel between int8 ones (with the DQ/Q around it);
    on TensorRT a full-precision layer with reformats: worth knowing before accepting one.
    """
    full = quantizer.tmp / "fully_int8.onnx"
    quantizer.quantize([k["node"] for k in graph.preset_float], out=full)
    metadata = read_metadata(out)
    predictors = {
        "artifact": OrtPredictor(out, threads=ctx.threads, metadata=metadata),
        "fully int8": OrtPredictor(full, threads=ctx.threads, metadata=metadata),
    }
    ctx.log(f"quantize: pricing {len(kept)} node(s) kept in float against the graph fully int8")
    frame = graph.reader.images[:1]
    timed = time_predictors(predictors, frame, ISLAND_TIMING_RUNS, warmup=3, threads=ctx.threads)
    artefact_ms = timed.stats["artifact"]["p50_ms"]
    full_ms = timed.stats["fully int8"]["p50_ms"]
    return {
        "nodes": kept,
        "convs_in_float": {
            name: list(conv_precisions(onnx.load(str(path))).values()).count("float island")
            for name, path in (("artifact", out), ("fully_int8", full))
        },
        "artifact_p50_ms": round(artefact_ms, 2),
        "fully_int8_p50_ms": round(full_ms, 2),
        "slowdown": round(artefact_ms / full_ms, 3) if full_ms else None,
        "runs": ISLAND_TIMING_RUNS,
        "runtime": predictors["artifact"].runtime,
    }


def _tensorrt_files(
    config: QuantizeConfig,
    ctx: StepContext,
    float_onnx: Path,
    reader: FrameReader,
    tmp: Path,
    checks: dict[str, Any],
) -> None:
    """TensorRT's own calibration cache (and dynamic ranges) for the FP32 graph."""
    amax = tensor_amax(float_onnx, reader, config.calibration, tmp)
    cache = write_tensorrt_cache(amax, ctx.workdir / "calibration.cache", config.tensorrt_version)
    ranges = write_dynamic_range(amax, ctx.workdir / "dynamic_range.txt")
    ctx.extra_files["calibration.cache"] = cache
    ctx.extra_files["dynamic_range.txt"] = ranges
    checks["tensorrt_calibration_cache"] = {
        "tensors": len(amax),
        "header": cache.read_text().splitlines()[0],
        "for": float_onnx.name,
    }
