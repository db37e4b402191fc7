"""How sure a figure is: a paired bootstrap over sequences, on the frames' confusion matrices.

An mIoU drop of 0.07 pp on 48 frames is not one on 4,000, and consecutive frames of one
recording are near duplicates: they are one observation, not many. So every accuracy figure
(mIoU, the drop, the headline drop, each condition's drop, pixel agreement) comes with a
percentile interval from resampling whole *units* — the sequences the frames belong to, or the
frames themselves where every frame is its own sequence — with replacement, within each
visibility condition (the strata: the splits are drawn per condition, so a resample keeps each
condition's weight, and every condition's drop is defined in every resample), rescaled as Rao
and Wu do so that few sequences per condition do not shrink the intervals (:meth:`Counts.weights`).

*Paired*: the reference and the candidate are resampled together (the same units in each
resample), so the interval of a drop measures the noise of the difference, not of two
independent means; :func:`difference` pairs two reports the same way for ``compare``.

It costs seconds because nothing is re-run: each frame's confusion matrix is kept
(:class:`~cmsnet_export.scoring.Evaluation`), summed per *cell* (the frames of one unit with the
same tags), and a resample is a vector of unit counts, so all resamples are one matrix product
(resamples × cells) · (cells × k²) followed by :func:`~cmsnet_export.metrics.mean_iou` on the
stack — the metric's one definition, vectorised. The resample draw is seeded (:data:`SEED`), so
a report's intervals are reproducible, and ``compare`` redraws over the cells report.json keeps.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Any

import numpy as np

from .data.kamino import Frame
from .metrics import HEADLINE_CLASSES, mean_iou

if TYPE_CHECKING:
    from .scoring import Evaluation

#: The report's interval: 90 %, two-sided (5th to 95th percentile of the resampled figure).
CONFIDENCE = 0.9
#: Resamples per interval; the Monte-Carlo error of a 5 % quantile at 2,000 is well under the
#: figures' own spread.
RESAMPLES = 2000
SEED = 0
#: A figure whose tag is missing from more resamples than this share has no interval (a terrain
#: or the dust held by one sequence of a condition vanishes from many resamples).
MAX_UNDEFINED = 0.5

#: Fewer units than this give no interval: one sequence says nothing of the spread between them.
MIN_UNITS = 2

Interval = tuple[float, float]


def unit_of(frame: Frame) -> str:
    """The independent unit a frame belongs to: its sequence, within its folder."""
    return f"{PurePosixPath(frame.rel).parent}/{frame.sequence}"


@dataclass
class Counts:
    """Confusion matrices of named predictors on the same frames, summed per cell.

    A cell is the frames of one unit that share their tags (condition, terrain, dust): a
    condition's figure sums the cells holding its tag. ``agree`` counts the pixels the
    ``artifact`` labels as the ``reference`` does (only for pairs).
    """

    class_names: list[str]
    headline: list[str]
    units: list[str]
    strata: list[str]
    cell_unit: np.ndarray  # (C,) index into units
    cell_tags: list[tuple[str, ...]]
    cell_frames: np.ndarray  # (C,)
    cell_pixels: np.ndarray  # (C,)
    matrices: dict[str, np.ndarray]  # role → (C, k, k)
    agree: np.ndarray | None = None  # (C,)

    @classmethod
    def of(
        cls,
        frames: Sequence[Frame],
        frame_matrices: Mapping[str, np.ndarray],
        class_names: Sequence[str],
        *,
        pixels: Sequence[int] | np.ndarray,
        agree: Sequence[int] | np.ndarray | None = None,
        headline: Sequence[str] = HEADLINE_CLASSES,
    ) -> Counts:
        """Group per-frame counts (``role → N×k×k``; ``pixels``, ``agree``: N) into cells."""
        of_frame = [unit_of(f) for f in frames]
        units = sorted(set(of_frame))
        index = {u: i for i, u in enumerate(units)}
        conditions: dict[str, Counter[str]] = defaultdict(Counter)
        cells: dict[tuple[int, tuple[str, ...]], list[int]] = {}
        for i, (f, unit) in enumerate(zip(frames, of_frame, strict=True)):
            conditions[unit][f.condition] += 1
            cells.setdefault((index[unit], f.tags), []).append(i)
        keys = sorted(cells)
        pix = np.asarray(pixels, dtype=np.int64)
        return cls(
            class_names=list(class_names),
            headline=[c for c in class_names if c in headline],
            units=units,
            strata=[conditions[u].most_common(1)[0][0] for u in units],
            cell_unit=np.array([u for u, _ in keys], dtype=np.int64),
            cell_tags=[tags for _, tags in keys],
            cell_frames=np.array([len(cells[k]) for k in keys], dtype=np.int64),
            cell_pixels=np.array([pix[cells[k]].sum() for k in keys], dtype=np.int64),
            matrices={
                role: np.stack([np.asarray(m)[cells[k]].sum(axis=0) for k in keys]).astype(np.int64)
                for role, m in frame_matrices.items()
            },
            agree=(
                None
                if agree is None
                else np.array([np.asarray(agree)[cells[k]].sum() for k in keys], dtype=np.int64)
            ),
        )

    @classmethod
    def paired(
        cls, reference: Evaluation, artifact: Evaluation, class_names: Sequence[str]
    ) -> Counts:
        """The pair as :func:`~cmsnet_export.scoring.evaluate` scored them together, the
        reference first (so ``artifact``'s per-frame agreement is with it)."""
        if not np.array_equal(reference.frame_agreement, reference.frame_pixels):
            # agreement is counted with the first predictor scored: with any other the
            # counts would pair the artefact with a third network, silently
            raise ValueError("the reference was not the first predictor evaluate scored")
        return cls.of(
            artifact.scored_frames,
            {"reference": reference.frame_matrices, "artifact": artifact.frame_matrices},
            class_names,
            pixels=artifact.frame_pixels,
            agree=artifact.frame_agreement,
        )

    @property
    def unit(self) -> str:
        """What was resampled: ``sequence``, or ``frame`` when every unit is one frame."""
        return "sequence" if int(self.cell_frames.sum()) > len(self.units) else "frame"

    @property
    def tags(self) -> list[str]:
        return sorted({t for tags in self.cell_tags for t in tags})

    def sequences_per_tag(self) -> dict[str, int]:
        """Units holding each tag: how many independent observations a condition's figure has."""
        return {
            t: len(
                {
                    int(u)
                    for u, tags in zip(self.cell_unit, self.cell_tags, strict=True)
                    if t in tags
                }
            )
            for t in self.tags
        }

    def same_units(self, other: Counts) -> bool:
        """Whether ``other`` was scored on the same units, so the two can be resampled together."""
        return (
            self.units == other.units
            and self.strata == other.strata
            and self.class_names == other.class_names
        )

    # -- resampling ---------------------------------------------------------------------------

    def weights(self, resamples: int = RESAMPLES, seed: int = SEED) -> np.ndarray:
        """resamples × units: each unit's weight in each resample.

        Rao and Wu's rescaled bootstrap for stratified samples: from each stratum of n units,
        n − 1 are drawn with replacement and weighted n / (n − 1), so the stratum keeps its
        weight and the resampled variance is unbiased (drawing n would shrink it by
        (n − 1) / n: with the val split's 3 sequences per condition, a third; measured in a
        simulation, 84 % coverage for a nominal 90 %, against 91 % so). A stratum of one unit
        is pooled with the others of one.
        """
        size = Counter(self.strata)
        strata = [s if size[s] > 1 else "" for s in self.strata]
        rng = np.random.default_rng(seed)
        w = np.zeros((resamples, len(self.units)))
        for stratum in sorted(set(strata)):
            members = np.array([i for i, s in enumerate(strata) if s == stratum])
            n = len(members)
            m = max(1, n - 1)
            draws = rng.integers(0, n, size=(resamples, m))
            flat = (np.arange(resamples)[:, None] * n + draws).ravel()
            counts = np.bincount(flat, minlength=resamples * n).reshape(resamples, n)
            w[:, members] = counts * (n / m)
        return w

    def _cells(self, w: np.ndarray, tag: str | None) -> np.ndarray:
        """Each cell's weight in each resample; zero for cells without ``tag``, given one."""
        cells = w[:, self.cell_unit]
        if tag is not None:
            cells = cells * np.array([tag in tags for tags in self.cell_tags])
        return cells

    def _summed(self, role: str, w: np.ndarray, tag: str | None) -> np.ndarray:
        k = len(self.class_names)
        cells = self._cells(w, tag)
        return (cells @ self.matrices[role].reshape(-1, k * k)).reshape(-1, k, k)

    def miou(
        self, role: str, w: np.ndarray, tag: str | None = None, headline: bool = False
    ) -> np.ndarray:
        """``role``'s mIoU (0–1) in each resample ``w`` (one row per resample)."""
        mask = np.array([c in self.headline for c in self.class_names]) if headline else None
        return mean_iou(self._summed(role, w, tag), mask)

    def agreement(self, w: np.ndarray, tag: str | None = None) -> np.ndarray:
        """Share of pixels the artefact labels as the reference does, in each resample (of
        ``tag``'s frames only, given one); undefined (NaN) in a resample that drew none of them,
        as the mIoU is, so :func:`interval` leaves it out instead of counting it as 0."""
        assert self.agree is not None
        cells = self._cells(w, tag)
        pixels = cells @ self.cell_pixels
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(pixels > 0, (cells @ self.agree) / pixels, np.nan)

    # -- report.json --------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Compact: one row-major k×k string of counts per cell and role (report.json stays
        readable; ``compare`` rebuilds the resamples from it)."""
        return {
            "unit": self.unit,
            "strata": "condition",
            "classes": self.class_names,
            "headline": self.headline,
            "units": [
                {"name": u, "stratum": s} for u, s in zip(self.units, self.strata, strict=True)
            ],
            "cells": [
                {
                    "unit": int(self.cell_unit[c]),
                    "tags": list(self.cell_tags[c]),
                    "frames": int(self.cell_frames[c]),
                    "pixels": int(self.cell_pixels[c]),
                    **({"agree": int(self.agree[c])} if self.agree is not None else {}),
                    **{
                        role: " ".join(map(str, m[c].ravel().tolist()))
                        for role, m in self.matrices.items()
                    },
                }
                for c in range(len(self.cell_unit))
            ],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], roles: Sequence[str]) -> Counts:
        k = len(data["classes"])
        cells = data["cells"]
        return cls(
            class_names=list(data["classes"]),
            headline=list(data["headline"]),
            units=[u["name"] for u in data["units"]],
            strata=[u["stratum"] for u in data["units"]],
            cell_unit=np.array([c["unit"] for c in cells], dtype=np.int64),
            cell_tags=[tuple(c["tags"]) for c in cells],
            cell_frames=np.array([c["frames"] for c in cells], dtype=np.int64),
            cell_pixels=np.array([c["pixels"] for c in cells], dtype=np.int64),
            matrices={
                role: np.array(
                    [np.array(c[role].split(), dtype=np.int64).reshape(k, k) for c in cells]
                ).reshape(-1, k, k)
                for role in roles
            },
            agree=(
                np.array([c["agree"] for c in cells], dtype=np.int64)
                if cells and "agree" in cells[0]
                else None
            ),
        )


def interval(values: np.ndarray, confidence: float = CONFIDENCE) -> Interval | None:
    """The two-sided percentile interval of resampled ``values`` (None where undefined)."""
    finite = values[np.isfinite(values)]
    if finite.size == 0 or finite.size < (1 - MAX_UNDEFINED) * values.size:
        return None
    lo, hi = np.percentile(finite, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(lo), float(hi)


def _method(
    counts: Counts, kind: str, confidence: float, resamples: int, seed: int
) -> dict[str, Any]:
    """How an interval was made, and on how many independent units (report.json records it)."""
    return {
        "confidence": confidence,
        "method": f"{kind} over {counts.unit}s, stratified by condition",
        "resamples": resamples,
        "seed": seed,
        "units": len(counts.units),
        "units_per_condition": counts.sequences_per_tag(),
    }


@dataclass
class PairedFigures:
    """Every figure of a reference–artefact pair in each resample (``w`` rows), in report units:
    mIoU 0–1, drops in pp, agreement 0–1."""

    counts: Counts
    w: np.ndarray

    def drop(self, tag: str | None = None, headline: bool = False) -> np.ndarray:
        ref = self.counts.miou("reference", self.w, tag, headline)
        art = self.counts.miou("artifact", self.w, tag, headline)
        return 100.0 * (ref - art)

    def miou(self, role: str) -> np.ndarray:
        return self.counts.miou(role, self.w)

    def agreement(self, tag: str | None = None) -> np.ndarray:
        return self.counts.agreement(self.w, tag)


def paired_intervals(
    counts: Counts,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> dict[str, Any]:
    """The intervals report.json and the budget quote, for a reference–artefact pair."""
    figures = PairedFigures(counts, counts.weights(resamples, seed))
    per_tag = counts.sequences_per_tag()
    overall = len(counts.units)
    return {
        **_method(counts, "paired bootstrap", confidence, resamples, seed),
        "miou_reference": _interval(figures.miou("reference"), overall, confidence),
        "miou_artifact": _interval(figures.miou("artifact"), overall, confidence),
        "miou_drop_pp": _interval(figures.drop(), overall, confidence),
        "miou_headline_drop_pp": _interval(figures.drop(headline=True), overall, confidence),
        "per_condition_drop_pp": {
            tag: _interval(figures.drop(tag), n, confidence) for tag, n in per_tag.items()
        },
        "pixel_agreement": (
            _interval(figures.agreement(), overall, confidence)
            if counts.agree is not None
            else None
        ),
        "per_condition_agreement": (
            {tag: _interval(figures.agreement(tag), n, confidence) for tag, n in per_tag.items()}
            if counts.agree is not None
            else {}
        ),
    }


def single_intervals(
    counts: Counts,
    role: str,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> dict[str, Any]:
    """One predictor's mIoU and headline mIoU intervals, overall and per condition (``eval``)."""
    w = counts.weights(resamples, seed)
    overall = len(counts.units)
    return {
        **_method(counts, "bootstrap", confidence, resamples, seed),
        "miou": _interval(counts.miou(role, w), overall, confidence),
        "miou_headline": _interval(counts.miou(role, w, headline=True), overall, confidence),
        "per_condition_miou": {
            tag: _interval(counts.miou(role, w, tag), n, confidence)
            for tag, n in counts.sequences_per_tag().items()
        },
    }


