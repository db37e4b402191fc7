"""The build phase: a recipe's context (network, data, frames), its steps, and :class:`Built`, the
artefact scored and tidied in its folder, ready to be timed (here or in another process)."""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import gc
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..checkpoint import Checkpoint, load_checkpoint
from ..data.kamino import Frame, load_frames
from ..data.sample import builtin_sample, resolve_data
from ..deploy.targets import get_target
from ..errors import CmsnetError
from ..latency import cpu_seconds, peak_rss_mb
from ..log_setup import print_plain
from ..models import arrangement, count_macs
from ..models.cmsnet import DEFAULT_INPUT
from ..recipe import ModelRef, Recipe
from ..steps import STEPS, StepContext
from .accuracy import Predictors, measure_accuracy
from .facts import StepsDone, model_facts

Log = Callable[[str], None]


class FrameCache:
    """Decodes each frame once at the model input size; steps and evaluation share it."""

    def __init__(self, size: tuple[int, int], strict: bool, log: Log) -> None:
        self.size, self.strict, self.log = size, strict, log
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, frames: Sequence[Frame]) -> tuple[list[Frame], np.ndarray, np.ndarray]:
        missing = [f for f in frames if f.rel not in self._cache]
        if missing:
            kept, images, labels = load_frames(
                missing, self.size, strict=self.strict, warn=self.log
            )
            for f, im, lb in zip(kept, images, labels, strict=True):
                self._cache[f.rel] = (im, lb)
        kept = [f for f in frames if f.rel in self._cache]
        if not kept:
            raise CmsnetError("none of the requested frames could be read")
        return (
            kept,
            np.stack([self._cache[f.rel][0] for f in kept]),
            np.stack([self._cache[f.rel][1] for f in kept]),
        )


def load_model(ref: ModelRef) -> Checkpoint:
    """The recipe's reference network: a checkpoint, or Keras weights imported as import-keras does."""
    if ref.keras_weights is not None:
        from ..keras_import import import_keras

        assert ref.arrangement is not None  # the recipe schema demands it
        return import_keras(
            ref.keras_weights, ref.arrangement, ref.num_classes, ref.input_size or DEFAULT_INPUT
        )
    assert ref.checkpoint is not None
    checkpoint = load_checkpoint(ref.checkpoint, allow_pickle=ref.allow_legacy_checkpoint)
    if ref.arrangement and checkpoint.config.name != arrangement(ref.arrangement).name:
        raise CmsnetError(
            f"checkpoint holds {checkpoint.config.name}, but the recipe's model.arrangement is "
            f"{ref.arrangement}",
            ref.checkpoint,
        )
    return checkpoint


def build_context(recipe: Recipe, workdir: Path, log: Log = print_plain) -> StepContext:
    """Checkpoint, data and eval frames of a recipe, ready for its steps (benchmarks use it too)."""
    checkpoint = load_model(recipe.model)
    input_size = checkpoint.config.input_size
    data = (
        resolve_data(recipe.data.root, strict=recipe.data.strict)
        if recipe.data.root is not None
        else builtin_sample(recipe.data.sample_frames, recipe.data.sample_seed)
    )
    log(f"data: {data.source}")
    cache = FrameCache(input_size, recipe.data.strict, log)
    eval_frames, _, _ = cache(data.split(recipe.data.eval_split)[: recipe.data.eval_frames])
    return StepContext(
        model=copy.deepcopy(checkpoint.model),
        reference=checkpoint.model,
        class_names=checkpoint.class_names,
        input_size=input_size,
        workdir=workdir,
        data=data,
        eval_frames=eval_frames,
        load=cache,
        seed=recipe.seed,
        threads=recipe.report.latency.threads,
        log=log,
        model_meta=checkpoint.meta,
        target=get_target(recipe.target) if recipe.target else None,
    )


@dataclass
class Built:
    """A recipe's artefact built, scored and tidied in its folder: everything but its latency.

    Plain data (no session, no network), so the timing phase may run in another process, later:
    a sweep keeps it on its shared folder until the variant's node is free to time it. Of the
    eval frames it keeps only what timing and report.html use (the first ones, with both
    networks' labels for the examples).
    """

    recipe: Recipe
    workdir: Path
    artifact: Path
    report: dict[str, Any]
    predictions: dict[str, list[np.ndarray]]  # "reference"/"artifact": the examples' labels
    images: np.ndarray
    labels: np.ndarray
    seconds: float
    peak_rss_mb: float


