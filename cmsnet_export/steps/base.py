"""What every recipe step sees and returns.

A step is one module with a typed ``Config`` (pydantic, unknown keys forbidden) and an
``apply(config, ctx) -> StepResult`` function. Torch-level steps change ``ctx.model`` in place;
the export step writes the first ONNX file; ONNX-level steps read ``ctx.onnx_path`` and write a
new file in ``ctx.workdir``, then point ``ctx.onnx_path`` at it. Steps never import each other:
the pipeline alone knows their order.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..config_io import StepConfig as StepConfig  # the steps' base, re-exported
from ..data.kamino import Frame, KaminoSet
from ..deploy.targets import Target
from ..errors import RecipeError
from ..models.cmsnet import CMSNet

Level = Literal["torch", "export", "onnx"]


@dataclass
class StepResult:
    """What a step changed (one line for the report) and the checks it ran (numbers)."""

    summary: str
    checks: dict[str, Any] = field(default_factory=dict)


@dataclass
class StepContext:
    """The state a recipe carries from step to step."""

    model: CMSNet
    reference: CMSNet
    class_names: list[str]
    input_size: tuple[int, int]
    workdir: Path
    data: KaminoSet
    eval_frames: list[Frame]
    load: Callable[[Sequence[Frame]], tuple[list[Frame], np.ndarray, np.ndarray]]
    seed: int = 0
    threads: int = 2
    log: Callable[[str], None] = print
    onnx_path: Path | None = None
    float_onnx_path: Path | None = None
    notes: list[str] = field(default_factory=list)
    extra_files: dict[str, Path] = field(default_factory=dict)
    precision: str = "fp32"
    #: the reference's checkpoint sidecar (training facts; ``provenance`` of imported weights)
    model_meta: dict[str, Any] = field(default_factory=dict)
    #: where a long step (``finetune``) keeps state that a rerun of the same recipe resumes
    #: from; it outlives a failed or killed run and goes once the artefact is published
    resume_dir: Path | None = None
    #: the recipe's deployment target (``target:``), which sets the export's graph form
    target: Target | None = None
    #: the labels head's layout (``head_layout`` makes it channels-last, as a recipe's last step)
    head: Literal["nchw", "nhwc"] = "nchw"

    def fp32_graph(self, step: str) -> Path:
        """The FP32 ONNX graph a precision step (``fp16``, ``quantize``) starts from; a recipe
        that puts one before ``export`` or after the other gets the same words from both."""
        if self.onnx_path is None:
            raise RecipeError(f"{step} must come after export (there is no ONNX graph yet)")
        if self.head != "nchw":
            raise RecipeError(f"{step} must come before head_layout (a recipe's last step)")
        if self.precision != "fp32":
            raise RecipeError(
                f"{step} needs an FP32 graph, but the current one is {self.precision}"
            )
        return self.onnx_path
