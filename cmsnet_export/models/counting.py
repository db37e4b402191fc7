"""Parameter and MAC counts, the way the thesis reports them.

The thesis counted parameters as Keras does: BatchNorm holds four numbers per channel (gamma,
beta, moving mean, moving variance). PyTorch's ``parameters()`` misses the two running
statistics, so both counts are given.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class LayerCount:
    """One conv layer of the per-layer table."""

    name: str
    kind: str
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    params: int
    macs: int
    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    dilation: tuple[int, int]
    groups: int


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_params_keras(model: nn.Module) -> int:
    """PyTorch parameters plus BatchNorm moving mean and variance."""
    stats = sum(
        buffer.numel()
        for m in model.modules()
        if isinstance(m, nn.BatchNorm2d)
        for buffer in (m.running_mean, m.running_var)
        if buffer is not None
    )
    return count_params(model) + stats


def conv_macs(conv: nn.Conv2d, out_shape: torch.Size) -> int:
    """Multiply-accumulates of one conv: every output element sums Cin/groups × kh × kw products."""
    kh, kw = conv.kernel_size
    per_output = (conv.in_channels // conv.groups) * kh * kw
    return int(out_shape[1] * out_shape[2] * out_shape[3]) * per_output


def _pair(value: object) -> tuple[int, int]:
    assert isinstance(value, tuple) and len(value) == 2, value  # "same" padding is not used
    return (int(value[0]), int(value[1]))


def layer_table(model: nn.Module, input_size: tuple[int, int]) -> list[LayerCount]:
    """Run one frame through the model and record each conv's shapes, params and MACs."""
    rows: list[LayerCount] = []
    hooks = []
    for name, module in model.named_modules():
        if isinstance(module, nn.Conv2d):

            def hook(mod: nn.Module, inputs: tuple, output: torch.Tensor, name: str = name) -> None:
                assert isinstance(mod, nn.Conv2d)
                kind = (
                    "depthwise"
                    if mod.groups > 1
                    else f"conv{mod.kernel_size[0]}x{mod.kernel_size[1]}"
                )
                rows.append(
                    LayerCount(
                        name=name,
                        kind=kind,
                        in_shape=tuple(inputs[0].shape[1:]),
                        out_shape=tuple(output.shape[1:]),
                        params=sum(p.numel() for p in mod.parameters()),
                        macs=conv_macs(mod, output.shape),
                        kernel=_pair(mod.kernel_size),
                        stride=_pair(mod.stride),
                        padding=_pair(mod.padding),
                        dilation=_pair(mod.dilation),
                        groups=mod.groups,
                    )
                )

            hooks.append(module.register_forward_hook(hook))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(torch.zeros(1, 3, *input_size))
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    return rows


def count_macs(model: nn.Module, input_size: tuple[int, int]) -> int:
    """Conv MACs of one frame at ``input_size`` (height, width)."""
    return sum(row.macs for row in layer_table(model, input_size))
