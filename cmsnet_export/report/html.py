"""report.html and compare --html: one self-contained page each.

A report is opened from a laptop, a CI artefact store or an air-gapped target, so the page
references nothing outside itself: CSS is inline, charts are inline SVG and photographs are
base64 PNG. The headline says the same as report.md (the numbers people quote) and the tables
repeat report.md's so the page can replace it; the figures add what a table cannot show.
"""

from __future__ import annotations

import html
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import plots
from .format import (
    compare_table_rows,
    gmacs,
    interval_note,
    mib,
    num,
    pct,
    pct_interval,
    pp_interval,
    speedup_text,
    timing_lines,
)
from .markdown import (
    accounting_sentence,
    budget_table,
    condition_rows,
    float_nodes,
    frame_lists,
    verdict_basis,
)

CSS = """
:root { --fg: #1d2330; --muted: #5b6475; --line: #d9dde5; --accent: #1f77b4; --bad: #b3261e;
        --good: #1b7f3b; }
* { box-sizing: border-box; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--fg);
       margin: 0 auto; padding: 24px; max-width: 1180px; background: #fff; }
h1 { font-size: 22px; margin: 0 0 8px; }
h2 { font-size: 17px; margin: 28px 0 8px; border-bottom: 1px solid var(--line); padding-bottom: 4px; }
.headline { font-size: 15px; background: #f3f6fb; border-left: 4px solid var(--accent);
            padding: 10px 14px; margin: 10px 0; }
.warning { background: #fff4e5; border-left: 4px solid #e8a33d; padding: 8px 14px; }
.muted { color: var(--muted); }
table { border-collapse: collapse; margin: 6px 0 12px; font-variant-numeric: tabular-nums; }
th, td { border-bottom: 1px solid var(--line); padding: 4px 10px; text-align: right; }
th { background: #f7f8fa; font-weight: 600; }
td:first-child, th:first-child, td.text, th.text { text-align: left; }
tr.best td { background: #eaf6ee; font-weight: 600; }
.scroll { overflow-x: auto; }
table.compare { font-size: 13px; }
table.compare td, table.compare th { white-space: nowrap; padding: 4px 7px; }
.figures { display: flex; flex-wrap: wrap; gap: 18px; align-items: flex-start; }
figure { margin: 0; }
figure svg, figure img { max-width: 100%; height: auto; display: block; }
figcaption { color: var(--muted); font-size: 12px; margin-top: 2px; }
code { font-size: 12px; background: #f3f4f6; padding: 1px 4px; border-radius: 3px; }
ul.reasons li { margin: 2px 0; }
.good { color: var(--good); } .bad { color: var(--bad); }
"""


def esc(value: object) -> str:
    return html.escape(str(value), quote=True)


def table_html(
    header: Sequence[str],
    rows: Sequence[Sequence[object]],
    classes: Sequence[str] = (),
    table_class: str = "",
) -> str:
    """An HTML table; cells are escaped; ``classes`` gives each row's class attribute."""
    text_columns = {j for row in rows for j, c in enumerate(row) if not _NUMBER.match(str(c))}
    head = "".join(
        f'<th class="text">{esc(h)}</th>' if j in text_columns else f"<th>{esc(h)}</th>"
        for j, h in enumerate(header)
    )
    body = []
    for i, row in enumerate(rows):
        cls = f' class="{esc(classes[i])}"' if i < len(classes) and classes[i] else ""
        body.append(f"<tr{cls}>" + "".join(_cell(c) for c in row) + "</tr>")
    attr = f' class="{esc(table_class)}"' if table_class else ""
    return f"<table{attr}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


_NUMBER = re.compile(r"^[-+×]?[\d,.]+( ?%| pp)?$|^[–◆]?$")


def _cell(value: object) -> str:
    """A cell: numbers right-aligned (so digits line up), text left-aligned."""
    text = str(value)
    cls = "" if _NUMBER.match(text) else ' class="text"'
    return f"<td{cls}>{esc(text)}</td>"


def figure_html(fig: Any, caption: str, salt: str) -> str:
    """A matplotlib figure inline as SVG with a caption ('' when there was nothing to draw)."""
    if fig is None:
        return ""
    return f"<figure>{plots.to_svg(fig, salt)}<figcaption>{esc(caption)}</figcaption></figure>"


