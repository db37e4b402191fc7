"""One recipe end to end, in three phases, each in its own module:

- :mod:`.build`: checkpoint → steps → artefact, its facts (:mod:`.facts`) and its accuracy
  against the unmodified network (:mod:`.accuracy`), the folder tidied: everything but latency;
- :mod:`.timing`: reference and artefact timed interleaved, then the report written;
- :mod:`.publish`: the folder swapped into place under a lock.

Everything is built in a hidden temporary folder beside the output and renamed into place only
when the report is complete, so an interrupted or failed run never leaves a folder that looks
like a finished artefact and never destroys the previous one. A sweep runs the same phases
(:mod:`cmsnet_export.sweep.runner`), possibly in other processes.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..errors import CmsnetError
from ..log_setup import print_plain
from ..recipe import Recipe, load_recipe
from .build import Log, build
from .publish import clean_stale, output_lock, put_in_place, resume_folder, sigterm_as_interrupt
from .timing import time_and_write


def run_recipe(
    path: str | Path,
    data_root: Path | None = None,
    out_dir: Path | None = None,
    log: Log = print_plain,
) -> Path:
    """Run the recipe at ``path``; returns the finished artefact folder."""
    recipe, recipe_sha = load_recipe(path)
    if data_root is not None:
        recipe.data.root = data_root.resolve()
    final = (out_dir or Path("artifacts")).resolve() / recipe.name
    with output_lock(final), sigterm_as_interrupt():
        clean_stale(final)
        tmp = final.parent / f".{final.name}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            _run(recipe, recipe_sha, tmp, log, resume_folder(final))
            put_in_place(tmp, final)
        except CmsnetError as exc:
            if exc.path is not None:
                raise
            # a step's own error (a budget not met, a split it cannot use): the recipe asked
            raise type(exc)(exc.message, path) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def _run(recipe: Recipe, recipe_sha: str, workdir: Path, log: Log, resume: Path) -> None:
    built, predictors = build(recipe, recipe_sha, workdir, log, resume_dir=resume)
    time_and_write(built, predictors, log)
