"""What the quantize step tells its reader: notes, the summary line, what stayed in float and why.

Numbers go into report.json rounded to 3 decimals: a thousandth of a dB or of a percentage point
is below what these measurements tell apart, and shorter numbers keep reports readable in diffs.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from onnxruntime.quantization import QuantType

from .presets import TargetPreset
from .qdq_graph import match_nodes
from .tensorrt import trtexec_shapes

if TYPE_CHECKING:
    from .config import QuantizeConfig


def rounded(value: float | None, digits: int = 3) -> float | None:
    """pp to a thousandth; shares (``digits=6``) to a ten-thousandth of a percent, as the
    99.3 % bounds they meet need more than three decimals of a fraction."""
    return None if value is None else round(float(value), digits)


def rounded_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [
        {
            k: (rounded(v, 6 if "agreement" in k else 3) if isinstance(v, float) else v)
            for k, v in row.items()
        }
        for row in rows
    ]


def exclusion_list(
    config: QuantizeConfig,
    node_names: list[str],
    preset_float: list[dict[str, str]],
    auto: list[dict[str, Any]],
) -> list[dict[str, Any]]:
    """Every node kept in float and the reason: the recipe's patterns, the preset's float stem
    and head, then the budget's choices with the SQNR (and drop-one gain) that chose them."""
    return (
        [
            {
                "pattern": p,
                "nodes": match_nodes([p], node_names)[0],
                "reason": "listed in quantize.exclude",
            }
            for p in config.exclude
        ]
        + preset_float
        + [
            {
                "node": a["node"],
                "op": a["op"],
                "reason": a["reason"],
                "sqnr_db": rounded(a.get("sqnr_db")),
                "worst_tensor": a.get("worst"),
                **({"drop_pp_alone": rounded(a["drop_pp_alone"])} if "drop_pp_alone" in a else {}),
            }
            for a in auto
        ]
    )


def summary_line(config: QuantizeConfig, frames: int, kept: int, checks: dict[str, Any]) -> str:
    """The step's line in the report: preset, calibration, size, float nodes, the budget's
    verdict on the eval split (in capitals when it was missed there)."""
    summary = (
        f"int8 QDQ for {config.target} ({config.calibration.method} calibration on "
        f"{frames} frames), file {checks['size_ratio']:.0%} of float"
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
    return summary


def step_notes(
    config: QuantizeConfig,
    preset: TargetPreset,
    out: Path,
    float_onnx: Path,
    checks: dict[str, Any],
) -> list[str]:
    """The notes under the report: what the graph is, and the commands that build engines."""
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
