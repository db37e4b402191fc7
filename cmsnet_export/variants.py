"""Variants of one recipe, built side by side from one loaded context and measured together.

The benchmarks compare several ways of making one artefact (pruning ratios and importances,
quantizer settings, a naive export). Each variant forks the recipe's context, so it shares the
loaded frames but owns its model copy, its folder and its notes, runs some of the recipe's own
steps, and ends as an ONNX file. All of them are then scored on the same eval frames and timed
interleaved against the PyTorch reference, so the difference between two rows is the variants'
and not the machine's drift.
"""

from __future__ import annotations

import copy
import tempfile
from collections.abc import Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .data.kamino import Frame
from .latency import time_interleaved
from .metrics import miou_drop_pp
from .models.cmsnet import CMSNet
from .pipeline.build import build_context
from .recipe import Recipe, load_recipe
from .runtimes import OrtPredictor, TorchPredictor
from .scoring import Evaluation, evaluate, worst_condition
from .steps import STEPS, StepContext
from .steps.base import StepConfig
from .uncertainty import Counts, Interval, difference, paired_intervals


def completed_change(
    config: StepConfig, change: Mapping[str, Any], nested: Collection[str]
) -> dict[str, Any]:
    """A benchmark row's ``change`` to a recipe step's ``config``, each mapping it gives for one
    of the ``nested`` sub-configs completed from the config's own: a change to one calibration
    or frames field keeps the recipe's other fields (one level deep)."""
    own = config.model_dump()
    return {
        k: (own[k] or {}) | v if k in nested and isinstance(v, dict) else v
        for k, v in change.items()
    }


@dataclass
class RowFigures:
    """A benchmark row's figures and intervals (:func:`row_figures`); drops in pp."""

    agreement: float  # 0–1
    agreement_interval: Interval | None
    drop: float | None
    drop_interval: Interval | None
    headline_drop: float | None
    headline_interval: Interval | None
    worst_condition: str
    worst_drop: float
    worst_interval: Interval | None
    #: (point, interval) of the row's pixel agreement minus the baseline row's, pp
    versus_baseline: tuple[float, Interval | None] | None


def row_figures(
    scored: Mapping[str, Evaluation],
    name: str,
    class_names: Sequence[str],
    baseline: str | None = None,
    reference: str = "reference",
) -> RowFigures:
    """``name``'s figures against ``reference``, with 90 % intervals (paired bootstrap over the
    sequences): two rows one run apart differ by noise a point estimate does not show. With a
    ``baseline`` row, also ``name`` minus it in pixel agreement, resampled together: whether a
    change bought anything is that difference's interval, not two overlapping ones."""
    ref, row = scored[reference], scored[name]
    counts = Counts.paired(ref, row, class_names)
    intervals = paired_intervals(counts)
    condition, drop = worst_condition(ref, row)
    versus = None
    if baseline is not None and baseline != name:
        other = Counts.paired(scored[reference], scored[baseline], class_names)
        versus = difference(counts, other, "pixel_agreement")
    return RowFigures(
        agreement=row.agreement or 0.0,
        agreement_interval=intervals["pixel_agreement"],
        drop=miou_drop_pp(ref.overall.miou, row.overall.miou),
        drop_interval=intervals["miou_drop_pp"],
        headline_drop=miou_drop_pp(ref.overall.miou_headline, row.overall.miou_headline),
        headline_interval=intervals["miou_headline_drop_pp"],
        worst_condition=condition,
        worst_drop=drop,
        worst_interval=intervals["per_condition_drop_pp"].get(condition),
        versus_baseline=versus,
    )


@dataclass
class RecipeVariants:
    """A recipe loaded once: its steps' configs by name, the base context, its eval frames."""

    recipe: Recipe
    steps: dict[str, StepConfig]
    base: StepContext
    work: Path
    frames: list[Frame]
    images: np.ndarray
    labels: np.ndarray

    @classmethod
    @contextmanager
    def opened(cls, path: Path, data: Path | None, prefix: str) -> Iterator[RecipeVariants]:
        """``path``'s recipe (``data`` in place of its Kamino root) in a scratch folder that goes
        when the block ends: a benchmark's exports and fine-tunes are gigabytes nobody reads."""
        recipe, _ = load_recipe(path)
        if data is not None:
            recipe.data.root = data.resolve()
        with tempfile.TemporaryDirectory(prefix=prefix) as scratch:
            work = Path(scratch)
            base = build_context(recipe, work)
            frames, images, labels = base.load(base.eval_frames)
            steps = {s.name: s.config for s in recipe.steps}
            yield cls(recipe, steps, base, work, frames, images, labels)

    def fork(
        self, source: StepContext, name: str | None = None, model: CMSNet | None = None
    ) -> StepContext:
        """A context of its own: ``source``'s state with a copy of ``model`` (default: its model).

        With a ``name`` it also gets its own folder, ``work/name``, for the files its steps write.
        """
        ctx = copy.copy(source)
        ctx.model = copy.deepcopy(source.model if model is None else model)
        ctx.notes, ctx.extra_files = [], {}
        if name is not None:
            ctx.workdir = self.work / name
            ctx.workdir.mkdir()
        return ctx

    def export_fp32(self, source: StepContext, name: str) -> Path:
        """The recipe's ``fuse_bn`` and ``export`` on a fork of ``source``: its FP32 ONNX file.

        A fork, because BN fusion changes the model in place and ``source`` may go on to more
        steps (a fine-tune after the un-tuned variant was exported).
        """
        ctx = self.fork(source, name)
        STEPS["fuse_bn"].apply(self.steps["fuse_bn"], ctx)
        STEPS["export"].apply(self.steps["export"], ctx)
        assert ctx.onnx_path is not None
        return ctx.onnx_path

    def score(
        self, variants: dict[str, Path], split: str, threads: int = 2, keep: bool = False
    ) -> dict[str, Evaluation]:
        """Each variant and the reference ("reference") on every frame of ``split``; ``keep``:
        with every frame's labels (``predictions``), for a look at where the misses are.

        A table a person chooses a row from needs a column of a split the rows were not
        reported on: choose on val, read the eval split's numbers of the row chosen.
        """
        frames, images, labels = self.base.load(self.base.data.split(split))
        return evaluate(
            self._predictors(variants, threads),
            frames,
            images,
            labels,
            self.base.class_names,
            keep_predictions=len(frames) if keep else 0,
        )

    def _predictors(self, variants: dict[str, Path], threads: int) -> dict[str, Any]:
        predictors: dict[str, Any] = {
            "reference": TorchPredictor(self.base.reference, threads=threads)
        }
        return predictors | {
            name: OrtPredictor(path, threads=threads) for name, path in variants.items()
        }

    def measure(
        self, variants: dict[str, Path], iterations: int, threads: int
    ) -> tuple[dict[str, Evaluation], dict[str, dict[str, Any]]]:
        """Each variant and the reference ("reference") on the eval frames, and timed at batch 1.

        Timing is interleaved in one loop (:func:`time_interleaved`), so drift hits all alike.
        """
        predictors = self._predictors(variants, threads)
        results = evaluate(predictors, self.frames, self.images, self.labels, self.base.class_names)
        timed = time_interleaved(
            {"reference": (predictors["reference"].raw, "pytorch")}
            | {name: (predictors[name].raw, "onnxruntime") for name in variants},
            {name: p.prepare(self.images[:1]) for name, p in predictors.items()},
            batch=1,
            iterations=iterations,
            warmup=5,
            threads=threads,
        ).stats
        return results, timed
