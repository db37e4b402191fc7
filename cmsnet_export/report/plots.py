"""Figures for report.html and compare --html, rendered to strings that embed in a page.

Charts are inline SVG (text stays selectable, scales with the page, a few kB each); the example
strip is a base64 PNG because it is made of photographs, which SVG would store far less compactly.
Everything goes through :class:`matplotlib.figure.Figure` with the Agg canvas, never pyplot, so
rendering keeps no global state, needs no display, and works from worker threads.
"""

from __future__ import annotations

import base64
import io
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..data.labelme import CLASSES as CLASS_NAMES
from ..render import PALETTE, colourise, disagreement

REFERENCE_COLOUR = "#7f8c9a"
ARTIFACT_COLOUR = "#1f77b4"
_SVG_PROLOGUE = re.compile(r"^.*?(?=<svg)", re.S)


def _hex(rgb: Sequence[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in rgb))


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def to_svg(fig: Figure, salt: str) -> str:
    """The figure as an ``<svg>`` element ready to inline (no XML prologue, no date).

    ``salt`` seeds matplotlib's element ids so one page with several figures gets distinct,
    reproducible ids (random ids would make every report.html differ from the last).
    """
    buf = io.StringIO()
    with rc_context({"svg.hashsalt": salt, "svg.fonttype": "none"}):
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    return _SVG_PROLOGUE.sub("", buf.getvalue(), count=1).strip()


