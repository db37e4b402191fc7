"""The sweep's own report: what became of each variant, what was shared, and the comparison.

The table, the Pareto front and the pick are :mod:`cmsnet_export.report.compare`'s, run on the
finished variants' report.json files, so a sweep's answer is the one ``cmsnet-export compare``
gives on the same folders. Written as sweep.json (for tools), sweep.md and sweep.html (with the
Pareto plot, one marker per precision; also pareto.svg beside them for the Markdown).
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..errors import CmsnetError
from ..report import plots
from ..report.compare import Constraints, compare
from ..report.html import compare_table_rows, esc, figure_html, page, table_html
from ..report.markdown import render_compare_markdown, table
from .plan import SweepPlan, sweep_folder
from .runner import SweepRun


def _exports(run: SweepRun) -> list[dict[str, Any]]:
    out = []
    for key, entry in run.exports.items():
        record = entry.get("record") or {}
        built_here = entry["status"] == "built"
        out.append(
            {
                "key": key,
                "status": entry["status"],
                "built_for": record.get("built_for"),
                "seconds": record.get("seconds"),
                "used_by": entry["used_by"],
                "reused_by": [
                    n for n in entry["used_by"] if not built_here or n != record.get("built_for")
                ],
                "phase": entry.get("phase"),
                "error": entry.get("error"),
            }
        )
    return out


def _comparison(paths: list[Path], constraints: Constraints, allow_mixed: bool) -> dict[str, Any]:
    if not paths:
        return {"error": "no variant has finished, so there is nothing to compare"}
    try:
        return compare(paths, constraints, "fps", allow_mixed)
    except CmsnetError as exc:
        return {"error": str(exc)}


def summarise(
    plan: SweepPlan,
    run: SweepRun,
    out: Path,
    constraints: Constraints,
    allow_mixed: bool,
) -> dict[str, Any]:
    """sweep.json's content."""
    variants: list[dict[str, Any]] = []
    for v in plan.variants:
        o = run.outcomes[v.name]
        variants.append(
            {
                "name": v.name,
                "labels": v.labels,
                "recipe": str(v.path),
                "recipe_sha256": v.sha256,
                "status": o.status,
                "error": o.error,
                "export": o.export,
                "phases": o.phases,
                "folder": str(out / v.name),
            }
        )
    done = [
        out / v["name"] / "report.json" for v in variants if v["status"] in ("finished", "skipped")
    ]
    return {
        "kind": "cmsnet-sweep",
        "name": plan.name,
        "sweep_file": str(plan.path),
        "sweep_sha256": plan.sha256,
        "folder": str(sweep_folder(out, plan.name)),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "constraints": asdict(constraints),
        "nodes": [{"id": node, "cpus": cpus} for node, cpus in run.cpus.items()],
        "counts": {
            s: sum(v["status"] == s for v in variants)
            for s in ("finished", "skipped", "failed", "interrupted")
        },
        "variants": variants,
        "exports": _exports(run),
        "compare": _comparison(done, constraints, allow_mixed),
    }


def _clock(t: float | None) -> str:
    return "–" if t is None else dt.datetime.fromtimestamp(t, dt.timezone.utc).strftime("%H:%M:%S")


