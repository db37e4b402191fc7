"""A built variant waiting for its timing, kept on the sweep's shared folder.

A build can take minutes to an hour (a prune and its fine-tune) and its timing waits until the
node is free; kept only in Ray's object store, a built variant would die with the driver. Here it
is a folder, ``OUT/.sweep/built/NAME/``: ``work/`` (the artefact folder as the build left it),
``frames.npz`` (the frames and labels timing and report.html use) and ``built.json`` (the report
so far, the recipe's and export's fingerprints, where and when it was built), written last, so a
folder without it is a build that did not finish. A rerun whose recipe and export match times it
without building it again. Plain JSON and arrays: nothing is unpickled from a folder on disk.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..pipeline.build import Built
from ..recipe import load_recipe

RECORD = "built.json"
FRAMES = "frames.npz"


def staged_folder(cache: Path, name: str) -> Path:
    """Where variant ``name``'s build waits (``cache``: the sweep's ``OUT/.sweep``)."""
    return cache / "built" / name


def work_folder(folder: Path) -> Path:
    """The artefact folder a build writes into (published as it is after its timing)."""
    return folder / "work"


def save(built: Built, folder: Path, recipe_path: Path, facts: dict[str, Any]) -> None:
    """Keep ``built`` (built in :func:`work_folder` of ``folder``) with ``facts`` for the driver
    (export key, recipe sha256, the build's phase); the record goes last, atomically."""
    assert built.workdir == work_folder(folder), built.workdir
    arrays = {"images": built.images, "labels": built.labels}
    arrays |= {f"predictions_{n}": np.stack(p) for n, p in built.predictions.items() if p}
    np.savez(folder / FRAMES, **arrays)  # type: ignore[arg-type]  # numpy's stub: str keys
    record = {
        **facts,
        "recipe": str(recipe_path),
        "artifact": built.artifact.name,
        "report": built.report,
        "seconds": built.seconds,
        "peak_rss_mb": built.peak_rss_mb,
        "predicted": sorted(n for n, p in built.predictions.items() if p),
        "files": sorted(f.name for f in built.workdir.iterdir()),
    }
    tmp = folder / f".{RECORD}.tmp"
    tmp.write_text(json.dumps(record), encoding="utf-8")
    os.replace(tmp, folder / RECORD)


def record(folder: Path) -> dict[str, Any] | None:
    """The finished build's record in ``folder``; None when there is none (or not whole)."""
    try:
        data = json.loads((folder / RECORD).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    artefact = work_folder(folder) / str(data.get("artifact"))
    return data if isinstance(data, dict) and artefact.is_file() else None


def load(folder: Path) -> Built:
    """The :class:`Built` kept in ``folder`` (its recipe read again from the recorded file)."""
    data = record(folder)
    if data is None:
        raise FileNotFoundError(f"no finished build in {folder}")
    recipe, sha = load_recipe(data["recipe"])
    if sha != data["recipe_sha256"]:
        raise ValueError(f"{data['recipe']} changed since it was built")
    with np.load(folder / FRAMES) as arrays:
        predictions = {n: list(arrays[f"predictions_{n}"]) for n in data["predicted"]}
        images, labels = arrays["images"], arrays["labels"]
    work = work_folder(folder)
    for stray in {p.name for p in work.iterdir()} - set(data["files"]):
        (work / stray).unlink()  # a report half-written by a timing that was killed
    return Built(
        recipe,
        work,
        work / data["artifact"],
        data["report"],
        predictions,
        images,
        labels,
        data["seconds"],
        data["peak_rss_mb"],
    )


def discard(folder: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)
