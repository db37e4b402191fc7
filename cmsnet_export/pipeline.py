"""One recipe end to end: checkpoint → steps → artefact → evaluation → timing → report.

Everything is built in a hidden temporary folder beside the output and renamed into place only
when the report is complete, under a lock, so an interrupted or failed run never leaves a folder
that looks like a finished artefact and never destroys the previous one.
"""

from __future__ import annotations

import copy
import ctypes
import datetime as dt
import errno
import fcntl
import json
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from .artefact_metadata import update_file
from .bench import fresh_process_memory_mb, host_description, sha256
from .checkpoint import Checkpoint, load_checkpoint
from .data.kamino import Frame, load_frames
from .data.sample import builtin_sample, resolve_data
from .deploy.conformance import conformance, failure_line
from .deploy.targets import get_target
from .errors import CmsnetError
from .latency import peak_rss_mb, time_interleaved
from .metrics import miou_drop_pp
from .models import arrangement, count_macs, count_params, count_params_keras, layer_table
from .models.cmsnet import DEFAULT_INPUT
from .onnx_graph import conv_macs, io_description
from .recipe import ModelRef, Recipe, load_recipe, recipe_as_dict
from .report.html import write_html
from .report.markdown import write_markdown
from .runtimes import OrtPredictor, TorchPredictor
from .scoring import condition_drops, evaluate
from .steps import STEPS, StepContext
from .uncertainty import Counts, paired_intervals

Log = Callable[[str], None]


@contextmanager
def output_lock(final: Path) -> Iterator[None]:
    """One writer per output folder: a second run fails clearly instead of corrupting the first.

    The lock file is removed on the way out (a failed run leaves the output folder as it found
    it, a created one included); a run that opened the file just before another removed it
    locks an unlinked file, so it checks it holds the file that is still there, and retries.
    """
    created = not final.parent.exists()
    final.parent.mkdir(parents=True, exist_ok=True)
    lock_path = final.parent / f".{final.name}.lock"
    while True:
        lock = open(lock_path, "a+")  # noqa: SIM115 (closed below, after the unlink)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "another process"
            lock.close()
            raise CmsnetError(
                f"another run ({holder}) is writing this output; try again later", final
            ) from None
        try:
            if os.stat(lock_path).st_ino == os.fstat(lock.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        lock.close()
    try:
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()}")
        lock.flush()
        yield
    finally:
        lock_path.unlink(missing_ok=True)  # still locked: no other run holds this inode
        lock.close()
        if created:
            with suppress(OSError):  # not empty: the artefact was published
                final.parent.rmdir()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into KeyboardInterrupt so the temporary folder is cleaned up on the way out."""

    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _clean_stale(final: Path) -> None:
    """Tidy what runs that were killed left (SIGKILL leaves no chance to clean): their temporary
    folders are removed, and an artefact one moved aside is put back if nothing replaced it."""
    for stale in final.parent.glob(f".{final.name}.tmp-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            shutil.rmtree(stale, ignore_errors=True)
    for old in final.parent.glob(f".{final.name}.old-*"):
        pid = old.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            if final.exists():
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(old, final)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(a: Path, b: Path) -> bool:
    """Swap two directories in one step (Linux ``renameat2(RENAME_EXCHANGE)``, through libc:
    Python's ``os`` has no binding). False where the C library, kernel or filesystem lacks it."""
    renameat2 = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if renameat2 is None:
        return False
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a), None, str(b))


#: Test hook (tests/test_reliability.py): when set, a run that replaces an artefact writes this
#: file and sleeps inside the publishing window, so a test can kill it exactly there. Unset, as in
#: every normal run, it does nothing.
PAUSE_IN_PUBLISH = "CMSNET_TEST_PAUSE_IN_PUBLISH"


def _pause_for_tests() -> None:
    marker = os.environ.get(PAUSE_IN_PUBLISH)
    if marker:
        Path(marker).write_text(str(os.getpid()))
        time.sleep(60)


def _publish(tmp: Path, final: Path) -> None:
    """Put the finished ``tmp`` at ``final``; the state a rerun would have resumed from goes."""
    _swap_into_place(tmp, final)
    shutil.rmtree(resume_folder(final), ignore_errors=True)


