"""FP32 → FP16 ONNX (onnxconverter-common), for GPU targets; measured against the FP32 graph.

FP16 halves the file and is the natural precision of a GPU (TensorRT, CUDA EP), but it is no win
on this CPU: ONNX Runtime's CPU provider has FP16 kernels for few ops and inserts Casts around the
rest, so an FP16 model runs slower than FP32 here (platform notes: ~129 vs ~140/44 ms). The step
therefore says so in the notes, and its check is numerical (outputs vs the FP32 graph), not speed.
"""

from __future__ import annotations

import warnings

import numpy as np
import onnx
from onnxconverter_common import float16
from pydantic import Field

from ..artefact_metadata import update_metadata
from ..errors import RecipeError
from ..runtimes import OrtPredictor, to_labels
from .base import StepConfig, StepContext, StepResult

#: Frames the FP16 outputs are compared on: enough to catch overflow/NaN, cheap at full size.
CHECK_FRAMES = 2


def _default_block_list() -> list[str]:
    # The converter's own list (ML ops, TopK, Range, Resize, Min/Max…). ONNX Runtime's CPU
    # provider runs every op of an FP16 graph (it casts around ops without FP16 kernels), so the
    # list is about precision and portability, not about what runs: Resize is the final
    # full-resolution bilinear upsample, kept in FP32 as the converter recommends.
    return list(float16.DEFAULT_OP_BLOCK_LIST)


class Fp16Config(StepConfig):
    keep_io_types: bool = Field(
        True, description="keep float32 inputs/outputs (callers feed and read float32)"
    )
    op_block_list: list[str] = Field(
        default_factory=_default_block_list, description="op types that stay float32"
    )


def _restore_output_types(converted: onnx.ModelProto, original: onnx.ModelProto) -> list[str]:
    """Make the graph outputs carry their original dtypes again; returns the outputs fixed.

    onnxconverter-common 1.16 with ``keep_io_types`` still ends the graph with a Cast to FP16
    when the node producing an output is in the block list (e.g. a final Resize): the output
    then comes out FP16 although the caller asked for FP32. A trailing Cast to FP16 of an FP32
    value is removed; any other mismatch gets a Cast back to the original type.
    """
    want = {o.name: o.type.tensor_type.elem_type for o in original.graph.output}
    producers = {out: node for node in converted.graph.node for out in node.output}
    fixed = []
    for out in converted.graph.output:
        target = want.get(out.name)
        if target is None or out.type.tensor_type.elem_type == target:
            continue
        node = producers.get(out.name)
        cast_to = next((a.i for a in node.attribute if a.name == "to"), None) if node else None
        source = node.input[0] if node is not None and node.op_type == "Cast" else None
        source_type = _elem_type(converted, source) if source else None
        if node is not None and cast_to == onnx.TensorProto.FLOAT16 and source_type == target:
            # drop the pointless Cast: rename its FP32 input to the output name
            converted.graph.node.remove(node)
            stale = [v for v in converted.graph.value_info if v.name == source]
            for v in stale:
                converted.graph.value_info.remove(v)
            for other in converted.graph.node:
                for i, name in enumerate(other.input):
                    if name == source:
                        other.input[i] = out.name
                for i, name in enumerate(other.output):
                    if name == source:
                        other.output[i] = out.name
        else:
            inner = f"{out.name}__fp16"
            for other in converted.graph.node:
                for i, name in enumerate(other.output):
                    if name == out.name:
                        other.output[i] = inner
                for i, name in enumerate(other.input):
                    if name == out.name:
                        other.input[i] = inner
            converted.graph.node.append(
                onnx.helper.make_node(
                    "Cast", [inner], [out.name], name=f"{out.name}_restore_cast", to=target
                )
            )
        out.type.tensor_type.elem_type = target
        fixed.append(out.name)
    return fixed


def _elem_type(model: onnx.ModelProto, name: str) -> int | None:
    for v in (*model.graph.value_info, *model.graph.input, *model.graph.output):
        if v.name == name:
            return v.type.tensor_type.elem_type
    for init in model.graph.initializer:
        if init.name == name:
            return init.data_type
    return None


def apply(config: Fp16Config, ctx: StepContext) -> StepResult:
    source = ctx.fp32_graph("fp16")
    original = onnx.load(str(source))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # one "truncated to 1e-07" warning per tiny weight
        work = onnx.ModelProto()
        work.CopyFrom(original)  # the converter edits its argument in place
        converted = float16.convert_float_to_float16(
            work,
            keep_io_types=config.keep_io_types,
            op_block_list=config.op_block_list,
        )
    fixed = _restore_output_types(converted, original) if config.keep_io_types else []
    update_metadata(converted, precision="fp16")
    onnx.checker.check_model(converted)
    path = ctx.workdir / "model.fp16.onnx"
    onnx.save(converted, str(path))

    # numerical check: the same frames through both graphs in ONNX Runtime
    frames, images, _ = ctx.load(ctx.eval_frames[:CHECK_FRAMES])
    fp32 = OrtPredictor(source, threads=ctx.threads, name="fp32")
    fp16 = OrtPredictor(path, threads=ctx.threads, name="fp16")
    max_abs, agree, pixels = 0.0, 0, 0
    for i in range(len(images)):
        a = fp32.raw(fp32.prepare(images[i : i + 1]))
        b = fp16.raw(fp16.prepare(images[i : i + 1]))
        if not np.all(np.isfinite(b.astype(np.float64))):
            raise RecipeError("fp16: the FP16 graph produced inf/NaN (an activation overflows)")
        max_abs = max(max_abs, float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()))
        size = images.shape[1:3]
        la, lb = to_labels(a, size), to_labels(b, size)
        agree += int((la == lb).sum())
        pixels += la.size
    import onnxruntime as ort

    ctx.onnx_path = path
    ctx.precision = "fp16"
    ctx.notes.append(
        "FP16 (model.fp16.onnx) is meant for GPU targets (TensorRT, CUDA): on this CPU ONNX "
        "Runtime casts around ops without FP16 kernels, so it runs slower than FP32."
    )
    size_ratio = path.stat().st_size / source.stat().st_size
    return StepResult(
        summary=f"converted to FP16 (file {size_ratio:.0%} of FP32), max |Δ| {max_abs:.3g}",
        checks={
            "frames": [f.rel for f in frames],
            "max_abs_diff": max_abs,
            "label_agreement": agree / max(1, pixels),
            "runtime": f"onnxruntime {ort.__version__} ({', '.join(fp16.session.get_providers())})",
            "keep_io_types": config.keep_io_types,
            "op_block_list": list(config.op_block_list),
            "outputs_recast_to_fp32": fixed,
            "bytes_fp32": source.stat().st_size,
            "bytes_fp16": path.stat().st_size,
        },
    )
