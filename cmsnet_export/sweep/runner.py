"""A sweep's variants as Ray tasks: built in parallel, then timed one at a time per node.

Each variant runs the pipeline's own phases (:func:`cmsnet_export.pipeline.build`, then
:func:`~cmsnet_export.pipeline.time_and_write`), so its folder and report are what a plain run
gives. Building asks Ray for the CPUs of the recipe's ``threads``; timing asks for every CPU of
the node the variant was built on (pinned there), so Ray starts it only when nothing else of the
sweep runs on that node and starts nothing else there until it ends: latency is never measured
beside other work. Every task runs in a fresh worker process (``max_calls=1``), so a report's peak
RSS is its own and a finished task gives its memory back.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from ..errors import CmsnetError
from ..pipeline import (
    Built,
    Predictors,
    build,
    load_model,
    publish,
    resume_folder,
    time_and_write,
)
from ..progress import progress_bar
from ..recipe import load_recipe
from .exports import build_export, cached, prefix_key, restorer
from .plan import SweepPlan, Variant, sweep_folder

Log = Callable[[str], None]


def _file_log(path: str) -> Log:
    def log(line: str) -> None:
        with open(path, "a", encoding="utf-8") as f:
            f.write(line + "\n")

    return log


def _phase(name: str, started: float) -> dict[str, Any]:
    node = ray.get_runtime_context().get_node_id()
    return {
        "phase": name,
        "node": node,
        "host": socket.gethostname(),
        "start": started,
        "end": time.time(),
    }


def _error(exc: BaseException, where: str, log: Log) -> str:
    """One line for the sweep report (a bug's traceback goes to the variant's log)."""
    if isinstance(exc, CmsnetError):
        return str(exc) if exc.path else f"{where}: {exc.message}"
    log(traceback.format_exc())
    return f"{where}: {type(exc).__name__}: {exc}"


@ray.remote(max_calls=1)
def export_task(recipe_path: str, folder: str, built_for: str, log_path: str) -> dict[str, Any]:
    os.environ["CMSNET_QUIET"] = "1"
    started, log = time.time(), _file_log(log_path)
    try:
        recipe, _ = load_recipe(recipe_path)
        record = build_export(recipe, Path(folder), built_for, log)
        return {"ok": True, "record": record, "phase": _phase("export", started)}
    except Exception as exc:
        return {
            "ok": False,
            "error": _error(exc, recipe_path, log),
            "phase": _phase("export", started),
        }


@ray.remote(max_calls=1, num_returns=2)
def build_task(
    recipe_path: str, staging: str, export: str, final: str, log_path: str
) -> tuple[dict[str, Any], Built | None]:
    os.environ["CMSNET_QUIET"] = "1"
    started, log = time.time(), _file_log(log_path)
    workdir = Path(staging)
    shutil.rmtree(workdir, ignore_errors=True)
    workdir.mkdir(parents=True)
    try:
        recipe, sha = load_recipe(recipe_path)
        resume = resume_folder(Path(final))
        built, _ = build(recipe, sha, workdir, log, restorer(Path(export), log), resume)
        return {"ok": True, "phase": _phase("build", started)}, built
    except Exception as exc:
        shutil.rmtree(workdir, ignore_errors=True)
        error = _error(exc, recipe_path, log)
        return {"ok": False, "error": error, "phase": _phase("build", started)}, None


@ray.remote(max_calls=1)
def time_task(built: Built, final: str, log_path: str) -> dict[str, Any]:
    os.environ["CMSNET_QUIET"] = "1"
    started, log = time.time(), _file_log(log_path)
    try:
        predictors = Predictors.of(
            built.recipe, load_model(built.recipe.model).model, built.artifact
        )
        time_and_write(built, predictors, log)
        phase = _phase("timing", started)
        publish(built.workdir, Path(final))
        return {"ok": True, "phase": phase}
    except Exception as exc:
        return {"ok": False, "error": _error(exc, final, log), "phase": _phase("timing", started)}
    finally:
        shutil.rmtree(built.workdir, ignore_errors=True)


@dataclass
class Outcome:
    """What became of one variant (``status``: finished, skipped, failed, interrupted)."""

    name: str
    status: str = "waiting"
    error: str | None = None
    export: str | None = None
    phases: list[dict[str, Any]] = field(default_factory=list)


def finished_before(variant: Variant, final: Path) -> bool:
    """A rerun skips a variant whose published report was made from this very recipe file."""
    try:
        report = json.loads((final / "report.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return bool(
        report.get("recipe_sha256") == variant.sha256
        and (final / str(report.get("artifact"))).is_file()
    )


def connect(address: str | None) -> bool:
    """Local Ray with this machine's CPUs, or the cluster at ``address``; True if started here."""
    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    return True