def _swap_into_place(tmp: Path, final: Path) -> None:
    """Put ``tmp`` at ``final`` so that ``final`` is, at every instant, either the previous
    artefact or the new one, whatever kills the run.

    An existing artefact is swapped with ``tmp`` in one atomic exchange (``tmp`` then holds the
    old one, removed here or, after a SIGKILL, by the next run). It keeps ``final`` a plain
    folder, unlike a versioned folder behind a symlink, which archivers, ``scp -r`` and target
    deploy scripts treat differently. Where the filesystem cannot exchange (NFS, old kernels),
    the old artefact is renamed aside first and put back on an interrupt, or by the next run
    after a SIGKILL (:func:`_clean_stale`).
    """
    if not final.exists():
        os.replace(tmp, final)
        return
    if _exchange(tmp, final):
        _pause_for_tests()
        shutil.rmtree(tmp, ignore_errors=True)
        return
    old = final.parent / f".{final.name}.old-{os.getpid()}"
    os.replace(final, old)
    try:
        _pause_for_tests()
        os.replace(tmp, final)
    except BaseException:
        os.replace(old, final)
        raise
    shutil.rmtree(old, ignore_errors=True)


def resume_folder(final: Path) -> Path:
    """Beside the artefact folder ``final``: the state an interrupted run of it resumes from."""
    return final.parent / f".{final.name}.resume"


def publish(tmp: Path, final: Path) -> None:
    """Put a folder finished elsewhere (a sweep's staging folder) at ``final``, as a run does."""
    with output_lock(final):
        _clean_stale(final)
        _publish(tmp, final)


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


def run_recipe(
    path: str | Path,
    data_root: Path | None = None,
    out_dir: Path | None = None,
    log: Log = print,
) -> Path:
    """Run the recipe at ``path``; returns the finished artefact folder."""
    recipe, recipe_sha = load_recipe(path)
    if data_root is not None:
        recipe.data.root = data_root.resolve()
    final = (out_dir or Path("artifacts")).resolve() / recipe.name
    with output_lock(final), sigterm_as_interrupt():
        _clean_stale(final)
        tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            _run(recipe, recipe_sha, tmp, log, resume_folder(final))
            _publish(tmp, final)
        except CmsnetError as exc:
            if exc.path is not None:
                raise
            # a step's own error (a budget not met, a split it cannot use): the recipe asked
            raise type(exc)(exc.message, path) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def load_model(ref: ModelRef) -> Checkpoint:
    """The recipe's reference network: a checkpoint, or Keras weights imported as import-keras does."""
    if ref.keras_weights is not None:
        from .keras_import import import_keras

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


def build_context(recipe: Recipe, workdir: Path, log: Log = print) -> StepContext:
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
class StepsDone:
    """What the recipe's steps left for the report: one record per step, and the conv MACs of
    the PyTorch network they produced (ONNX-level steps no longer change it), so a run that
    takes its FP32 export from elsewhere (a sweep's shared one) still reports them."""

    reports: list[dict[str, Any]]
    torch_macs: int


