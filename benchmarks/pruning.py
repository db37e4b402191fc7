"""Pruning sweep: ratio × importance, with and without the distillation fine-tune, in one run.

    python benchmarks/pruning.py recipes/cm3_pruned_int8.yaml [--ratios 0.2,0.35,0.5]
        [--importance l1,bn_scale,taylor] [--iterations 100] [--plot pruning.png] [--data ROOT]
        [--reconstruct] [--macs 0.5] [--peer 0.5] [--no-distill]
        [--finetunes '[{"lr": 0.001, "steps": 420}, {"lr": 0.01, "steps": 420}]']

Every variant starts from the recipe's checkpoint and runs the recipe's own ``remove``, ``prune``
(ratio and importance swept), ``finetune`` (its settings as written, BN recalibration included, or
nothing at all for the "no distill" row; ``--finetunes`` runs changed copies of it instead, each
from the same pruned weights) and ``fuse_bn`` + ``export`` steps, so a row is what the recipe would
ship in FP32 at that point. Accuracy is against the unpruned PyTorch FP32 reference:
the "choose on" columns on the val split (``--choose-on``), the others on the recipe's eval frames,
so a row picked by its val numbers is reported on frames the choice never saw. Latency is ONNX
Runtime, all variants timed interleaved in one loop so machine drift hits them alike. Prints a
Markdown table, each figure with its 90 % interval and each row's agreement minus the first
fine-tune's (paired bootstrap over sequences); ``--plot`` writes mIoU and pixel agreement against
latency.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import Any

import torch
import torch_pruning as tp
from pydantic import ValidationError

from cmsnet_export.log_setup import quiet_onnxruntime
from cmsnet_export.models.cmsnet import CMSNet
from cmsnet_export.models.counting import count_macs
from cmsnet_export.onnx_graph import conv_macs
from cmsnet_export.reconstruction import ReconstructConfig
from cmsnet_export.report.format import pct_interval, pp_interval
from cmsnet_export.scoring import Evaluation
from cmsnet_export.steps import STEPS
from cmsnet_export.steps.base import StepContext
from cmsnet_export.steps.finetune import FinetuneConfig
from cmsnet_export.steps.prune import PruneConfig
from cmsnet_export.variants import RecipeVariants, RowFigures, completed_change, row_figures

#: the finetune fields that set how long it trains: a change giving one replaces the recipe's
LENGTHS = {"epochs", "steps", "cpu_minutes"}

#: bisection steps on the peer's one ratio (0…0.9: to within 0.001)
PEER_BISECTIONS = 10


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("recipe", type=Path, help="a recipe with remove, prune and finetune steps")
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--ratios", default="0.2,0.35,0.5")
    parser.add_argument("--importance", default="l1,bn_scale,taylor")
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument(
        "--macs",
        default="",
        help="comma-separated conv-MAC shares to keep, each with per-group ratios searched "
        "(prune.macs, the recipe's prune.search settings)",
    )
    parser.add_argument(
        "--peer",
        default="",
        help="comma-separated conv-MAC shares at which plain Torch-Pruning (one ratio over every "
        "conv, group L2 norm, no refit) is the peer, with the same fine-tune",
    )
    parser.add_argument(
        "--no-distill", action="store_true", help="only the un-tuned rows (no fine-tune at all)"
    )
    parser.add_argument(
        "--finetunes",
        type=json.loads,
        default=[{}],
        help="JSON list, each a change to the recipe's finetune config (one level deep: frames "
        "keeps the recipe's other fields; epochs, steps or cpu_minutes replaces the recipe's "
        "length), each a distilled row from the same pruned weights, e.g. "
        '\'[{"lr": 0.001, "steps": 420}, {"lr": 0.01, "warmup_steps": 60, "steps": 420}]\' '
        "(default: the recipe's as written)",
    )
    parser.add_argument(
        "--reconstruct",
        action="store_true",
        help="each variant both without and with prune.reconstruct (the least-squares refit: the "
        "recipe's settings, or the defaults); without it, as the recipe's prune step has it",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--choose-on", default="val", help="split of the columns a row is chosen by (not eval)"
    )
    parser.add_argument(
        "--plot", type=Path, default=None, help="PNG: mIoU and pixel agreement against latency"
    )
    args = parser.parse_args()
    quiet_onnxruntime()
    with RecipeVariants.opened(args.recipe, args.data, "cmsnet-prune-bench-") as v:
        _run(v, args, parser)


def _run(v: RecipeVariants, args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    missing = {"remove", "prune", "finetune", "fuse_bn", "export"} - set(v.steps)
    if missing:
        parser.error(f"{args.recipe} has no {', '.join(sorted(missing))} step")
    variants, rows = _build(
        v,
        [float(r) for r in args.ratios.split(",") if r],
        args.importance.split(","),
        args.reconstruct,
        [float(m) for m in args.macs.split(",") if m],
        not args.no_distill,
        [float(m) for m in args.peer.split(",") if m],
        [_changed_finetune(v.steps["finetune"], change, parser) for change in args.finetunes],
    )
    chosen_on = v.score(variants, args.choose_on, args.threads)
    results, timed = v.measure(variants, args.iterations, args.threads)
    print(
        f"\n{v.recipe.model.arrangement or ''} on {v.base.data.source}: choose on the "
        f"{chosen_on['reference'].frames} frames of split {args.choose_on}, read the "
        f"{len(v.frames)} frames of split {v.recipe.data.eval_split}; {args.iterations} "
        f"interleaved runs, {args.threads} threads\n"
    )
    points = _print_table(v, variants, rows, chosen_on, results, timed)
    if args.plot is not None:
        _plot(points, args.plot)
        print(f"\nwrote {args.plot}")


def _build(
    v: RecipeVariants,
    ratios: list[float],
    importances: list[str],
    reconstruct: bool,
    macs: list[float],
    distill_rows: bool = True,
    peer: list[float] | None = None,
    finetunes: list[tuple[str, FinetuneConfig]] | None = None,
) -> tuple[dict[str, Path], dict[str, dict[str, Any]]]:
    """The unpruned export and each ratio (or searched MAC share) × importance (with the refit as
    the recipe has it, or both with and without it with ``--reconstruct``), and plain Torch-Pruning at each
    ``peer`` MAC share, un-tuned and distilled by each of ``finetunes`` (default: the recipe's)."""
    peer = peer or []
    finetune = v.steps["finetune"]
    assert isinstance(finetune, FinetuneConfig)
    finetunes = finetunes or [("recipe", finetune)]
    unpruned = v.fork(v.base, model=v.base.reference)
    STEPS["remove"].apply(v.steps["remove"], unpruned)
    variants: dict[str, Path] = {"unpruned": v.export_fp32(unpruned, "unpruned")}
    rows: dict[str, dict[str, Any]] = {
        "unpruned": {"ratio": "0", "importance": "–", "distill": "–"}
    }
    # the recipe's own refit settings when it has them
    prune = v.steps["prune"]
    assert isinstance(prune, PruneConfig)
    refit_config = prune.reconstruct or ReconstructConfig()
    # one ratio everywhere, or a MAC share whose per-group ratios the prune step searches
    choices = [(f"{r:g}", {"ratio": r, "macs": None}) for r in ratios] + [
        (f"macs {m:g}", {"ratio": None, "macs": m}) for m in macs
    ]

    def add(ctx: StepContext, label: str, importance: str, refit: bool) -> None:
        """The pruned ``ctx`` as it is, and a fork of it distilled by each fine-tune."""
        pruned = f"{label} {importance}{' recon' if refit else ''}"
        rows[pruned] = {"ratio": label, "importance": importance, "reconstruct": refit}
        rows[pruned]["distill"] = "no"
        variants[pruned] = v.export_fp32(ctx, pruned.replace(" ", "_"))
        for tune_label, config in finetunes if distill_rows else ():
            name = f"{pruned} distill" + ("" if tune_label == "recipe" else f" {tune_label}")
            tuned = v.fork(ctx)
            checks = STEPS["finetune"].apply(config, tuned).checks
            kl, kept = {r["epoch"]: r["kl"] for r in checks["val"]}, checks["kept_epoch"]
            rows[name] = rows[pruned] | {
                "distill": tune_label,
                "steps": checks["steps"],
                "kl": f"{kl[0]:.4g} → {kl[kept]:.4g} ({kept})" if kept in kl else "–",
                "minutes": checks["wall_seconds"] / 60,
            }
            variants[name] = v.export_fp32(tuned, name.replace(" ", "_"))

    for label, amount in choices:
        for importance in importances:
            # both with --reconstruct, else as the recipe's prune step has it
            for refit in (False, True) if reconstruct else (prune.reconstruct is not None,):
                ctx = v.fork(unpruned)
                update = amount | {"importance": importance}
                config = prune.model_copy(
                    update=update | {"reconstruct": refit_config if refit else None}
                )
                STEPS["prune"].apply(config, ctx)
                add(ctx, label, importance, refit)
    for share in peer:
        ctx = v.fork(unpruned)
        ctx.model, ratio = _plain_torch_pruning(ctx.model, share, ctx.input_size)
        add(ctx, f"torch-pruning {ratio:.3f}", "group_norm", False)
    return variants, rows


def _changed_finetune(
    recipe: Any, change: dict[str, Any], parser: argparse.ArgumentParser
) -> tuple[str, FinetuneConfig]:
    """``--finetunes``: one change merged into the recipe's finetune config, and its row label.

    A change that gives a length (epochs, steps or cpu_minutes) replaces the recipe's, so the
    trials compare rates or losses at equal steps.
    """
    assert isinstance(recipe, FinetuneConfig)
    base = recipe.model_dump()
    if LENGTHS & change.keys():
        base |= dict.fromkeys(LENGTHS)
    merged = base | completed_change(recipe, change, ("frames", "val"))
    try:
        config = FinetuneConfig.model_validate(merged)
    except ValidationError as e:
        parser.error(f"--finetunes {json.dumps(change)}: {e}")
    label = ", ".join(f"{k} {json.dumps(v)}" for k, v in change.items()) or "recipe"
    return label, config


def _plain_torch_pruning(
    model: CMSNet, share: float, input_size: tuple[int, int]
) -> tuple[CMSNet, float]:
    """The peer: Torch-Pruning as its own examples use it, on a copy of ``model``. Every conv but the
    classifier's outputs is prunable (block outputs too, across the residuals), one ratio
    everywhere, ranked by the group L2 norm (its GroupNormPruner's criterion), no refit; the
    ratio is bisected so the conv MACs meet ``share``. Returns the pruned copy and the ratio."""
    whole = count_macs(model, input_size)

    def pruned(ratio: float) -> CMSNet:
        candidate = copy.deepcopy(model)
        output, candidate.output = candidate.output, "logits"
        tp.pruner.MetaPruner(
            candidate,
            torch.zeros(1, 3, 64, 64),
            importance=tp.importance.GroupMagnitudeImportance(p=2),
            pruning_ratio=ratio,
            ignored_layers=[candidate.classifier],
            round_to=8,
        ).step()
        candidate.output = output
        return candidate.eval()

    low, high = 0.0, 0.9
    for _ in range(PEER_BISECTIONS):
        mid = (low + high) / 2
        low, high = (
            (low, mid) if count_macs(pruned(mid), input_size) <= share * whole else (mid, high)
        )
    return pruned(high), high


def _print_table(
    v: RecipeVariants,
    variants: dict[str, Path],
    rows: dict[str, dict[str, Any]],
    chosen_on: dict[str, Evaluation],
    results: dict[str, Evaluation],
    timed: dict[str, dict[str, Any]],
) -> list[tuple[str, float, float, float]]:
    """The Markdown table; returns (name, mean ms, mIoU %, agreement %) per variant for the plot.

    The "choose on" columns (agreement and headline mIoU drop on the val split) are the ones to
    pick a row by; the eval split's columns are what the row then delivers. Every figure has its
    90 % interval, and each row's agreement minus the baseline row's is resampled together with
    it: trials from the same pruned weights a tenth of a point apart are told from noise by that
    difference, not by their overlapping intervals.
    """
    full_macs = conv_macs(variants["unpruned"])
    names = v.base.class_names
    # the row the others are paired with: the first fine-tune (the --finetunes trials' own
    # baseline), else the first pruned row
    tuned = [n for n in variants if rows[n]["distill"] not in ("–", "no")]
    baseline = (tuned or [n for n in variants if n != "unpruned"] or ["unpruned"])[0]
    print(f"(agreement vs {baseline!r}: each row's minus that row's, resampled together)\n")
    print(
        "| ratio | importance | refit | fine-tune | steps | val KL → kept (epoch) | conv GMAC | MACs % | choose on: agreement % "
        "| choose on: agreement vs baseline pp | choose on: headline drop pp | mIoU % | drop pp "
        "| headline drop pp | worst condition pp | pixel agreement % | agreement vs baseline pp "
        "| mean ms | speedup vs PyTorch | fine-tune min |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    points = []
    for name, path in variants.items():
        s, row, macs = results[name].overall, rows[name], conv_macs(path)
        chosen = row_figures(chosen_on, name, names, baseline)
        read = row_figures(results, name, names, baseline)
        ms = timed[name]["mean_ms"]
        distilled = row["distill"]
        refit = {True: "yes", False: "no"}.get(row.get("reconstruct", "–"), "–")
        minutes = f"{row['minutes']:.1f}" if "minutes" in row else "–"
        print(
            f"| {row['ratio']} | {row['importance']} | {refit} | {distilled} | "
            f"{row.get('steps', '–')} | {row.get('kl', '–')} | {macs / 1e9:.2f} | "
            f"{100 * macs / full_macs:.1f} | "
            f"{pct_interval(chosen.agreement, chosen.agreement_interval)} | "
            f"{_versus(chosen)} | {pp_interval(chosen.headline_drop, chosen.headline_interval)} | "
            f"{100 * (s.miou or 0):.2f} | {pp_interval(read.drop, read.drop_interval)} | "
            f"{pp_interval(read.headline_drop, read.headline_interval)} | "
            f"{read.worst_condition} {pp_interval(read.worst_drop, read.worst_interval)} | "
            f"{pct_interval(read.agreement, read.agreement_interval)} | {_versus(read)} | "
            f"{ms:.1f} | {timed['reference']['mean_ms'] / ms:.2f} | {minutes} |"
        )
        points.append((name, ms, 100 * (s.miou or 0), 100 * read.agreement))
    print("\n(brackets: 90 % intervals, paired bootstrap over each split's sequences)")
    return points


def _versus(figures: RowFigures) -> str:
    return "–" if figures.versus_baseline is None else pp_interval(*figures.versus_baseline)


def _plot(points: list[tuple[str, float, float, float]], path: Path) -> None:
    """Two panels against latency: mIoU, and pixel agreement with the unpruned network (the
    measure a class the reference predicts by mistake cannot flatter)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, k, label in ((axes[0], 2, "eval mIoU (%)"), (axes[1], 3, "pixel agreement (%)")):
        for point in points:
            name, ms = point[0], point[1]
            marker = "*" if name == "unpruned" else ("o" if "distill" in name else "x")
            ax.scatter(ms, point[k], marker=marker, s=60)
            ax.annotate(name, (ms, point[k]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("ONNX Runtime FP32 latency, batch 1 (ms)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle("pruning: accuracy against latency (o: distilled, x: not, *: unpruned)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
