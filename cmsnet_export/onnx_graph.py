"""Facts read from an ONNX graph itself: conv MACs, inputs/outputs, op counts.

The report computes MACs from the exported graph as well as from the PyTorch model, so an export
that silently changed the network shows up as a disagreement.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import onnx
from onnx import shape_inference


def _dims(value_info: onnx.ValueInfoProto) -> list[int | str]:
    return [
        d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
        for d in value_info.type.tensor_type.shape.dim
    ]


def io_description(model: onnx.ModelProto) -> dict[str, list[dict[str, Any]]]:
    def describe(v: onnx.ValueInfoProto) -> dict[str, Any]:
        elem = onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type)
        return {"name": v.name, "dtype": str(np.dtype(elem)), "shape": _dims(v)}

    inits = {i.name for i in model.graph.initializer}
    return {
        "inputs": [describe(v) for v in model.graph.input if v.name not in inits],
        "outputs": [describe(v) for v in model.graph.output],
    }


def conv_macs(model: onnx.ModelProto | str | Path, batch: int = 1) -> int:
    """Sum over Conv/ConvInteger/QLinearConv of output elements × Cin/group × kh × kw."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load(str(model))
    inferred = shape_inference.infer_shapes(model)
    shapes = {
        v.name: _dims(v)
        for v in [*inferred.graph.value_info, *inferred.graph.output, *inferred.graph.input]
    }
    weights = {i.name: list(i.dims) for i in inferred.graph.initializer}
    # weights behind a DequantizeLinear (QDQ models) keep the float weight's shape
    for node in inferred.graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in weights:
            weights[node.output[0]] = weights[node.input[0]]
    total = 0
    for node in inferred.graph.node:
        if node.op_type not in ("Conv", "ConvInteger", "QLinearConv"):
            continue
        w_name = node.input[3] if node.op_type == "QLinearConv" else node.input[1]
        w = weights.get(w_name)
        out = shapes.get(node.output[0])
        if w is None or out is None or not all(isinstance(d, int) for d in out[1:]):
            raise ValueError(f"cannot infer the shape of conv {node.name!r}")
        _, cin_per_group, *kernel = w
        spatial = int(np.prod([int(d) for d in out[2:]]))
        total += out[1] * spatial * cin_per_group * int(np.prod(kernel))
    return total * batch


def op_counts(model: onnx.ModelProto) -> dict[str, int]:
    return dict(Counter(node.op_type for node in model.graph.node).most_common())
