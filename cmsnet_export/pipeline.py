"""One recipe end to end: checkpoint → steps → artefact → evaluation → timing → report.

Everything is built in a hidden temporary folder beside the output and renamed into place only
when the report is complete, under a lock, so an interrupted or failed run never leaves a folder
that looks like a finished artefact and never destroys the previous one.
"""

from __future__ import annotations

import copy
import datetime as dt
import fcntl
import json
import os
import shutil
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from .bench import cpu_name, fresh_process_memory_mb, sha256
from .checkpoint import load_checkpoint
from .data.kamino import Frame, load_frames
from .data.sample import builtin_sample, resolve_data
from .errors import CmsnetError, RecipeError
from .evaluate import evaluate
from .latency import peak_rss_mb, time_interleaved
from .metrics import ConfusionMatrix, scores
from .models import arrangement, count_macs, count_params, count_params_keras, layer_table
from .onnx_graph import conv_macs, io_description
from .recipe import Recipe, load_recipe, recipe_as_dict
from .report.markdown import write_markdown
from .runtimes import OrtPredictor, TorchPredictor
from .steps import STEPS, StepContext

Log = Callable[[str], None]


@contextmanager
def output_lock(final: Path) -> Iterator[None]:
    """One writer per output folder: a second run fails clearly instead of corrupting the first."""
    final.parent.mkdir(parents=True, exist_ok=True)
    lock_path = final.parent / f".{final.name}.lock"
    with open(lock_path, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "another process"
            raise CmsnetError(
                f"another run ({holder}) is writing this output; try again later", final
            ) from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()}")
        lock.flush()
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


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
    """Remove temporary folders left by runs that were killed (SIGKILL leaves no chance to clean)."""
    for stale in final.parent.glob(f".{final.name}.tmp-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            shutil.rmtree(stale, ignore_errors=True)


def _publish(tmp: Path, final: Path) -> None:
    old = final.parent / f".{final.name}.old-{os.getpid()}"
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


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
            _run(recipe, recipe_sha, tmp, log)
            _publish(tmp, final)
        except RecipeError as exc:
            if exc.path is not None:
                raise
            raise RecipeError(exc.message, path) from None  # a step's refusal names the recipe
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def build_context(recipe: Recipe, workdir: Path, log: Log = print) -> StepContext:
    """Checkpoint, data and eval frames of a recipe, ready for its steps (benchmarks use it too)."""
    checkpoint = load_checkpoint(
        recipe.model.checkpoint, allow_pickle=recipe.model.allow_legacy_checkpoint
    )
    if (
        recipe.model.arrangement
        and checkpoint.config.name != arrangement(recipe.model.arrangement).name
    ):
        raise CmsnetError(
            f"checkpoint holds {checkpoint.config.name}, but the recipe's model.arrangement is "
            f"{recipe.model.arrangement}",
            recipe.model.checkpoint,
        )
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
    )


