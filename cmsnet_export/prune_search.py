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

MACs are not time on a CPU (``conv_latency``): with ``price: latency`` each group's cost is the
network's predicted conv time with that group pruned (ONNX Runtime's INT8 kernel timed at every
conv's shape on this machine), and ``latency`` bounds that time as ``macs`` bounds the MACs.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, Literal

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from .conv_latency import ConvTimer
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
    price: Literal["macs", "latency"] = Field(
        "macs",
        description="what a group's cut is priced in: conv MACs, or the convs' predicted time "
        "(ONNX Runtime's INT8 kernels timed at each conv's shape on this CPU; experimental: "
        "inside the search the times disagree with a fresh process's, docs/pruning.md)",
    )
    latency: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="with price latency: keep at most this share of the convs' predicted time "
        "as well as prune.macs of their MACs",
    )

    @model_validator(mode="after")
    def _latency_is_priced(self) -> SearchConfig:
        if self.latency is not None and self.price != "latency":
            raise ValueError("search.latency bounds the predicted time: set price: latency")
        return self


#: what a candidate network costs: its conv MACs ("macs") and, priced by latency, its convs'
#: predicted time in ms ("ms")
Cost = Callable[[nn.Module], dict[str, float]]


def network_cost(input_size: tuple[int, int], timer: ConvTimer | None) -> Cost:
    """The search's cost of a network: its MACs, and its predicted conv time when ``timer``."""

    def cost(model: nn.Module) -> dict[str, float]:
        rows = layer_table(model, input_size)
        out = {"macs": float(sum(r.macs for r in rows))}
        if timer is not None:
            out["ms"] = timer.network(rows)
        return out

    return cost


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
    cost: Cost,
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, dict[float, dict[str, float]]]:
    """group → ratio → {"kl"} and the network's ``cost``: each group pruned alone
    (``prune(copy, {group: r})`` prunes, and refits, a copy in place); ratio 0 is the unpruned
    network."""
    whole = cost(model)
    reference = log_probs(model, batches)
    out: dict[str, dict[float, dict[str, float]]] = {}
    for group in groups:
        out[group] = {0.0: {"kl": 0.0, **whole}}
        for ratio in config.ratios:
            candidate = copy.deepcopy(model)
            prune(candidate, {group: ratio})
            out[group][ratio] = {
                "kl": sensitivity(reference, candidate, batches),
                **cost(candidate),
            }
        worst = max(config.ratios)
        log(f"prune: sensitivity of {group} at {worst:g}: KL {out[group][worst]['kl']:.2e}")
    return out


def _choose(
    table: dict[str, dict[float, dict[str, float]]], price: float, key: str
) -> dict[str, float]:
    return {
        group: min(rows, key=lambda r: rows[r]["kl"] + price * rows[r][key])
        for group, rows in table.items()
    }


def choose_ratios(
    table: dict[str, dict[float, dict[str, float]]],
    key: str,
    fits: Callable[[dict[str, float]], bool],
    *,
    spend: bool,
) -> dict[str, float]:
    """The least sensitive choice that ``fits`` (the targets, checked on the network as pruned
    with it), λ per unit of ``key`` ("macs" or "ms") bisected on a log scale, then, with
    ``spend``, the budget it leaves spent where it helps most. Only a priced cost that has a
    bound of its own is spent: priced by time under a MAC bound alone, spending the MACs left
    would give them back to the slow blocks the price cut. The largest ratios everywhere are the
    last resort; if even they do not fit they are returned and the caller says so."""
    low, high = 1e-18, 1e3
    best = _choose(table, high, key)
    if not fits(best):
        return best
    for _ in range(BISECTIONS):
        mid = (low * high) ** 0.5
        ratios = _choose(table, mid, key)
        if fits(ratios):
            high, best = mid, ratios
        else:
            low = mid
    return _spend(table, best, key, fits) if spend else best


def _spend(
    table: dict[str, dict[float, dict[str, float]]],
    ratios: dict[str, float],
    key: str,
    fits: Callable[[dict[str, float]], bool],
) -> dict[str, float]:
    """``ratios`` with the budget λ left unspent given back to the groups it helps most.

    A price per unit of cost only reaches the choices on the convex hull of each group's
    (cost, sensitivity) curve, so the bisected choice can keep well under the target (CM3 at
    ``macs: 0.5``: 45.4 % once). Each round lowers the one group's ratio that removes the most
    sensitivity per unit of cost added while the network still fits, until none does."""
    ratios = dict(ratios)
    while True:
        steps = []
        for group, ratio in ratios.items():
            rows = table[group]
            for lower in (r for r in rows if r < ratio):
                gain = rows[ratio]["kl"] - rows[lower]["kl"]
                added = rows[lower][key] - rows[ratio][key]
                if gain > 0:
                    steps.append((gain / max(added, 1e-30), group, lower))
        for _, group, lower in sorted(steps, reverse=True):
            if fits(candidate := {**ratios, group: lower}):
                ratios = candidate
                break
        else:
            return ratios


def search_report(
    table: dict[str, dict[float, dict[str, float]]],
    ratios: dict[str, float],
    targets: dict[str, float],
    shares: dict[str, float],
    config: SearchConfig,
    frames: list[str],
) -> dict[str, Any]:
    """``targets`` and ``shares``: the bound and the pruned network's share of the unpruned
    one's, by cost ("macs", and "ms" when priced by latency)."""
    out: dict[str, Any] = {
        "price": config.price,
        "target_macs_share": targets["macs"],
        "macs_share": shares["macs"],
    }
    if "ms" in shares:
        out["target_latency_share"] = targets.get("ms")
        out["latency_share"] = shares["ms"]  # predicted: the convs' kernels timed alone
        out["latency_ms"] = {
            group: {f"{r:g}": rows[r]["ms"] for r in sorted(rows)} for group, rows in table.items()
        }
    return out | {
        "split": config.split,
        "frames": frames,
        "chosen": ratios,
        "sensitivity": {
            group: {f"{r:g}": rows[r]["kl"] for r in sorted(rows)} for group, rows in table.items()
        },
    }
