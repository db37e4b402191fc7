"""report.md: the headline first (mIoU drop, speedup, FPS, MACs, params), then tables."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pct(x: float | None, digits: int = 2) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f}"


def num(x: float | None, fmt: str = ".2f") -> str:
    return "–" if x is None else format(x, fmt)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_markdown(report: dict[str, Any]) -> str:
    acc, lat, model = report["accuracy"], report["latency"], report["model"]
    art1 = lat["artifact"].get("1", {})
    ref1 = lat["reference"].get("1", {})
    out = [
        f"# {report['name']} — {model['arrangement']} → `{report['artifact']}` ({report['precision']})",
        "",
        f"**mIoU drop {num(acc['miou_drop_pp'])} pp** "
        f"(reference {pct(acc['reference']['miou'])} % → artefact {pct(acc['artifact']['miou'])} %), "
        f"pixel agreement {pct(acc['pixel_agreement'], 3)} %, "
        f"**speedup ×{num(report['speedup'])}** at batch 1 "
        f"({num(art1.get('fps'), '.1f')} FPS vs {num(ref1.get('fps'), '.1f')} FPS reference), "
        f"{model['macs_artifact_onnx'] / 1e9:.2f} GMACs, {model['params_keras']:,} params (Keras count), "
        f"{report['artifact_bytes'] / 2**20:.1f} MiB.",
        "",
        f"Data: {report['data']['source']}; {len(report['data']['eval_frames'])} eval frames "
        f"({report['data']['eval_split']} split).",
    ]
    if report["data"].get("builtin_sample"):
        out.append("**Built-in generated sample data was used, not a real Kamino root.**")
    out += ["", "## Latency", ""]
    rows = []
    for who in ("reference", "artifact"):
        for batch, s in lat[who].items():
            rows.append(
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
            )
    out.append(
        table(
            ["model", "runtime", "batch", "runs", "mean ms", "std %", "p50 ms", "p99 ms", "FPS"],
            rows,
        )
    )
    out += ["", "## Accuracy per condition (mIoU %)", ""]
    rows = []
    for tag, ref_s in acc["reference"]["per_condition"].items():
        art_s = acc["artifact"]["per_condition"][tag]
        rows.append(
            [
                tag,
                str(ref_s.get("frames", "")),
                pct(ref_s["miou"]),
                pct(art_s["miou"]),
                num(acc["per_condition_drop_pp"].get(tag)),
            ]
        )
    out.append(table(["condition", "frames", "reference", "artifact", "drop pp"], rows))
    out += ["", "## Accuracy per class (IoU %)", ""]
    rows = [
        [name, pct(r["iou"]), pct(acc["artifact"]["per_class"][name]["iou"]), pct(r["acc"])]
        for name, r in acc["reference"]["per_class"].items()
    ]
    out.append(table(["class", "reference IoU", "artifact IoU", "reference acc"], rows))
    out += ["", "## Steps", ""]
    out.append(
        table(
            ["step", "seconds", "what changed"],
            [[s["name"], num(s["seconds"]), s["changed"]] for s in report["steps"]],
        )
    )
    if report.get("notes"):
        out += ["", "## Notes", "", *[f"- {n}" for n in report["notes"]]]
    io = [
        f"`{v['name']}` {v['dtype']} {v['shape']}"
        for v in model.get("inputs", []) + model.get("outputs", [])
    ]
    out += [
        "",
        "## Artefact",
        "",
        f"- file `{report['artifact']}`, sha256 `{report['artifact_sha256']}`",
        f"- inputs/outputs: {', '.join(io)}",
        f"- MACs: {model['macs_artifact_torch']:,} (PyTorch) / {model['macs_artifact_onnx']:,} (ONNX graph)",
        f"- memory: runtime session {report['memory']['runtime_mb']} MiB, peak RSS {report['memory']['peak_rss_mb']} MiB",
        f"- environment: {report['environment']['cpu']}, {report['environment']['threads']} threads",
        "",
    ]
    return "\n".join(out)


def write_markdown(report: dict[str, Any], path: Path) -> None:
    path.write_text(render_markdown(report), encoding="utf-8")