def page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head>"
        f"<body>{body}</body></html>\n"
    )


# --- one report -----------------------------------------------------------------------------------


def headline_html(report: Mapping[str, Any]) -> str:
    """The sentence report.md opens with, with the two numbers that matter in bold."""
    acc, lat, model = report["accuracy"], report["latency"], report["model"]
    art1 = lat.get("artifact", {}).get("1", {})
    ref1 = lat.get("reference", {}).get("1", {})
    macs = model.get("macs_artifact_onnx") or model.get("macs") or 0
    iv = acc.get("intervals") or {}
    return (
        f"<strong>mIoU drop {esc(pp_interval(acc.get('miou_drop_pp'), iv.get('miou_drop_pp')))}"
        f"</strong> (reference {esc(pct(acc['reference'].get('miou')))} % → artefact "
        f"{esc(pct(acc['artifact'].get('miou')))} %), headline drop "
        f"{esc(pp_interval(acc.get('miou_headline_drop_pp'), iv.get('miou_headline_drop_pp')))}, "
        f"pixel agreement {esc(pct_interval(acc.get('pixel_agreement'), iv.get('pixel_agreement'), 3))}, "
        f"<strong>speedup {esc(speedup_text(report))}</strong> at batch 1 "
        f"({esc(num(art1.get('fps'), '.1f'))} FPS vs {esc(num(ref1.get('fps'), '.1f'))} FPS "
        f"reference), {gmacs(macs)} GMACs, {model.get('params_keras', 0):,} params (Keras count), "
        f"{mib(report.get('artifact_bytes', 0))} MiB."
    )


def _latency_table(lat: Mapping[str, Any]) -> str:
    rows = []
    for who in ("reference", "artifact"):
        for batch, s in (lat.get(who) or {}).items():
            rows.append(
                [
                    "artefact" if who == "artifact" else who,
                    s.get("runtime", ""),
                    batch,
                    s.get("iterations", ""),
                    num(s.get("mean_ms")),
                    num(s.get("std_pct"), ".1f"),
                    num(s.get("p50_ms")),
                    num(s.get("p99_ms")),
                    num(s.get("fps"), ".1f"),
                ]
            )
    return table_html(
        ["model", "runtime", "batch", "runs", "mean ms", "std %", "p50 ms", "p99 ms", "FPS"], rows
    )


def _accuracy_tables(acc: Mapping[str, Any]) -> str:
    classes = [
        [
            name,
            pct(r.get("iou")),
            pct(((acc["artifact"].get("per_class") or {}).get(name) or {}).get("iou")),
            pct(r.get("acc")),
            f"{r.get('pixels', 0):,}",
        ]
        for name, r in (acc["reference"].get("per_class") or {}).items()
    ]
    header, cond = condition_rows(acc)
    return (
        "<h2>Accuracy per condition (mIoU %)</h2>"
        + f'<p class="muted">{esc(accounting_sentence(acc))} '
        + f"{esc(interval_note(acc.get('intervals')))}</p>"
        + table_html(header, cond)
        + "<h2>Accuracy per class (IoU %)</h2>"
        + table_html(["class", "reference IoU", "artefact IoU", "reference acc", "pixels"], classes)
    )


def _budget_html(report: Mapping[str, Any]) -> str:
    budget = budget_table(dict(report))
    kept = float_nodes(dict(report))
    out = ""
    if budget is not None:
        header, rows, warnings = budget
        out += "<h2>Accuracy budget (int8 vs float ONNX)</h2>" + table_html(
            header, [[c.replace("**", "") for c in r] for r in rows]
        )
        out += f'<p class="muted">{esc(verdict_basis(dict(report)))}</p>'
        out += "".join(f'<p class="warning"><strong>{esc(w)}</strong></p>' for w in warnings)
        out += "".join(f'<p class="muted">{esc(line)}</p>' for line in frame_lists(dict(report)))
    if kept:
        out += (
            "<h2>Kept in float</h2><ul>"
            + "".join(f"<li>{esc(k.replace('`', ''))}</li>" for k in kept)
            + "</ul>"
        )
    return out


