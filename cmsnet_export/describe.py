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


def describe_lines(result: dict[str, Any]) -> list[str]:
    """The description for a terminal (``--json`` gives all of it)."""
    lines = [f"{result['artifact']}: {result['bytes'] / 2**20:.2f} MiB, sha256 {result['sha256']}"]
    meta = result["metadata"]
    if meta is None:
        lines.append(result["metadata_hint"])
    else:
        inp, out = meta["input"], meta["output"]
        lines += [
            f"arrangement {meta['arrangement']}, precision {meta['precision']}"
            + (f", target preset {meta['target']}" if meta["target"] else ""),
            f"input {inp['name']}: {inp['dtype']} {inp['layout']} {inp['channels']} "
            f"{inp['height']}×{inp['width']}, normalisation: {inp['normalisation']}",
            f"output {out['name']}: {out['kind']} ({out['dtype']}), stride {out['stride']}",
            "classes: "
            + ", ".join(
                f"{i} {c['name']} #{''.join(f'{v:02x}' for v in c['colour'])}"
                for i, c in enumerate(meta["classes"])
            ),
        ]
        if meta["calibration"]:
            c = meta["calibration"]
            lines.append(f"calibration: {c['method']} on {c['frames']} frames of {c['split']}")
        if meta["recipe"]:
            lines.append(f"recipe {meta['recipe']['name']} (sha256 {meta['recipe']['sha256']})")
        if meta["checkpoint"]:
            ck = meta["checkpoint"]
            lines.append(f"checkpoint sha256 {ck['sha256']}")
            if ck.get("source"):
                s = ck["source"]
                lines.append(f"imported from {s['path']} ({s['format']}, sha256 {s['sha256']})")
        lines.append(f"written by cmsnet-export {meta['package_version']}")
    for kind in ("inputs", "outputs"):
        for v in result[kind]:
            lines.append(f"{kind[:-1]} {v['name']}: {v['dtype']} {v['shape']}")
    macs = f"{result['macs'] / 1e9:.2f} GMACs" if result["macs"] is not None else "MACs unknown"
    lines.append(f"opset {result['opset']}, {result['nodes']} nodes, conv {macs}")
    lines.append("ops: " + ", ".join(f"{k} {v}" for k, v in result["ops"].items()))
    lines.append(
        "convs: " + ", ".join(f"{v} {k}" for k, v in sorted(result["conv_precision"].items()))
    )
    islands = [n for n, p in result["convs"].items() if p == "float island"]
    if islands:
        lines.append("kept in float: " + ", ".join(islands))
    return lines
