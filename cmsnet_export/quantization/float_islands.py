"""Make the convolutions a QDQ graph keeps in float actually run in float in ONNX Runtime.

A node left out of quantization sits between quantized neighbours as ``DQ → Conv(float W) → Q``.
ONNX Runtime's ``WeightBiasQuantization`` graph transformer (on at every optimisation level)
rewrites exactly that shape: when a Conv/Gemm input comes from a DequantizeLinear with a scalar
scale and its weight is a float initializer, it quantizes the weight to *per-tensor* symmetric
INT8 and fuses the node into a QLinearConv. So a node the accuracy budget "kept in float" ran in
ONNX Runtime as a coarser INT8 node than its per-channel neighbours, while OpenVINO and the QDQ
semantics ran it in float: the two runtimes computed different networks (measured on CM3: the
ONNX Runtime output of such a node differed from the QDQ reference on 5.7 % of its elements,
OpenVINO's on 0.003 %).

The transformer only fires on a scalar input scale, so each float node gets its own
DequantizeLinear with the same scale and zero point repeated per input channel (``axis=1``). That
is the same arithmetic (every channel dequantized identically), valid ONNX, and leaves the
node in float everywhere. Not for TensorRT graphs: TensorRT accepts only per-tensor activation
scales, and it decides float/INT8 per layer itself.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
from onnx import helper, numpy_helper

_WEIGHTED = ("Conv", "ConvTranspose")  # and Gemm, which CMSNet has none of


def _input_channels(node: onnx.NodeProto, weight: np.ndarray) -> int:
    """Channels along the input's axis 1, from the weight's shape."""
    if node.op_type == "ConvTranspose":
        return int(weight.shape[0])
    group = next((a.i for a in node.attribute if a.name == "group"), 1)
    return int(weight.shape[1] * group)


def keep_float_islands(model: onnx.ModelProto) -> list[str]:
    """Give every float-weight Conv fed by a scalar DequantizeLinear a per-channel copy of it.

    Returns the nodes changed. The model is modified in place.
    """
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    producer = {out: n for n in graph.node for out in n.output}
    consumers = Counter(name for n in graph.node for name in n.input)
    consumers.update(o.name for o in graph.output)
    changed: list[str] = []
    for node in list(graph.node):
        if node.op_type not in _WEIGHTED or len(node.input) < 2:
            continue
        weight = inits.get(node.input[1])
        if weight is None or weight.data_type != onnx.TensorProto.FLOAT:
            continue  # quantized weight (behind a DQ) or not a constant
        dq = producer.get(node.input[0])
        if dq is None or dq.op_type != "DequantizeLinear" or dq.input[1] not in inits:
            continue
        scale = numpy_helper.to_array(inits[dq.input[1]])
        if scale.size != 1:
            continue  # already per-channel: the transformer leaves it alone
        channels = _input_channels(node, numpy_helper.to_array(weight))
        zero = (
            numpy_helper.to_array(inits[dq.input[2]])
            if len(dq.input) > 2 and dq.input[2]
            else np.zeros((), np.uint8)
        )
        base = f"{node.name}_float_input"
        graph.initializer.extend(
            [
                numpy_helper.from_array(
                    np.full(channels, scale.item(), scale.dtype), base + "_scale"
                ),
                numpy_helper.from_array(
                    np.full(channels, zero.item(), zero.dtype), base + "_zero_point"
                ),
            ]
        )
        inputs = [dq.input[0], base + "_scale", base + "_zero_point"]
        if consumers[dq.output[0]] == 1:  # its own DQ: change it in place
            del dq.input[:]
            dq.input.extend(inputs)
            kept = [a for a in dq.attribute if a.name != "axis"]
            del dq.attribute[:]
            dq.attribute.extend([*kept, helper.make_attribute("axis", 1)])
        else:  # shared with quantized consumers, which need the scalar scale: a copy
            dequantize = helper.make_node(
                "DequantizeLinear", inputs, [base], name=base + "_DequantizeLinear", axis=1
            )
            graph.node.insert(list(graph.node).index(node), dequantize)
            node.input[0] = base
        changed.append(node.name)
    return changed