def _run(recipe: Recipe, recipe_sha: str, workdir: Path, log: Log) -> None:
    started = time.time()
    ctx = build_context(recipe, workdir, log)
    reference, data, input_size = ctx.reference, ctx.data, ctx.input_size
    eval_frames, eval_images, eval_labels = ctx.load(ctx.eval_frames)
    config = reference.config
    step_reports = []
    for i, step in enumerate(recipe.steps):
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
    assert ctx.onnx_path is not None
    artifact = ctx.onnx_path
    torch_model_macs = count_macs(ctx.model, input_size)  # type: ignore[arg-type]
    reference_layers = layer_table(reference, input_size)  # type: ignore[arg-type]
    onnx_macs = conv_macs(ctx.float_onnx_path or artifact)
    report: dict[str, Any] = {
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
            "checkpoint": str(recipe.model.checkpoint),
            "training": _training_summary(recipe.model.checkpoint),
            "checkpoint_sha256": sha256(recipe.model.checkpoint),
            "params": count_params(reference),
            "params_keras": count_params_keras(reference),
            "macs": sum(r.macs for r in reference_layers),
            "macs_artifact_torch": torch_model_macs,
            "macs_artifact_onnx": onnx_macs,
            "layers": [
                {"name": r.name, "kind": r.kind, "macs": r.macs, "params": r.params}
                for r in reference_layers
            ],
            "input_shape": [1, 3, *input_size],
        },
        "steps": step_reports,
        "notes": ctx.notes,
    }
    # --- accuracy: the unmodified PyTorch model vs the artefact in ONNX Runtime, same frames
    lat = recipe.report.latency
    ref_predictor = TorchPredictor(reference, name="pytorch", threads=lat.threads)
    art_predictor = OrtPredictor(artifact, threads=lat.threads, providers=lat.providers)
    graph_io = io_description(__import__("onnx").load(str(artifact), load_external_data=False))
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
    report["accuracy"] = {
        "reference": ref.to_dict(),
        "artifact": art.to_dict(),
        "miou_drop_pp": _drop(ref.overall.miou, art.overall.miou),
        "miou_headline_drop_pp": _drop(ref.overall.miou_headline, art.overall.miou_headline),
        "per_condition_drop_pp": {
            tag: _drop(ref.per_condition[tag].miou, art.per_condition[tag].miou)
            for tag in ref.per_condition
        },
        "pixel_agreement": art.agreement,
    }
    report["verification"] = verification_record(
        art_predictor, eval_frames, eval_images, eval_labels, ctx.class_names
    )
    # --- latency, interleaved, same inputs and threads
    log("timing reference and artefact (interleaved)")
    report["latency"] = {"artifact": {}, "reference": {}}
    runtime_name = f"onnxruntime {__import__('onnxruntime').__version__} " + ",".join(
        art_predictor.session.get_providers()
    )
    import torch

    for batch in lat.batches:
        if isinstance(art_predictor.batch_dim, int) and art_predictor.batch_dim != batch:
            report["notes"].append(f"batch {batch} not timed: the graph has a static batch of 1")
            continue
        frames_batch = np.stack([eval_images[i % len(eval_images)] for i in range(batch)])
        timed = time_interleaved(
            {
                "reference": (ref_predictor.raw, f"pytorch {torch.__version__} eager"),
                "artifact": (art_predictor.raw, runtime_name),
            },
            {
                "reference": ref_predictor.prepare(frames_batch),
                "artifact": art_predictor.prepare(frames_batch),
            },
            batch=batch,
            iterations=lat.iterations if batch == 1 else (lat.iterations_batched or lat.iterations),
            warmup=lat.warmup,
            threads=lat.threads,
        )
        report["latency"]["artifact"][str(batch)] = timed["artifact"]
        report["latency"]["reference"][str(batch)] = timed["reference"]
    b1 = report["latency"]["artifact"].get("1")
    report["speedup"] = (
        report["latency"]["reference"]["1"]["mean_ms"] / b1["mean_ms"] if b1 else None
    )
    report["memory"] = {
        "runtime_mb": fresh_process_memory_mb(artifact, lat.providers, lat.threads),
        "peak_rss_mb": 0.0,
    }
    # --- files: keep the artefact, the FP32 export and what steps registered; drop intermediates
    keep = {artifact.name, *(p.name for p in ctx.extra_files.values())}
    if ctx.float_onnx_path is not None:
        keep.add(ctx.float_onnx_path.name)
    for p in workdir.iterdir():
        if p.name not in keep:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    report["files"] = {
        p.name: {"bytes": p.stat().st_size, "sha256": sha256(p)} for p in sorted(workdir.iterdir())
    }
    report["artifact_sha256"] = report["files"][artifact.name]["sha256"]
    report["artifact_bytes"] = report["files"][artifact.name]["bytes"]
    report["environment"] = environment(lat.threads)
    report["seconds"] = round(time.time() - started, 1)
    report["memory"]["peak_rss_mb"] = round(peak_rss_mb(), 1)
    (workdir / "report.json").write_text(json.dumps(report, indent=2))
    write_markdown(report, workdir / "report.md")
    _write_html(report, results, eval_images, eval_labels, workdir)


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
    cm = ConfusionMatrix(len(class_names))
    for i in range(n):
        cm.update(labels[i], predictor(images[i : i + 1])[0])
    s = scores(cm, class_names)
    return {"frames": [f.rel for f in frames[:n]], "miou": s.miou, "pacc": s.pacc}


def _write_html(
    report: dict[str, Any], results: Any, images: np.ndarray, labels: np.ndarray, workdir: Path
) -> None:
    from .report.html import write_html

    write_html(report, workdir / "report.html", examples=(images, labels, results))


def _training_summary(checkpoint: Path) -> dict[str, Any]:
    """What the checkpoint's sidecar says about how it was trained (for traceability)."""
    sidecar = checkpoint.with_suffix(".json")
    if not sidecar.is_file():
        return {}
    meta = json.loads(sidecar.read_text())
    return {k: meta.get(k) for k in ("seed", "epochs", "steps", "data") if k in meta}


def _drop(reference: float | None, artifact: float | None) -> float | None:
    if reference is None or artifact is None:
        return None
    return 100.0 * (reference - artifact)


def environment(threads: int) -> dict[str, Any]:
    from importlib.metadata import PackageNotFoundError, version

    packages = {}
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
    import platform

    return {
        "packages": packages,
        "python": platform.python_version(),
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "threads": threads,
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
    }
