"""The accuracy budget: which nodes stay in float so the int8 graph keeps close to the float one.

The int8 graph is always scored against the float ONNX graph (not the PyTorch reference: the
question is what quantization itself cost). While the budget is missed on the frames of
``accuracy.split`` (val), the most sensitive nodes are kept in float, a batch at a time, and the
search fails with the numbers if ``max_excluded`` nodes are not enough. The search is fitted on
val and the result then scored on the eval split, which no search saw: a budget chosen and judged
on the same frames reports the frames' luck, not the quantization's cost.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..data.kamino import Frame, spread
from ..errors import RecipeError
from ..metrics import Scores, miou_drop_pp
from ..report.markdown import holds_only_where_fitted
from ..runtimes import OrtPredictor
from ..scoring import Evaluation, condition_drops, evaluate
from ..uncertainty import CONFIDENCE, Counts, paired_intervals, unit_of
from .notes import rounded, rounded_rows
from .quantizer import QdqQuantizer

if TYPE_CHECKING:
    from ..steps.base import StepContext
    from .config import AccuracyConfig


def fit_frames(acc: AccuracyConfig | None, ctx: StepContext) -> list[Frame]:
    """The frames the budget's search is fitted on: ``acc.split``, never an eval frame."""
    if acc is None:
        return []
    eval_splits = sorted({f.split for f in ctx.eval_frames})
    if acc.split in eval_splits:
        raise RecipeError(
            f"quantize.accuracy.split is {acc.split!r}, the eval split; a budget fitted on the "
            "frames it is reported on reports their luck: fit it on val"
        )
    frames = [f for f in (ctx.data.frames if ctx.data is not None else []) if f.split == acc.split]
    if not frames:
        raise RecipeError(
            f"quantize.accuracy: split {acc.split!r} has no frames to fit the budget on"
        )
    eval_keys = {f.rel for f in ctx.eval_frames}
    leaked = sorted(f.rel for f in frames if f.rel in eval_keys)
    if leaked:
        raise RecipeError(
            f"quantize.accuracy: {len(leaked)} frame(s) of split {acc.split!r} are also eval "
            f"frames ({', '.join(leaked[:5])}); fitting and reporting must be disjoint"
        )
    return spread(frames, acc.frames) if acc.frames else frames


# ------------------------------------------------------------------ scoring


@dataclass
class _Split:
    """One split's frames, loaded once, and the float graph's evaluation on them."""

    name: str
    frames: list[Frame]
    images: np.ndarray
    labels: np.ndarray
    reference: Evaluation
    class_names: list[str]


def _evaluate(
    ctx: StepContext,
    predictor: OrtPredictor,
    frames: list[Frame],
    images: np.ndarray,
    labels: np.ndarray,
    what: str,
) -> Evaluation:
    return evaluate(
        {predictor.name: predictor},
        frames,
        images,
        labels,
        ctx.class_names,
        keep_predictions=len(frames),  # for the pixel agreement with the float graph
        description=what,
    )[predictor.name]


def _load_split(ctx: StepContext, float_onnx: Path, frames: list[Frame], name: str) -> _Split:
    frames, images, labels = ctx.load(frames)
    predictor = OrtPredictor(float_onnx, threads=ctx.threads, name="float")
    reference = _evaluate(ctx, predictor, frames, images, labels, f"quantize: float on {name}")
    return _Split(name, frames, images, labels, reference, list(ctx.class_names))


def _score_int8(ctx: StepContext, split: _Split, int8_onnx: Path, what: str) -> Evaluation:
    """The int8 graph as it is on disk now (each round rewrites it), on ``split``'s frames."""
    predictor = OrtPredictor(int8_onnx, threads=ctx.threads, name="int8")
    description = f"quantize: int8 {what} on {split.name}"
    return _evaluate(ctx, predictor, split.frames, split.images, split.labels, description)


def _drop_pp(reference: Scores, candidate: Scores) -> float:
    drop = miou_drop_pp(reference.miou, candidate.miou)
    if drop is None:
        raise RecipeError("quantize.accuracy: no class present in the eval frames; no mIoU")
    return drop