def node_cpus() -> dict[str, float]:
    return {n["NodeID"]: n["Resources"].get("CPU", 1.0) for n in ray.nodes() if n["Alive"]}


def default_parallel(plan: SweepPlan, cpus: dict[str, float]) -> int:
    """As many builds as the cluster's CPUs run at once: one more would only queue inside Ray,
    ahead of the timings the driver holds builds back for."""
    threads = max(v.recipe.report.latency.threads for v in plan.variants)
    return max(1, int(sum(cpus.values()) // threads))


class SweepRun:
    """The driver: which task to start next, and what each finished task means."""

    def __init__(self, plan: SweepPlan, out: Path, max_parallel: int | None, log: Log) -> None:
        self.plan, self.out, self.log = plan, out, log
        self.logs = sweep_folder(out, plan.name) / "logs"
        self.cache = out / ".sweep"
        self.cpus = node_cpus()
        self.max_parallel = max_parallel or default_parallel(plan, self.cpus)
        self.outcomes = {v.name: Outcome(v.name) for v in plan.variants}
        self.exports: dict[str, dict[str, Any]] = {}
        self.waiting: deque[Variant] = deque()
        self.timing: dict[str, deque[tuple[Variant, Any]]] = {}
        self.timing_busy: set[str] = set()
        self.in_flight: dict[Any, tuple[str, Any]] = {}
        self.staging = self.cache / "staging" / str(os.getpid())
        for stale in (self.cache / "staging").glob("*"):  # left by a killed sweep
            if stale.name.isdigit() and not Path(f"/proc/{stale.name}").exists():
                shutil.rmtree(stale, ignore_errors=True)

    def _log_path(self, name: str) -> str:
        return str(self.logs / f"{name}.log")

    def plan_exports(self, todo: list[Variant]) -> None:
        """Group the variants by the FP32 export they need (each missing one is built once)."""
        for v in todo:
            key = prefix_key(v.recipe)
            self.outcomes[v.name].export = key
            entry = self.exports.setdefault(key, {"key": key, "used_by": [], "status": None})
            entry["used_by"].append(v.name)
            if entry["status"] is None:
                record = cached(self.cache / "exports" / key)
                entry.update(status="cached" if record else "missing", record=record)
            self.waiting.append(v)

    def _start_export(self, v: Variant, entry: dict[str, Any]) -> None:
        ref = export_task.options(num_cpus=v.recipe.report.latency.threads).remote(
            str(v.path), str(self.cache / "exports" / entry["key"]), v.name, self._log_path(v.name)
        )
        self.in_flight[ref] = ("export", entry["key"])
        entry["status"] = "building"

    def _builds_running(self) -> int:
        return sum(kind in ("export", "build") for kind, _ in self.in_flight.values())

    def submit(self) -> None:
        """Start exports and builds (up to --max-parallel), and one timing per node.

        Nothing new is built while a built variant waits for its timing: Ray hands freed CPUs
        to queued builds first (in the zoo run the first variant built waited 26 minutes for
        its timing), so a sweep stopped early would have published almost nothing. On a
        cluster this holds builds on every node back, not only on the waiting variant's.
        """
        hold = any(self.timing.values())
        for _ in range(len(self.waiting)):
            v = self.waiting.popleft()
            entry = self.exports[self.outcomes[v.name].export or ""]
            busy = hold or self._builds_running() >= self.max_parallel
            if entry["status"] == "failed":
                self._fail(v.name, f"its FP32 export failed: {entry['error']}")
            elif entry["status"] == "missing" and not busy:
                self._start_export(v, entry)
                self.waiting.append(v)
            elif entry["status"] in ("missing", "building") or busy:
                self.waiting.append(v)
            else:
                refs = build_task.options(num_cpus=v.recipe.report.latency.threads).remote(
                    str(v.path),
                    str(self.staging / v.name),
                    str(self.cache / "exports" / entry["key"]),
                    str(self.out / v.name),
                    self._log_path(v.name),
                )
                meta, built = cast(list[Any], refs)  # num_returns=2: a list of two refs
                self.in_flight[meta] = ("build", (v, built))
                self.outcomes[v.name].status = "building"
        for node, queue in self.timing.items():
            if queue and node not in self.timing_busy:
                v, built = queue.popleft()
                ref = time_task.options(
                    num_cpus=self.cpus.get(node, 1.0),
                    scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False),
                ).remote(built, str(self.out / v.name), self._log_path(v.name))
                self.in_flight[ref] = ("timing", (v, node))
                self.timing_busy.add(node)
                self.outcomes[v.name].status = "timing"

    def _fail(self, name: str, error: str) -> None:
        self.outcomes[name].status, self.outcomes[name].error = "failed", error
        self.log(f"[red]{name} failed[/red]: {error}")

    def finished(self, ref: Any, result: dict[str, Any]) -> None:
        kind, what = self.in_flight.pop(ref)
        if kind == "export":
            entry = self.exports[what]
            entry.update(status="built" if result["ok"] else "failed", error=result.get("error"))
            entry.update(record=result.get("record"), phase=result.get("phase"))
            return
        v, extra = what
        outcome = self.outcomes[v.name]
        if result.get("phase"):  # a failed task's too: the report shows when it held the node
            outcome.phases.append(result["phase"])
        if not result["ok"]:
            self.timing_busy.discard(extra if kind == "timing" else "")
            self._fail(v.name, result["error"])
            return
        if kind == "build":
            node = result["phase"]["node"]
            self.timing.setdefault(node, deque()).append((v, extra))
            outcome.status = "waiting for timing"
        else:
            self.timing_busy.discard(extra)
            outcome.status = "finished"
            self.log(f"[green]{v.name} finished[/green] ({self.out / v.name})")

    def loop(self) -> None:
        """Run until every variant is finished or failed, with a done/running/failed display."""
        todo = [o for o in self.outcomes.values() if o.status != "skipped"]
        with progress_bar() as bar:
            task = bar.add_task(f"sweep {self.plan.name}", total=len(todo), info="")
            while self.in_flight or self.waiting or any(self.timing.values()):
                self.submit()
                if not self.in_flight:  # every waiting variant failed with its export
                    continue
                ready, _ = ray.wait(list(self.in_flight), num_returns=1)
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayError as exc:  # a worker killed (out of memory, …)
                    result = {"ok": False, "error": f"Ray: {type(exc).__name__}: {exc}"}
                self.finished(ready[0], result)
                counts = {s: sum(o.status == s for o in todo) for s in ("finished", "failed")}
                running = sum(kind != "export" for kind, _ in self.in_flight.values())
                bar.update(
                    task,
                    completed=sum(counts.values()),
                    info=f"{counts['finished']} done · {running} running · "
                    f"{counts['failed']} failed",
                )

    def interrupt(self) -> None:
        for ref in list(self.in_flight):
            ray.cancel(ref, force=True)
        for outcome in self.outcomes.values():
            if outcome.status not in ("finished", "failed", "skipped"):
                outcome.status = "interrupted"


def run_variants(
    plan: SweepPlan, out: Path, address: str | None, max_parallel: int | None, log: Log
) -> SweepRun:
    """Skip the variants finished before, run the others on Ray; returns what became of each."""
    started_here = connect(address)
    try:
        run = SweepRun(plan, out, max_parallel, log)
        run.logs.mkdir(parents=True, exist_ok=True)
        todo = []
        for v in plan.variants:
            if finished_before(v, out / v.name):
                run.outcomes[v.name].status = "skipped"
                log(f"{v.name}: finished before from the same recipe (sha256 {v.sha256[:12]}…)")
            else:
                (run.logs / f"{v.name}.log").unlink(missing_ok=True)
                todo.append(v)
        run.plan_exports(todo)
        try:
            run.loop()
        except KeyboardInterrupt:
            run.interrupt()
            log("interrupted: finished variants stay published; rerun to resume the others")
            raise
        return run
    finally:
        if started_here:
            ray.shutdown()
