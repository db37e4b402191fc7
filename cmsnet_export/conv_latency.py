"""What each conv costs in time, not MACs: ONNX Runtime's INT8 kernel timed at the conv's own
shape on this CPU, the price the pruning search can pay instead of MACs.

MACs are not latency here: CM3's stride-16 blocks hold most of its MACs in wide 1×1 GEMMs that
run near the CPU's peak, while the stride-4 and stride-8 blocks spend their time in depthwise
convs and narrow GEMMs bound by memory. A search that prices MACs cuts the cheap MACs (the
issue-34 run kept 49.7 % of them and ran only ×1.49 faster). Each conv is timed alone as the
QLinearConv ONNX Runtime fuses from the Q/DQ pattern the quantize step writes (uint8 activations,
int8 per-channel weights), batch 1, and only that node's kernel time is read from ORT's profile
(not the layout transposes a one-node graph needs at its ends). A network's predicted time is
the sum over its convs: what this leaves out (the full-size resize and argmax, reorders between
layers) does not change when channels are pruned.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .bench import kernel_profiles
from .models.counting import LayerCount


@dataclass(frozen=True)
class ConvShape:
    """A conv as its kernel sees it: input channels and size, output channels, the window."""

    in_channels: int
    out_channels: int
    height: int
    width: int
    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    groups: int

    @classmethod
    def of(cls, row: LayerCount) -> ConvShape:
        return cls(
            in_channels=row.in_shape[0],
            out_channels=row.out_shape[0],
            height=row.in_shape[1],
            width=row.in_shape[2],
            kernel=row.kernel,
            stride=row.stride,
            padding=row.padding,
            dilation=row.dilation,
            groups=row.groups,
        )


def _qdq_conv(shape: ConvShape) -> onnx.ModelProto:
    """uint8 in → DequantizeLinear → Conv (int8 per-channel weights) → QuantizeLinear → uint8."""
    rng = np.random.default_rng(0)
    c_in, c_out = shape.in_channels, shape.out_channels
    weight = rng.integers(-127, 128, (c_out, c_in // shape.groups, *shape.kernel), dtype=np.int8)
    inits = [
        numpy_helper.from_array(np.array(0.02, np.float32), "x_scale"),
        numpy_helper.from_array(np.array(128, np.uint8), "x_zero"),
        numpy_helper.from_array(weight, "w_q"),
        numpy_helper.from_array(np.full(c_out, 0.01, np.float32), "w_scale"),
        numpy_helper.from_array(np.zeros(c_out, np.int8), "w_zero"),
        numpy_helper.from_array(np.zeros(c_out, np.float32), "bias"),
        numpy_helper.from_array(np.array(0.05, np.float32), "y_scale"),
        numpy_helper.from_array(np.array(0, np.uint8), "y_zero"),
    ]
    (pad_h, pad_w) = shape.padding
    nodes = [
        helper.make_node("DequantizeLinear", ["x", "x_scale", "x_zero"], ["x_f"]),
        helper.make_node("DequantizeLinear", ["w_q", "w_scale", "w_zero"], ["w_f"], axis=0),
        helper.make_node(
            "Conv",
            ["x_f", "w_f", "bias"],
            ["y_f"],
            name="conv",
            kernel_shape=list(shape.kernel),
            strides=list(shape.stride),
            pads=[pad_h, pad_w, pad_h, pad_w],
            dilations=list(shape.dilation),
            group=shape.groups,
        ),
        helper.make_node("Relu", ["y_f"], ["y_r"]),
        helper.make_node("QuantizeLinear", ["y_r", "y_scale", "y_zero"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes,
        "conv",
        [
            helper.make_tensor_value_info(
                "x", TensorProto.UINT8, [1, c_in, shape.height, shape.width]
            )
        ],
        [helper.make_tensor_value_info("y", TensorProto.UINT8, None)],
        inits,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


class ConvTimer:
    """Median kernel time (ms) of each conv shape, measured once per shape and remembered."""

    def __init__(self, threads: int = 2, runs: int = 25, warmup_s: float = 0.2):
        self.threads, self.runs, self.warmup_s = threads, runs, warmup_s
        self._ms: dict[ConvShape, float] = {}

    def __call__(self, shape: ConvShape) -> float:
        if shape not in self._ms:
            self._ms[shape] = self._measure(shape)
        return self._ms[shape]

    def network(self, rows: list[LayerCount]) -> float:
        """Predicted conv time of a network (ms): the sum over its convs (``layer_table`` rows)."""
        return sum(self(ConvShape.of(row)) for row in rows)

    def _measure(self, shape: ConvShape) -> float:
        x = np.random.default_rng(1).integers(
            0, 256, (1, shape.in_channels, shape.height, shape.width), dtype=np.uint8
        )
        model = (_qdq_conv(shape).SerializeToString(), {"x": x})
        runs = kernel_profiles({"conv": model}, self.threads, self.runs, self.warmup_s)["conv"]
        per_run = [[ms for op, ms in run if op == "QLinearConv"] for run in runs]
        if len(runs) != self.runs or any(len(ms) != 1 for ms in per_run):
            raise RuntimeError(
                f"conv timing: expected one QLinearConv per run in ONNX Runtime's profile, found "
                f"{[len(ms) for ms in per_run]} in {len(runs)} of {self.runs} runs for {shape}"
            )
        return statistics.median(ms[0] for ms in per_run)
