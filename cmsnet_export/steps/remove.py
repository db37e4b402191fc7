"""Named layer removals, each either exact (labels unchanged) or measured like any lossy step.

Exact: dropout (identity at inference), softmax → argmax/logits (argmax of probabilities equals
argmax of logits), final upsample → low-res (the target resizes). Lossy: dropping residual blocks
(the identity shortcut remains) and pyramid branches (the projection is narrowed to match).
"""

from __future__ import annotations

from typing import Literal, cast

import torch
from pydantic import Field
from torch import nn

from ..errors import RecipeError
from ..models.cmsnet import CMSNet
from ..models.mobilenetv2 import InvertedResidual
from .base import StepConfig, StepContext, StepResult


class RemoveConfig(StepConfig):
    dropout: bool = Field(True, description="replace dropout by identity (exact)")
    softmax: Literal["argmax", "logits", "keep"] = Field(
        "argmax", description="argmax: int labels out; logits: raw scores; keep: probabilities"
    )
    final_upsample: Literal["keep", "low_res"] = "keep"
    residual_blocks: list[int] = Field(
        default_factory=list, description="MobileNetV2 residual blocks to drop (lossy)"
    )
    pyramid_branches: list[str] = Field(
        default_factory=list, description="pyramid branches to drop (lossy)"
    )

    @property
    def lossy(self) -> bool:
        return bool(self.residual_blocks or self.pyramid_branches)


def _drop_residual_blocks(model: CMSNet, indices: list[int]) -> list[str]:
    blocks = getattr(model.backbone, "blocks", None)
    if blocks is None:
        raise RecipeError("residual_blocks: only the MobileNetV2 backbone has numbered blocks")
    done = []
    for i in indices:
        if not 0 <= i < len(blocks):
            raise RecipeError(f"residual_blocks: there is no block {i} (0–{len(blocks) - 1})")
        block = blocks[i]
        if not (isinstance(block, InvertedResidual) and block.use_residual):
            raise RecipeError(
                f"residual_blocks: block {i} has no identity shortcut "
                "(it changes stride or width), so removing it would change the network's shape"
            )
        blocks[i] = nn.Identity()
        done.append(f"block {i}")
    return done


def _drop_pyramid_branches(model: CMSNet, names: list[str]) -> list[str]:
    branches = model.pyramid.branches
    unknown = [n for n in names if n not in branches]
    if unknown:
        raise RecipeError(
            f"pyramid_branches: unknown branches {unknown}; this pyramid has {list(branches)}"
        )
    if len(set(names)) >= len(branches):
        raise RecipeError("pyramid_branches: at least one branch must remain")
    keep: list[int] = []  # input channels of the projection that survive, in concatenation order
    offset = 0
    for name, branch in branches.items():
        width = [m for m in branch.modules() if isinstance(m, nn.Conv2d)][-1].out_channels
        if name not in names:
            keep.extend(range(offset, offset + width))
        offset += width
    for name in names:
        del branches[name]
    old = cast(nn.Conv2d, model.projection[0])
    new = nn.Conv2d(len(keep), old.out_channels, 1, bias=old.bias is not None)
    with torch.no_grad():
        new.weight.copy_(old.weight[:, keep])
        if old.bias is not None and new.bias is not None:
            new.bias.copy_(old.bias)
    model.projection[0] = new
    return [f"branch {n}" for n in names]


def apply(config: RemoveConfig, ctx: StepContext) -> StepResult:
    model = ctx.model
    removed: list[str] = []
    exact = True
    if config.dropout and not isinstance(model.dropout, nn.Identity):
        model.dropout = nn.Identity()
        removed.append("dropout")
    if config.softmax != "keep":
        model.output = config.softmax
        removed.append(f"softmax (output: {config.softmax})")
    if config.final_upsample == "low_res":
        # not exact: argmax at 1/16 then a nearest upsample is not the argmax of bilinearly
        # upsampled logits (labels move along class boundaries; the report measures by how much)
        model.low_res = True
        removed.append(f"final upsample (output at 1/{model.config.output_stride}, lossy)")
        exact = False
    if config.residual_blocks:
        removed += _drop_residual_blocks(model, config.residual_blocks)
        exact = False
    if config.pyramid_branches:
        removed += _drop_pyramid_branches(model, config.pyramid_branches)
        exact = False
    return StepResult(
        summary="removed " + (", ".join(removed) if removed else "nothing"),
        checks={"removed": removed, "exact": exact},
    )
