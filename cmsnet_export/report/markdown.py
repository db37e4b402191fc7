"""report.md (the headline first: mIoU drop, speedup, FPS, MACs, params; then tables) and
``compare --md``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .format import compare_table_rows, gmacs, mib, num, pct, speedup_text, timing_lines


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def budget_table(report: dict[str, Any]) -> tuple[list[str], list[list[str]], list[str]] | None:
    """The quantizer's accuracy budget on the split it was fitted on and on the eval split it was
    reported on (header, rows, warnings), or None when no step measured one.

    Both are shown because a budget that holds only where it was fitted was not met: the eval
    split is the one no search saw. Shared by report.md and report.html.
    """
    acc = next(
        (s["checks"]["accuracy"] for s in report["steps"] if "accuracy" in s.get("checks", {})),
        None,
    )
    if acc is None:
        return None
    rows, warnings = [], []
    for role, part in (("fitted on", acc.get("fitted")), ("reported on", acc.get("reported"))):
        if part is None:
            continue
        worst = part["worst_condition"]
        holds = {True: "yes", False: "**no**", None: "no budget"}[part["holds"]]
        rows.append(
            [
                role,
                part["split"],
                str(len(part["frames"])),
                num(part["miou_drop_pp"], ".3f"),
                f"{worst['condition']} {num(worst['drop_pp'], '.3f')}",
                pct(part["pixel_agreement"], 3),
                holds,
            ]
        )
        if part["holds"] is False:
            warnings.append(
                f"The budget holds on the {acc['fitted']['split']} frames it was fitted on but "
                f"NOT on the {part['split']} frames it is reported on: {'; '.join(part['missed'])}."
            )
    header = ["", "split", "frames", "mIoU drop pp", "worst condition pp", "agreement %", "holds"]
    return header, rows, warnings


def float_nodes(report: dict[str, Any]) -> list[str]:
    """Every node the quantizer left in float, with why (shared by report.md and report.html)."""
    out = []
    for step in report["steps"]:
        for e in step.get("checks", {}).get("excluded", []):
            what = e.get("node") or f"{e['pattern']} ({len(e.get('nodes', []))} nodes)"
            sqnr = f", SQNR {e['sqnr_db']} dB" if e.get("sqnr_db") is not None else ""
            out.append(f"`{what}`: {e['reason']}{sqnr}")
    return out


def frame_lists(report: dict[str, Any]) -> list[str]:
    """Which frames the budget was fitted on and which it was reported on (for traceability)."""
    acc = next(
        (s["checks"]["accuracy"] for s in report["steps"] if "accuracy" in s.get("checks", {})),
        None,
    )
    out = []
    for role in ("fitted", "reported"):
        part = (acc or {}).get(role)
        if part:
            out.append(f"{role} on {part['split']}: " + ", ".join(part["frames"]))
    return out


def render_report_markdown(report: dict[str, Any]) -> str:
    """report.md: the headline, then latency, accuracy, budget, steps, notes and the artefact."""
    out = _headline(report)
    out += ["", "## Latency", "", _latency_table(report["latency"])]
    out += ["", *[f"- {line}" for line in timing_lines(report["latency"])]]
    out += ["", "## Accuracy per condition (mIoU %)", "", _condition_table(report["accuracy"])]
    out += _budget_section(report)
    kept = float_nodes(report)
    if kept:
        out += ["", "## Kept in float", "", *[f"- {k}" for k in kept]]
    out += ["", "## Accuracy per class (IoU %)", "", _class_table(report["accuracy"])]
    out += ["", "## Steps", ""]
    out.append(
        table(
            ["step", "seconds", "what changed"],
            [[s["name"], num(s["seconds"]), s["changed"]] for s in report["steps"]],
        )
    )
    if report.get("notes"):
        out += ["", "## Notes", "", *[f"- {n}" for n in report["notes"]]]
    out += ["", "## Artefact", "", *_artefact_lines(report), ""]
    return "\n".join(out)


def _headline(report: dict[str, Any]) -> list[str]:
    """The title, the sentence with the numbers people quote, and where the data came from."""
    acc, lat, model = report["accuracy"], report["latency"], report["model"]
    art1 = lat["artifact"].get("1", {})
    ref1 = lat["reference"].get("1", {})
    out = [
        f"# {report['name']} — {model['arrangement']} → `{report['artifact']}` ({report['precision']})",
        "",
        f"**mIoU drop {num(acc['miou_drop_pp'])} pp** "
        f"(reference {pct(acc['reference']['miou'])} % → artefact {pct(acc['artifact']['miou'])} %), "
        f"pixel agreement {pct(acc['pixel_agreement'], 3)} %, "
        f"**speedup {speedup_text(report)}** at batch 1 "
        f"({num(art1.get('fps'), '.1f')} FPS vs {num(ref1.get('fps'), '.1f')} FPS reference), "
        f"{gmacs(model['macs_artifact_onnx'])} GMACs, {model['params_keras']:,} params (Keras count), "
        f"{mib(report['artifact_bytes'])} MiB.",
        "",
        f"Data: {report['data']['source']}; {len(report['data']['eval_frames'])} eval frames "
        f"({report['data']['eval_split']} split).",
    ]
    if report["data"].get("builtin_sample"):
        out.append("**Built-in generated sample data was used, not a real Kamino root.**")
    return out


def _latency_table(lat: dict[str, Any]) -> str:
    rows = [
        [
            who,
            s["runtime"],
            batch,
            str(s["iterations"]),
            num(s["mean_ms"]),
            num(s["std_pct"], ".1f"),
            num(s["p50_ms"]),
            num(s["p99_ms"]),
            num(s["fps"], ".1f"),
        ]
        for who in ("reference", "artifact")
        for batch, s in lat[who].items()
    ]
    header = ["model", "runtime", "batch", "runs", "mean ms", "std %", "p50 ms", "p99 ms", "FPS"]
    return table(header, rows)


def _condition_table(acc: dict[str, Any]) -> str:
    rows = [
        [
            tag,
            str(ref_s.get("frames", "")),
            pct(ref_s["miou"]),
            pct(acc["artifact"]["per_condition"][tag]["miou"]),
            num(acc["per_condition_drop_pp"].get(tag)),
        ]
        for tag, ref_s in acc["reference"]["per_condition"].items()
    ]
    return table(["condition", "frames", "reference", "artifact", "drop pp"], rows)


def _budget_section(report: dict[str, Any]) -> list[str]:
    budget = budget_table(report)
    if budget is None:
        return []
    header, rows, warnings = budget
    out = ["", "## Accuracy budget (int8 vs float ONNX)", "", table(header, rows)]
    out += [f"\n**{w}**" for w in warnings]
    return [*out, "", *[f"- {line}" for line in frame_lists(report)]]


def _class_table(acc: dict[str, Any]) -> str:
    rows = [
        [name, pct(r["iou"]), pct(acc["artifact"]["per_class"][name]["iou"]), pct(r["acc"])]
        for name, r in acc["reference"]["per_class"].items()
    ]
    return table(["class", "reference IoU", "artifact IoU", "reference acc"], rows)


def _artefact_lines(report: dict[str, Any]) -> list[str]:
    model = report["model"]
    io = [
        f"`{v['name']}` {v['dtype']} {v['shape']}"
        for v in model.get("inputs", []) + model.get("outputs", [])
    ]
    return [
        f"- file `{report['artifact']}`, sha256 `{report['artifact_sha256']}`",
        f"- inputs/outputs: {', '.join(io)}",
        f"- MACs: {model['macs_artifact_torch']:,} (PyTorch) / {model['macs_artifact_onnx']:,} (ONNX graph)",
        f"- memory: runtime session {report['memory']['runtime_mb']} MiB, peak RSS {report['memory']['peak_rss_mb']} MiB",
        f"- environment: {report['environment']['cpu']}, {report['environment']['threads']} threads",
    ]


def write_markdown(report: dict[str, Any], path: Path) -> None:
    path.write_text(render_report_markdown(report), encoding="utf-8")


def render_compare_markdown(result: Mapping[str, Any]) -> str:
    """``compare --md``: decision, reasons, table (◆ = Pareto front), notes."""
    decision = result["decision"]
    out = ["# Artefact comparison", ""]
    out += [*decision["summary"], ""]
    if decision["lost"]:
        out += [f"- **{name}**: {why}" for name, why in decision["lost"].items()]
        out.append("")
    header, cells = compare_table_rows(result["rows"])
    out += [table(header, cells), "", "◆ = on the Pareto front (mIoU vs FPS at batch 1)."]
    if result.get("notes"):
        out += ["", "## Notes", "", *[f"- {n}" for n in result["notes"]]]
    return "\n".join(out) + "\n"
