"""``cmsnet-export sweep``: many variants of a recipe on Ray, one Pareto report.

:mod:`.plan` expands and validates the sweep file, :mod:`.exports` keeps the FP32 exports
variants share, :mod:`.runner` runs the variants as Ray tasks, :mod:`.report` writes the result.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..log_setup import print_plain
from ..pipeline.build import Log
from ..pipeline.publish import output_lock, sigterm_as_interrupt
from ..report.compare import Constraints
from .plan import load_sweep, sweep_folder, write_recipes
from .report import export_lines, summarise, summary_lines, write
from .runner import run_variants


def run_sweep(
    sweep_file: Path,
    out: Path | None = None,
    address: str | None = None,
    max_parallel: int | None = None,
    constraints: Constraints | None = None,
    allow_mixed: bool = False,
    log: Log = print_plain,
    data: Path | None = None,
) -> dict[str, Any]:
    """Validate every variant, run the unfinished ones, write OUT/sweep-NAME/sweep.{json,md,html}.

    ``data``: the Kamino root of every variant (a recipe run's ``--data``)."""
    out = (out or Path("artifacts")).resolve()
    plan = load_sweep(Path(sweep_file), out, data)
    folder = sweep_folder(out, plan.name)
    with output_lock(folder), sigterm_as_interrupt():
        write_recipes(plan)
        run = run_variants(plan, out, address, max_parallel, log)
        summary = summarise(plan, run, out, constraints or Constraints(), allow_mixed)
        write(summary, folder)
    for line in export_lines(summary):
        log(line)
    return summary


__all__ = ["load_sweep", "run_sweep", "summary_lines"]
