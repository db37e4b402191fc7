"""MobileNetV2 backbone of CMSNet, cut after block 16's projection.

Blocks are numbered 0–16 as in Keras (block 0 is the first bottleneck after the stem), which is how
the thesis names them. Output stride 16 or 8 is obtained by removing strides and dilating the blocks
that follow, so the same weights serve both strides.

Two graph modes exist because two kinds of weights exist (see ``ArrangementConfig``):
``padding="tensorflow"`` pads the stride-2 convs as TensorFlow does (extra row/column at the
bottom/right) and ``dilation="keras"`` removes strides as the thesis's Keras code does; the
checkpoints this package trained before those modes existed use ``"symmetric"``/``"deeplab"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast

import torch
from torch import nn

from .padding import TFPaddedConv2d

Padding = Literal["tensorflow", "symmetric"]
Dilation = Literal["keras", "deeplab"]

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
    """Stride and dilation of one block's depthwise conv.

    ``removed_at`` is 0 for a block that keeps its stride; for a block whose stride was removed it
    is the product of the strides removed before it (how much larger its input is than in the
    unmodified network), which a Keras graph's leftover ``ZeroPadding2D`` depends on.
    """

    stride: int
    dilation: int
    removed_at: int = 0


def block_patterns(output_stride: int, dilation: Dilation = "keras") -> list[BlockPattern]:
    """Stride/dilation of every block for an output stride.

    The blocks after a removed stride get the product of the strides removed before them as
    dilation, which keeps their receptive fields: OS16 gives blocks 14–16 dilation 2; OS8 gives
    blocks 7–12 dilation 2 and 14–16 dilation 4. The block that loses its stride differs:
    ``"keras"`` keeps its own rate 1, as the thesis's code (which trained the Keras weights) does
    (OS8: block 13 at rate 1); ``"deeplab"`` gives it the rate of the blocks before it, as in
    DeepLabV3+'s MobileNetV2 (OS8: block 13 at rate 2).
    """
    if output_stride not in _STRIDES_REMOVED:
        raise ValueError(f"output stride must be 8, 16 or 32, not {output_stride}")
    removed = _STRIDES_REMOVED[output_stride]
    patterns, rate = [], 1
    for index, (_, _, stride) in enumerate(BLOCKS):
        if index in removed:
            own = 1 if dilation == "keras" else rate
            patterns.append(BlockPattern(stride=1, dilation=own, removed_at=rate))
            rate *= stride
        else:
            patterns.append(BlockPattern(stride=stride, dilation=rate))
    return patterns


def depthwise_conv(
    channels: int, pattern: BlockPattern, padding: Padding, dilation: Dilation, bias: bool = False
) -> nn.Conv2d:
    """A block's 3×3 depthwise conv, padded as the graph mode says.

    With TensorFlow padding, a stride-2 conv gets TensorFlow's ``same`` pads; a conv whose stride
    the thesis's code removed keeps its stride-2 ``ZeroPadding2D`` (``"keras"``: at an even side
    that is (0, 1), so that block trims a row or column); every other conv is stride 1 and pads
    symmetrically in both frameworks.
    """
    kept_pad = padding == "tensorflow" and (
        pattern.stride > 1 or (dilation == "keras" and pattern.removed_at > 0)
    )
    if kept_pad:
        return TFPaddedConv2d(
            channels,
            channels,
            3,
            pattern.stride,
            0,
            pattern.dilation,
            channels,
            bias=bias,
            pad_stride=2,
            pad_scale=max(pattern.removed_at, 1),
        )
    return nn.Conv2d(
        channels, channels, 3, pattern.stride, pattern.dilation, pattern.dilation, channels, bias
    )


def conv_bn(
    cin: int,
    cout: int,
    kernel: int = 1,
    stride: int = 1,
    dilation: int = 1,
    groups: int = 1,
    act: type[nn.Module] | None = nn.ReLU6,
    conv: nn.Conv2d | None = None,
) -> nn.Sequential:
    """Conv (no bias, BN follows) + BN (+ activation); ``conv`` replaces the plain conv."""
    padding = dilation * (kernel - 1) // 2
    layers: list[nn.Module] = [
        conv or nn.Conv2d(cin, cout, kernel, stride, padding, dilation, groups, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
    ]
    if act is not None:
        layers.append(act())
    return nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """Expand 1×1 → depthwise 3×3 → project 1×1 (linear), with identity shortcut when shapes match."""

    def __init__(
        self,
        cin: int,
        cout: int,
        expansion: int,
        pattern: BlockPattern,
        padding: Padding = "tensorflow",
        dilation: Dilation = "keras",
    ) -> None:
        super().__init__()
        hidden = cin * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(conv_bn(cin, hidden))
        depthwise = depthwise_conv(hidden, pattern, padding, dilation)
        layers.append(conv_bn(hidden, hidden, conv=depthwise))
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

    def __init__(
        self, output_stride: int = 16, padding: Padding = "tensorflow", dilation: Dilation = "keras"
    ) -> None:
        super().__init__()
        self.padding: Padding = padding
        self.dilation: Dilation = dilation
        stem = (
            TFPaddedConv2d(3, STEM_CHANNELS, 3, 2, 0, bias=False, pad_stride=2)
            if padding == "tensorflow"
            else None
        )
        self.stem = conv_bn(3, STEM_CHANNELS, 3, stride=2, conv=stem)
        blocks, cin = [], STEM_CHANNELS
        patterns = block_patterns(output_stride, dilation)
        for (t, c, _), pattern in zip(BLOCKS, patterns, strict=True):
            blocks.append(InvertedResidual(cin, c, t, pattern, padding, dilation))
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
    """Move the stride/dilation pattern in place, in the backbone's graph mode.

    Each depthwise conv (which carries the stride/dilation) is rebuilt for its new pattern, since
    its padding may change kind, and takes the old one's weights (same shapes; a bias too if
    ``fuse_bn`` ran first).
    """
    patterns = block_patterns(output_stride, backbone.dilation)
    for block, pattern in zip(backbone.blocks, patterns, strict=True):
        if not isinstance(block, InvertedResidual):  # a block removed by a recipe
            continue
        for layer in block.conv:
            old = cast(nn.Conv2d, cast(nn.Sequential, layer)[0])
            if old.groups > 1:
                new = depthwise_conv(
                    old.in_channels,
                    pattern,
                    backbone.padding,
                    backbone.dilation,
                    bias=old.bias is not None,
                )
                new.load_state_dict(old.state_dict())
                cast(nn.Sequential, layer)[0] = new
