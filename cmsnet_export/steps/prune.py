"""Structured channel pruning with Torch-Pruning's dependency graph (lossy, measured).

What is pruned: the expansion channels of MobileNetV2 blocks 1–16 (the 1×1 expand conv's
outputs, which the depthwise conv and the projection's inputs follow) and the output channels of
the pyramid branches and of the projection. Block outputs are not pruned: residual shortcuts tie
them across blocks, and the stride-8 shortcut reads block 5. The image input and the classifier's
outputs never change, so the artefact keeps its interface. The coupled layers (BN, depthwise conv,
the next conv's inputs, concatenations) are found by ``torch_pruning.DependencyGraph``, not by us.

Each group keeps ``round(1 − ratio)`` of its channels, rounded down to a multiple of
``round_to`` (what int8 kernels and TensorRT want), so the MACs of every pruned 1×1/depthwise
conv fall by the ratio within that rounding.
"""

from __future__ import annotations

import copy
import fnmatch
import re
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
import torch_pruning as tp
from pydantic import Field, field_validator, model_validator
from torch import nn

from ..conv_latency import ConvTimer
from ..data.kamino import Frame, normalise_batch, spread
from ..errors import RecipeError
from ..models.cmsnet import CMSNet
from ..models.counting import LayerCount, layer_table
from ..models.mobilenetv2 import InvertedResidual, MobileNetV2Backbone
from ..prune_search import (
    SearchConfig,
    choose_ratios,
    measure_sensitivities,
    network_cost,
    search_report,
)
from ..reconstruction import ReconstructConfig, UnprunedOutputs, reconstruct
from .base import StepConfig, StepContext, StepResult

#: ratio groups: ``expansion`` (blocks 1–16), ``blocks.N`` (one block), ``pyramid``, ``projection``
GROUP_PATTERN = re.compile(r"^(expansion|pyramid|projection|blocks\.(?:[1-9]|1[0-6]))$")


class PruneConfig(StepConfig):
    ratio: float | dict[str, float] | None = Field(
        None,
        description="share of channels removed from every target group (0 < ratio < 1), or a "
        "mapping expansion / blocks.N / pyramid / projection → ratio (0 leaves a group whole)",
    )
    macs: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="instead of ratio: the share of conv MACs to keep; each group's ratio is "
        "searched from its measured sensitivity on val (prune.search)",
    )
    search: SearchConfig = Field(
        default_factory=SearchConfig, description="how macs: measures the sensitivities"
    )
    importance: Literal["l1", "group_norm", "bn_scale", "taylor"] = Field(
        "l1",
        description="channel ranking: L1 or L2 (group_norm) norm over the coupled group's "
        "weights, BN |γ|, or first-order Taylor",
    )
    taylor_frames: int = Field(4, ge=1, description="train frames whose loss gradient ranks taylor")
    round_to: int = Field(8, ge=1, description="kept channel counts are multiples of this")
    protect: list[str] = Field(
        default_factory=list,
        description="layer-name patterns (fnmatch, e.g. 'backbone.blocks.16*') left unpruned",
    )
    reconstruct: ReconstructConfig | None = Field(
        None,
        description="least-squares refit of the 1×1 convs that lost input channels, on train "
        "frames, before any training (null: none)",
    )

    @property
    def lossy(self) -> bool:
        return True

    @model_validator(mode="after")
    def _ratio_or_macs(self) -> PruneConfig:
        if (self.ratio is None) == (self.macs is None):
            raise ValueError("give either ratio or macs (the share of conv MACs to keep)")
        return self

    @field_validator("ratio")
    @classmethod
    def _ratio_range(
        cls, value: float | dict[str, float] | None
    ) -> float | dict[str, float] | None:
        if value is None:
            return value
        if isinstance(value, dict):
            for key, r in value.items():
                if not GROUP_PATTERN.match(key):
                    raise ValueError(
                        f"unknown group {key!r}; groups: expansion, blocks.1–blocks.16, "
                        "pyramid, projection"
                    )
                if not 0 <= r < 1:
                    raise ValueError(f"ratio of {key} must be in [0, 1), got {r}")
        elif not 0 < value < 1:
            raise ValueError(f"must be between 0 and 1 (exclusive), got {value}")
        return value


