"""How much to prune where: per-group ratios under a MAC target, from each group's measured
sensitivity.

One ratio everywhere prunes a block the network barely uses as hard as one it cannot do without.
Here each ratio group (the expansion of blocks 1–16, the pyramid, the projection) is pruned alone
at each candidate ratio (with the least-squares refit when the step has one, never training), and
its *sensitivity* measured on val frames: the KL divergence of the pruned network's class
distribution from the unpruned one's, per pixel at the logits' resolution. Choosing one ratio per
group then trades sensitivity against MACs: for a price λ per MAC each group takes the ratio that
minimises ``sensitivity + λ · MACs`` (sensitivities add to first order for small changes), and λ is
bisected until the network as pruned with those ratios meets the target. The MACs are counted on
the pruned network itself, so coupled groups (the pyramid and the projection share a conv) are
counted as they are.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from .models.counting import layer_table

#: bisection steps on λ (its range spans 1e-12…1e3 of sensitivity per MAC)
BISECTIONS = 60


class SearchConfig(BaseModel):
    """``prune.search``: what the sensitivities are measured on."""

    model_config = ConfigDict(extra="forbid")
    ratios: list[float] = Field(
        [0.25, 0.5, 0.75], min_length=1, description="candidate ratios tried on each group"
    )
    frames: int = Field(4, ge=1, description="val frames each sensitivity is measured on")
    split: str = Field("val", description="the split they come from (never the eval split)")
    refit_frames: int | None = Field(
        None,
        ge=2,
        description="with prune.reconstruct: the candidates are refit on this many of its "
        "frames (fewer: a cheaper search; default: all of them, as the final refit)",
    )


def macs_of(model: nn.Module, input_size: tuple[int, int]) -> int:
    return sum(r.macs for r in layer_table(model, input_size))


def log_probs(model: nn.Module, batches: list[torch.Tensor]) -> list[torch.Tensor]:
    """The class log-probabilities at the logits' size, one tensor per batch."""
    with torch.inference_mode():
        return [F.log_softmax(model.logits(x), dim=1) for x in batches]  # type: ignore[operator]


def sensitivity(
    reference: list[torch.Tensor], pruned: nn.Module, batches: list[torch.Tensor]
) -> float:
    """Mean per-pixel KL(unpruned ‖ pruned) of the class distributions at the logits' size
    (``reference``: the unpruned network's ``log_probs`` of the same batches)."""
    total, count = 0.0, 0
    for p, q in zip(reference, log_probs(pruned, batches), strict=True):
        total += float((p.exp() * (p - q)).sum(dim=1).sum())
        count += p.shape[0] * p.shape[2] * p.shape[3]
    return total / max(1, count)


def measure_sensitivities(
    model: nn.Module,
    groups: list[str],
    config: SearchConfig,
    prune: Callable[[nn.Module, dict[str, float]], None],
    batches: list[torch.Tensor],
    input_size: tuple[int, int],
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, dict[float, dict[str, float]]]:
    """group → ratio → {"kl", "macs"}: each group pruned alone (``prune(copy, {group: r})``
    prunes, and refits, a copy in place); ratio 0 is the unpruned network."""
    whole = macs_of(model, input_size)
    reference = log_probs(model, batches)
    out: dict[str, dict[float, dict[str, float]]] = {}
    for group in groups:
        out[group] = {0.0: {"kl": 0.0, "macs": float(whole)}}
        for ratio in config.ratios:
            candidate = copy.deepcopy(model)
            prune(candidate, {group: ratio})
            out[group][ratio] = {
                "kl": sensitivity(reference, candidate, batches),
                "macs": float(macs_of(candidate, input_size)),
            }
        worst = max(config.ratios)
        log(f"prune: sensitivity of {group} at {worst:g}: KL {out[group][worst]['kl']:.2e}")
    return out


def _choose(table: dict[str, dict[float, dict[str, float]]], price: float) -> dict[str, float]:
    return {
        group: min(rows, key=lambda r: rows[r]["kl"] + price * rows[r]["macs"])
        for group, rows in table.items()
    }


def choose_ratios(
    table: dict[str, dict[float, dict[str, float]]],
    target_macs: float,
    macs_with: Callable[[dict[str, float]], float],
) -> tuple[dict[str, float], float]:
    """The least sensitive choice whose real MACs (``macs_with(ratios)``) meet ``target_macs``:
    λ bisected on a log scale; returns (ratios, their MACs). The largest ratios everywhere are
    the last resort; if even they miss the target, they are returned and the caller says so."""
    low, high = 1e-18, 1e3
    best = _choose(table, high)
    best_macs = macs_with(best)
    if best_macs > target_macs:
        return best, best_macs
    for _ in range(BISECTIONS):
        mid = (low * high) ** 0.5
        ratios = _choose(table, mid)
        macs = macs_with(ratios)
        if macs <= target_macs:
            high, best, best_macs = mid, ratios, macs
        else:
            low = mid
    return best, best_macs


def search_report(
    table: dict[str, dict[float, dict[str, float]]],
    ratios: dict[str, float],
    target_share: float,
    achieved_share: float,
    config: SearchConfig,
    frames: list[str],
) -> dict[str, Any]:
    return {
        "target_macs_share": target_share,
        "macs_share": achieved_share,
        "split": config.split,
        "frames": frames,
        "chosen": ratios,
        "sensitivity": {
            group: {f"{r:g}": rows[r]["kl"] for r in sorted(rows)} for group, rows in table.items()
        },
    }
