"""Fold every BatchNorm into the conv before it, and prove it on calibration frames.

At inference BN is an affine map per channel, so ``W' = W·γ/σ``, ``b' = (b − μ)·γ/σ + β`` gives
the same outputs with one op less per conv. The proof is the max |Δlogit| between the network
before and after, on real frames.
"""

from __future__ import annotations

import copy
import itertools

import torch
from pydantic import Field
from torch import nn

from ..data.kamino import normalise_batch, spread
from .base import StepConfig, StepContext, StepResult


class FuseBnConfig(StepConfig):
    check_frames: int = Field(4, ge=0, description="frames on which max |Δlogit| is measured")


def fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    fused = copy.deepcopy(conv)
    mean, var = bn.running_mean, bn.running_var
    if mean is None or var is None:
        raise ValueError(f"{bn}: no running statistics to fuse (track_running_stats=False)")
    scale = bn.weight / torch.sqrt(var + bn.eps)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(mean)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale.reshape(-1, 1, 1, 1))
        fused.bias = nn.Parameter((bias - mean) * scale + bn.bias)
    return fused


def fuse_model(model: nn.Module) -> int:
    """Fuse every Conv2d→BatchNorm2d pair inside a Sequential, in place; returns how many."""
    count = 0
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in itertools.pairwise(names):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module._modules[a] = fuse_conv_bn(conv, bn)
                module._modules[b] = nn.Identity()
                count += 1
    return count


def apply(config: FuseBnConfig, ctx: StepContext) -> StepResult:
    model = ctx.model.eval()
    frames = spread(ctx.data.split("train"), config.check_frames) if config.check_frames else []
    images = normalise_batch(ctx.load(frames)[1]) if frames else None
    # no autograd: with it, four full-resolution frames kept every activation alive (3 GB here)
    with torch.no_grad():
        before = model.logits(torch.from_numpy(images)) if images is not None else None
        fused = fuse_model(model)
        after = model.logits(torch.from_numpy(images)) if images is not None else None
    remaining = sum(isinstance(m, nn.BatchNorm2d) for m in model.modules())
    checks: dict[str, object] = {"fused": fused, "batchnorm_left": remaining}
    if before is not None and after is not None:
        checks["max_abs_logit_delta"] = float((after - before).abs().max())
        checks["frames"] = len(frames)
    return StepResult(summary=f"fused {fused} conv+BN pairs", checks=checks)