@dataclass
class _Measured:
    """The int8 graph against the float one on one split: each figure the budget bounds as
    measured, its interval, and the value the verdict takes: the point estimate, or with
    ``accuracy.confidence`` the unfavourable end of the interval at that confidence (the point
    estimate where a figure has no interval: fewer than two sequences hold it)."""

    drop: float
    conditions: dict[str, float]
    agreement: float
    condition_agreements: dict[str, float]
    intervals: dict[str, Any]
    confidence: float | None

    @classmethod
    def of(cls, acc: AccuracyConfig | None, split: _Split, current: Evaluation) -> _Measured:
        reference = split.reference
        agree = [
            int((a == b).sum())
            for a, b in zip(reference.predictions, current.predictions, strict=True)
        ]
        counts = Counts.of(
            split.frames,
            {"reference": reference.frame_matrices, "artifact": current.frame_matrices},
            split.class_names,
            pixels=[p.size for p in reference.predictions],
            agree=agree,
        )
        confidence = acc.confidence if acc is not None else None
        drops = condition_drops(reference, current)
        return cls(
            drop=_drop_pp(reference.overall, current.overall),
            conditions={t: d for t, d in drops.items() if d is not None},
            agreement=sum(agree) / max(1, int(counts.cell_pixels.sum())),
            # every sequence once: the point estimate of each condition's share (the int8
            # graph is scored alone, so its Evaluation has no reference to agree with)
            condition_agreements={
                t: float(counts.agreement(np.ones((1, len(counts.units))), t)[0])
                for t in counts.tags
            },
            intervals=paired_intervals(counts, confidence or CONFIDENCE),
            confidence=confidence,
        )

    def _end(self, point: float, bounds: Any, upper: bool) -> float:
        if self.confidence is None or bounds is None:
            return point
        return float(bounds[1] if upper else bounds[0])

    @property
    def drop_bound(self) -> float:
        return self._end(self.drop, self.intervals["miou_drop_pp"], upper=True)

    def condition_bounds(self) -> dict[str, float]:
        per_tag = self.intervals["per_condition_drop_pp"]
        return {t: self._end(d, per_tag.get(t), upper=True) for t, d in self.conditions.items()}

    @property
    def agreement_bound(self) -> float:
        return self._end(self.agreement, self.intervals["pixel_agreement"], upper=False)

    def condition_agreement_bounds(self) -> dict[str, float]:
        per_tag = self.intervals["per_condition_agreement"]
        return {
            t: self._end(a, per_tag.get(t), upper=False)
            for t, a in self.condition_agreements.items()
        }

    def lowest_agreement(self) -> tuple[str, float]:
        """The condition whose measured pixel agreement is lowest (``none`` without conditions)."""
        return _lowest(self.condition_agreements)

    def worst(self) -> tuple[str, float]:
        """The condition whose measured drop is largest (``none`` without conditions)."""
        return _largest(self.conditions)

    def worst_bound(self) -> tuple[str, float]:
        """The condition whose drop, as the verdict takes it, is largest."""
        return _largest(self.condition_bounds())

    def worded(self, what: str, point: float, bound: float, unit: str = "pp") -> str:
        """``mIoU drop 0.210 pp`` (point estimates decide) or ``mIoU drop 0.210 pp, upper end
        of its 90 % interval 0.412 pp`` (the budget's confidence decides)."""
        fmt = (lambda v: f"{v:.4%}") if unit == "%" else (lambda v: f"{v:.3f} pp")
        if self.confidence is None or bound == point:
            return f"{what} {fmt(point)}"
        end = "upper" if bound > point else "lower"
        return f"{what} {fmt(point)}, {end} end of its {self.confidence:.0%} interval {fmt(bound)}"


def _largest(drops: dict[str, float]) -> tuple[str, float]:
    return max(drops.items(), key=lambda d: d[1], default=("none", 0.0))


def _lowest(agreements: dict[str, float]) -> tuple[str, float]:
    return min(agreements.items(), key=lambda a: a[1], default=("none", 1.0))


def _violations(acc: AccuracyConfig, m: _Measured) -> list[str]:
    """Every part of the accuracy budget the quantized model misses, worded for the user."""
    out = []
    if m.drop_bound > acc.max_miou_drop:
        out.append(f"{m.worded('mIoU drop', m.drop, m.drop_bound)} > {acc.max_miou_drop} pp")
    if acc.max_condition_drop is not None:
        tag, bound = m.worst_bound()
        if bound > acc.max_condition_drop:
            drop = m.conditions.get(tag, 0.0)
            out.append(f"{m.worded(f'{tag} drop', drop, bound)} > {acc.max_condition_drop} pp")
    if acc.min_pixel_agreement is not None and m.agreement_bound < acc.min_pixel_agreement:
        agreement = m.worded("pixel agreement", m.agreement, m.agreement_bound, "%")
        out.append(f"{agreement} < {acc.min_pixel_agreement:.2%}")
    if acc.min_condition_agreement is not None:
        tag, bound = _lowest(m.condition_agreement_bounds())
        if bound < acc.min_condition_agreement:
            point = m.condition_agreements[tag]
            agreement = m.worded(f"{tag} pixel agreement", point, bound, "%")
            out.append(f"{agreement} < {acc.min_condition_agreement:.2%}")
    return out


