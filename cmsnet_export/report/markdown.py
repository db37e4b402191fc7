"""report.md (the headline first: mIoU drop, speedup, FPS, MACs, params; then tables) and
``compare --md``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .format import (
    MISSING,
    classes_counted,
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


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def holds_only_where_fitted(fitted_split: str, reported: dict[str, Any]) -> str:
    """The sentence for a budget met on the frames it was fitted on and missed on the eval
    frames (the terminal and report.md/html say it alike)."""
    return (
        f"The budget holds on the {fitted_split} frames it was fitted on but NOT on the "
        f"{reported['split']} frames it is reported on: {'; '.join(reported['missed'])}."
    )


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
        iv = part.get("intervals") or {}
        holds = {True: "yes", False: "**no**", None: "no budget"}[part["holds"]]
        condition_iv = (iv.get("per_condition_drop_pp") or {}).get(worst["condition"])
        rows.append(
            [
                role,
                part["split"],
                str(len(part["frames"])),
                str(part.get("sequences", MISSING)),
                pp_interval(part["miou_drop_pp"], iv.get("miou_drop_pp"), 3),
                f"{worst['condition']} {pp_interval(worst['drop_pp'], condition_iv, 3)}",
                pct_interval(part["pixel_agreement"], iv.get("pixel_agreement"), 3),
                _lowest_agreement(part),
                holds,
            ]
        )
        if part["holds"] is False:
            warnings.append(holds_only_where_fitted(acc["fitted"]["split"], part))
        warnings += part.get("warnings") or []
    header = [
        "",
        "split",
        "frames",
        "sequences",
        "mIoU drop",
        "worst condition",
        "agreement",
        "lowest condition agreement",
        "holds",
    ]
    return header, rows, warnings


def _lowest_agreement(part: dict[str, Any]) -> str:
    """The condition the int8 graph agrees least with the float one on, with its interval."""
    per_tag = part.get("per_condition_agreement")
    if not per_tag:
        return MISSING  # a report written before the budget recorded it
    tag = min(per_tag, key=per_tag.get)
    interval = ((part.get("intervals") or {}).get("per_condition_agreement") or {}).get(tag)
    return f"{tag} {pct_interval(per_tag[tag], interval, 3)}"


def verdict_basis(report: dict[str, Any]) -> str:
    """What the budget's verdict rests on: the point estimates, or an interval's end."""
    acc = next(
        (s["checks"]["accuracy"] for s in report["steps"] if "accuracy" in s.get("checks", {})),
        None,
    )
    budget = (acc or {}).get("budget") or {}
    iv = ((acc or {}).get("fitted") or (acc or {}).get("reported") or {}).get("intervals")
    note = interval_note(iv)
    if budget.get("confidence"):
        return (
            f"Each bound must hold at the unfavourable end of its {100 * budget['confidence']:g} % "
            f"interval, not only at the measured value. {note}"
        ).strip()
    return f"The verdict takes the measured values (no accuracy.confidence). {note}".strip()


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
            ["step", "seconds", "CPU seconds", "peak RSS so far, MiB", "what changed"],
            [
                [
                    s["name"],
                    num(s["seconds"]),
                    num(s.get("cpu_seconds")),
                    num(s.get("peak_rss_mb")),
                    s["changed"],
                ]
                for s in report["steps"]
            ],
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
    iv = acc.get("intervals") or {}
    out = [
        f"# {report['name']} — {model['arrangement']} → `{report['artifact']}` ({report['precision']})",
        "",
        f"**mIoU drop {pp_interval(acc['miou_drop_pp'], iv.get('miou_drop_pp'))}** "
        f"(reference {pct(acc['reference']['miou'])} % → artefact {pct(acc['artifact']['miou'])} %), "
        f"headline drop {pp_interval(acc.get('miou_headline_drop_pp'), iv.get('miou_headline_drop_pp'))}, "
        f"pixel agreement {pct_interval(acc['pixel_agreement'], iv.get('pixel_agreement'), 3)}, "
        f"**speedup {speedup_text(report)}** at batch 1 "
        f"({num(art1.get('fps'), '.1f')} FPS vs {num(ref1.get('fps'), '.1f')} FPS reference), "
        f"{gmacs(model['macs_artifact_onnx'])} GMACs, {model['params_keras']:,} params (Keras count), "
        f"{mib(report['artifact_bytes'])} MiB.",
        "",
        f"Data: {report['data']['source']}; {len(report['data']['eval_frames'])} eval frames "
        f"({report['data']['eval_split']} split). {accounting_sentence(acc)} {interval_note(iv)}".rstrip(),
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


def accounting_sentence(acc: Mapping[str, Any]) -> str:
    """Which classes the means average over: those in the eval frames' ground truth (the same
    for reference and artefact); a class no frame holds is not a 0 % class."""
    ref = acc["reference"]
    counted = ref.get("classes_counted")
    if counted is None:
        return ""
    left = [c for c in ref.get("per_class", {}) if c not in counted]
    return (
        f"Every mIoU averages over the {len(counted)} classes in these frames' ground truth "
        f"({', '.join(counted)})"
        + (f"; not counted, as no frame holds them: {', '.join(left)}." if left else ".")
    )


def condition_rows(acc: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per condition: frames, sequences, mIoU of both, the drop with its interval, the share of
    pixels labelled as the reference labels them and the classes counted (shared by report.md
    and report.html)."""
    iv = acc.get("intervals") or {}
    drops_iv = iv.get("per_condition_drop_pp") or {}
    units = iv.get("units_per_condition") or {}
    rows = [
        [
            tag,
            str(ref_s.get("frames", "")),
            str(units.get(tag, MISSING)),
            pct(ref_s.get("miou")),
            pct(((acc["artifact"].get("per_condition") or {}).get(tag) or {}).get("miou")),
            pp_interval((acc.get("per_condition_drop_pp") or {}).get(tag), drops_iv.get(tag)),
            pct((acc.get("per_condition_agreement") or {}).get(tag), 2),
            classes_counted(ref_s),
        ]
        for tag, ref_s in (acc["reference"].get("per_condition") or {}).items()
    ]
    header = [
        "condition",
        "frames",
        "sequences",
        "reference",
        "artifact",
        "drop",
        "pixel agreement %",
        "classes counted",
    ]
    return header, rows


def _condition_table(acc: dict[str, Any]) -> str:
    return table(*condition_rows(acc))


def _budget_section(report: dict[str, Any]) -> list[str]:
    budget = budget_table(report)
    if budget is None:
        return []
    header, rows, warnings = budget
    out = ["", "## Accuracy budget (int8 vs float ONNX)", "", table(header, rows)]
    out += ["", verdict_basis(report)]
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
        f"- the run: {num(report.get('seconds'))} s wall, {num(report.get('cpu_seconds'))} CPU s (every thread)",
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
