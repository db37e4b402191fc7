"""The labels head on channels-last logits: the same labels, faster in the target's CPU runtime.

A CMSNet file ends in Resize (the classifier's logits, bilinear, to the input size) → ArgMax
over the classes (axis 1). In NCHW an argmax reads each pixel's classes a whole plane apart.
This step moves the classes last, where each runtime runs it faster, in one of two forms:
``resize`` transposes the logits at the classifier's stride (31×49×10 values for CM3), resizes
over axes 1–2 and reduces the last axis; ``argmax`` keeps the resize and transposes its
full-size output before the argmax. The same arithmetic in another order, but the runtimes
disagree on which order is fast: measured side by side on cm3_int8 (AMD EPYC Zen 5 with VNNI,
2 threads, 2026-12-24, ``benchmarks/head_layout.py``), ONNX Runtime 1.32 ran ``resize`` ×1.07–1.12
and ``argmax`` ×0.99, OpenVINO 2026 ran ``resize`` ×0.54 and ``argmax`` ×1.19. So ``form: auto``
takes ``argmax`` for an ``openvino`` target and ``resize`` otherwise, and the file is tuned for
that runtime only. It is a recipe's last step (``quantize`` and ``fp16`` work on the graph as
exported), refused for TensorRT targets (their engines lay out the head themselves; not
measured), and it checks its file's labels against the file before it, pixel for pixel, in the
target's runtime, on eval frames: any difference fails the recipe.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import onnx
from onnx import helper, numpy_helper
from pydantic import Field

from ..errors import RecipeError
from ..runtimes import OpenVinoPredictor, OrtPredictor
from .base import StepConfig, StepContext, StepResult

#: NCHW → NHWC, and the same permutation of a 4-element sizes or scales vector
TO_NHWC = [0, 2, 3, 1]


class HeadLayoutConfig(StepConfig):
    form: Literal["auto", "resize", "argmax"] = Field(
        "auto",
        description="resize: resize and argmax channels-last (ONNX Runtime); argmax: only the "
        "argmax (OpenVINO); auto: by the target's runtime",
    )
    check_frames: int = Field(
        4, ge=1, description="eval frames whose labels must be identical before and after"
    )


def channels_last_head(
    model: onnx.ModelProto, form: Literal["resize", "argmax"]
) -> onnx.ModelProto:
    """A copy of ``model`` whose final ArgMax(axis 1) reduces channels-last logits: transposed
    before the final Resize (``resize``) or after it (``argmax``)."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    producer = {o: n for n in graph.node for o in n.output}
    argmax = producer.get(graph.output[0].name)
    resize = producer.get(argmax.input[0]) if argmax is not None else None
    if argmax is None or argmax.op_type != "ArgMax" or resize is None or resize.op_type != "Resize":
        raise RecipeError(
            "head_layout: the graph does not end in Resize → ArgMax (remove: {softmax: argmax})"
        )
    attrs = {a.name: helper.get_attribute_value(a) for a in argmax.attribute}
    if attrs.get("axis", 0) != 1:
        raise RecipeError(
            f"head_layout: the final ArgMax reduces axis {attrs.get('axis', 0)}, not the "
            "classes (1): the head is laid out already"
        )
    if form == "argmax":
        nodes = [helper.make_node("Transpose", [resize.output[0]], ["resized_nhwc"], perm=TO_NHWC)]
        replaced = [argmax]
    else:
        nodes, replaced = _resize_channels_last(graph, resize), [resize, argmax]
    reduced = helper.make_node("ArgMax", ["resized_nhwc"], list(argmax.output), name=argmax.name)
    reduced.attribute.extend(a for a in argmax.attribute if a.name != "axis")
    reduced.attribute.append(helper.make_attribute("axis", 3))
    kept = [n for n in graph.node if all(n is not r for r in replaced)]
    del graph.node[:]
    graph.node.extend([*kept, *nodes, reduced])
    onnx.checker.check_model(out)
    return out


def _resize_channels_last(graph: onnx.GraphProto, resize: onnx.NodeProto) -> list[onnx.NodeProto]:
    """The logits transposed to NHWC, then ``resize`` over axes 1–2 (its sizes or scales
    permuted alike), into ``resized_nhwc``."""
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
    return [*nodes, resized]


def apply(config: HeadLayoutConfig, ctx: StepContext) -> StepResult:
    if ctx.onnx_path is None:
        raise RecipeError("head_layout must come after export (there is no ONNX graph yet)")
    runtime = ctx.target.runtime if ctx.target is not None else "onnxruntime"
    if runtime == "tensorrt":
        assert ctx.target is not None
        raise RecipeError(
            f"head_layout: target {ctx.target.name} is a TensorRT one, whose engine lays out "
            "the head itself; the step is for CPU runtimes (onnxruntime-cpu, openvino-cpu)"
        )
    form = config.form if config.form != "auto" else "argmax" if runtime == "openvino" else "resize"
    source = ctx.onnx_path
    rewritten = channels_last_head(onnx.load(str(source)), form)
    path = source.with_name(f"{source.stem}.nhwc_head.onnx")
    onnx.save(rewritten, str(path))
    frames, images, _ = ctx.load(ctx.eval_frames[: config.check_frames])
    kind = OpenVinoPredictor if runtime == "openvino" else OrtPredictor  # checked where it runs
    before = kind(source, threads=ctx.threads)
    after = kind(path, threads=ctx.threads)
    differ = pixels = 0
    for i in range(len(images)):
        a, b = before(images[i : i + 1]), after(images[i : i + 1])
        differ += int((a != b).sum())
        pixels += a.size
    if differ:
        path.unlink()
        raise RecipeError(
            f"head_layout: the channels-last head labels {differ} of {pixels} pixels "
            f"differently in {runtime} on {len(images)} eval frame(s); the recipe writes nothing"
        )
    path.replace(source)  # the artefact keeps its name (model.int8.onnx, model.onnx)
    ctx.head = "nhwc"
    return StepResult(
        summary=f"labels head channels-last, form {form} for {runtime} (identical labels on "
        f"{pixels:,} pixels)",
        checks={
            "form": form,
            "runtime": runtime,
            "frames": [f.rel for f in frames],
            "pixels": pixels,
            "pixels_differing": differ,
        },
    )