def target_groups(model: CMSNet) -> dict[str, list[nn.Conv2d]]:
    """The convs whose output channels may be pruned, by ratio group name."""
    if not isinstance(model.backbone, MobileNetV2Backbone):
        raise RecipeError("prune: defined for the MobileNetV2 backbone")
    groups: dict[str, list[nn.Conv2d]] = {}
    for index, block in enumerate(model.backbone.blocks):
        if index == 0 or not isinstance(block, InvertedResidual):
            continue  # block 0 has no expansion; a removed block is an Identity
        expand, depthwise, _ = (m for m in block.conv.modules() if isinstance(m, nn.Conv2d))
        groups[f"blocks.{index}"] = [expand, depthwise]
    groups["pyramid"] = [m for m in model.pyramid.branches.modules() if isinstance(m, nn.Conv2d)]
    groups["projection"] = [m for m in model.projection.modules() if isinstance(m, nn.Conv2d)]
    return groups


def _ratios(
    ratio: float | dict[str, float], groups: dict[str, list[nn.Conv2d]]
) -> dict[str, float]:
    if not isinstance(ratio, dict):
        return dict.fromkeys(groups, ratio)
    base = ratio.get("expansion", 0.0)
    out = {}
    for name in groups:
        default = base if name.startswith("blocks.") else 0.0
        out[name] = ratio.get(name, default)
    return out


def _protected(model: nn.Module, patterns: list[str]) -> set[nn.Module]:
    """Every conv named by, or inside a module named by, a pattern; an idle pattern is an error."""
    names = dict(model.named_modules())
    protected: set[nn.Module] = set()
    for pattern in patterns:
        hits = [n for n in names if n and fnmatch.fnmatchcase(n, pattern)]
        if not hits:
            raise RecipeError(
                f"prune.protect: {pattern!r} matches no layer (layers look like "
                "'backbone.blocks.16.conv.0.0', 'pyramid.branches.conv.0', 'projection.0')"
            )
        for hit in hits:
            protected.update(m for m in names[hit].modules() if isinstance(m, nn.Conv2d))
    return protected


def _importance(config: PruneConfig, model: CMSNet, ctx: StepContext) -> tp.importance.Importance:
    if config.importance in ("l1", "group_norm"):
        # Torch-Pruning sums each channel's norm over the coupled layers it scores (the expand
        # conv's outputs, both BNs, the projection's inputs; not the depthwise weights);
        # group_norm is its GroupNormPruner's ranking, the squared L2 norm
        return tp.importance.GroupMagnitudeImportance(p=1 if config.importance == "l1" else 2)
    if config.importance == "bn_scale":
        if not any(isinstance(m, nn.BatchNorm2d) for m in model.modules()):
            raise RecipeError(
                "prune.importance: bn_scale needs BatchNorm layers (prune before fuse_bn)"
            )
        return tp.importance.BNScaleImportance()
    # taylor: |w · ∂L/∂w| needs the loss gradient of a few labelled train frames
    _, images, labels = ctx.load(spread(ctx.data.split("train"), config.taylor_frames))
    model.zero_grad(set_to_none=True)
    model.eval()  # BN statistics and dropout as at inference: rank what will be deployed
    logits = model.logits(torch.from_numpy(normalise_batch(images)))
    target = torch.from_numpy(labels.astype(np.int64))
    F.cross_entropy(
        F.interpolate(logits, size=target.shape[-2:], mode="bilinear"), target
    ).backward()
    return tp.importance.TaylorImportance()


def apply(config: PruneConfig, ctx: StepContext) -> StepResult:
    model = ctx.model
    groups = target_groups(model)
    _protected(model, config.protect)  # an idle pattern fails before any search
    # the unpruned copy the refit reproduces, its outputs captured once for search and refit
    refit_frames = _refit_frames(config.reconstruct, ctx) if config.reconstruct else None
    searched = None
    if config.macs is not None:
        ratios, searched = _search(config, ctx, list(groups), refit_frames)
    else:
        assert config.ratio is not None  # the validator's either/or
        ratios = _ratios(config.ratio, groups)
    before = layer_table(model, ctx.input_size)
    names = {m: n for n, m in model.named_modules()}
    widths_before = {names[c]: c.out_channels for conv_list in groups.values() for c in conv_list}
    _prune_with(config, ctx, model, ratios)
    refit = _refit(refit_frames, ctx, model) if refit_frames is not None else None
    after = layer_table(model, ctx.input_size)
    channels = {
        name: {"before": widths_before[name], "after": conv.out_channels}
        for conv_list in groups.values()
        for conv in conv_list
        if (name := names[conv]) and conv.groups == 1
    }
    protected = sorted(names[m] for m in _protected(model, config.protect))
    checks = _checks(config, ratios, protected, before, after, channels)
    if refit is not None:
        checks["reconstruction"] = refit
    if searched is not None:
        checks["search"] = searched
    macs_before, macs_after = checks["macs_before"], checks["macs_after"]
    share = 100 * macs_after / macs_before
    ctx.notes.append(
        f"prune: the artefact is {model.config.name} with fewer channels (widths in the prune "
        "step's checks.channels); the model block above describes the unpruned reference"
    )
    return StepResult(
        summary=(
            f"pruned channels ({config.importance}, round to {config.round_to}): conv MACs "
            f"{macs_before / 1e9:.2f} → {macs_after / 1e9:.2f} G ({share:.1f} %), params "
            f"{checks['params_before']:,} → {checks['params_after']:,}"
        ),
        checks=checks,
    )


