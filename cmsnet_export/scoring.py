"""Frames × predictors → confusion matrices → metrics overall, per class and per condition.

The one scoring loop of the package: ``eval``, the report's accuracy and verification record,
``verify``, ``check``, robustness, training's validation and the quantizer's accuracy budget all
come through :func:`evaluate`, so a number in one place means what it means in another. All
predictors see exactly the same frames in the same order, so pixel agreement between them is
measured on identical inputs.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .data.kamino import Frame
from .metrics import HEADLINE_CLASSES, ConfusionMatrix, Scores, miou_drop_pp, scores
from .progress import progress_bar
from .runtimes import Predictor


@dataclass
class Evaluation:
    """One predictor's scores on a set of frames, and the per-frame counts they came from."""

    overall: Scores
    per_condition: dict[str, Scores]
    frames: int
    frames_per_condition: dict[str, int] = field(default_factory=dict)
    agreement: float | None = None  # pixel agreement with the first predictor
    agreement_per_condition: dict[str, float] = field(default_factory=dict)
    predictions: list[np.ndarray] = field(default_factory=list, repr=False)
    #: N×k×k: each frame's confusion matrix (the bootstrap resamples them, ``uncertainty``)
    frame_matrices: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0)), repr=False)
    #: N: each frame's pixels labelled as the first predictor labels them
    frame_agreement: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    #: the N frames scored, and each one's pixels: what a bootstrap over their sequences needs
    scored_frames: list[Frame] = field(default_factory=list, repr=False)
    frame_pixels: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.overall.to_dict(),
            "frames": self.frames,
            "per_condition": {
                k: {**v.to_dict(), "frames": self.frames_per_condition.get(k, 0)}
                for k, v in self.per_condition.items()
            },
        }


def evaluate(
    predictors: Mapping[str, Predictor],
    frames: Sequence[Frame],
    images: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    headline: Sequence[str] = HEADLINE_CLASSES,
    keep_predictions: int = 0,
    description: str = "evaluating",
    progress: bool = True,
) -> dict[str, Evaluation]:
    """Score every predictor frame by frame; the first predictor is the reference for agreement.

    Each frame's confusion matrix is kept: the overall and per-condition scores are their sums,
    and the bootstrap (:mod:`.uncertainty`) resamples them by sequence.
    ``progress=False`` for callers that score a handful of frames or already show a bar of
    their own (rich allows one live display at a time: training's validation runs inside one).
    """
    k = len(class_names)
    names = list(predictors)
    matrices = {n: np.zeros((len(frames), k, k), dtype=np.int64) for n in names}
    agree = {n: np.zeros(len(frames), dtype=np.int64) for n in names}
    kept: dict[str, list[np.ndarray]] = {n: [] for n in names}
    with progress_bar(disable=not progress) as bar:
        task = bar.add_task(description, total=len(images), info="")
        for i in range(len(frames)):
            first: np.ndarray | None = None
            for n in names:
                pred = predictors[n](images[i : i + 1])[0]
                cm = ConfusionMatrix(k)
                cm.update(labels[i], pred)
                matrices[n][i] = cm.matrix
                if first is None:
                    first = pred
                agree[n][i] = int((pred == first).sum())
                if i < keep_predictions:
                    kept[n].append(pred.astype(np.uint8))
            bar.advance(task)
    tags = sorted({t for f in frames for t in f.tags})
    frame_pixels = np.array([lb.size for lb in labels[: len(frames)]], dtype=np.int64)
    pixels = max(1, int(frame_pixels.sum()))
    masks = {t: np.array([t in f.tags for f in frames]) for t in tags}
    return {
        n: Evaluation(
            overall=scores(matrices[n].sum(axis=0), class_names, headline),
            per_condition={
                t: scores(matrices[n][masks[t]].sum(axis=0), class_names, headline) for t in tags
            },
            frames=len(frames),
            frames_per_condition=dict(Counter(t for f in frames for t in f.tags)),
            agreement=int(agree[n].sum()) / pixels,
            agreement_per_condition={
                t: int(agree[n][m].sum()) / int(frame_pixels[m].sum()) for t, m in masks.items()
            },
            predictions=kept[n],
            frame_matrices=matrices[n],
            frame_agreement=agree[n],
            scored_frames=list(frames),
            frame_pixels=frame_pixels,
        )
        for n in names
    }


def condition_drops(reference: Evaluation, candidate: Evaluation) -> dict[str, float | None]:
    """mIoU drop (pp) in each of the reference's conditions (``None`` where either has no mIoU):
    a mean over all frames hides a variant that lost the night or the dust."""
    return {
        tag: miou_drop_pp(ref.miou, candidate.per_condition[tag].miou)
        if tag in candidate.per_condition
        else None
        for tag, ref in reference.per_condition.items()
    }


def worst_condition(reference: Evaluation, candidate: Evaluation) -> tuple[str, float]:
    """The condition whose mIoU fell most and by how much; ``("none", 0.0)`` without any."""
    drops = [(t, d) for t, d in condition_drops(reference, candidate).items() if d is not None]
    return max(drops, key=lambda d: d[1], default=("none", 0.0))