def _frame_warnings(acc: AccuracyConfig, split: _Split, role: str) -> list[str]:
    """Too few independent frames for the verdict to mean much: fewer sequences than
    ``accuracy.min_sequences``, or a condition with fewer frames than ``min_condition_frames``."""
    out = []
    sequences = len({unit_of(f) for f in split.frames})
    if sequences < acc.min_sequences:
        out.append(
            f"The budget was {role} {len(split.frames)} {split.name} frames from only "
            f"{sequences} sequence(s) (accuracy.min_sequences {acc.min_sequences}): frames of "
            "one sequence are near duplicates, so its verdict rests on few observations."
        )
    few = {
        tag: n
        for tag, n in sorted(split.reference.frames_per_condition.items())
        if n < acc.min_condition_frames
    }
    if few:
        listed = ", ".join(f"{tag} {n}" for tag, n in few.items())
        out.append(
            f"The budget was {role} fewer than {acc.min_condition_frames} {split.name} frames "
            f"(accuracy.min_condition_frames) in: {listed}."
        )
    return out


# ------------------------------------------------------------------ records


def _round_record(excluded: int, m: _Measured) -> dict[str, Any]:
    tag, worst = m.worst()
    low_tag, low = m.lowest_agreement()
    record: dict[str, Any] = {
        "excluded": excluded,
        "miou_drop_pp": m.drop,
        "worst_condition": tag,
        "worst_condition_drop_pp": worst,
        "pixel_agreement": m.agreement,
        "lowest_agreement_condition": low_tag,
        "lowest_condition_agreement": low,
    }
    if m.confidence is not None:  # what the verdict took
        bound_tag, bound = m.worst_bound()
        record |= {
            "miou_drop_pp_upper": m.drop_bound,
            "bound_condition": bound_tag,
            "bound_condition_drop_pp_upper": bound,
            "pixel_agreement_lower": m.agreement_bound,
        }
    return record


def _log_round(ctx: StepContext, i: int, record: dict[str, Any], added: int) -> None:
    """One line per budget round, so a long fallback shows what it tried and what it measured."""
    upper = (
        f" (upper end {record['miou_drop_pp_upper']:.3f} pp)"
        if "miou_drop_pp_upper" in record
        else ""
    )
    ctx.log(
        f"quantize: budget round {i}: {record['excluded']} node(s) kept in float (+{added}), "
        f"mIoU drop {record['miou_drop_pp']:.3f} pp{upper}, worst condition "
        f"{record['worst_condition']} {record['worst_condition_drop_pp']:.3f} pp, "
        f"pixel agreement {100 * record['pixel_agreement']:.3f} % (lowest: "
        f"{record['lowest_agreement_condition']} {100 * record['lowest_condition_agreement']:.3f} %)"
    )


def _split_record(
    split: _Split, current: Evaluation, acc: AccuracyConfig | None, role: str
) -> dict[str, Any]:
    """One split's scores of the final int8 graph against the float ONNX, and the budget's
    verdict on them (``holds`` is None without a budget)."""
    reference = split.reference
    m = _Measured.of(acc, split, current)
    missed = _violations(acc, m) if acc is not None else []
    ref, cur = reference.overall, current.overall
    tag, worst = m.worst()
    return {
        "split": split.name,
        "frames": [f.rel for f in split.frames],
        "sequences": len({unit_of(f) for f in split.frames}),
        "miou_float": ref.miou,
        "miou_int8": cur.miou,
        "miou_drop_pp": m.drop,
        "miou_headline_float": ref.miou_headline,
        "miou_headline_int8": cur.miou_headline,
        "miou_headline_drop_pp": miou_drop_pp(ref.miou_headline, cur.miou_headline),
        "per_condition_drop_pp": {t: rounded(d) for t, d in m.conditions.items()},
        "worst_condition": {"condition": tag, "drop_pp": worst},
        "pixel_agreement": m.agreement,
        "per_condition_agreement": {t: rounded(a, 6) for t, a in m.condition_agreements.items()},
        "classes_counted": list(ref.counted),
        "per_condition_classes_counted": {
            t: list(s.counted) for t, s in reference.per_condition.items()
        },
        "intervals": m.intervals,
        "confidence": m.confidence,
        "holds": None if acc is None else not missed,
        "missed": missed,
        "warnings": _frame_warnings(acc, split, role) if acc is not None else [],
    }


def _warn(ctx: StepContext, record: dict[str, Any]) -> None:
    for warning in record["warnings"]:
        ctx.log(f"[bold yellow]warning: {warning}[/bold yellow]")


# ------------------------------------------------------------------ the search