@dataclass
class _RefitFrames:
    """The refit's frames and the unpruned outputs on them, loaded once (the search refits many
    candidates)."""

    names: list[str]
    outputs: UnprunedOutputs


def _pick(ctx: StepContext, split: str, count: int, what: str) -> list[Frame]:
    """``count`` frames spread over ``split`` (an error if it has fewer)."""
    frames = spread(ctx.data.split(split), count)
    if len(frames) < count:
        raise RecipeError(
            f"prune.{what}: {count} {split} frames wanted, the data has {len(frames)}"
        )
    return frames


def _batches(ctx: StepContext, frames: list[Frame]) -> list[torch.Tensor]:
    """``frames`` as normalised one-frame batches."""
    _, images, _ = ctx.load(frames)
    return [torch.from_numpy(normalise_batch(images[i : i + 1])) for i in range(len(images))]


def _refit_frames(config: ReconstructConfig, ctx: StepContext) -> _RefitFrames:
    """Fit and held-out frames spread over the train split, the held-out ones among the fit's."""
    frames = _pick(ctx, "train", config.frames + config.held_out, "reconstruct")
    held = {f.rel for f in spread(frames, config.held_out)}
    fit = [f for f in frames if f.rel not in held]
    held_out = [f for f in frames if f.rel in held]
    return _RefitFrames(
        [f.rel for f in fit + held_out],
        UnprunedOutputs(
            copy.deepcopy(ctx.model), _batches(ctx, fit), _batches(ctx, held_out), config
        ),
    )


def _refit(frames: _RefitFrames, ctx: StepContext, model: nn.Module) -> dict[str, Any]:
    """The refit on its fit frames, its error measured on its held-out ones."""
    fitted = frames.outputs.config.frames
    ctx.log(f"prune: refitting the convs that lost inputs on {fitted} train frame(s)")
    rows = reconstruct(model, frames.outputs, ctx.log)
    return {
        "frames": frames.names[:fitted],
        "held_out": frames.names[fitted:],
        "layers": rows,
        "median_error_before": float(np.median([r["error_before"] for r in rows]))
        if rows
        else None,
        "median_error_after": float(np.median([r["error_after"] for r in rows])) if rows else None,
    }


def _search(
    config: PruneConfig, ctx: StepContext, groups: list[str], refit: _RefitFrames | None
) -> tuple[dict[str, float], dict[str, Any]]:
    """Each group's ratio under ``config.macs``, from its sensitivity on val (prune_search)."""
    search = config.search
    if any(f.split == search.split for f in ctx.eval_frames):
        raise RecipeError(
            f"prune.search.split: {search.split!r} is the eval split; the search is fitted on "
            "another (val) and reported on the eval split"
        )
    frames = _pick(ctx, search.split, search.frames, "search")
    names, batches = [f.rel for f in frames], _batches(ctx, frames)
    model = ctx.model

    outputs = refit.outputs if refit is not None else None
    if outputs is not None and search.refit_frames is not None:
        fit = spread(outputs.batches["fit"], search.refit_frames)
        outputs = UnprunedOutputs(
            outputs.unpruned, fit, outputs.batches["held_out"], outputs.config
        )

    def prune(candidate: nn.Module, ratios: dict[str, float]) -> None:
        _prune_with(config, ctx, candidate, ratios)
        if outputs is not None:
            # the held-out check as the step's own refit makes it: a candidate is scored as
            # the network the step would ship with those ratios, harmful refits undone
            reconstruct(candidate, outputs)

    assert config.macs is not None
    cost = network_cost(ctx.input_size, ConvTimer() if search.price == "latency" else None)
    whole = cost(model)
    targets = {"macs": config.macs * whole["macs"]}
    if search.latency is not None:
        targets["ms"] = search.latency * whole["ms"]
    counted: dict[tuple[float, ...], dict[str, float]] = {}

    def cost_with(ratios: dict[str, float]) -> dict[str, float]:
        key = tuple(ratios[g] for g in groups)
        if key not in counted:
            candidate = copy.deepcopy(model)
            _prune_with(config, ctx, candidate, ratios)
            counted[key] = cost(candidate)
        return counted[key]

    def fits(ratios: dict[str, float]) -> bool:
        costs = cost_with(ratios)
        return all(costs[k] <= bound for k, bound in targets.items())

    floor = cost_with(dict.fromkeys(groups, max(search.ratios)))
    for key, bound in targets.items():  # before the search's cost
        if floor[key] > bound:
            what = "prune.macs" if key == "macs" else "prune.search.latency"
            share = bound / whole[key]
            raise RecipeError(
                f"{what}: {share:g} of the convs' {'MACs' if key == 'macs' else 'time'} is out "
                f"of reach with ratios up to {max(search.ratios):g} in every group "
                f"({floor[key] / whole[key]:.3f} at most); add a larger ratio to "
                "prune.search.ratios"
            )
    ctx.log(
        f"prune: sensitivity of {len(groups)} groups at ratios {search.ratios} on "
        f"{len(batches)} {search.split} frame(s), priced by {search.price}"
    )
    table = measure_sensitivities(model, groups, search, prune, batches, cost, ctx.log)
    key = "ms" if search.price == "latency" else "macs"
    ratios = choose_ratios(table, key, fits, spend=key in targets)
    chosen = {g: ratios.get(g, 0.0) for g in groups}
    shares = {k: v / whole[k] for k, v in cost_with(chosen).items()}
    ctx.log(
        f"prune: searched ratios keep {100 * shares['macs']:.1f} % of the conv MACs"
        + (f", {100 * shares['ms']:.1f} % of their predicted time" if "ms" in shares else "")
    )
    shares_of_targets = {k: v / whole[k] for k, v in targets.items()}
    return chosen, search_report(table, chosen, shares_of_targets, shares, search, names)


