"""How every report and terminal summary writes a number: one rule per kind of number.

report.md, report.html, ``compare`` (Markdown, HTML and the terminal) and the console summaries
quote the same measurements; writing each kind in one place keeps them from drifting apart (a
size shown as 8.0 MiB in one and 8.04 in another reads as two different files). A missing number
is "–" everywhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

MISSING = "–"


def pct(x: float | None, digits: int = 2, missing: str = MISSING) -> str:
    """A 0–1 fraction (mIoU, agreement) as a percentage, without the % sign."""
    return missing if x is None else f"{100 * x:.{digits}f}"


def num(x: float | None, fmt: str = ".2f") -> str:
    return MISSING if x is None else format(x, fmt)


def signed(x: float | None, digits: int = 2) -> str:
    """A difference with its sign always written, and a real minus: ``+0.05``, ``−0.21``."""
    if x is None:
        return MISSING
    text = f"{x:+.{digits}f}"
    return "−" + text[1:] if text.startswith("-") else text


def pp_interval(value: float | None, bounds: Sequence[float] | None, digits: int = 2) -> str:
    """A drop in percentage points with its interval: ``−0.07 pp [−0.21, +0.05]``."""
    return _with_interval(value, bounds, lambda v: signed(v, digits), " pp")


def pct_interval(value: float | None, bounds: Sequence[float] | None, digits: int = 2) -> str:
    """A 0–1 fraction as a percentage with its interval: ``99.56 % [99.41, 99.68]``."""
    return _with_interval(value, bounds, lambda v: pct(v, digits), " %")


def _with_interval(
    value: float | None, bounds: Sequence[float] | None, write: Callable[[float], str], unit: str
) -> str:
    if value is None:
        return MISSING
    text = write(value) + unit
    return text if bounds is None else f"{text} [{write(bounds[0])}, {write(bounds[1])}]"


def interval_note(intervals: Mapping[str, Any] | None) -> str:
    """What the brackets mean, said once per report: ``90 % intervals, paired bootstrap over
    24 sequences (2000 resamples)``; '' for a report made before intervals existed."""
    if not intervals:
        return ""
    return (
        f"(brackets: {100 * intervals['confidence']:g} % intervals, {intervals['method']}, "
        f"{intervals['units']} units, {intervals['resamples']} resamples)"
    )


def classes_counted(scores: Mapping[str, Any]) -> str:
    """The classes a mean averaged over (those in the frames' ground truth)."""
    counted = scores.get("classes_counted")
    return MISSING if counted is None else ", ".join(counted) or "none"


def mib(nbytes: float | None, digits: int = 1) -> str:
    """A size in bytes as MiB (2**20), the unit every table and headline uses."""
    return num(None if nbytes is None else nbytes / 2**20, f".{digits}f")


def gmacs(macs: float | None, digits: int = 2) -> str:
    """Multiply-accumulates as GMACs (1e9), the unit the thesis's table uses."""
    return num(None if macs is None else macs / 1e9, f".{digits}f")


COMPARE_HEADER = [
    "artefact",
    "arrangement",
    "steps",
    "precision",
    "params",
    "GMACs",
    "MiB",
    "mIoU %",
    "drop",
    "worst condition",
    "FPS b1",
    "FPS b4",
    "std %",
    "speedup",
    "Pareto",
    "measured on",
]


def compare_table_rows(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """The comparison table's header and cells (shared by the terminal, Markdown and HTML)."""
    return list(COMPARE_HEADER), [_compare_cells(r) for r in rows]


def _compare_cells(r: Mapping[str, Any]) -> list[str]:
    worst = (
        f"{r['worst_condition']} {pp_interval(r['worst_drop_pp'], r.get('worst_drop_interval'))}"
        if r.get("worst_condition")
        else MISSING
    )
    return [
        str(r["name"]),
        str(r.get("arrangement") or MISSING),
        str(r.get("steps") or MISSING),
        str(r.get("precision") or MISSING),
        f"{r['params']:,}" if r.get("params") is not None else MISSING,
        gmacs(r.get("macs"), 3),
        mib(r.get("bytes")),
        pct(r.get("miou")),
        pp_interval(r.get("miou_drop_pp"), r.get("miou_drop_interval")),
        worst,
        num(r.get("fps_1"), ".1f"),
        num(r.get("fps_4"), ".1f"),
        num(r.get("std_pct"), ".1f"),
        "×" + num(r.get("speedup")) if r.get("speedup") is not None else MISSING,
        "◆" if r.get("pareto") else "",
        str(r.get("measured_on") or (r.get("machine") or {}).get("cpu") or MISSING),
    ]


def speedup_interval(latency: Mapping[str, Any], batch: str = "1") -> str:
    """The batch's speedup interval as "[low, high]" ("" for a report without one)."""
    interval = ((latency.get("speedup") or {}).get(batch) or {}).get("interval")
    return f"[{num(interval[0])}, {num(interval[1])}]" if interval else ""


def speedup_text(report: Mapping[str, Any]) -> str:
    """The headline's speedup, with its interval where the report has one: "×3.96 [3.90, 4.02]"."""
    interval = speedup_interval(report.get("latency") or {})
    return f"×{num(report.get('speedup'))}" + (f" {interval}" if interval else "")


def timing_lines(latency: Mapping[str, Any]) -> list[str]:
    """Per batch: the speedup (the ratio of the medians) with its interval, the runs timed and
    why timing stopped."""
    lines = []
    for batch, r in (latency.get("speedup") or {}).items():
        rule = r.get("rule")
        if r["interval"]:
            spread = (
                f"{speedup_interval(latency, batch)}, {pct(r['confidence'], 0)} % bootstrap "
                f"interval over {r['blocks']} blocks"
            )
        else:
            spread = f"no interval: {r['blocks']} block(s) of {r['block']} runs are too few"
        if rule is None:
            why = "a fixed count (no stop rule)"
        else:
            bound = (
                f"{pct(rule['ci'], 0)} % interval within ±{pct(rule['rel_halfwidth'], 1)} %, "
                f"at least {rule['min_runs']} runs"
            )
            why = (
                f"stopped by the rule ({bound})"
                if r["stopped_by"] == "interval"
                else f"the most allowed; the rule ({bound}) had not held"
            )
        lines.append(
            f"batch {batch}: speedup ×{num(r['estimate'])} ({spread}); {r['runs']} runs of "
            f"each of at most {r['max_runs']}, {why}"
        )
    return lines