@dataclass
class Predictors:
    """The unmodified PyTorch network and the artefact, at the recipe's threads, side by side."""

    reference: TorchPredictor
    artifact: OrtPredictor

    @classmethod
    def of(cls, recipe: Recipe, reference: Any, artifact: Path) -> Predictors:
        lat = recipe.report.latency
        return cls(
            TorchPredictor(reference, name="pytorch", threads=lat.threads),
            OrtPredictor(artifact, threads=lat.threads, providers=lat.providers),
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


def run_steps(
    recipe: Recipe, ctx: StepContext, log: Log, done: StepsDone | None = None
) -> StepsDone:
    """Apply the recipe's steps in order; ``done``: the first ones already applied to ``ctx``."""
    step_reports = list(done.reports) if done else []
    for i, step in enumerate(recipe.steps):
        if i < len(step_reports):
            continue
        log(f"step {i + 1}/{len(recipe.steps)}: {step.name}")
        t0 = time.time()
        result = STEPS[step.name].apply(step.config, ctx)
        step_reports.append(
            {
                "name": step.name,
                "config": step.config.model_dump(mode="json"),
                "seconds": round(time.time() - t0, 3),
                "changed": result.summary,
                "checks": result.checks,
            }
        )
    macs = done.torch_macs if done else count_macs(ctx.model, ctx.input_size)  # type: ignore[arg-type]
    return StepsDone(step_reports, macs)


def model_facts(
    recipe: Recipe, recipe_sha: str, ctx: StepContext, steps: StepsDone, eval_frames: list[Frame]
) -> dict[str, Any]:
    """The report's first half: what was built, from what, on which data (and the artefact's
    fingerprints written into its metadata)."""
    reference, data, input_size = ctx.reference, ctx.data, ctx.input_size
    config = reference.config
    assert ctx.onnx_path is not None
    artifact = ctx.onnx_path
    fingerprints = _fingerprints(recipe, recipe_sha, ctx.model_meta)
    if recipe.target:
        fingerprints["target"] = recipe.target
    for path in {p for p in (artifact, ctx.float_onnx_path) if p is not None}:
        update_file(path, **fingerprints)
    reference_layers = layer_table(reference, input_size)  # type: ignore[arg-type]
    onnx_macs = conv_macs(ctx.float_onnx_path or artifact)
    return {
        "name": recipe.name,
        "recipe": recipe_as_dict(recipe),
        "recipe_sha256": recipe_sha,
        "artifact": artifact.name,
        "precision": ctx.precision,
        "data": {
            "source": data.source,
            "root": str(data.root) if recipe.data.root is not None else "built-in sample",
            "builtin_sample": recipe.data.root is None,
            "eval_split": recipe.data.eval_split,
            "eval_frames": [f.rel for f in eval_frames],
            "frames": data.counts(),
        },
        "model": {
            "arrangement": config.name,
            "config": config.model_dump(mode="json"),
            "checkpoint": str(recipe.model.source),
            "training": _training_summary(ctx.model_meta),
            "checkpoint_sha256": fingerprints["checkpoint"]["sha256"],
            **_provenance(ctx.model_meta),
            "params": count_params(reference),
            "params_keras": count_params_keras(reference),
            "macs": sum(r.macs for r in reference_layers),
            "macs_artifact_torch": steps.torch_macs,
            "macs_artifact_onnx": onnx_macs,
            "layers": [
                {"name": r.name, "kind": r.kind, "macs": r.macs, "params": r.params}
                for r in reference_layers
            ],
            "input_shape": [1, 3, *input_size],
        },
        "steps": steps.reports,
        "notes": ctx.notes,
        **({"target": target_facts(ctx)} if ctx.target else {}),
    }


def target_facts(ctx: StepContext) -> dict[str, Any]:
    """What the recipe's target gets (file, builder flags, cache) and the conformance check of
    that file against the target's support matrices; a file that would not import fails the run.
    The report says its latency is this machine's until the kit's numbers are ingested."""
    target = ctx.target
    assert target is not None and ctx.onnx_path is not None
    precision = ctx.precision
    float_name = ctx.float_onnx_path.name if ctx.float_onnx_path else None
    row = target.deployment(precision, ctx.onnx_path.name, float_name)  # type: ignore[arg-type]
    name = target.deployed_name(precision, ctx.onnx_path.name, float_name)  # type: ignore[arg-type]
    checked = conformance(ctx.workdir / name, target)
    if not checked["passed"]:
        raise CmsnetError(f"{name} {failure_line(checked)}")
    deployed = [name, *(["calibration.cache"] if row.cache else [])]
    ctx.notes.append(
        f"Built for target {target.name} ({target.description}): the board gets "
        f"{' + '.join(deployed)}"
        + (f", built with trtexec {' '.join(row.flags)}" if row.flags else "")
        + (
            f" ({ctx.onnx_path.name} is the stand-in whose accuracy this report measures)"
            if name != ctx.onnx_path.name
            else ""
        )
        + f"; it imports in {', '.join(g['generation'] for g in checked['generations'])}."
    )
    ctx.notes.append(
        "Latency in this report is this machine's (ONNX Runtime on its CPU), not the target's, "
        "until a kit result is ingested: cmsnet-export kit <this folder> --out KIT, run KIT/run.sh "
        "on the board, cmsnet-export ingest KIT, then compare with the bench JSON it writes."
    )
    return {
        "name": target.name,
        "description": target.description,
        "runtime": target.runtime,
        "precision": precision,
        "deploy": {"files": deployed, "flags": row.flags},
        "conformance": checked,
        "latency_measured_on": "this machine (until a kit result is ingested)",
    }


def measure_accuracy(
    recipe: Recipe,
    ctx: StepContext,
    predictors: Predictors,
    eval_frames: list[Frame],
    eval_images: np.ndarray,
    eval_labels: np.ndarray,
    report: dict[str, Any],
) -> dict[str, Any]:
    """The unmodified PyTorch model vs the artefact in ONNX Runtime, same frames; returns the
    evaluation results (report.html draws its examples from them)."""
    ref_predictor, art_predictor = predictors.reference, predictors.artifact
    graph_io = io_description(onnx.load(str(ctx.onnx_path), load_external_data=False))
    report["model"]["outputs"] = graph_io["outputs"]
    report["model"]["inputs"] = graph_io["inputs"]
    results = evaluate(
        {"reference": ref_predictor, "artifact": art_predictor},
        eval_frames,
        eval_images,
        eval_labels,
        ctx.class_names,
        keep_predictions=recipe.report.examples,
    )
    ref, art = results["reference"], results["artifact"]
    counts = Counts.of(
        eval_frames,
        {"reference": ref.frame_matrices, "artifact": art.frame_matrices},
        ctx.class_names,
        pixels=[lb.size for lb in eval_labels[: len(eval_frames)]],
        agree=art.frame_agreement,
    )
    iv = recipe.report.intervals
    report["accuracy"] = {
        "reference": ref.to_dict(),
        "artifact": art.to_dict(),
        "miou_drop_pp": miou_drop_pp(ref.overall.miou, art.overall.miou),
        "miou_headline_drop_pp": miou_drop_pp(ref.overall.miou_headline, art.overall.miou_headline),
        "per_condition_drop_pp": condition_drops(ref, art),
        "pixel_agreement": art.agreement,
        "intervals": paired_intervals(counts, iv.confidence, iv.resamples, iv.seed),
        # what compare needs to pair two reports: the per-sequence confusion matrices
        "bootstrap": counts.to_dict(),
    }
    report["verification"] = verification_record(
        art_predictor, eval_frames, eval_images, eval_labels, ctx.class_names
    )
    return results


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
    started = time.time()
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


def measure_latency(built: Built, predictors: Predictors, log: Log) -> None:
    """Latency, interleaved, same inputs and threads, until the recipe's stop rule holds; then
    the artefact's memory in a fresh process. Nothing else should run on the machine meanwhile.

    The speedup is the median of the blocks' reference/artefact ratios, with its interval
    (:class:`~cmsnet_export.bench.StopRule` says why); the means stay in the latency table.
    """
    report, lat = built.report, built.recipe.report.latency
    ref_predictor, art_predictor = predictors.reference, predictors.artifact
    rule = lat.stop
    log(
        "timing reference and artefact (interleaved), "
        + (
            f"until the speedup's {100 * rule.ci:g} % interval is within "
            f"±{100 * rule.rel_halfwidth:g} % "
            f"(at most {lat.iterations} runs of each)"
            if rule
            else f"{lat.iterations} runs of each"
        )
    )
    report["latency"] = {"artifact": {}, "reference": {}, "speedup": {}}
    for batch in lat.batches:
        if isinstance(art_predictor.batch_dim, int) and art_predictor.batch_dim != batch:
            report["notes"].append(f"batch {batch} not timed: the graph has a static batch of 1")
            continue
        frames_batch = np.stack([built.images[i % len(built.images)] for i in range(batch)])
        timed = time_interleaved(
            {
                "reference": (ref_predictor.raw, f"pytorch {torch.__version__} eager"),
                "artifact": (art_predictor.raw, art_predictor.runtime),
            },
            {
                "reference": ref_predictor.prepare(frames_batch),
                "artifact": art_predictor.prepare(frames_batch),
            },
            batch=batch,
            iterations=lat.iterations if batch == 1 else (lat.iterations_batched or lat.iterations),
            warmup=lat.warmup,
            threads=lat.threads,
            stop=lat.stop,
        )
        for who in ("artifact", "reference"):
            report["latency"][who][str(batch)] = timed.stats[who]
        report["latency"]["speedup"][str(batch)] = timed.speedups["artifact"]
    b1 = report["latency"]["speedup"].get("1")
    report["speedup"] = b1["estimate"] if b1 else None
    report["memory"] = {
        "runtime_mb": fresh_process_memory_mb(built.artifact, lat.providers, lat.threads),
        "peak_rss_mb": 0.0,
    }


def write_report(built: Built, seconds: float) -> None:
    """report.json (with the kept files' hashes), report.md and report.html into the folder."""
    report, workdir = built.report, built.workdir
    report["files"] = {
        p.name: {"bytes": p.stat().st_size, "sha256": sha256(p)} for p in sorted(workdir.iterdir())
    }
    report["artifact_sha256"] = report["files"][built.artifact.name]["sha256"]
    report["artifact_bytes"] = report["files"][built.artifact.name]["bytes"]
    report["environment"] = environment(built.recipe.report.latency.threads)
    report["seconds"] = round(seconds, 1)
    report["memory"]["peak_rss_mb"] = round(max(built.peak_rss_mb, peak_rss_mb()), 1)
    (workdir / "report.json").write_text(json.dumps(report, indent=2))
    write_markdown(report, workdir / "report.md")
    write_html(
        report, workdir / "report.html", examples=(built.images, built.labels, built.predictions)
    )


def time_and_write(built: Built, predictors: Predictors, log: Log) -> None:
    """The last phases, latency then the report; the run's seconds leave out any wait between
    :func:`build` and this (a sweep queues variants for the timing machine)."""
    started = time.time()
    measure_latency(built, predictors, log)
    write_report(built, built.seconds + time.time() - started)


def _run(recipe: Recipe, recipe_sha: str, workdir: Path, log: Log, resume: Path) -> None:
    built, predictors = build(recipe, recipe_sha, workdir, log, resume_dir=resume)
    time_and_write(built, predictors, log)


VERIFY_FRAMES = 4


def verification_record(
    predictor: OrtPredictor,
    frames: Sequence[Frame],
    images: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
) -> dict[str, Any]:
    """The artefact's scores on the first few eval frames, for ``cmsnet-export verify``."""
    n = min(VERIFY_FRAMES, len(frames))
    scored = evaluate(
        {"artifact": predictor}, frames[:n], images[:n], labels[:n], class_names, progress=False
    )
    s = scored["artifact"].overall
    return {"frames": [f.rel for f in frames[:n]], "miou": s.miou, "pacc": s.pacc}


def _fingerprints(recipe: Recipe, recipe_sha: str, meta: dict[str, Any]) -> dict[str, Any]:
    """Recipe and checkpoint fingerprints for the artefact's metadata (and the Keras source's,
    when the checkpoint was imported from one and its sidecar says so)."""
    checkpoint: dict[str, Any] = {"sha256": sha256(recipe.model.source)}
    source = meta.get("provenance") or {}
    if source.get("source_sha256"):
        checkpoint["source"] = {
            "path": str(source.get("source")),
            "sha256": source["source_sha256"],
            "format": source.get("format"),
        }
    return {"recipe": {"name": recipe.name, "sha256": recipe_sha}, "checkpoint": checkpoint}


def _training_summary(meta: dict[str, Any]) -> dict[str, Any]:
    """What the checkpoint's sidecar says about how it was trained (for traceability)."""
    return {k: meta.get(k) for k in ("seed", "epochs", "steps", "data") if k in meta}


def _provenance(meta: dict[str, Any]) -> dict[str, Any]:
    """Where imported weights came from (the layer map stays in the checkpoint's sidecar)."""
    if "provenance" not in meta:
        return {}
    return {"provenance": {k: v for k, v in meta["provenance"].items() if k != "layer_map"}}


def environment(threads: int) -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    packages: dict[str, str | None] = {}
    for name in (
        "cmsnet-export",
        "torch",
        "onnx",
        "onnxruntime",
        "onnxsim",
        "onnxconverter-common",
        "numpy",
        "opencv-python-headless",
    ):
        try:
            packages[name] = version(name)
        except PackageNotFoundError:
            packages[name] = None
    return {
        "packages": packages,
        **host_description(),
        "threads": threads,
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