def keep_nodes_in_float(
    acc: AccuracyConfig,
    ctx: StepContext,
    frames: list[Frame],
    float_onnx: Path,
    quantizer: QdqQuantizer,
    ranking: list[dict[str, Any]],
    excluded: list[str],
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Keep ``ranking``'s nodes in float, most sensitive first, until the budget holds on
    ``frames``: (the nodes kept, with why; the fitted split's record with every round)."""
    ctx.log(f"quantize: fitting the budget on {len(frames)} {acc.split} frame(s)")
    split = _load_split(ctx, float_onnx, frames, acc.split)
    current = _score_int8(ctx, split, quantizer.out, "round 0")
    measured = _Measured.of(acc, split, current)
    history = [_round_record(0, measured)]
    _log_round(ctx, 0, history[-1], 0)
    reason = "lowest SQNR"
    if acc.method == "drop_one" and _violations(acc, measured):
        ranking, reason = _drop_one(acc, ctx, split, quantizer, excluded, ranking), "drop-one gain"
    auto: list[dict[str, Any]] = []
    while missed := _violations(acc, measured):
        if len(auto) >= acc.max_excluded or len(auto) >= len(ranking):
            raise _budget_missed(acc, missed, auto, split, current)
        take = min(acc.batch, acc.max_excluded - len(auto))
        for entry in ranking[len(auto) : len(auto) + take]:
            auto.append({**entry, "reason": f"accuracy budget ({reason}, fitted on {acc.split})"})
        quantizer.quantize(excluded + [a["node"] for a in auto])
        current = _score_int8(ctx, split, quantizer.out, f"round {len(history)}")
        measured = _Measured.of(acc, split, current)
        history.append(_round_record(len(auto), measured))
        _log_round(ctx, len(history) - 1, history[-1], take)
    record = _split_record(split, current, acc, "fitted on")
    shared = sorted({unit_of(f) for f in split.frames} & {unit_of(f) for f in ctx.eval_frames})
    if shared:
        record["warnings"].append(
            f"{len(shared)} sequence(s) have frames in both the {acc.split} frames the budget "
            f"is fitted on and the eval frames it is reported on ({', '.join(shared[:3])}"
            f"{', …' if len(shared) > 3 else ''}): near-duplicate frames on both sides make "
            "the reported verdict look better than it is"
        )
    _warn(ctx, record)
    return auto, {**record, "rounds": rounded_rows(history)}


def _budget_missed(
    acc: AccuracyConfig,
    missed: list[str],
    auto: list[dict[str, Any]],
    split: _Split,
    current: Evaluation,
) -> RecipeError:
    limit = (
        f"max_excluded {acc.max_excluded}"
        if len(auto) >= acc.max_excluded
        else "no quantized node left to keep in float"
    )
    # both are set: the drop in ``missed`` was computed from them
    int8_miou, float_miou = (e.overall.miou or 0.0 for e in (current, split.reference))
    return RecipeError(
        f"quantize.accuracy: {'; '.join(missed)} after keeping {len(auto)} node(s) "
        f"in float ({limit}) (measured on {len(split.frames)} {acc.split} frames against "
        f"the float ONNX; int8 mIoU {int8_miou * 100:.2f} %, float "
        f"{float_miou * 100:.2f} %); kept in float: "
        + (", ".join(a["node"] for a in auto) or "none")
    )


def _drop_one(
    acc: AccuracyConfig,
    ctx: StepContext,
    split: _Split,
    quantizer: QdqQuantizer,
    excluded: list[str],
    ranking: list[dict[str, Any]],
) -> list[dict[str, Any]]:
    """Re-rank the SQNR shortlist by the measured mIoU gain of keeping each node alone in float.

    Each candidate costs one quantization and one evaluation, so only the 3 × max_excluded
    lowest-SQNR nodes are measured; the rest keep their SQNR order behind them.
    """
    shortlist = ranking[: max(3 * acc.max_excluded, acc.batch)]
    measured = []
    for i, entry in enumerate(shortlist):
        quantizer.quantize([*excluded, entry["node"]])
        current = _score_int8(ctx, split, quantizer.out, f"drop-one {i + 1}/{len(shortlist)}")
        measured.append(
            {**entry, "drop_pp_alone": _drop_pp(split.reference.overall, current.overall)}
        )
    measured.sort(key=lambda e: e["drop_pp_alone"])
    return measured + ranking[len(shortlist) :]


def score_on_eval(
    acc: AccuracyConfig | None, ctx: StepContext, float_onnx: Path, int8_onnx: Path
) -> dict[str, Any]:
    """The int8 graph against the float graph on the eval frames, which no search saw, with the
    budget's verdict there (None without a budget)."""
    ctx.log(f"quantize: measuring int8 against float on {len(ctx.eval_frames)} eval frame(s)")
    split = _load_split(ctx, float_onnx, ctx.eval_frames, ctx.eval_frames[0].split)
    record = _split_record(split, _score_int8(ctx, split, int8_onnx, "final"), acc, "reported on")
    _warn(ctx, record)
    if record["holds"] is False:  # it held where it was fitted, or the search would have failed
        ctx.log(
            f"[bold yellow]warning: {holds_only_where_fitted(acc.split if acc else '', record)}"
            "[/bold yellow]"
        )
    return record
