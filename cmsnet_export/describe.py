"""``cmsnet-export describe``: everything an artefact says about itself, for whoever receives it.

Its metadata (how to feed it, what comes out, what each label means, where it came from), its
inputs and outputs, op counts, conv MACs, file size, and the precision each convolution really
runs in: ``int8`` when both its activation and its weight come through DequantizeLinear (or it
is a QLinearConv/ConvInteger), ``float island`` when a quantized graph keeps it in float,
``fp16``/``fp32`` by its weight's type otherwise.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import onnx

from .artefact_metadata import OPTIONS_HINT, read_metadata
from .bench import sha256
from .onnx_graph import conv_macs, io_description, op_counts

_CONVS = ("Conv", "ConvInteger", "QLinearConv", "ConvTranspose")


def conv_precisions(model: onnx.ModelProto) -> dict[str, str]:
    """Each conv node's name → int8 | float island | fp16 | fp32."""
    producer = {out: node for node in model.graph.node for out in node.output}
    inits = {i.name: i for i in model.graph.initializer}
    quantized_graph = any(n.op_type == "DequantizeLinear" for n in model.graph.node)

    def dequantized(name: str) -> bool:
        node = producer.get(name)
        return node is not None and node.op_type == "DequantizeLinear"

    out = {}
    for node in model.graph.node:
        if node.op_type not in _CONVS:
            continue
        if node.op_type in ("ConvInteger", "QLinearConv") or (
            dequantized(node.input[0]) and dequantized(node.input[1])
        ):
            out[node.name] = "int8"
            continue
        weight = inits.get(node.input[1])
        cast = producer.get(node.input[1])
        if weight is None and cast is not None and cast.op_type == "Cast":
            weight = inits.get(cast.input[0])
        fp16 = weight is not None and weight.data_type == onnx.TensorProto.FLOAT16
        out[node.name] = "fp16" if fp16 else ("float island" if quantized_graph else "fp32")
    return out


def describe(path: Path) -> dict[str, Any]:
    metadata = read_metadata(path)
    model = onnx.load(str(path))
    try:
        macs: int | None = conv_macs(model)
    except ValueError:  # symbolic sizes besides the batch
        macs = None
    precisions = conv_precisions(model)
    return {
        "artifact": str(path),
        "bytes": path.stat().st_size,
        "sha256": sha256(path),
        "metadata": metadata.model_dump(mode="json") if metadata else None,
        "metadata_hint": None if metadata else f"no cmsnet-export metadata; {OPTIONS_HINT}",
        **io_description(model),
        "opset": next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), None),
        "nodes": len(model.graph.node),
        "ops": op_counts(model),
        "macs": macs,
        "conv_precision": dict(Counter(precisions.values())),
        "convs": precisions,
    }
