"""The conv timer the latency-priced pruning search pays with (``conv_latency``): it times the
int8 kernel ONNX Runtime runs, at the conv's own shape, and a conv with many more MACs costs more."""

from __future__ import annotations

from dataclasses import replace

import pytest
from conftest import TINY_INPUT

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
