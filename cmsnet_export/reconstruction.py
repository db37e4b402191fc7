"""Least-squares refit of the convs that read pruned channels (ThiNet, Luo et al. 2017; He et al.
2017's channel pruning), before any training.

Removing input channels of a 1×1 conv (the projection after a pruned expansion, the conv after a
pruned pyramid branch) leaves its remaining weights fitted to channels that are gone. Its output
can be reproduced far better from the channels that remain: on features sampled from calibration
frames, the refit weights (and a bias) minimise ‖Y − W·X‖² where Y is the *unpruned* network's
output of that conv and X the *pruned* network's input to it, so each refit also absorbs the error
of the layers before it. Layers are refit in graph order, each on inputs computed with the earlier
refits in place. A small ridge term keeps the solve stable when kept channels are collinear.

Each layer's relative error ‖Y − Ŷ‖² / ‖Y‖² is measured before and after on held-out frames the
fit never saw, and reported; a refit that raises it is undone (the layer keeps its pruned
weights). Few samples per unknown overfit: at a small input the stride-16 maps hold a few dozen
positions per frame, and 4 frames then gave block 9's projection, with 193 unknowns per output,
a held-out error three times the one it started from.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

#: ridge λ relative to the mean diagonal of XᵀX
RIDGE = 1e-4


class ReconstructConfig(BaseModel):
    """``prune.reconstruct``: the frames the refit is fitted and measured on."""

    model_config = ConfigDict(extra="forbid")
    frames: int = Field(16, ge=2, description="train frames the refit is fitted on")
    held_out: int = Field(4, ge=1, description="further train frames its error is measured on")
    positions: int = Field(
        4096, ge=64, description="output positions sampled per frame and layer for the fit"
    )
    seed: int = 0


def refit_targets(pruned: nn.Module, unpruned: nn.Module) -> list[str]:
    """Names of the 1×1 convs that lost input channels and kept all their outputs (so the
    unpruned output is the target as it is), in module order."""
    whole = dict(unpruned.named_modules())
    out = []
    for name, module in pruned.named_modules():
        original = whole.get(name)
        if (
            isinstance(module, nn.Conv2d)
            and isinstance(original, nn.Conv2d)
            and module.groups == 1
            and module.kernel_size == (1, 1)
            and module.in_channels < original.in_channels
            and module.out_channels == original.out_channels
        ):
            out.append(name)
    return out


class _Enough(Exception):
    """Raised by the last hook a capture needs: the rest of the forward pass is not computed."""


def _capture(
    model: nn.Module,
    names: list[str],
    batches: list[torch.Tensor],
    what: str,
    config: ReconstructConfig,
) -> dict[str, torch.Tensor]:
    """The input (``what="input"``) or output of each module in ``names`` at
    ``config.positions`` positions of each frame (rows × channels, float32), in one pass over
    ``batches``: the same positions for the same batch list in either network, so rows pair up,
    and no full feature map is kept. Each pass stops at the last module it needs (a refit of
    an early block costs a fraction of a forward pass)."""
    modules = dict(model.named_modules())
    rows: dict[str, list[torch.Tensor]] = {name: [] for name in names}
    fired: set[str] = set()

    def hook_for(name: str) -> Callable[[nn.Module, tuple[torch.Tensor, ...], torch.Tensor], None]:
        def hook(_: nn.Module, args: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
            t = (args[0] if what == "input" else out).detach()
            flat = t.permute(0, 2, 3, 1).reshape(t.shape[0], -1, t.shape[1])
            rng = np.random.default_rng([config.seed, len(rows[name])])
            size = min(config.positions, flat.shape[1])
            picked = torch.from_numpy(rng.choice(flat.shape[1], size=size, replace=False))
            rows[name].append(flat[:, picked].reshape(-1, t.shape[1]).float())
            fired.add(name)
            if len(fired) == len(names):
                raise _Enough

        return hook

    handles = [modules[name].register_forward_hook(hook_for(name)) for name in names]
    try:
        with torch.inference_mode():
            for batch in batches:
                fired.clear()
                with contextlib.suppress(_Enough):
                    model(batch)
    finally:
        for handle in handles:
            handle.remove()
    return {name: torch.cat(found) for name, found in rows.items()}


class UnprunedOutputs:
    """The unpruned network's outputs at the refit layers, on the fit and the held-out frames.

    They never change, so each layer's are captured once: for the layers of one refit, and for
    the search's many candidates, which refit the same layers again and again."""

    def __init__(
        self,
        unpruned: nn.Module,
        fit: list[torch.Tensor],
        held_out: list[torch.Tensor],
        config: ReconstructConfig,
    ) -> None:
        self.unpruned, self.config = unpruned.eval(), config
        self.batches = {"fit": fit, "held_out": held_out}
        self._cache: dict[tuple[str, str], torch.Tensor] = {}

    def get(self, names: list[str], which: str) -> dict[str, torch.Tensor]:
        missing = [n for n in names if (which, n) not in self._cache]
        if missing:
            found = _capture(self.unpruned, missing, self.batches[which], "output", self.config)
            self._cache.update({(which, n): t for n, t in found.items()})
        return {n: self._cache[(which, n)] for n in names}


