"""Cross-layer equalization (Nagel et al., "Data-Free Quantization", 2019) on an ONNX graph.

Per-tensor int8 weights fail on MobileNetV2 because, once BatchNorm is folded, the per-channel
weight ranges of a depthwise conv differ by orders of magnitude: the widest channel sets the scale
and the narrow ones round to a handful of levels. For two convs in a row, A (output channel i) →
B (input channel i), scaling A's channel i by 1/s_i and B's input channel i by s_i leaves the
float function unchanged (for a positively homogeneous activation between them) and, with
s_i = sqrt(r1_i / r2_i) (r = per-channel max |w|), gives both the same range sqrt(r1_i · r2_i).

ReLU6 is the catch. ``Clip(0, 6)`` is not positively homogeneous:
``clip(y / s, 0, 6) = clip(y, 0, 6·s) / s``, so after scaling, channel i would need the clip
threshold 6/s_i, and a single Clip has one scalar max. Replacing it by ReLU (what the paper does)
changes the float network wherever activations exceed 6, and clamping s_i cannot make a scalar
threshold right for every channel. The exact approach taken here: a Clip(0, m) between an
equalized pair becomes ``Relu → Min(c)`` with the per-channel vector c_i = m / s_i (a broadcast
``[1, C, 1, 1]`` constant), which is ``clip(y, 0, m) / s_i`` exactly, for every input. Pairs through
plain Relu or no activation need nothing extra. The float outputs are unchanged up to rounding
(the test checks max |Δlogit| ~1e-5).

Scales are bounded to [``min_scale``, ``max_scale``] (cumulatively per pair): s_i < 1 divides the
bias and the clip threshold by s_i, so a near-dead channel (tiny r1_i) would otherwise blow up
that channel's activation range, which is quantized per tensor; ``min_scale = 0.5`` caps that
growth at 2× (one bit), while large s (shrinking a wide depthwise channel) is what fixes the
weights and costs no activation range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import onnx
from onnx import numpy_helper

EQUALIZABLE_ACTIVATIONS = ("Relu", "Clip")


@dataclass
class _Pair:
    first: onnx.NodeProto
    act: onnx.NodeProto | None
    second: onnx.NodeProto
    depthwise_second: bool
    clip_max: float | None = None
    total_scale: np.ndarray | None = None  # cumulative s per channel


@dataclass
class EqualizeReport:
    """What equalization did, for the step's checks."""

    pairs: list[dict[str, Any]] = field(default_factory=list)
    iterations: int = 0
    clips_rewritten: int = 0
    skipped: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "pairs": len(self.pairs),
            "iterations": self.iterations,
            "clips_rewritten_as_relu_min": self.clips_rewritten,
            "skipped": dict(self.skipped),
            "range_ratio_before_median": _median([p["range_ratio_before"] for p in self.pairs]),
            "range_ratio_after_median": _median([p["range_ratio_after"] for p in self.pairs]),
            "details": self.pairs,
        }


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _attr(node: onnx.NodeProto, name: str, default: Any) -> Any:
    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


class _Dynamic(Exception):
    """A Clip bound that is computed at run time (cannot be rescaled statically)."""


def _scalar(
    inits: dict[str, onnx.TensorProto], consts: dict[str, np.ndarray], name: str
) -> float | None:
    if not name:
        return None
    if name in inits:
        value = numpy_helper.to_array(inits[name])
    elif name in consts:
        value = consts[name]
    else:
        raise _Dynamic(name)
    if value.size != 1:
        raise _Dynamic(name)
    return float(value.reshape(-1)[0])


def _clip_bounds(
    node: onnx.NodeProto, inits: dict[str, onnx.TensorProto], consts: dict[str, np.ndarray]
) -> tuple[float | None, float | None] | None:
    """(min, max) of a Clip (None = unbounded side), or None when they are not constants."""
    try:
        if len(node.input) > 1:  # opset ≥ 11: bounds are inputs
            lo = _scalar(inits, consts, node.input[1])
            hi = _scalar(inits, consts, node.input[2]) if len(node.input) > 2 else None
        else:
            lo, hi = _attr(node, "min", None), _attr(node, "max", None)
    except _Dynamic:
        return None
    return lo, hi


