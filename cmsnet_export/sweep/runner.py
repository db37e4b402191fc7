"""A sweep's variants as Ray tasks: built in parallel, each timed alone on the node it was built on.

Each variant runs the pipeline's own phases (:func:`cmsnet_export.pipeline.build`, then
:func:`~cmsnet_export.pipeline.time_and_write`), so its folder and report are what a plain run
gives. The driver places every export and build on a node itself (Ray's node affinity), with the
CPUs of the recipe's ``threads``; a finished build is kept on the shared folder
(:mod:`.staged`) and timed on its node with every CPU of it, once nothing else of the sweep runs
there. No build starts on a node while a built variant waits for its timing there; the other
nodes go on building. Every task runs in a fresh worker process (``max_calls=1``), so a report's
peak RSS is its own and a finished task gives its memory back.
"""

from __future__ import annotations

import json
import os
import socket
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from ..errors import CmsnetError
from ..pipeline.accuracy import Predictors
from ..pipeline.build import Log, build, load_model
from ..pipeline.publish import publish, resume_folder
from ..pipeline.timing import time_and_write
from ..progress import progress_bar
from ..recipe import load_recipe
from . import staged
from .exports import build_export, cached, prefix_key, restorer
from .plan import SweepPlan, Variant, sweep_folder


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


@ray.remote(max_calls=1)
def build_task(
    recipe_path: str, folder: str, export: str, final: str, facts: dict[str, Any], log_path: str
) -> dict[str, Any]:
    os.environ["CMSNET_QUIET"] = "1"
    started, log = time.time(), _file_log(log_path)
    staging = Path(folder)
    staged.discard(staging)  # what a killed build left
    staged.work_folder(staging).mkdir(parents=True)
    try:
        recipe, sha = load_recipe(recipe_path)
        resume = resume_folder(Path(final))
        built, _ = build(
            recipe, sha, staged.work_folder(staging), log, restorer(Path(export), log), resume
        )
        phase = _phase("build", started)
        staged.save(built, staging, Path(recipe_path), {**facts, "phase": phase})
        return {"ok": True, "phase": phase}
    except Exception as exc:
        staged.discard(staging)
        error = _error(exc, recipe_path, log)
        return {"ok": False, "error": error, "phase": _phase("build", started)}