def to_png_data_uri(fig: Figure, dpi: int = 100) -> str:
    """The figure as a ``data:image/png;base64,…`` URI (for ``<img src>``)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def png_bytes(fig: Figure, dpi: int = 100) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def _style(ax: Any) -> None:
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


# --- single report ------------------------------------------------------------------------------


def latency_boxplot(report: Mapping[str, Any]) -> Figure | None:
    """Per batch size, reference vs artefact latency distributions, as the thesis's box plots.

    Log scale when the two differ by more than 10×: PyTorch eager is often far slower than the
    artefact, and on a linear axis the artefact's box would be a flat line.
    """
    lat = report.get("latency") or {}
    batches = sorted(
        {b for who in ("reference", "artifact") for b in (lat.get(who) or {})}, key=int
    )
    series: list[tuple[str, str, list[float]]] = []
    for b in batches:
        for who in ("reference", "artifact"):
            s = (lat.get(who) or {}).get(b)
            if s and s.get("samples_ms"):
                series.append((who, b, list(s["samples_ms"])))
    if not series:
        return None
    fig = _figure(max(4.0, 1.1 * len(series) + 1.5), 3.4)
    ax = fig.add_subplot()
    data = [s[2] for s in series]
    box = ax.boxplot(
        data,
        patch_artist=True,
        widths=0.6,
        showfliers=True,
        medianprops={"color": "black"},
        flierprops={"markersize": 3, "alpha": 0.5},
    )
    for patch, (who, _, _) in zip(box["boxes"], series, strict=True):
        patch.set_facecolor(ARTIFACT_COLOUR if who == "artifact" else REFERENCE_COLOUR)
        patch.set_alpha(0.8)
    ax.set_xticks(
        range(1, len(series) + 1),
        [f"{'artefact' if w == 'artifact' else w}\nbatch {b}" for w, b, _ in series],
    )
    lows = [min(d) for d in data if d]
    highs = [max(d) for d in data if d]
    if lows and highs and min(lows) > 0 and max(highs) / min(lows) > 10:
        ax.set_yscale("log")
    ax.set_ylabel("latency per batch (ms)")
    ax.set_title("Inference time (interleaved runs)")
    _style(ax)
    return fig


def condition_bars(report: Mapping[str, Any]) -> Figure | None:
    """mIoU per condition/terrain tag, reference next to artefact."""
    acc = report.get("accuracy") or {}
    ref = (acc.get("reference") or {}).get("per_condition") or {}
    art = (acc.get("artifact") or {}).get("per_condition") or {}
    tags = [t for t in ref if t in art]
    if not tags:
        return None

    def values(d: Mapping[str, Any]) -> list[float]:
        return [100 * (d[t].get("miou") or 0.0) for t in tags]

    x = np.arange(len(tags))
    fig = _figure(max(4.0, 0.9 * len(tags) + 2), 3.2)
    ax = fig.add_subplot()
    ax.bar(x - 0.2, values(ref), 0.4, label="reference (PyTorch)", color=REFERENCE_COLOUR)
    ax.bar(x + 0.2, values(art), 0.4, label="artefact", color=ARTIFACT_COLOUR)
    ax.set_xticks(x, tags)
    ax.set_ylabel("mIoU (%)")
    ax.set_title("mIoU per condition")
    top = max([*values(ref), *values(art), 1.0])
    ax.set_ylim(0, top * 1.3)  # headroom so the legend never covers a bar
    ax.legend(frameon=False, fontsize="small", loc="upper center", ncols=2)
    _style(ax)
    return fig


def layer_macs(report: Mapping[str, Any], top: int = 30) -> Figure | None:
    """The ``top`` layers by MACs, as horizontal bars (where the compute goes)."""
    layers = [row for row in (report.get("model") or {}).get("layers") or [] if row.get("macs")]
    if not layers:
        return None
    layers = sorted(layers, key=lambda r: (-r["macs"], r["name"]))[:top]
    total = sum(r["macs"] for r in (report.get("model") or {}).get("layers") or []) or 1
    fig = _figure(7.0, 0.22 * len(layers) + 1.2)
    ax = fig.add_subplot()
    y = np.arange(len(layers))
    ax.barh(y, [r["macs"] / 1e6 for r in layers], color=ARTIFACT_COLOUR)
    ax.set_yticks(y, [f"{r['name']} ({r['kind']})" for r in layers], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("MMACs")
    share = 100 * sum(r["macs"] for r in layers) / total
    ax.set_title(f"Top {len(layers)} layers by MACs ({share:.0f} % of the total)")
    ax.spines[["top", "right"]].set_visible(False)
    ax.grid(axis="x", alpha=0.3)
    ax.set_axisbelow(True)
    return fig


def example_strip(
    images: np.ndarray,
    labels: np.ndarray,
    reference: Sequence[np.ndarray],
    artifact: Sequence[np.ndarray],
    limit: int = 4,
) -> Figure | None:
    """Rows of image | ground truth | reference | artefact | disagreement, with a class legend."""
    n = min(limit, len(images), len(labels), len(reference), len(artifact))
    if n == 0:
        return None
    h, w = images.shape[1:3]
    cols = ("image", "ground truth", "reference", "artefact", "disagreement")
    cell = 2.4
    fig = _figure(cell * len(cols), cell * h / w * n + 1.0)
    grid = fig.add_gridspec(n, len(cols))
    for i in range(n):
        ref, art = np.asarray(reference[i]), np.asarray(artifact[i])
        panels = (
            images[i],
            colourise(labels[i]),
            colourise(ref),
            colourise(art),
            disagreement(images[i], ref, art),
        )
        for j, panel in enumerate(panels):
            ax = fig.add_subplot(grid[i, j])
            ax.imshow(panel, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                title = cols[j]
                if j == 4:
                    title += f" ({100 * float((ref != art).mean()):.2f} %)"
                ax.set_title(title, fontsize=9)
            elif j == 4:
                ax.set_title(f"{100 * float((ref != art).mean()):.2f} %", fontsize=8)
    from matplotlib.patches import Patch

    fig.legend(
        handles=[
            Patch(color=_hex(c), label=name) for name, c in zip(CLASS_NAMES, PALETTE, strict=True)
        ],
        loc="outside lower center",
        ncols=5,
        fontsize=8,
        frameon=False,
    )
    return fig


# --- many reports ---------------------------------------------------------------------------------


def pareto_scatter(points: Sequence[Mapping[str, Any]]) -> Figure | None:
    """mIoU against FPS at batch 1, one dot per artefact, the Pareto front joined and marked.

    ``points`` are dicts with ``name``, ``fps``, ``miou`` (0–1) and ``pareto`` (bool); points
    without both numbers are left out (they cannot be placed).
    """
    pts = [p for p in points if p.get("fps") is not None and p.get("miou") is not None]
    if not pts:
        return None
    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot()
    front = sorted((p for p in pts if p.get("pareto")), key=lambda p: p["fps"])
    rest = [p for p in pts if not p.get("pareto")]
    if any(p.get("precision") for p in pts):
        _precision_markers(ax, front, rest)
        rest, front_markers = [], False
    else:
        front_markers = True
    if rest:
        ax.scatter(
            [p["fps"] for p in rest],
            [100 * p["miou"] for p in rest],
            color=REFERENCE_COLOUR,
            label="dominated",
            zorder=2,
        )
    if front:
        ax.step(
            [p["fps"] for p in front],
            [100 * p["miou"] for p in front],
            where="post",
            color=ARTIFACT_COLOUR,
            alpha=0.5,
            zorder=1,
        )
        if front_markers:
            ax.scatter(
                [p["fps"] for p in front],
                [100 * p["miou"] for p in front],
                color=ARTIFACT_COLOUR,
                marker="D",
                label="Pareto front",
                zorder=3,
            )
    for p in pts:
        ax.annotate(
            str(p["name"]),
            (p["fps"], 100 * p["miou"]),
            textcoords="offset points",
            xytext=(4, 4),
            fontsize=7,
        )
    ax.set_xlabel("FPS at batch 1")
    ax.set_ylabel("artefact mIoU (%)")
    ax.set_title("Accuracy vs speed")
    ax.legend(frameon=False, fontsize="small")
    _style(ax)
    return fig


#: One marker per precision (a sweep's Pareto plot), so FP32/FP16/INT8 read apart at a glance.
PRECISION_MARKERS = {"fp32": "o", "fp16": "s", "int8": "^"}


def _precision_markers(
    ax: Any, front: list[Mapping[str, Any]], rest: list[Mapping[str, Any]]
) -> None:
    """Points marked by precision, coloured by whether they are on the Pareto front."""
    for precision in sorted({str(p.get("precision")) for p in [*front, *rest]}):
        for group, colour, where in (
            (front, ARTIFACT_COLOUR, "front"),
            (rest, REFERENCE_COLOUR, "dominated"),
        ):
            mine = [p for p in group if str(p.get("precision")) == precision]
            if mine:
                ax.scatter(
                    [p["fps"] for p in mine],
                    [100 * p["miou"] for p in mine],
                    color=colour,
                    marker=PRECISION_MARKERS.get(precision, "D"),
                    label=f"{precision} ({where})",
                    zorder=3 if group is front else 2,
                )


def robustness_curves(curves: Mapping[str, Sequence[Mapping[str, Any]]]) -> Figure | None:
    """One panel per impairment: reference and artefact mIoU against severity."""
    names = [k for k, v in curves.items() if v]
    if not names:
        return None
    fig = _figure(4.2 * len(names), 3.2)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names, strict=True):
        rows = curves[name]
        x = [r["severity_pct"] for r in rows]
        top = 1.0
        for who, colour, marker, style in (
            ("reference", REFERENCE_COLOUR, "o", "-"),
            ("artifact", ARTIFACT_COLOUR, "s", "--"),  # dashed: visible on top of the reference
        ):
            y = [100 * (r[f"{who}_miou"] or 0.0) for r in rows]
            top = max(top, *y)
            ax.plot(
                x,
                y,
                marker=marker,
                linestyle=style,
                color=colour,
                label="artefact" if who == "artifact" else "reference (PyTorch)",
            )
        ax.set_ylim(0, top * 1.3)  # from zero, so a fall reads at its true size
        ax.set_xlabel(rows[0].get("severity_label", "severity (%)"))
        ax.set_ylabel("mIoU (%)")
        ax.set_title(name)
        ax.legend(frameon=False, fontsize="small")
        _style(ax)
    return fig