def status_rows(summary: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """One row per variant: status, export, where and when it was built and timed, error."""
    header = [
        "variant",
        "status",
        "FP32 export",
        "build (UTC)",
        "timing (UTC)",
        "built and timed on",
        "error",
    ]
    rows = []
    for v in summary["variants"]:
        phases = {p["phase"]: p for p in v["phases"]}
        spans = [
            f"{_clock(p['start'])}–{_clock(p['end'])}"
            + (" (earlier run)" if p.get("earlier_run") else "")
            if (p := phases.get(k))
            else "–"
            for k in ("build", "timing")
        ]
        nodes = [f"{p['host']} (node {p['node'][:8]})" for p in phases.values()]
        where = " → ".join(dict.fromkeys(nodes))  # once when timed where it was built
        rows.append(
            [v["name"], v["status"], v["export"] or "–", *spans, where or "–", v["error"] or ""]
        )
    return header, rows


def export_lines(summary: dict[str, Any]) -> list[str]:
    lines = []
    for e in summary["exports"]:
        how = {
            "built": f"built for {e['built_for']} ({e['seconds']} s)",
            "cached": "from an earlier run",
        }
        lines.append(
            f"FP32 export {e['key']}: {how.get(e['status'], e['status'])}; reused by "
            f"{', '.join(e['reused_by']) or 'no other variant'}"
            + (f"; error: {e['error']}" if e.get("error") else "")
        )
    return lines


def _pareto(rows: list[dict[str, Any]]) -> Any:
    return plots.pareto_scatter(
        [
            {
                "name": r["name"],
                "fps": r.get("fps_1"),
                "miou": r.get("miou"),
                "pareto": r.get("pareto"),
                "precision": r.get("precision") or "?",
            }
            for r in rows
        ]
    )


def render_md(summary: dict[str, Any]) -> str:
    c = summary["counts"]
    out = [
        f"# Sweep {summary['name']}",
        "",
        f"{c['finished']} finished, {c['skipped']} finished before "
        f"(skipped), {c['failed']} failed, {c['interrupted']} interrupted.",
        "",
    ]
    header, rows = status_rows(summary)
    out += [table(header, rows), "", *[f"- {line}" for line in export_lines(summary)], ""]
    comparison = summary["compare"]
    if "error" in comparison:
        out += [f"No comparison: {comparison['error']}", ""]
    else:
        out += ["![mIoU vs FPS, one marker per precision](pareto.svg)", ""]
        out += ["#" + render_compare_markdown(comparison)]
    return "\n".join(out) + "\n"


def render_page(summary: dict[str, Any]) -> str:
    parts = [f"<h1>Sweep {esc(summary['name'])}</h1>"]
    comparison = summary["compare"]
    if "error" in comparison:
        parts.append(f'<p class="headline">No comparison: {esc(comparison["error"])}</p>')
    else:
        parts += [
            f'<p class="headline">{esc(line)}</p>' for line in comparison["decision"]["summary"]
        ]
        parts.append(
            figure_html(
                _pareto(comparison["rows"]),
                "Artefact mIoU against FPS at batch 1, "
                "one marker per precision; blue = Pareto front.",
                "sweep-pareto",
            )
        )
        header, cells = compare_table_rows(comparison["rows"])
        parts.append(
            f'<div class="scroll">{table_html(header, cells, table_class="compare")}</div>'
        )
    header, rows = status_rows(summary)
    parts.append(f"<h2>Variants</h2>{table_html(header, rows)}")
    parts.append(
        "<ul>" + "".join(f"<li>{esc(line)}</li>" for line in export_lines(summary)) + "</ul>"
    )
    return page(f"cmsnet-export sweep {summary['name']}", "".join(parts))


def write(summary: dict[str, Any], folder: Path) -> None:
    """sweep.json, sweep.md, sweep.html (and pareto.svg) into ``folder``, each written whole."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "sweep.json": json.dumps(summary, indent=2),
        "sweep.md": render_md(summary),
        "sweep.html": render_page(summary),
    }
    if "rows" in summary["compare"] and (fig := _pareto(summary["compare"]["rows"])) is not None:
        files["pareto.svg"] = plots.to_svg(fig, "sweep-pareto")
    for name, text in files.items():
        tmp = folder / f".{name}.tmp"
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(folder / name)


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """What the terminal shows at the end: the counts, each failure, the pick, the files."""
    c = summary["counts"]
    lines = [
        f"sweep {summary['name']}: {c['finished']} finished, {c['skipped']} skipped (finished "
        f"before), {c['failed']} failed"
    ]
    lines += [f"  {v['name']}: {v['error']}" for v in summary["variants"] if v["error"]]
    comparison = summary["compare"]
    lines += [comparison["error"]] if "error" in comparison else comparison["decision"]["summary"]
    lines.append(f"wrote {Path(summary['folder']) / 'sweep.md'} (sweep.json, sweep.html)")
    return lines
