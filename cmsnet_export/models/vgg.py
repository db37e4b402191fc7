"""VGG-16 backbone of CMSNet, cut before the last pooling (stride 16), dilated for stride 8.

Configuration D of Simonyan & Zisserman: 13 convs with bias and ReLU, no BatchNorm. Output
stride 16 drops pool5; output stride 8 also drops pool4 and dilates conv5_x by 2. The stride-8
features for the shortcut are conv4_3's output.
"""

from __future__ import annotations

import torch
from torch import nn

BLOCKS: tuple[tuple[int, int], ...] = ((2, 64), (2, 128), (3, 256), (3, 512), (3, 512))


class VGG16Backbone(nn.Module):
    """Returns (stride-8 conv4_3 features, final 512-channel conv5_3 features)."""

    out_channels = 512
    low_level_channels = 512

    def __init__(self, output_stride: int = 16) -> None:
        super().__init__()
        if output_stride not in (8, 16):
            raise ValueError(f"output stride must be 8 or 16, not {output_stride}")
        blocks, cin = [], 3
        for index, (convs, width) in enumerate(BLOCKS):
            dilation = 2 if index == 4 and output_stride == 8 else 1
            layers: list[nn.Module] = []
            if index > 0 and not (index == 4 and output_stride == 8):
                layers.append(
                    nn.MaxPool2d(2, 2, ceil_mode=True)
                )  # pool1–pool4 (pool4 kept at OS16)
            for _ in range(convs):
                layers += [nn.Conv2d(cin, width, 3, 1, dilation, dilation), nn.ReLU()]
                cin = width
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = x
        for index, block in enumerate(self.blocks):
            x = block(x)
            if index == 3:
                low = x
        return low, x
