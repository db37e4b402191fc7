"""The recipe steps: name → (level, config type, apply). The pipeline alone knows their order."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from . import export, finetune, fuse_bn, output_stride, prune, remove
from .base import Level, StepConfig, StepContext, StepResult


@dataclass(frozen=True)
class StepSpec:
    level: Level
    config: type[StepConfig]
    apply: Callable[[Any, StepContext], StepResult]
    doc: str


def _spec(level: Level, module: Any, config: type[StepConfig]) -> StepSpec:
    return StepSpec(level, config, module.apply, (module.__doc__ or "").strip().splitlines()[0])


def _registry() -> dict[str, StepSpec]:
    from . import fp16, head_layout, quantize

    return {
        "remove": _spec("torch", remove, remove.RemoveConfig),
        "fuse_bn": _spec("torch", fuse_bn, fuse_bn.FuseBnConfig),
        "output_stride": _spec("torch", output_stride, output_stride.OutputStrideConfig),
        "prune": _spec("torch", prune, prune.PruneConfig),
        "finetune": _spec("torch", finetune, finetune.FinetuneConfig),
        "export": _spec("export", export, export.ExportConfig),
        "quantize": _spec("onnx", quantize, quantize.QuantizeConfig),
        "fp16": _spec("onnx", fp16, fp16.Fp16Config),
        "head_layout": _spec("onnx", head_layout, head_layout.HeadLayoutConfig),
    }


STEPS: dict[str, StepSpec] = _registry()

__all__ = ["STEPS", "StepContext", "StepResult", "StepSpec"]