_LIBC = ctypes.CDLL(ctypes.util.find_library("c") or None)


def return_freed_memory() -> None:
    """Hand the pages a finished step freed back to the OS (glibc's ``malloc_trim``).

    glibc keeps freed heap chunks resident when a live allocation sits above them. Measured on
    ``cm0_pruned_int8``: without the trim the quantize step stacked 565 MiB on the fine-tune's
    leftovers (peak 3961 MiB), with it the peak stayed at the fine-tune's (3410 MiB). That the
    next step's allocations (ONNX Runtime's arenas, large mmapped arrays) do not reuse those
    chunks is the likely reason, not a measured one. A no-op where the C library has no
    ``malloc_trim`` (macOS, musl).
    """
    gc.collect()
    trim = getattr(_LIBC, "malloc_trim", None)
    if trim is not None:
        trim(0)


def run_steps(
    recipe: Recipe, ctx: StepContext, log: Log, done: StepsDone | None = None
) -> StepsDone:
    """Apply the recipe's steps in order; ``done``: the first ones already applied to ``ctx``."""
    step_reports = list(done.reports) if done else []
    for i, step in enumerate(recipe.steps):
        if i < len(step_reports):
            continue
        log(f"step {i + 1}/{len(recipe.steps)}: {step.name}")
        t0, cpu0 = time.time(), cpu_seconds()
        result = STEPS[step.name].apply(step.config, ctx)
        return_freed_memory()
        step_reports.append(
            {
                "name": step.name,
                "config": step.config.model_dump(mode="json"),
                "seconds": round(time.time() - t0, 3),
                "cpu_seconds": round(cpu_seconds() - cpu0, 1),
                # the process's peak so far: the first step that reaches the run's peak made it
                "peak_rss_mb": round(peak_rss_mb(), 1),
                "changed": result.summary,
                "checks": result.checks,
            }
        )
    macs = done.torch_macs if done else count_macs(ctx.model, ctx.input_size)  # type: ignore[arg-type]
    return StepsDone(step_reports, macs)


def prune_files(ctx: StepContext) -> None:
    """Keep the artefact, the FP32 export and what steps registered; drop intermediates."""
    assert ctx.onnx_path is not None
    keep = {ctx.onnx_path.name, *(p.name for p in ctx.extra_files.values())}
    if ctx.float_onnx_path is not None:
        keep.add(ctx.float_onnx_path.name)
    for p in ctx.workdir.iterdir():
        if p.name not in keep:
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def build(
    recipe: Recipe,
    recipe_sha: str,
    workdir: Path,
    log: Log,
    restore: Callable[[StepContext], StepsDone] | None = None,
    resume_dir: Path | None = None,
) -> tuple[Built, Predictors]:
    """Every phase but latency: steps → model facts → accuracy → files pruned.

    ``restore`` puts already-built steps into the context (a sweep's shared FP32 export) and
    says which; the run goes on from the first step it did not do. ``resume_dir``: where the
    fine-tune keeps its per-epoch state (:attr:`StepContext.resume_dir`).
    """
    started, cpu_started = time.time(), cpu_seconds()
    ctx = build_context(recipe, workdir, log)
    ctx.resume_dir = resume_dir
    eval_frames, eval_images, eval_labels = ctx.load(ctx.eval_frames)
    steps = run_steps(recipe, ctx, log, restore(ctx) if restore else None)
    report = model_facts(recipe, recipe_sha, ctx, steps, eval_frames)
    assert ctx.onnx_path is not None
    predictors = Predictors.of(recipe, ctx.reference, ctx.onnx_path)
    results = measure_accuracy(
        recipe, ctx, predictors, eval_frames, eval_images, eval_labels, report
    )
    prune_files(ctx)
    report["cpu_seconds"] = round(cpu_seconds() - cpu_started, 1)  # the timing phase adds its own
    kept = max(recipe.report.examples, *recipe.report.latency.batches)
    built = Built(
        recipe,
        workdir,
        ctx.onnx_path,
        report,
        {name: r.predictions for name, r in results.items()},
        eval_images[:kept],
        eval_labels[:kept],
        time.time() - started,
        peak_rss_mb(),
    )
    return built, predictors