def _relative_error(conv: nn.Conv2d, x: torch.Tensor, y: torch.Tensor) -> float:
    """‖y − conv(x)‖² / ‖y‖² over sampled positions (a 1×1 conv is a matrix product there)."""
    weight = conv.weight.detach().double().reshape(conv.out_channels, -1)
    got = x @ weight.T
    if conv.bias is not None:
        got = got + conv.bias.detach().double()
    return float(((y - got) ** 2).sum() / (y**2).sum().clamp(min=1e-30))


def reconstruct(
    pruned: nn.Module,
    unpruned: UnprunedOutputs,
    log: Callable[[str], None] = lambda _: None,
) -> list[dict[str, Any]]:
    """Refit every conv of ``pruned`` that lost input channels (in place), keeping a refit only
    where it lowers the error on the held-out frames; returns each layer's held-out relative
    error before and after."""
    pruned.eval()
    config, fit, held_out = unpruned.config, unpruned.batches["fit"], unpruned.batches["held_out"]
    rows = []
    for name in refit_targets(pruned, unpruned.unpruned):
        conv = dict(pruned.named_modules())[name]
        assert isinstance(conv, nn.Conv2d)
        # the pruned inputs change with every earlier refit, so they are captured per layer
        x = _capture(pruned, [name], fit, "input", config)[name].double()
        y = unpruned.get([name], "fit")[name].double()
        x_held = _capture(pruned, [name], held_out, "input", config)[name].double()
        y_held = unpruned.get([name], "held_out")[name].double()
        before = _relative_error(conv, x_held, y_held)
        design = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], dim=1)
        gram = design.T @ design
        ridge = RIDGE * gram.diagonal().mean() * torch.eye(len(gram), dtype=gram.dtype)
        solution = torch.linalg.solve(gram + ridge, design.T @ y)  # (C_in + 1) × C_out
        weight, bias = solution[:-1].T, solution[-1]
        pruned_weight = conv.weight.detach().clone()
        pruned_bias = None if conv.bias is None else conv.bias.detach().clone()
        with torch.no_grad():
            conv.weight.copy_(weight.reshape(conv.weight.shape).to(conv.weight.dtype))
            if conv.bias is None:
                conv.bias = nn.Parameter(bias.to(conv.weight.dtype))
            else:
                conv.bias.copy_(bias.to(conv.bias.dtype))
        refit = _relative_error(conv, x_held, y_held)
        kept = refit < before
        if not kept:  # the held-out frames say the fit learnt its samples, not the layer
            with torch.no_grad():
                conv.weight.copy_(pruned_weight)
                if pruned_bias is None:
                    conv.bias = None
                else:
                    conv.bias.copy_(pruned_bias)
        rows.append(
            {
                "layer": name,
                "error_before": before,
                "error_refit": refit,
                "kept": kept,
                # the layer as the step leaves it
                "error_after": refit if kept else before,
            }
        )
        log(
            f"prune: refit {name}: held-out relative error {before:.4f} → {refit:.4f}"
            + (
                ""
                if kept
                else f", worse: undone ({len(x)} samples for {design.shape[1]} unknowns per output)"
            )
        )
    return rows
