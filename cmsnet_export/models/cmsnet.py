"""CMSNet: backbone → pyramid → projection → (shortcut) → classifier → upsample → softmax.

The nine arrangements CM0–CM8 of the thesis are rows of :data:`ARRANGEMENTS`; any other valid
combination is built from an :class:`ArrangementConfig`.
"""

from __future__ import annotations

from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from ..errors import CmsnetError
from .heads import ASPP, GPP, SPP, Pyramid, Shortcut, conv_bn_relu
from .interpolation import resize
from .mobilenetv2 import Dilation, MobileNetV2Backbone, Padding
from .resnet import ResNet50Backbone
from .vgg import VGG16Backbone

#: Every backbone gives the head two feature maps and says how wide they are.
Backbone = MobileNetV2Backbone | ResNet50Backbone | VGG16Backbone

PyramidName = Literal["gpp", "spp", "aspp"]
BackboneName = Literal["mobilenetv2", "resnet50", "vgg16"]
Output = Literal["softmax", "logits", "argmax"]

PROJECTION_CHANNELS = 256
DEFAULT_INPUT = (483, 769)

#: The graph of checkpoints that record no graph mode: this package trained those before the
#: modes existed, with PyTorch's symmetric padding and DeepLab's dilation pattern.
LEGACY_GRAPH: dict[str, str] = {"padding": "symmetric", "dilation": "deeplab"}


class ArrangementConfig(BaseModel):
    """Everything that fixes a CMSNet's layers (and so its checkpoint's tensors)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backbone: BackboneName = "mobilenetv2"
    output_stride: Literal[8, 16] = 16
    pyramid: PyramidName = "gpp"
    shortcut: bool = False
    num_classes: int = Field(10, ge=2)
    input_size: tuple[int, int] = DEFAULT_INPUT
    dropout: float = Field(0.1, ge=0.0, lt=1.0)
    # The graph the weights were trained in. Weights fit only the graph they were trained in:
    # at 483×769 block 1's input is 242 rows, which TensorFlow pads (0, 1) and PyTorch (1, 1).
    # The defaults are what a Keras file of the thesis's code needs; the MobileNetV2 backbone
    # honours them (ResNet-50 and VGG-16 here always pad symmetrically).
    padding: Padding = Field(
        "tensorflow",
        description="tensorflow: stride-2 convs padded as TensorFlow/Keras do (extra row/column "
        "bottom/right on an even side); symmetric: as PyTorch does",
    )
    dilation: Dilation = Field(
        "keras",
        description="keras: the block that loses its stride keeps rate 1 and its padding, as the "
        "thesis's Keras code builds it (OS8: block 13 at rate 1); deeplab: it takes the rate of "
        "the blocks before it (OS8: block 13 at rate 2)",
    )

    @model_validator(mode="after")
    def _shortcut_needs_os16(self) -> ArrangementConfig:
        if self.shortcut and self.output_stride != 16:
            raise ValueError(
                "the stride-8 shortcut exists only at output stride 16 "
                "(at OS8 the features already are stride-8)"
            )
        return self

    @property
    def name(self) -> str:
        same_layers = {"num_classes", "input_size", "padding", "dilation"}
        for name, row in ARRANGEMENTS.items():
            if row.model_dump(exclude=same_layers) == self.model_dump(exclude=same_layers):
                return name
        shortcut = "+shortcut" if self.shortcut else ""
        return f"{self.backbone}-os{self.output_stride}-{self.pyramid}{shortcut}"


def _row(os: Literal[8, 16], pyramid: PyramidName, shortcut: bool = False) -> ArrangementConfig:
    return ArrangementConfig(output_stride=os, pyramid=pyramid, shortcut=shortcut)


#: The thesis's table of arrangements (MobileNetV2 backbone).
ARRANGEMENTS: dict[str, ArrangementConfig] = {
    "CM0": _row(8, "gpp"),
    "CM1": _row(8, "spp"),
    "CM2": _row(8, "aspp"),
    "CM3": _row(16, "gpp"),
    "CM4": _row(16, "spp"),
    "CM5": _row(16, "aspp"),
    "CM6": _row(16, "gpp", True),
    "CM7": _row(16, "spp", True),
    "CM8": _row(16, "aspp", True),
}


def arrangement(name: str, **overrides: object) -> ArrangementConfig:
    """The named arrangement, with e.g. ``num_classes`` or ``input_size`` overridden."""
    key = name.upper()
    if key not in ARRANGEMENTS:
        raise CmsnetError(f"unknown arrangement {name!r}; known: {', '.join(ARRANGEMENTS)}")
    try:
        return ArrangementConfig.model_validate({**ARRANGEMENTS[key].model_dump(), **overrides})
    except ValueError as exc:
        raise CmsnetError(f"arrangement {name}: {exc}") from None


def build_backbone(config: ArrangementConfig) -> Backbone:
    if config.backbone == "mobilenetv2":
        return MobileNetV2Backbone(config.output_stride, config.padding, config.dilation)
    if config.backbone == "resnet50":
        return ResNet50Backbone(config.output_stride)
    return VGG16Backbone(config.output_stride)


def build_pyramid(name: PyramidName, cin: int, output_stride: int) -> Pyramid:
    if name == "gpp":
        return GPP(cin)
    if name == "spp":
        return SPP(cin)
    return ASPP(cin, output_stride)


class CMSNet(nn.Module):
    """A CMSNet arrangement.

    ``output`` selects what the network returns at inference: class probabilities (the thesis's
    softmax), raw logits, or int64 labels; ``low_res`` skips the final bilinear upsample. These
    are switched by the ``remove`` recipe step, not by rebuilding the network.
    """

    def __init__(self, config: ArrangementConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone: Backbone = build_backbone(config)
        self.pyramid = build_pyramid(
            config.pyramid, self.backbone.out_channels, config.output_stride
        )
        self.projection = conv_bn_relu(self.pyramid.out_channels, PROJECTION_CHANNELS)
        self.shortcut = (
            Shortcut(PROJECTION_CHANNELS, self.backbone.low_level_channels)
            if config.shortcut
            else None
        )
        head_channels = self.backbone.low_level_channels if config.shortcut else PROJECTION_CHANNELS
        self.dropout: nn.Module = nn.Dropout(config.dropout)
        self.classifier = nn.Conv2d(head_channels, config.num_classes, 1, bias=True)
        self.output: Output = "softmax"
        self.low_res = False

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """Logits at 1/OS resolution (1/8 with the shortcut)."""
        low, features = self.backbone(x)
        y = self.projection(self.pyramid(features))
        if self.shortcut is not None:
            y = self.shortcut(y, low)
        return self.classifier(self.dropout(y))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.logits(x)
        if not self.low_res:
            y = resize(y, x.shape[-2:])
        if self.output == "softmax":
            return torch.softmax(y, dim=1)
        if self.output == "argmax":
            return y.argmax(dim=1)
        return y


def build(config: ArrangementConfig | str, **overrides: object) -> CMSNet:
    """Build a CMSNet from a config or an arrangement name (CM0–CM8), with fields overridden
    (``input_size=…``) either way."""
    if isinstance(config, str):
        return CMSNet(arrangement(config, **overrides))
    return CMSNet(ArrangementConfig.model_validate({**config.model_dump(), **overrides}))
