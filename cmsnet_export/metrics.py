"""The thesis's segmentation metrics, all derived from one streaming confusion matrix.

Notation as in the thesis: n_ij = pixels of true class i predicted as j, t_i = Σ_j n_ij.
A class absent from both ground truth and prediction has no defined IoU or accuracy: it is left
out of every mean and reported as absent (``None``), never as 0 or 100 %.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

#: The classes of the thesis's headline comparison.
HEADLINE_CLASSES: tuple[str, ...] = ("background", "road", "car", "person")


class ConfusionMatrix:
    """Accumulates n_ij over frames with one bincount per update."""

    def __init__(self, num_classes: int) -> None:
        self.num_classes = num_classes
        self.matrix = np.zeros((num_classes, num_classes), dtype=np.int64)

    def update(self, target: np.ndarray, prediction: np.ndarray) -> None:
        """Add frames; labels outside [0, num_classes) in ``target`` are ignored."""
        t = np.asarray(target).reshape(-1).astype(np.int64)
        p = np.asarray(prediction).reshape(-1).astype(np.int64)
        if t.shape != p.shape:
            raise ValueError(f"target has {t.size} pixels, prediction {p.size}")
        valid = (t >= 0) & (t < self.num_classes)
        k = self.num_classes
        self.matrix += np.bincount(k * t[valid] + p[valid], minlength=k * k).reshape(k, k)

    def __iadd__(self, other: ConfusionMatrix) -> ConfusionMatrix:
        self.matrix += other.matrix
        return self


@dataclass(frozen=True)
class ClassScore:
    iou: float | None
    acc: float | None
    pixels: int


@dataclass(frozen=True)
class Scores:
    """Every metric of one confusion matrix; fractions in 0–1, ``None`` where undefined."""

    pacc: float | None
    mcpacc: float | None
    miou: float | None
    fwiou: float | None
    miou_headline: float | None
    per_class: dict[str, ClassScore] = field(default_factory=dict)
    absent: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        return {
            "pacc": self.pacc,
            "mcpacc": self.mcpacc,
            "miou": self.miou,
            "fwiou": self.fwiou,
            "miou_headline": self.miou_headline,
            "per_class": {
                name: {"iou": s.iou, "acc": s.acc, "pixels": s.pixels}
                for name, s in self.per_class.items()
            },
            "absent": list(self.absent),
        }


def _mean(values: np.ndarray) -> float | None:
    return float(values.mean()) if values.size else None


def scores(
    cm: ConfusionMatrix | np.ndarray,
    class_names: Sequence[str],
    headline: Sequence[str] = HEADLINE_CLASSES,
) -> Scores:
    """Pacc, CPacc, mCPacc, IoU, mIoU, FWIoU (and mIoU over the headline classes)."""
    n = (cm.matrix if isinstance(cm, ConfusionMatrix) else np.asarray(cm)).astype(np.float64)
    if n.shape != (len(class_names), len(class_names)):
        raise ValueError(f"confusion matrix {n.shape} does not match {len(class_names)} classes")
    diag = np.diag(n)
    t = n.sum(axis=1)  # ground-truth pixels per class
    predicted = n.sum(axis=0)
    union = t + predicted - diag
    present = union > 0  # in ground truth or prediction
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(present, diag / np.where(union > 0, union, 1), np.nan)
        acc = np.where(t > 0, diag / np.where(t > 0, t, 1), np.nan)
    total = t.sum()
    per_class = {
        name: ClassScore(
            iou=None if np.isnan(iou[i]) else float(iou[i]),
            acc=None if np.isnan(acc[i]) else float(acc[i]),
            pixels=int(t[i]),
        )
        for i, name in enumerate(class_names)
    }
    head = [i for i, name in enumerate(class_names) if name in headline and present[i]]
    return Scores(
        pacc=float(diag.sum() / total) if total else None,
        mcpacc=_mean(acc[t > 0]),
        miou=_mean(iou[present]),
        fwiou=float((t[present] * iou[present]).sum() / total) if total else None,
        miou_headline=_mean(iou[head]),
        per_class=per_class,
        absent=tuple(name for i, name in enumerate(class_names) if not present[i]),
    )


def miou_drop_pp(reference: float | None, candidate: float | None) -> float | None:
    """How far ``candidate``'s mIoU (0–1) falls below ``reference``'s, in percentage points: the
    unit every accuracy budget and report states; ``None`` when either is undefined."""
    if reference is None or candidate is None:
        return None
    return 100.0 * (reference - candidate)