def _examples_html(
    examples: tuple[np.ndarray, np.ndarray, Mapping[str, Any]] | None, limit: int
) -> str:
    if examples is None:
        return ""
    images, labels, predicted = examples
    ref, art = predicted.get("reference") or [], predicted.get("artifact") or []
    fig = plots.example_strip(images, labels, ref, art, limit=limit)
    if fig is None:
        return ""
    return (
        "<h2>Examples</h2><figure>"
        f'<img alt="example frames: image, ground truth, reference, artefact, disagreement" '
        f'src="{plots.to_png_data_uri(fig)}">'
        "<figcaption>Disagreement: pixels where the artefact's label differs from the "
        "reference's, in red (percentage of the frame).</figcaption></figure>"
    )


def render_html(
    report: Mapping[str, Any],
    examples: tuple[np.ndarray, np.ndarray, Mapping[str, Any]] | None = None,
) -> str:
    """The whole report page as a string, in report.md's order with the figures added."""
    model = report["model"]
    title = (
        f"{report['name']} — {model['arrangement']} → {report['artifact']} ({report['precision']})"
    )
    examples_limit = int(((report.get("recipe") or {}).get("report") or {}).get("examples") or 4)
    parts = [
        f"<h1>{esc(title)}</h1>",
        f'<p class="headline">{headline_html(report)}</p>',
        _data_html(report.get("data") or {}),
        _figures_html(report),
        "<h2>Latency</h2>",
        _latency_table(report["latency"]),
        "".join(f"<p>{esc(line)}</p>" for line in timing_lines(report["latency"])),
        _accuracy_tables(report["accuracy"]),
        _budget_html(report),
        _examples_html(examples, examples_limit),
        "<h2>Where the compute goes</h2>",
        figure_html(
            plots.layer_macs(report),
            "MACs per layer of the reference model (conv layers; the largest first).",
            "layers",
        ),
        _steps_html(report.get("steps", [])),
        _notes_html(report.get("notes") or []),
        _artefact_html(report),
    ]
    return page(title, "".join(parts))


def _data_html(data: Mapping[str, Any]) -> str:
    out = (
        f'<p class="muted">Data: {esc(data.get("source", ""))}; '
        f"{len(data.get('eval_frames') or [])} eval frames ({esc(data.get('eval_split', ''))} split).</p>"
    )
    if data.get("builtin_sample"):
        out += (
            '<p class="warning"><strong>Built-in generated sample data was used, not a real '
            "Kamino root.</strong> Accuracy here says nothing about real off-road performance.</p>"
        )
    return out


def _figures_html(report: Mapping[str, Any]) -> str:
    return (
        '<div class="figures">'
        + figure_html(
            plots.latency_boxplot(report),
            "Latency per batch, reference and artefact timed interleaved on the same inputs.",
            "latency",
        )
        + figure_html(plots.condition_bars(report), "mIoU per condition tag.", "conditions")
        + "</div>"
    )


def _steps_html(steps: Sequence[Mapping[str, Any]]) -> str:
    return "<h2>Steps</h2>" + table_html(
        ["step", "seconds", "CPU seconds", "peak RSS so far, MiB", "what changed"],
        [
            [
                s["name"],
                num(s.get("seconds")),
                num(s.get("cpu_seconds")),
                num(s.get("peak_rss_mb")),
                s.get("changed", ""),
            ]
            for s in steps
        ],
    )


def _notes_html(notes: Sequence[str]) -> str:
    if not notes:
        return ""
    return "<h2>Notes</h2><ul>" + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>"


def _artefact_html(report: Mapping[str, Any]) -> str:
    model = report["model"]
    io = [
        f"{v['name']} {v['dtype']} {v['shape']}"
        for v in (model.get("inputs") or []) + (model.get("outputs") or [])
    ]
    env = report.get("environment") or {}
    mem = report.get("memory") or {}
    items = [
        f"file <code>{esc(report['artifact'])}</code>, sha256 <code>{esc(report.get('artifact_sha256', ''))}</code>",
        f"inputs/outputs: {esc(', '.join(io))}",
        f"MACs: {model.get('macs_artifact_torch', 0):,} (PyTorch) / {model.get('macs_artifact_onnx', 0):,} (ONNX graph)",
        f"memory: runtime session {esc(mem.get('runtime_mb', '–'))} MiB, peak RSS {esc(mem.get('peak_rss_mb', '–'))} MiB",
        f"the run: {num(report.get('seconds'))} s wall, {num(report.get('cpu_seconds'))} CPU s (every thread)",
        f"environment: {esc(env.get('cpu', ''))}, {esc(env.get('threads', ''))} threads, "
        f"{esc(env.get('machine', ''))}, {esc(env.get('date', ''))}",
    ]
    return "<h2>Artefact</h2><ul>" + "".join(f"<li>{i}</li>" for i in items) + "</ul>"