@ray.remote(max_calls=1)
def time_task(folder: str, final: str, log_path: str) -> dict[str, Any]:
    """Time the build kept in ``folder`` and publish it; a kill (driver gone, Ctrl-C) leaves the
    build in place for the next run, a failure removes it."""
    os.environ["CMSNET_QUIET"] = "1"
    started, log = time.time(), _file_log(log_path)
    try:
        built = staged.load(Path(folder))
        predictors = Predictors.of(
            built.recipe, load_model(built.recipe.model).model, built.artifact
        )
        time_and_write(built, predictors, log)
        phase = _phase("timing", started)
        publish(built.workdir, Path(final))
        staged.discard(Path(folder))
        return {"ok": True, "phase": phase}
    except Exception as exc:
        staged.discard(Path(folder))
        return {"ok": False, "error": _error(exc, final, log), "phase": _phase("timing", started)}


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
    """The driver: which task to start next and where, and what each finished task means."""

    def __init__(self, plan: SweepPlan, out: Path, max_parallel: int | None, log: Log) -> None:
        self.plan, self.out, self.log = plan, out, log
        self.logs = sweep_folder(out, plan.name) / "logs"
        self.cache = out / ".sweep"
        self.cpus = node_cpus()
        self.max_parallel = max_parallel or default_parallel(plan, self.cpus)
        self.outcomes = {v.name: Outcome(v.name) for v in plan.variants}
        self.exports: dict[str, dict[str, Any]] = {}
        self.waiting: deque[Variant] = deque()
        self.timing: dict[str, deque[Variant]] = {n: deque() for n in self.cpus}
        self.timing_busy: set[str] = set()
        self.load: dict[str, float] = dict.fromkeys(self.cpus, 0.0)  # CPUs our builds hold
        self.in_flight: dict[Any, tuple[str, Any, str, float]] = {}  # kind, what, node, CPUs

    def _log_path(self, name: str) -> str:
        return str(self.logs / f"{name}.log")

    def _staged(self, name: str) -> Path:
        return staged.staged_folder(self.cache, name)

    def plan_exports(self, todo: list[Variant]) -> None:
        """Group the variants by the FP32 export they need (each missing one is built once); a
        variant built by an earlier run that was stopped before its timing goes to be timed."""
        for v in todo:
            key = prefix_key(v.recipe)
            self.outcomes[v.name].export = key
            if self._resume(v, key):
                continue
            entry = self.exports.setdefault(key, {"key": key, "used_by": [], "status": None})
            entry["used_by"].append(v.name)
            if entry["status"] is None:
                record = cached(self.cache / "exports" / key)
                entry.update(status="cached" if record else "missing", record=record)
            self.waiting.append(v)

    def _resume(self, v: Variant, key: str) -> bool:
        """Queue ``v`` for timing if the shared folder holds its build from this recipe and export
        (on the node it was built on, if that is still in the cluster)."""
        record = staged.record(self._staged(v.name))
        if not record or (record.get("recipe_sha256"), record.get("export")) != (v.sha256, key):
            return False
        phase = record["phase"]
        node = phase["node"] if phase["node"] in self.cpus else min(self.cpus, key=self._queued)
        self.outcomes[v.name].phases.append({**phase, "earlier_run": True})
        self.outcomes[v.name].status = "waiting for timing"
        self.timing[node].append(v)
        self.log(f"{v.name}: built by an earlier run ({phase['host']}); timing it, not rebuilding")
        return True

    def _queued(self, node: str) -> int:
        return len(self.timing[node]) + (node in self.timing_busy)

    def _builds_running(self) -> int:
        return sum(kind in ("export", "build") for kind, *_ in self.in_flight.values())

    def _held(self, node: str) -> bool:
        """A built variant waits for its timing on ``node``, or is being timed there."""
        return bool(self.timing[node]) or node in self.timing_busy

    def _node_for(self, v: Variant) -> tuple[str, float] | None:
        """The least loaded node free to build ``v`` now, and the CPUs to ask for there."""
        if self._builds_running() >= self.max_parallel:
            return None
        threads = float(v.recipe.report.latency.threads)
        free = [
            (n, min(threads, cpus))  # a node smaller than threads builds alone, oversubscribed
            for n, cpus in self.cpus.items()
            if not self._held(n) and self.load[n] + min(threads, cpus) <= cpus
        ]
        return min(free, key=lambda f: (self.load[f[0]], f[0]), default=None)

    def _pinned(self, node: str, cpus: float) -> dict[str, Any]:
        strategy = NodeAffinitySchedulingStrategy(node, soft=False)
        return {"num_cpus": cpus, "scheduling_strategy": strategy}

    def _start(self, kind: str, v: Variant, entry: dict[str, Any], node: str, cpus: float) -> None:
        export = str(self.cache / "exports" / entry["key"])
        if kind == "export":
            ref = export_task.options(**self._pinned(node, cpus)).remote(
                str(v.path), export, v.name, self._log_path(v.name)
            )
            self.in_flight[ref] = ("export", entry["key"], node, cpus)
            entry["status"] = "building"
        else:
            facts = {"recipe_sha256": v.sha256, "export": entry["key"]}
            ref = build_task.options(**self._pinned(node, cpus)).remote(
                str(v.path),
                str(self._staged(v.name)),
                export,
                str(self.out / v.name),
                facts,
                self._log_path(v.name),
            )
            self.in_flight[ref] = ("build", v, node, cpus)
            self.outcomes[v.name].status = "building"
        self.load[node] += cpus

    def submit(self) -> None:
        """Start exports and builds (up to --max-parallel, each on a node with room), and the
        timing of a built variant on its node once nothing else of the sweep runs there.

        No build starts on a node while a built variant waits for its timing there: Ray hands
        freed CPUs to queued builds first (in the zoo run the first variant built waited 26
        minutes for its timing), so a sweep stopped early would have published almost nothing.
        Builds go on on the other nodes.
        """
        for _ in range(len(self.waiting)):
            v = self.waiting.popleft()
            entry = self.exports[self.outcomes[v.name].export or ""]
            if entry["status"] == "failed":
                self._fail(v.name, f"its FP32 export failed: {entry['error']}")
                continue
            self.waiting.append(v)
            if entry["status"] == "building":
                continue
            placed = self._node_for(v)
            if placed is not None:
                kind = "export" if entry["status"] == "missing" else "build"
                self._start(kind, v, entry, *placed)
                if kind == "build":
                    self.waiting.pop()
        for node, queue in self.timing.items():
            if queue and node not in self.timing_busy and not self.load[node]:
                v = queue.popleft()
                ref = time_task.options(**self._pinned(node, self.cpus[node])).remote(
                    str(self._staged(v.name)), str(self.out / v.name), self._log_path(v.name)
                )
                self.in_flight[ref] = ("timing", v, node, 0.0)
                self.timing_busy.add(node)
                self.outcomes[v.name].status = "timing"

    def _fail(self, name: str, error: str) -> None:
        self.outcomes[name].status, self.outcomes[name].error = "failed", error
        self.log(f"[red]{name} failed[/red]: {error}")

    def finished(self, ref: Any, result: dict[str, Any]) -> None:
        kind, what, node, cpus = self.in_flight.pop(ref)
        self.load[node] -= cpus
        if kind == "timing":
            self.timing_busy.discard(node)
        if kind == "export":
            entry = self.exports[what]
            entry.update(status="built" if result["ok"] else "failed", error=result.get("error"))
            entry.update(record=result.get("record"), phase=result.get("phase"))
            return
        outcome = self.outcomes[what.name]
        if result.get("phase"):  # a failed task's too: the report shows when it held the node
            outcome.phases.append(result["phase"])
        if not result["ok"]:
            self._fail(what.name, result["error"])
        elif kind == "build":
            self.timing[node].append(what)
            outcome.status = "waiting for timing"
        else:
            outcome.status = "finished"
            self.log(f"[green]{what.name} finished[/green] ({self.out / what.name})")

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
                running = sum(kind != "export" for kind, *_ in self.in_flight.values())
                bar.update(
                    task,
                    completed=sum(counts.values()),
                    info=f"{counts['finished']} done · {running} running · "
                    f"{counts['failed']} failed",
                )

    def interrupt(self) -> None:
        """Cancel what runs; a variant built but not yet timed stays on the shared folder."""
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
                staged.discard(run._staged(v.name))  # published by a run killed just after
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
