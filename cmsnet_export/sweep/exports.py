"""The FP32 export several variants share, built once and reused.

Variants that differ only after the ``export`` step (quantization settings, FP16, …) would each
rebuild the same ONNX file, and the PyTorch-level steps before it (a prune and its fine-tune) can
take far longer than the rest. An export is keyed by what produced it: the checkpoint's sha256,
the steps up to the export with their configs, the data, seed and threads those steps see, and
the package version; its folder holds the files and what the steps reported, so a variant that
reuses it writes the same artefact bytes and the same step records as if it had built it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..artefact_metadata import package_version
from ..bench import sha256
from ..data.synth import GENERATOR_VERSION
from ..pipeline.build import Log, build_context, run_steps
from ..pipeline.facts import StepsDone
from ..recipe import Recipe
from ..steps.base import StepContext

RECORD = "export.json"


def _export_index(recipe: Recipe) -> int:
    return next(i for i, s in enumerate(recipe.steps) if s.name == "export")


def prefix_key(recipe: Recipe) -> str:
    """What the FP32 export depends on, hashed (the recipe's name and ONNX-level steps aside)."""
    at = _export_index(recipe)
    payload = {
        "checkpoint_sha256": sha256(recipe.model.source),
        "model": recipe.model.model_dump(mode="json", exclude={"checkpoint", "keras_weights"}),
        "data": recipe.data.model_dump(mode="json"),
        # the built-in sample is defined by its generator too, not only by its frames and seed
        "sample_generator": GENERATOR_VERSION if recipe.data.root is None else None,
        "seed": recipe.seed,
        "threads": recipe.report.latency.threads,
        "steps": [{s.name: s.config.model_dump(mode="json")} for s in recipe.steps[: at + 1]],
        "package_version": package_version(),
    }
    text = json.dumps(payload, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cached(folder: Path) -> dict[str, Any] | None:
    """The record of a finished export in ``folder`` (None if there is none)."""
    try:
        return json.loads((folder / RECORD).read_text())  # type: ignore[no-any-return]
    except (OSError, json.JSONDecodeError):
        return None


def build_export(recipe: Recipe, folder: Path, built_for: str, log: Log) -> dict[str, Any]:
    """Run the recipe's steps up to its export into ``folder`` (renamed into place when done)."""
    started = time.time()
    at = _export_index(recipe)
    prefix = recipe.model_copy(update={"steps": recipe.steps[: at + 1]})
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        ctx = build_context(prefix, tmp, log)
        done = run_steps(prefix, ctx, log)
        assert ctx.onnx_path is not None
        record = {
            "key": folder.name,
            "built_for": built_for,
            "seconds": round(time.time() - started, 1),
            "steps": done.reports,
            "torch_macs": done.torch_macs,
            "notes": ctx.notes,
            "onnx_path": ctx.onnx_path.name,
            "float_onnx_path": ctx.float_onnx_path.name if ctx.float_onnx_path else None,
            "extra_files": {k: p.name for k, p in ctx.extra_files.items()},
            "precision": ctx.precision,
        }
        (tmp / RECORD).write_text(json.dumps(record, indent=2))
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return record


def restorer(folder: Path, log: Log) -> Callable[[StepContext], StepsDone]:
    """A ``restore`` for :func:`cmsnet_export.pipeline.build`: copies the export's files into the
    variant's folder and puts the context where the export step left it."""

    def restore(ctx: StepContext) -> StepsDone:
        record = cached(folder)
        assert record is not None, folder
        for p in folder.iterdir():
            if p.name != RECORD:
                shutil.copyfile(p, ctx.workdir / p.name)
        ctx.onnx_path = ctx.workdir / record["onnx_path"]
        if record["float_onnx_path"]:
            ctx.float_onnx_path = ctx.workdir / record["float_onnx_path"]
        ctx.extra_files.update({k: ctx.workdir / n for k, n in record["extra_files"].items()})
        ctx.precision = record["precision"]
        n = len(record["steps"])
        ctx.notes.extend(record["notes"])
        ctx.notes.append(
            f"steps 1–{n} reused from the sweep's shared FP32 export {record['key']} "
            f"(built for {record['built_for']} in {record['seconds']} s)"
        )
        log(f"steps 1–{n}: reused the shared FP32 export {record['key']}")
        return StepsDone(record["steps"], record["torch_macs"])

    return restore
