"""Facts about QDQ graphs and the graphs they are made from: node matching, the stem, the head,
the scales a QDQ graph carries, the opsets it declares."""

from __future__ import annotations

import fnmatch
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper


def opset_version(model: onnx.ModelProto) -> int:
    """The default-domain opset the graph declares (0: none)."""
    return next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)


def initializers(model: onnx.ModelProto) -> dict[str, onnx.TensorProto]:
    """The graph's constants by name."""
    return {i.name: i for i in model.graph.initializer}


def qdq_summary(model: onnx.ModelProto) -> dict[str, Any]:
    """Scales and zero points of a QDQ graph, split into activations, weights and biases."""
    inits = initializers(model)
    producers = {o: n for n in model.graph.node for o in n.output}
    groups: dict[str, dict[str, list]] = {
        k: {"scales": [], "zero_points": []} for k in ("activations", "weights", "biases")
    }
    seen: set[tuple[str, str]] = set()
    for node in model.graph.node:
        if node.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        src = node.input[0]
        if (
            node.op_type == "DequantizeLinear"
            and src in producers
            and (producers[src].op_type == "QuantizeLinear")
        ):
            continue  # the Q of this pair already counted the tensor
        if src in inits:
            dtype = inits[src].data_type
            kind = "biases" if dtype == onnx.TensorProto.INT32 else "weights"
            if node.op_type == "QuantizeLinear" and ("bias" in src.lower()):
                kind = "biases"
        else:
            kind = "activations"
        key = (node.input[1], node.input[2] if len(node.input) > 2 else "")
        if key in seen:
            continue
        seen.add(key)
        scale = numpy_helper.to_array(inits[node.input[1]]) if node.input[1] in inits else None
        zp = (
            numpy_helper.to_array(inits[node.input[2]])
            if len(node.input) > 2 and node.input[2] in inits
            else np.zeros(1, dtype=np.int8)
        )
        if scale is not None:
            groups[kind]["scales"].extend(np.asarray(scale, dtype=np.float64).reshape(-1).tolist())
            groups[kind]["zero_points"].extend(np.asarray(zp).reshape(-1).tolist())
    out: dict[str, Any] = {}
    for kind, g in groups.items():
        s = np.asarray(g["scales"])
        out[kind] = {
            "count": int(s.size),
            "scale_min": float(s.min()) if s.size else None,
            "scale_median": float(np.median(s)) if s.size else None,
            "scale_max": float(s.max()) if s.size else None,
            "zero_points_all_zero": bool(all(z == 0 for z in g["zero_points"])),
        }
    return out


def stem_convs(model: onnx.ModelProto, max_channels: int = 4) -> list[str]:
    """Convs that read at most ``max_channels`` channels: the stem on the RGB image."""
    inits = initializers(model)
    return [
        n.name
        for n in model.graph.node
        if n.op_type == "Conv"
        and len(n.input) > 1
        and n.input[1] in inits
        and len(inits[n.input[1]].dims) == 4
        and inits[n.input[1]].dims[1] <= max_channels
        and all(a.name != "group" or a.i == 1 for a in n.attribute)
    ]


def head_nodes(model: onnx.ModelProto) -> list[tuple[str, str]]:
    """(name, op) of the last conv and what follows it to each output along the data input:
    the classifier, the upsample to the input size, the ArgMax or Softmax."""
    producer = {out: n for n in model.graph.node for out in n.output}
    found: list[tuple[str, str]] = []
    for output in model.graph.output:
        node = producer.get(output.name)
        while node is not None and (node.name, node.op_type) not in found:
            found.append((node.name, node.op_type))
            if node.op_type in ("Conv", "ConvTranspose", "Gemm", "MatMul"):
                break
            node = producer.get(node.input[0]) if node.input else None
    return found


def match_nodes(patterns: list[str], names: list[str]) -> tuple[list[str], list[str]]:
    """(node names matched by any pattern, patterns that matched nothing)."""
    matched: list[str] = []
    unused: list[str] = []
    for pattern in patterns:
        hits = [n for n in names if n == pattern or fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            unused.append(pattern)
        matched.extend(h for h in hits if h not in matched)
    return matched, unused


def drop_unused_opsets(model: onnx.ModelProto) -> None:
    """Keep only the opset imports the graph uses.

    ``quant_pre_process`` saves through onnxruntime, which declares every domain it knows
    (com.microsoft, nchwc, aten…); consumers such as TensorRT need not see domains no node uses.
    """
    used = {n.domain or "" for n in model.graph.node}
    keep = [
        o for o in model.opset_import if (o.domain or "") in used or o.domain in ("", "ai.onnx")
    ]
    del model.opset_import[:]
    model.opset_import.extend(keep)