def _find_pairs(model: onnx.ModelProto, report: EqualizeReport) -> list[_Pair]:
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    consts = {
        n.output[0]: numpy_helper.to_array(n.attribute[0].t)
        for n in graph.node
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value"
    }
    consumers: dict[str, list[onnx.NodeProto]] = {}
    uses: dict[str, int] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
            uses[name] = uses.get(name, 0) + 1
    outputs = {o.name for o in graph.output}

    def skip(reason: str) -> None:
        report.skipped[reason] = report.skipped.get(reason, 0) + 1

    def conv_ok(node: onnx.NodeProto) -> bool:
        if len(node.input) < 2 or node.input[1] not in inits or uses.get(node.input[1], 0) != 1:
            return False
        return not (len(node.input) > 2 and node.input[2] and uses.get(node.input[2], 0) != 1)

    pairs: list[_Pair] = []
    for node in graph.node:
        if node.op_type != "Conv" or not conv_ok(node):
            continue
        out = node.output[0]
        nxt = consumers.get(out, [])
        if out in outputs or len(nxt) != 1:
            continue
        act: onnx.NodeProto | None = None
        clip_max: float | None = None
        second = nxt[0]
        if second.op_type in EQUALIZABLE_ACTIVATIONS:
            act = second
            if act.op_type == "Clip":
                bounds = _clip_bounds(act, inits, consts)
                if bounds is None or bounds[0] is None or bounds[0] != 0.0 or bounds[1] is None:
                    skip("clip other than Clip(0, m)")
                    continue
                clip_max = float(bounds[1])
            after = consumers.get(act.output[0], [])
            if act.output[0] in outputs or len(after) != 1:
                continue
            second = after[0]
        if second.op_type != "Conv" or second.input[0] != (act.output[0] if act else out):
            continue
        if not conv_ok(second):
            skip("second conv weight not a private initializer")
            continue
        w1 = inits[node.input[1]]
        w2 = inits[second.input[1]]
        group2 = int(_attr(second, "group", 1))
        channels = w1.dims[0]
        if group2 == 1:
            if w2.dims[1] != channels:
                continue
            depthwise = False
        elif group2 == channels and w2.dims[1] == 1 and w2.dims[0] == channels:
            depthwise = True
        else:
            skip("grouped second conv")
            continue
        pairs.append(_Pair(node, act, second, depthwise, clip_max, np.ones(channels)))
    return pairs


def _ranges(weight: np.ndarray, axis_keep: int) -> np.ndarray:
    axes = tuple(a for a in range(weight.ndim) if a != axis_keep)
    return np.abs(weight).max(axis=axes)


def equalize(
    model: onnx.ModelProto,
    iterations: int = 20,
    tolerance: float = 1e-3,
    min_scale: float = 0.5,
    max_scale: float = 16.0,
) -> tuple[onnx.ModelProto, EqualizeReport]:
    """Equalize every conv → (Relu | Clip(0, m) | nothing) → conv pair in place; returns it.

    Conv weights must be initializers (run after export / ``quant_pre_process``). Pairs are
    swept repeatedly because a depthwise conv belongs to two pairs (expand → dw, dw → project):
    each sweep's scaling of one pair moves the ranges of the next, and the iteration of the
    paper converges in a few sweeps. Equalized Clips become ``Relu → Min(per-channel)``.
    """
    report = EqualizeReport()
    pairs = _find_pairs(model, report)
    graph = model.graph
    weights = _Weights(graph)
    before = [weights.ratio(p) for p in pairs]
    for sweep in range(iterations):
        worst = 0.0
        for pair in pairs:
            worst = max(worst, _scale_pair(pair, weights, min_scale, max_scale))
        report.iterations = sweep + 1
        if worst < tolerance:
            break
    weights.write_back()
    _rewrite_clips(graph, pairs, before, weights, report)
    return model, report


