"""The conv timer the latency-priced pruning search pays with (``conv_latency``): it times the
int8 kernel ONNX Runtime runs, at the conv's own shape, and a conv with many more MACs costs more."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import onnxruntime as ort
import pytest
import torch
from conftest import TINY_INPUT
from onnx import numpy_helper

from cmsnet_export import conv_latency
from cmsnet_export.conv_latency import ConvShape, ConvTimer
from cmsnet_export.models import build, layer_table

NARROW = ConvShape(32, 16, 48, 64, (1, 1), (1, 1), (0, 0), (1, 1), 1)


def test_more_channels_cost_more_time_and_each_shape_is_timed_once(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """16× the output channels of a 1×1 conv (16× its MACs) takes over twice the kernel time;
    a depthwise 3×3 is timed too; asking again for a shape measures nothing."""
    timer = ConvTimer(runs=9, warmup_s=0.05)
    wide = replace(NARROW, out_channels=256)
    depthwise = ConvShape(64, 64, 48, 64, (3, 3), (1, 1), (1, 1), (1, 1), 64)
    narrow_ms, wide_ms, dw_ms = timer(NARROW), timer(wide), timer(depthwise)
    assert narrow_ms > 0 and wide_ms > 2 * narrow_ms and dw_ms > 0
    monkeypatch.setattr(timer, "_measure", lambda _: pytest.fail("measured again"))
    assert timer(wide) == wide_ms


def test_a_network_costs_the_sum_of_its_convs_at_their_shapes() -> None:
    """``network`` adds each ``layer_table`` row's time at that row's shape: the stride-2
    depthwise convs and the dilated ones are timed as such (their shapes differ)."""
    rows = layer_table(build("CM0", input_size=TINY_INPUT).eval(), TINY_INPUT)
    shapes = [ConvShape.of(r) for r in rows]
    assert {s.stride for s in shapes} == {(1, 1), (2, 2)}
    assert {s.dilation for s in shapes} > {(1, 1)}  # CM0 is OS8: blocks past 8 dilated
    seen: list[ConvShape] = []
    timer = ConvTimer()
    timer._measure = lambda shape: seen.append(shape) or float(len(seen))  # type: ignore[method-assign]
    total = timer.network(rows)
    assert seen == list(dict.fromkeys(shapes))  # each distinct shape once, in order
    assert total == sum(seen.index(s) + 1 for s in shapes)


def test_a_graph_ort_does_not_fuse_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """If ONNX Runtime ran the float Conv instead of fusing the Q/DQ pattern into QLinearConv,
    the time would be a float kernel's: the timer says so instead of returning it."""
    real = conv_latency._qdq_conv

    def unfused(shape: ConvShape):  # type: ignore[no-untyped-def]
        model = real(shape)
        model.graph.node[3].op_type = "Sigmoid"  # between Conv and Q: no QLinearConv fusion
        return model

    monkeypatch.setattr(conv_latency, "_qdq_conv", unfused)
    with pytest.raises(RuntimeError, match="expected one QLinearConv per run"):
        ConvTimer(runs=2, warmup_s=0.0)(NARROW)


def test_the_timed_graph_computes_the_conv_at_its_shape() -> None:
    """The graph timed for a grouped conv with stride, padding and dilation differing between
    height and width computes that conv: ONNX Runtime's uint8 output is torch's conv2d of the
    dequantized input and weights at the shape's window, ReLU, requantized (±1 for rounding)."""
    shape = ConvShape(8, 16, 9, 11, (3, 3), (2, 1), (1, 2), (2, 1), 4)
    model = conv_latency._qdq_conv(shape)
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    x = np.random.default_rng(2).integers(0, 256, (1, 8, 9, 11), dtype=np.uint8)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {"x": x})
    t = {k: torch.from_numpy(np.asarray(v).astype(np.float32)) for k, v in inits.items()}
    x_f = (torch.from_numpy(x).float() - t["x_zero"]) * t["x_scale"]
    w_f = t["w_q"] * t["w_scale"][:, None, None, None]
    y = torch.nn.functional.conv2d(x_f, w_f, t["bias"], (2, 1), (1, 2), (2, 1), groups=4).relu()
    want = torch.clamp(torch.round(y / t["y_scale"]) + t["y_zero"], 0, 255).numpy()
    assert got.shape == want.shape == (1, 16, 4, 13)
    assert np.abs(got.astype(np.int32) - want).max() <= 1
    assert float((got == want).mean()) > 0.9
