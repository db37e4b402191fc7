"""Convert a trained arrangement between output stride 8 and 16, keeping its weights.

The backbone's stride/dilation pattern is moved to the zoo definition of the new stride and ASPP
rates are rescaled (12/24/36 ↔ 6/12/18); every tensor keeps its shape, so the weights carry over.
An optional short fine-tune recovers what the new stride costs (the same mechanism as the
``finetune`` step; ``output_stride: {to: 16, finetune: {...}}`` is shorthand for that step after
this one).
"""

from __future__ import annotations

from typing import Literal

from ..errors import RecipeError
from ..finetune import FinetuneOptions, finetune
from ..models.cmsnet import CMSNet
from ..models.heads import ASPP
from ..models.mobilenetv2 import MobileNetV2Backbone, set_output_stride
from .base import StepConfig, StepContext, StepResult


class OutputStrideConfig(StepConfig):
    to: Literal[8, 16]
    finetune: FinetuneOptions | None = None

    @property
    def lossy(self) -> bool:
        return True


def convert(model: CMSNet, output_stride: int) -> None:
    """Change the output stride of ``model`` in place."""
    if model.config.shortcut and output_stride != 16:
        raise RecipeError("output_stride: an arrangement with the stride-8 shortcut must stay OS16")
    if not isinstance(model.backbone, MobileNetV2Backbone):
        raise RecipeError("output_stride: conversion is defined for the MobileNetV2 backbone")
    set_output_stride(model.backbone, output_stride)
    if isinstance(model.pyramid, ASPP):
        model.pyramid.set_output_stride(output_stride)
    model.config = model.config.model_copy(update={"output_stride": output_stride})


def apply(config: OutputStrideConfig, ctx: StepContext) -> StepResult:
    before = ctx.model.config.output_stride
    convert(ctx.model, config.to)
    checks: dict[str, object] = {"from": before, "to": config.to}
    if config.finetune is not None:
        checks["finetune"] = finetune(ctx, config.finetune)
    return StepResult(summary=f"output stride {before} → {config.to}", checks=checks)
