"""MobileNetV2 backbone of CMSNet, cut after block 16's projection.

Blocks are numbered 0–16 as in Keras (block 0 is the first bottleneck after the stem), which is how
the thesis names them. Output stride 16 or 8 is obtained by removing strides and dilating the blocks
that follow, so the same weights serve both strides.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

# (expansion t, output channels c, stride s) per block, as in MobileNetV2's Table 2 unrolled.
BLOCKS: tuple[tuple[int, int, int], ...] = (
    (1, 16, 1),  # 0
    (6, 24, 2),  # 1
    (6, 24, 1),  # 2
    (6, 32, 2),  # 3
    (6, 32, 1),  # 4
    (6, 32, 1),  # 5  -> stride-8 features used by the shortcut
    (6, 64, 2),  # 6
    (6, 64, 1),  # 7
    (6, 64, 1),  # 8
    (6, 64, 1),  # 9
    (6, 96, 1),  # 10
    (6, 96, 1),  # 11
    (6, 96, 1),  # 12
    (6, 160, 2),  # 13
    (6, 160, 1),  # 14
    (6, 160, 1),  # 15
    (6, 320, 1),  # 16
)
STEM_CHANNELS = 32
OUT_CHANNELS = 320
STRIDE8_BLOCK = 5

# The blocks whose depthwise stride is removed for each output stride.
_STRIDES_REMOVED: dict[int, tuple[int, ...]] = {32: (), 16: (13,), 8: (6, 13)}


@dataclass(frozen=True)
class BlockPattern:
    """Stride and dilation of one block's depthwise conv."""

    stride: int
    dilation: int


def block_patterns(output_stride: int) -> list[BlockPattern]:
    """Stride/dilation of every block for an output stride.

    A block's dilation is the product of the strides removed *before* it, which keeps every
    receptive field of the original network: OS16 gives blocks 14–16 dilation 2; OS8 gives
    blocks 7–13 dilation 2 and 14–16 dilation 4 (as in DeepLabV3+'s MobileNetV2).
    """
    if output_stride not in _STRIDES_REMOVED:
        raise ValueError(f"output stride must be 8, 16 or 32, not {output_stride}")
    removed = _STRIDES_REMOVED[output_stride]
    patterns, dilation = [], 1
    for index, (_, _, stride) in enumerate(BLOCKS):
        if index in removed:
            patterns.append(BlockPattern(stride=1, dilation=dilation))
            dilation *= stride
        else:
            patterns.append(BlockPattern(stride=stride, dilation=dilation))
    return patterns


def conv_bn(
    cin: int,
    cout: int,
    kernel: int = 1,
    stride: int = 1,
    dilation: int = 1,
    groups: int = 1,
    act: type[nn.Module] | None = nn.ReLU6,
) -> nn.Sequential:
    """Conv (no bias, BN follows) + BN (+ activation)."""
    padding = dilation * (kernel - 1) // 2
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, kernel, stride, padding, dilation, groups, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
    ]
    if act is not None:
        layers.append(act())
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """Expand 1×1 → depthwise 3×3 → project 1×1 (linear), with identity shortcut when shapes match."""

    def __init__(self, cin: int, cout: int, expansion: int, pattern: BlockPattern) -> None:
        super().__init__()
        hidden = cin * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(conv_bn(cin, hidden))
        layers.append(conv_bn(hidden, hidden, 3, pattern.stride, pattern.dilation, groups=hidden))
        layers.append(conv_bn(hidden, cout, act=None))
        self.conv = nn.Sequential(*layers)
        self.use_residual = pattern.stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv(x)
        return x + out if self.use_residual else out


class MobileNetV2Backbone(nn.Module):
    """Stem + blocks 0–16; returns (stride-8 features of block 5, final 320-channel features)."""

    out_channels = OUT_CHANNELS
    low_level_channels = BLOCKS[STRIDE8_BLOCK][1]

    def __init__(self, output_stride: int = 16) -> None:
        super().__init__()
        self.stem = conv_bn(3, STEM_CHANNELS, 3, stride=2)
        blocks, cin = [], STEM_CHANNELS
        for (t, c, _), pattern in zip(BLOCKS, block_patterns(output_stride), strict=True):
            blocks.append(InvertedResidual(cin, c, t, pattern))
            cin = c
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        low = x
        for index, block in enumerate(self.blocks):
            x = block(x)
            if index == STRIDE8_BLOCK:
                low = x
        return low, x


def set_output_stride(backbone: MobileNetV2Backbone, output_stride: int) -> None:
    """Move the stride/dilation pattern in place; weights are untouched (same shapes)."""
    for block, pattern in zip(backbone.blocks, block_patterns(output_stride), strict=True):
        if not isinstance(block, InvertedResidual):  # a block removed by a recipe
            continue
        for layer in block.conv:
            conv = layer[0]
            if conv.groups > 1:  # the depthwise conv carries the stride/dilation
                conv.stride = (pattern.stride, pattern.stride)
                conv.dilation = (pattern.dilation, pattern.dilation)
                conv.padding = (pattern.dilation, pattern.dilation)