def write_html(
    report: dict[str, Any],
    path: Path,
    examples: tuple[np.ndarray, np.ndarray, dict[str, Any]] | None = None,
) -> None:
    """Write report.html; ``examples`` = (images, labels, {"reference"/"artifact": labels})."""
    Path(path).write_text(render_html(report, examples), encoding="utf-8")


# --- compare --------------------------------------------------------------------------------------


def render_compare_html(
    rows: Sequence[Mapping[str, Any]],
    decision: Mapping[str, Any] | None = None,
    title: str = "cmsnet-export: artefact comparison",
    notes: Sequence[str] = (),
) -> str:
    """The comparison page: decision first, then the Pareto plot and the table of every artefact.

    ``rows`` and ``decision`` are what :func:`cmsnet_export.report.compare.compare` returns.
    """
    parts = [f"<h1>{esc(title)}</h1>"]
    if decision:
        for line in decision.get("summary") or []:
            parts.append(f'<p class="headline">{esc(line)}</p>')
        if decision.get("lost"):
            parts.append(
                '<ul class="reasons">'
                + "".join(
                    f"<li><strong>{esc(name)}</strong>: {esc(why)}</li>"
                    for name, why in decision["lost"].items()
                )
                + "</ul>"
            )
    parts.append(
        figure_html(
            plots.pareto_scatter(
                [
                    {
                        "name": r["name"],
                        "fps": r.get("fps_1"),
                        "miou": r.get("miou"),
                        "pareto": r.get("pareto"),
                    }
                    for r in rows
                ]
            ),
            "Artefact mIoU against FPS at batch 1; ◆ = Pareto front (no other artefact is both "
            "more accurate and faster).",
            "pareto",
        )
    )
    header, cells = compare_table_rows(rows)
    best = (decision or {}).get("best")
    classes = [
        " ".join(
            c
            for c in ("best" if r["name"] == best else "", "pareto" if r.get("pareto") else "")
            if c
        )
        for r in rows
    ]
    parts.append(f'<div class="scroll">{table_html(header, cells, classes, "compare")}</div>')
    parts.append(_notes_html(notes))
    return page(title, "".join(parts))


# --- robustness -----------------------------------------------------------------------------------


def render_robustness_html(report: Mapping[str, Any]) -> str:
    """robustness.html: the curves as inline SVG, the method, and a table per impairment."""
    title = f"Robustness — {Path(report['artifact']).name} vs {Path(report['reference']).name}"
    parts = [
        f"<h1>{esc(title)}</h1>",
        f'<p class="muted">{len(report["frames"])} frames of {esc(report["data"])} '
        f"({esc(report['split'])} split) at {report['input_size'][0]}×{report['input_size'][1]}; "
        f"brackets: {esc(report.get('intervals', '–'))}; mIoU over the classes in the frames' "
        f"ground truth: {esc(', '.join(report.get('classes_counted') or []))}.</p>",
        figure_html(
            plots.robustness_curves(report["curves"]),
            "mIoU of the PyTorch reference and the artefact against impairment severity.",
            "robustness",
        ),
    ]
    for name, rows in report["curves"].items():
        parts.append(
            f"<h2>{esc(name)}</h2><p class='muted'>{esc(report['method'].get(name, ''))}</p>"
        )
        parts.append(
            table_html(
                [
                    rows[0]["severity_label"] if rows else "severity",
                    "reference mIoU %",
                    "artefact mIoU %",
                    "drop",
                    "pixel agreement",
                ],
                [
                    [
                        f"{r['severity_pct']:.1f}",
                        pct(r["reference_miou"]),
                        pct(r["artifact_miou"]),
                        pp_interval(r["drop_pp"], r.get("drop_pp_interval")),
                        pct_interval(r["agreement"], r.get("agreement_interval")),
                    ]
                    for r in rows
                ],
            )
        )
    return page(title, "".join(parts))
