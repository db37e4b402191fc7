"""ResNet-50 backbone of CMSNet (the thesis's heavier alternative), dilated like MobileNetV2.

Stages conv2_x–conv5_x as in He et al. (3, 4, 6, 3 bottlenecks); output stride 16 removes
conv5_x's stride and dilates it by 2, output stride 8 also removes conv4_x's and dilates conv4_x
by 2 and conv5_x by 4. The stride-8 features for the shortcut are conv3_x's output.
"""

from __future__ import annotations

import torch
from torch import nn

# (bottlenecks, width, stride) of conv2_x … conv5_x
STAGES: tuple[tuple[int, int, int], ...] = ((3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2))
EXPANSION = 4
_REMOVED: dict[int, tuple[int, ...]] = {16: (3,), 8: (2, 3)}  # stage indices losing their stride


class Bottleneck(nn.Module):
    def __init__(self, cin: int, width: int, stride: int, dilation: int) -> None:
        super().__init__()
        cout = width * EXPANSION
        self.conv = nn.Sequential(
            nn.Conv2d(cin, width, 1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(),
            nn.Conv2d(width, width, 3, stride, dilation, dilation, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(),
            nn.Conv2d(width, cout, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.downsample = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )
        self.relu = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.conv(x) + self.downsample(x))


class ResNet50Backbone(nn.Module):
    """Returns (stride-8 conv3_x features, final 2048-channel features)."""

    out_channels = 512 * EXPANSION
    low_level_channels = 128 * EXPANSION

    def __init__(self, output_stride: int = 16) -> None:
        super().__init__()
        if output_stride not in _REMOVED:
            raise ValueError(f"output stride must be 8 or 16, not {output_stride}")
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, cin, dilation = [], 64, 1
        for index, (blocks, width, stride) in enumerate(STAGES):
            if index in _REMOVED[output_stride]:
                dilation *= stride
                stride = 1
            layers = []
            for b in range(blocks):
                layers.append(Bottleneck(cin, width, stride if b == 0 else 1, dilation))
                cin = width * EXPANSION
            stages.append(nn.Sequential(*layers))
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        low = x
        for index, stage in enumerate(self.stages):
            x = stage(x)
            if index == 1:
                low = x
        return low, x