def _interval(values: np.ndarray, units: int, confidence: float) -> Interval | None:
    """:func:`interval`, but none from fewer than :data:`MIN_UNITS` units: resampling one
    sequence says nothing of how another would have scored."""
    return interval(values, confidence) if units >= MIN_UNITS else None


def difference(
    a: Counts,
    b: Counts,
    figure: str,
    confidence: float = CONFIDENCE,
    resamples: int = RESAMPLES,
    seed: int = SEED,
) -> tuple[float, Interval | None] | None:
    """``a``'s figure minus ``b``'s, resampled together (the same units in each resample): the
    point difference and its interval; None when the two were not scored on the same units.

    ``figure``: ``miou`` (the artefacts' mIoU, pp), ``miou_drop_pp`` (each against its own
    reference, pp) or ``pixel_agreement`` (each with its own reference, pp).
    """
    if not a.same_units(b):
        return None
    ones = np.ones((1, len(a.units)))
    w = np.concatenate([ones, a.weights(resamples, seed)])
    if figure == "miou":
        values = 100.0 * (a.miou("artifact", w) - b.miou("artifact", w))
    elif figure == "miou_drop_pp":
        values = PairedFigures(a, w).drop() - PairedFigures(b, w).drop()
    elif figure == "pixel_agreement" and a.agree is not None and b.agree is not None:
        values = 100.0 * (PairedFigures(a, w).agreement() - PairedFigures(b, w).agreement())
    else:
        raise ValueError(f"no paired difference for {figure!r}")
    return float(values[0]), _interval(values[1:], len(a.units), confidence)


def contains_zero(bounds: Interval | None) -> bool:
    """Whether an interval of a difference leaves the sign undecided (a tie)."""
    return bounds is not None and bounds[0] <= 0.0 <= bounds[1]