class _Weights:
    """The pairs' weights and biases in float64 while they are rescaled, written back once (so
    the sweeps round to the graph's dtype only at the end)."""

    def __init__(self, graph: onnx.GraphProto) -> None:
        self.inits = {i.name: i for i in graph.initializer}
        self.arrays: dict[str, np.ndarray] = {}

    def get(self, name: str) -> np.ndarray:
        if name not in self.arrays:
            self.arrays[name] = numpy_helper.to_array(self.inits[name]).astype(np.float64)
        return self.arrays[name]

    def ratio(self, pair: _Pair) -> float:
        """Widest over narrowest channel range of the pair's two weights (1: equal)."""
        r1 = _ranges(self.get(pair.first.input[1]), 0)
        r2 = _ranges(self.get(pair.second.input[1]), 0 if pair.depthwise_second else 1)
        both = np.concatenate([r1, r2])
        both = both[both > 0]
        return float(both.max() / both.min()) if both.size else 1.0

    def write_back(self) -> None:
        for name, value in self.arrays.items():
            dtype = onnx.helper.tensor_dtype_to_np_dtype(self.inits[name].data_type)
            self.inits[name].CopyFrom(numpy_helper.from_array(value.astype(dtype), name))


def _scale_pair(pair: _Pair, weights: _Weights, min_scale: float, max_scale: float) -> float:
    """One equalization step of one pair; returns the largest |log s| it applied."""
    arrays = weights.arrays
    w1 = weights.get(pair.first.input[1])
    w2 = weights.get(pair.second.input[1])
    r1 = _ranges(w1, 0)
    r2 = _ranges(w2, 0 if pair.depthwise_second else 1)
    valid = (r1 > 0) & (r2 > 0)
    s = np.ones_like(r1)
    s[valid] = np.sqrt(r1[valid] / r2[valid])
    assert pair.total_scale is not None
    s = np.clip(s, min_scale / pair.total_scale, max_scale / pair.total_scale)
    pair.total_scale = pair.total_scale * s
    step = float(np.abs(np.log(s)).max(initial=0.0))
    arrays[pair.first.input[1]] = w1 / s[:, None, None, None]
    if len(pair.first.input) > 2 and pair.first.input[2]:
        arrays[pair.first.input[2]] = weights.get(pair.first.input[2]) / s
    if pair.depthwise_second:
        arrays[pair.second.input[1]] = w2 * s[:, None, None, None]
    else:
        arrays[pair.second.input[1]] = w2 * s[None, :, None, None]
    return step


def _rewrite_clips(
    graph: onnx.GraphProto,
    pairs: list[_Pair],
    before: list[float],
    weights: _Weights,
    report: EqualizeReport,
) -> None:
    """Equalized Clips become ``Relu → Min(per-channel)``; each pair's record goes in the report."""
    bounds: set[str] = set()
    for pair, ratio_before in zip(pairs, before, strict=True):
        assert pair.total_scale is not None
        if pair.act is not None and pair.act.op_type == "Clip":
            assert pair.clip_max is not None
            if not np.allclose(pair.total_scale, 1.0, rtol=0, atol=1e-12):
                bounds.update(pair.act.input[1:])
                _clip_to_relu_min(graph, pair.act, pair.clip_max / pair.total_scale)
                report.clips_rewritten += 1
        report.pairs.append(
            {
                "first": pair.first.name,
                "second": pair.second.name,
                "activation": pair.act.op_type if pair.act is not None else None,
                "range_ratio_before": ratio_before,
                "range_ratio_after": weights.ratio(pair),
                "scale_min": float(pair.total_scale.min()),
                "scale_max": float(pair.total_scale.max()),
            }
        )
    # the Clip bounds are shared initializers; drop those no node reads any more
    used = {name for node in graph.node for name in node.input}
    stale = [i for i in graph.initializer if i.name in bounds and i.name not in used]
    for init in stale:
        graph.initializer.remove(init)


def _clip_to_relu_min(graph: onnx.GraphProto, clip: onnx.NodeProto, threshold: np.ndarray) -> None:
    """Replace ``Clip(0, m)`` by ``Relu → Min(threshold[c])`` at the same place in the graph."""
    name = clip.name or clip.output[0]
    relu_out = f"{name}/cle_relu_output"
    const = f"{name}/cle_clip_max"
    graph.initializer.append(
        numpy_helper.from_array(threshold.astype(np.float32).reshape(1, -1, 1, 1), const)
    )
    relu = onnx.helper.make_node("Relu", [clip.input[0]], [relu_out], name=f"{name}/cle_relu")
    minimum = onnx.helper.make_node(
        "Min", [relu_out, const], [clip.output[0]], name=f"{name}/cle_min"
    )
    nodes = list(graph.node)
    index = nodes.index(clip)
    graph.node.remove(clip)
    graph.node.insert(index, minimum)
    graph.node.insert(index, relu)