def _prune_with(
    config: PruneConfig, ctx: StepContext, model: nn.Module, ratios: dict[str, float]
) -> None:
    """Prune ``model`` in place by ``ratios`` (group → ratio; missing groups whole)."""
    assert isinstance(model, CMSNet)
    groups = target_groups(model)
    ratio_dict = {  # a group at 0 stays whole (rounding to round_to never trims it)
        conv: ratios[name]
        for name, convs in groups.items()
        if ratios.get(name, 0) > 0
        for conv in convs
    }
    _prune(config, ctx, model, ratio_dict, _protected(model, config.protect))


def _prune(
    config: PruneConfig,
    ctx: StepContext,
    model: CMSNet,
    ratio_dict: dict[nn.Conv2d, float],
    protected: set[nn.Module],
) -> None:
    """Torch-Pruning's dependency graph removes the chosen channels and everything coupled to
    them; every conv outside the targets (and every protected one) is left whole."""
    ignored = [
        m
        for m in model.modules()
        if isinstance(m, nn.Conv2d) and (m not in ratio_dict or m in protected)
    ]
    # the dependency graph needs the structure only: tracing a full frame was ~10× slower
    example = torch.zeros(1, 3, 64, 64)
    output = model.output
    model.output = "logits"  # argmax output has no gradient and is not traceable by the graph
    try:
        pruner = tp.pruner.BasePruner(
            model,
            example,
            importance=_importance(config, model, ctx),
            pruning_ratio=0.0,
            pruning_ratio_dict=ratio_dict,
            ignored_layers=ignored,
            round_to=config.round_to,
        )
        pruner.step()
    finally:
        model.output = output
        model.zero_grad(set_to_none=True)
    model.eval()


def _checks(
    config: PruneConfig,
    ratios: dict[str, float],
    protected: list[str],
    before: list[LayerCount],
    after: list[LayerCount],
    channels: dict[str, dict[str, int]],
) -> dict[str, Any]:
    """MACs and parameters per layer before and after, and the totals."""
    macs_before, macs_after = sum(r.macs for r in before), sum(r.macs for r in after)
    rows_after = {r.name: r for r in after}
    layers = [
        {
            "name": r.name,
            "macs_before": r.macs,
            "macs_after": rows_after[r.name].macs,
            "params_before": r.params,
            "params_after": rows_after[r.name].params,
            "out_channels_before": r.out_shape[0],
            "out_channels_after": rows_after[r.name].out_shape[0],
        }
        for r in before
    ]
    return {
        "importance": config.importance,
        "ratios": ratios,
        "round_to": config.round_to,
        "protected": protected,
        "macs_before": macs_before,
        "macs_after": macs_after,
        "macs_share": macs_after / macs_before,
        "params_before": sum(r.params for r in before),
        "params_after": sum(r.params for r in after),
        "channels": channels,
        "layers": layers,
    }
