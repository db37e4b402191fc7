"""Quantization-aware fine-tuning of the int8 graph, distilled from its float graph.

When post-training int8 does not hold the budget, the int8 network itself is trained: the QDQ
graph the preset produced is replayed in torch (:mod:`.qdq_torch`), its weights fake-quantized on
the preset's grid and its activation scales and zero points learned (LSQ), and fine-tuned to
reproduce the float graph's logits with the project's one fine-tune loop (:mod:`..finetune`:
the same frame options, seeding, per-epoch resume, progress bar, threads and early stopping on
val). The teacher is the float graph being quantized, replayed the same way (for a pruned
recipe the pruned float network, not the unpruned checkpoint), so QAT recovers what quantization
cost and nothing else.

What comes out is the float graph with the trained weights and the learned ranges in
onnxruntime's calibration file; the preset's own quantizer then writes the QDQ graph from them,
so every later stage (the budget, ``describe``, ``check``, ``verify``, the TensorRT preset's
invariants) takes a QAT artefact unchanged. The scales in that graph are checked to be the
learned ones, and the written file's own KL to the float graph is measured on the val frames
before and after, in ONNX Runtime: the replay's per-epoch KL is torch's, and the file is another
evaluation of the trained network (each scale rewritten from its range, each bias on the new
scales; at a small size, per tensor, one flipped value grows), so what the report says QAT
bought is the file's, not only the replay's.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from onnxruntime.quantization.calibrate import TensorData, load_tensors_data, save_tensors_data

from ..bench import ort_session
from ..errors import RecipeError
from ..finetune import FinetuneOptions, finetune, held_out, kl_to_teacher
from .calibration import FrameReader
from .qdq_torch import QdqNetwork, replay
from .quantizer import QdqQuantizer

if TYPE_CHECKING:
    from ..steps.base import StepContext

#: Relative difference tolerated between a learned scale and the one the quantizer wrote
#: (float32 arithmetic of (rmax − rmin) / 255).
SCALE_RTOL = 1e-5


def quantization_aware_training(
    options: FinetuneOptions,
    ctx: StepContext,
    quantizer: QdqQuantizer,
    excluded: list[str],
) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """Train the int8 graph ``quantizer`` last wrote, write it again from the trained weights
    and learned ranges; returns the trained float graph (for later budget rounds) and the
    fine-tune's record for the report."""
    float_graph, student, teacher = replay(quantizer, ctx.input_size)
    ctx.log(
        f"quantize: quantization-aware fine-tuning of {len(student.convs)} int8 conv(s) and "
        f"{len(student.quantizers)} activation scale(s)"
    )
    _, val_images = held_out(ctx, options)
    before = _file_kl(quantizer, val_images, ctx.threads)
    train_ctx = copy.copy(ctx)
    train_ctx.model, train_ctx.reference = student, teacher  # type: ignore[assignment]
    record = finetune(train_ctx, options)
    trained = _with_weights(float_graph, student.trained())
    _write_ranges(quantizer, student.ranges())
    quantizer.model, quantizer.corrections = trained, {}  # the corrections are in the biases now
    quantizer.quantize(excluded)
    record["scales_learned"] = len(student.quantizers)
    record["max_scale_change"] = _check_scales(quantizer, student)
    after = _file_kl(quantizer, val_images, ctx.threads)
    record["file_kl"] = {"before": before, "after": after}
    if before is not None and after is not None and after >= before:
        what = (
            f"QAT's written int8 file is no closer to the float graph than the one it started "
            f"from (val KL {before:.3g} → {after:.3g}, the file op by op in ONNX Runtime)"
        )
        ctx.log(f"warning: {what}")
        ctx.notes.append(what)
    return trained, record


def _file_kl(quantizer: QdqQuantizer, images: np.ndarray | None, threads: int) -> float | None:
    """Mean per-pixel KL (T = 1) of the int8 file's logits (the tensor its last Resize
    upsamples) to the float reference's, frame by frame; the file op by op, the Q/DQ graph as
    ONNX defines it (ONNX Runtime's fused int8 kernels compute a slightly different network, and
    the replay reproduces the definition). None without val frames."""
    if images is None:
        return None
    sessions = [
        _logits_session(onnx.load(str(quantizer.out)), "disabled", threads),
        _logits_session(quantizer.reference, "all", threads),
    ]
    reader = FrameReader(quantizer.reference, images)
    total = 0.0
    for i in range(len(images)):
        student, teacher = (torch.from_numpy(s.run(None, reader.batch(i))[0]) for s in sessions)
        total += float(kl_to_teacher(student.double(), teacher.double()))
    return total / len(images)


def _logits_session(
    model: onnx.ModelProto, optimization: Literal["all", "disabled"], threads: int
) -> Any:
    resizes = [n for n in model.graph.node if n.op_type == "Resize"]
    if not resizes:
        raise RecipeError("quantize.qat: the graph has no Resize, so no logits to compare")
    tapped = onnx.ModelProto()
    tapped.CopyFrom(model)
    del tapped.graph.output[:]
    tapped.graph.output.append(onnx.ValueInfoProto(name=resizes[-1].input[0]))
    return ort_session(tapped.SerializeToString(), threads, ["CPUExecutionProvider"], optimization)


def _with_weights(model: onnx.ModelProto, values: dict[str, np.ndarray]) -> onnx.ModelProto:
    out = onnx.ModelProto()
    out.CopyFrom(model)
    for init in out.graph.initializer:
        if init.name in values:
            init.CopyFrom(numpy_helper.from_array(values[init.name].astype(np.float32), init.name))
    return out


def _write_ranges(quantizer: QdqQuantizer, ranges: dict[str, tuple[float, float]]) -> None:
    """Put the learned ranges into onnxruntime's calibration file the quantizer reads."""
    data = load_tensors_data(quantizer.ranges)
    missing = sorted(set(ranges) - set(data.keys()))
    if missing:
        raise RecipeError(
            f"quantize.qat: learned ranges of unknown tensors: {', '.join(missing[:3])}"
        )
    for name, (low, high) in ranges.items():
        data[name] = TensorData(lowest=np.float32(low), highest=np.float32(high))
    save_tensors_data(data, quantizer.ranges)


def _check_scales(quantizer: QdqQuantizer, student: QdqNetwork) -> float:
    """The scales the quantizer wrote are the learned ones; returns the largest relative change
    from calibration to training (how far QAT moved the ranges)."""
    written = {
        i.name: numpy_helper.to_array(i) for i in onnx.load(str(quantizer.out)).graph.initializer
    }
    moved = 0.0
    for name, module in student.learned_scales().items():
        learned = float(module.scale.detach())
        if name not in written:
            continue  # a tensor the re-quantized graph no longer quantizes (kept in float)
        got = float(written[name])
        if abs(got - learned) > SCALE_RTOL * abs(learned):
            raise RecipeError(
                f"quantize.qat: the quantizer wrote scale {got:.6g} for {name}, not the "
                f"learned {learned:.6g}"
            )
        moved = max(moved, abs(learned - module.initial_scale) / module.initial_scale)
    return moved
