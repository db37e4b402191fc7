"""Recover what a lossy step cost: fine-tune on the train split, distilled from the checkpoint.

The recipe loader only accepts it after a lossy step (``prune``, ``remove`` of residual blocks or
pyramid branches, ``output_stride``): after exact steps alone the student already equals its
teacher, and label training would be a training run, which ``cmsnet-export train`` is for.
"""

from __future__ import annotations

from ..finetune import FinetuneOptions, finetune
from .base import StepConfig, StepContext, StepResult


class FinetuneConfig(FinetuneOptions, StepConfig):
    """The fine-tune's options as a recipe step."""


def apply(config: FinetuneConfig, ctx: StepContext) -> StepResult:
    checks = finetune(ctx, config)
    generated = checks["generated_frames"]
    frames = f"{checks['frames'] - generated} {checks['split']}"
    frames += f" + {generated} generated frames" if generated else " frames"
    summary = f"fine-tuned {checks['steps']} steps on {frames}"
    summary += f" ({checks['targets']}, {checks['cpu_seconds'] / 60:.1f} CPU min)"
    if len(checks["val"]) > 1:
        first = checks["val"][0]
        kept = next(r for r in checks["val"] if r["epoch"] == checks["kept_epoch"])
        summary += (
            f"; val KL to the teacher {first['kl']:.4f} → {kept['kl']:.4f}, label agreement "
            f"{100 * first['agreement']:.2f} → {100 * kept['agreement']:.2f} % (epoch "
            f"{kept['epoch']} kept)"
        )
    return StepResult(summary=summary, checks=checks)
