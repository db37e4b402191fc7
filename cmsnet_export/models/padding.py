"""TensorFlow's padding for the strided convs of a MobileNetV2 trained in Keras.

PyTorch pads a conv symmetrically; TensorFlow's ``same`` padding (and Keras MobileNetV2's
``ZeroPadding2D`` before a ``valid`` stride-2 conv) puts the odd extra row or column at the
bottom/right. On an even side a stride-2 3×3 conv is padded (0, 1), not (1, 1): the two sample
different grids, and every later layer differs. The pad depends on the input's size, so it is
computed from the tensor at run time; at export the sizes are static and the exporter writes
constants, which onnxsim folds into the Conv's own (asymmetric) ``pads``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """(before, after) of TensorFlow's ``same`` padding along one side of ``size`` pixels."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class TFPaddedConv2d(nn.Conv2d):
    """A padding-0 conv behind TensorFlow's ``same`` padding of a stride-``pad_stride`` conv.

    ``pad_scale`` > 1 reproduces a Keras graph whose stride was removed by editing the model's
    config (the thesis's code does this for output stride 8/16): the conv runs at stride 1 but its
    ``ZeroPadding2D`` layer keeps the padding computed for the stride-2 conv of the unmodified
    network, whose input there was ``pad_scale`` times smaller than this one's.
    """

    def __init__(
        self, *args: object, pad_stride: int, pad_scale: int = 1, **kwargs: object
    ) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.pad_stride = pad_stride
        self.pad_scale = pad_scale

    def tf_pads(self, height: int, width: int) -> tuple[int, int, int, int]:
        """(left, right, top, bottom), as :func:`torch.nn.functional.pad` takes them."""
        k = self.kernel_size[0]
        top, bottom = same_pads(-(-height // self.pad_scale), k, self.pad_stride)
        left, right = same_pads(-(-width // self.pad_scale), k, self.pad_stride)
        return left, right, top, bottom

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # int(): the pads are part of the graph's structure, not a computation on the input
        pads = self.tf_pads(int(x.shape[-2]), int(x.shape[-1]))
        return super().forward(F.pad(x, pads))
