"""``cmsnet-export verify DIR``: does the report describe the artefact beside it?

Re-hashes every file the report lists and re-scores the artefact on the frames the report recorded
for this purpose; a mismatch in either means the folder cannot be trusted for release.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .bench import sha256
from .data.kamino import load_frames
from .data.sample import builtin_sample, resolve_data
from .errors import CmsnetError
from .metrics import ConfusionMatrix, scores
from .runtimes import OrtPredictor

#: Runtimes on other machines may break argmax ties differently; more than this is not a tie.
TOLERANCE_PP = 0.5


def verify(folder: Path) -> dict[str, Any]:
    report_path = folder / "report.json"
    if not report_path.is_file():
        raise CmsnetError("no report.json in this folder", folder)
    try:
        report = json.loads(report_path.read_text())
        artifact = folder / report["artifact"]
        listed = report["files"]
        record = report["verification"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CmsnetError(
            f"report.json is not a cmsnet-export report ({exc})", report_path
        ) from None
    problems = []
    for name, entry in listed.items():
        path = folder / name
        if not path.is_file():
            problems.append(f"{name} is missing")
        elif sha256(path) != entry["sha256"]:
            problems.append(f"{name} does not match its sha256 in the report")
    if artifact.is_file() and sha256(artifact) != report["artifact_sha256"]:
        problems.append(f"{artifact.name} is not the artefact the report describes")
    if problems:
        raise CmsnetError("; ".join(problems), folder)
    data_cfg = report["recipe"]["data"]
    data = (
        builtin_sample(data_cfg["sample_frames"], data_cfg["sample_seed"])
        if report["data"]["builtin_sample"]
        else resolve_data(report["data"]["root"])
    )
    by_rel = {f.rel: f for f in data.frames}
    missing = [rel for rel in record["frames"] if rel not in by_rel]
    if missing:
        raise CmsnetError(f"verification frames not found in {data.source}: {missing}", folder)
    h, w = report["model"]["input_shape"][2:]
    frames, images, labels = load_frames([by_rel[r] for r in record["frames"]], (h, w))
    predictor = OrtPredictor(artifact)
    classes = predictor.metadata.class_names
    cm = ConfusionMatrix(len(classes))
    for i in range(len(frames)):
        cm.update(labels[i], predictor(images[i : i + 1])[0])
    measured = scores(cm, classes).miou
    delta = 100 * abs((measured or 0) - (record["miou"] or 0))
    result = {
        "folder": str(folder),
        "artifact": artifact.name,
        "sha256": "ok",
        "frames": len(frames),
        "miou_report": record["miou"],
        "miou_measured": measured,
        "delta_pp": delta,
    }
    if delta > TOLERANCE_PP:
        raise CmsnetError(
            f"the artefact scores mIoU {100 * (measured or 0):.2f} % on the verification frames, "
            f"the report says {100 * (record['miou'] or 0):.2f} %",
            folder,
        )
    return result
