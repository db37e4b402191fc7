"""Reference vs artefact under the thesis's synthetic impairments: fog and Gaussian noise.

Compression can cost more accuracy on hard frames than on clean ones (quantisation ranges
calibrated on clear days clip a foggy frame's compressed contrast), which a clean-frame mIoU
drop does not show. So the same eval frames are impaired at increasing severity and both the
PyTorch reference and the ONNX artefact are scored on each level; the curves should fall
together, and a gap that widens with severity is the warning sign.

Severity, one ``level`` in 0–1 per step, mapped per impairment:

* **fog** — ``level`` is the fog *density*, applied to every frame. The thesis fogged a growing
  fraction of frames at one density; with the handful of frames a check uses, a fraction moves
  in coarse steps (2 frames: 0, 50 or 100 %), whereas density degrades every frame smoothly.
  Fog follows the atmospheric scattering model ``I = J·t + A·(1 − t)`` with airlight ``A`` a
  grey-white and transmission ``t = exp(−3·level·d)``, where the depth proxy ``d`` falls
  linearly from 1 at the top row (horizon, far) to 0.15 at the bottom (ground in front of the
  vehicle): at level 1 the top of the frame keeps 5 % of its contrast, the bottom 64 %.
* **noise** — additive Gaussian noise of standard deviation ``25 % × level`` of the 0–255 range,
  clipped back to bytes, seeded per level so runs repeat exactly.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .artefact_metadata import ArtefactMetadata
from .bench import sha256
from .checkpoint import load_checkpoint
from .data.kamino import load_frames, spread
from .data.sample import resolve_data
from .errors import CmsnetError
from .metrics import miou_drop_pp
from .report.format import pct
from .report.html import render_robustness_html
from .report.plots import png_bytes, robustness_curves
from .runtimes import OrtPredictor, Predictor, TorchPredictor
from .scoring import evaluate
from .uncertainty import CONFIDENCE, Counts, paired_intervals

#: Fog airlight (RGB): a slightly blue grey-white, as real fog looks on camera.
AIRLIGHT = np.array([225.0, 228.0, 232.0], dtype=np.float32)
FOG_BETA = 3.0
FOG_NEAR_DEPTH = 0.15
NOISE_MAX_STD = 0.25  # of the 0–255 range, at level 1
DEFAULT_LEVELS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)


def fog(images: np.ndarray, level: float, rng: np.random.Generator | None = None) -> np.ndarray:
    """N×H×W×3 uint8 frames under fog of density ``level`` (0 = clear, 1 = dense)."""
    if level <= 0:
        return images.copy()
    h = images.shape[1]
    depth = FOG_NEAR_DEPTH + (1.0 - FOG_NEAR_DEPTH) * (1.0 - np.linspace(0.0, 1.0, h))
    t = np.exp(-FOG_BETA * level * depth).astype(np.float32)[None, :, None, None]
    out = images.astype(np.float32) * t + AIRLIGHT * (1.0 - t)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def noise(images: np.ndarray, level: float, rng: np.random.Generator | None = None) -> np.ndarray:
    """N×H×W×3 uint8 frames plus Gaussian noise of std ``25 % × level`` of the range."""
    if level <= 0:
        return images.copy()
    rng = rng or np.random.default_rng(0)
    std = NOISE_MAX_STD * level * 255.0
    out = images.astype(np.float32) + rng.normal(0.0, std, images.shape).astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


IMPAIRMENTS: dict[str, tuple[Callable[..., np.ndarray], float, str]] = {
    # name → (function, severity % at level 1, axis label)
    "fog": (fog, 100.0, "fog density (%)"),
    "noise": (noise, 100.0 * NOISE_MAX_STD, "noise std (% of the 0–255 range)"),
}
#: How each impairment is made, in words, for the report (robustness.json and .html).
METHOD = {
    "fog": (
        f"every frame fogged with density = level: I = J·t + A·(1−t), A = "
        f"{AIRLIGHT.astype(int).tolist()}, t = exp(−{FOG_BETA:g}·level·d), depth proxy d "
        f"from 1 (top row) to {FOG_NEAR_DEPTH:g} (bottom row)"
    ),
    "noise": f"additive Gaussian noise, std = {100 * NOISE_MAX_STD:.0f} % × level of 0–255, clipped",
}


def robustness(
    artifact_onnx: str | Path,
    reference_checkpoint: str | Path,
    data_root: Path | None,
    frames: int = 8,
    levels: Sequence[float] = DEFAULT_LEVELS,
    impairments: Sequence[str] = ("fog", "noise"),
    out_dir: Path | None = None,
    split: str = "test",
    seed: int = 0,
    threads: int = 2,
    log: Callable[[str], None] = lambda _: None,
    metadata: ArtefactMetadata | None = None,
) -> dict[str, Any]:
    """mIoU of the reference (PyTorch checkpoint) and the artefact at each impairment level.

    Writes ``robustness.json``, ``robustness.html`` (self-contained) and ``robustness.png`` to
    ``out_dir`` when given. Level 0 is the clean frames, evaluated once and shared by the curves.
    """
    artifact_onnx, reference_checkpoint = Path(artifact_onnx), Path(reference_checkpoint)
    levels = _checked_levels(artifact_onnx, impairments, levels)
    checkpoint = load_checkpoint(reference_checkpoint)
    size = (int(checkpoint.config.input_size[0]), int(checkpoint.config.input_size[1]))
    predictors: dict[str, Predictor] = {
        "reference": TorchPredictor(checkpoint.model, threads=threads),
        "artifact": _artifact_predictor(
            artifact_onnx, reference_checkpoint, size, threads, metadata
        ),
    }
    data = resolve_data(data_root)
    kept, images, labels = load_frames(spread(data.split(split), frames), size, warn=log)

    def score(impaired: np.ndarray, what: str) -> dict[str, Any]:
        res = evaluate(predictors, kept, impaired, labels, checkpoint.class_names, description=what)
        ref, art = res["reference"], res["artifact"]
        counts = Counts.paired(ref, art, checkpoint.class_names)
        intervals = paired_intervals(counts)
        return {
            "reference_miou": ref.overall.miou,
            "artifact_miou": art.overall.miou,
            "drop_pp": miou_drop_pp(ref.overall.miou, art.overall.miou),
            "drop_pp_interval": intervals["miou_drop_pp"],
            "agreement": art.agreement,
            "agreement_interval": intervals["pixel_agreement"],
            "classes_counted": list(ref.overall.counted),
        }

    report: dict[str, Any] = {
        "artifact": str(artifact_onnx),
        "artifact_sha256": sha256(artifact_onnx),
        "reference": str(reference_checkpoint),
        "data": data.source,
        "split": split,
        "frames": [f.rel for f in kept],
        "input_size": list(size),
        "seed": seed,
        "method": dict(METHOD),
        "intervals": f"{100 * CONFIDENCE:g} % paired bootstrap over the frames' sequences",
        "curves": _curves(score, images, levels, impairments, seed, log),
    }
    # the impairments leave the ground truth alone: every level counts the same classes
    first: dict[str, Any] = next(iter(report["curves"].values()), [{}])[0]
    report["classes_counted"] = first.get("classes_counted", [])
    if out_dir is not None:
        write_outputs(report, Path(out_dir))
    return report


def _checked_levels(
    artifact_onnx: Path, impairments: Sequence[str], levels: Sequence[float]
) -> list[float]:
    """The levels in order, once the artefact, the impairments and the levels are all valid."""
    if not artifact_onnx.is_file():
        raise CmsnetError("ONNX file not found", artifact_onnx)
    unknown = [i for i in impairments if i not in IMPAIRMENTS]
    if unknown:
        raise CmsnetError(f"unknown impairments {unknown}; known: {', '.join(IMPAIRMENTS)}")
    ordered = sorted({float(v) for v in levels})
    if not ordered or ordered[0] < 0 or ordered[-1] > 1:
        raise CmsnetError(f"levels must lie in 0–1, got {ordered}")
    return ordered


def _artifact_predictor(
    artifact_onnx: Path,
    reference_checkpoint: Path,
    size: tuple[int, int],
    threads: int,
    metadata: ArtefactMetadata | None,
) -> OrtPredictor:
    """The artefact's session, refused when its input size is not the reference's."""
    artifact = OrtPredictor(artifact_onnx, threads=threads, metadata=metadata)
    dims = artifact.input_size()
    if dims is not None and dims != size:
        raise CmsnetError(
            f"the artefact takes {dims[0]}×{dims[1]} frames but the checkpoint "
            f"{reference_checkpoint} was built for {size[0]}×{size[1]}; is it the right reference?",
            artifact_onnx,
        )
    return artifact


def _curves(
    score: Callable[[np.ndarray, str], dict[str, Any]],
    images: np.ndarray,
    levels: Sequence[float],
    impairments: Sequence[str],
    seed: int,
    log: Callable[[str], None],
) -> dict[str, list[dict[str, Any]]]:
    """Each impairment's scores at each level (the clean frames scored once for all curves)."""
    clean = score(images, "clean frames") if levels[0] == 0 else None
    curves: dict[str, list[dict[str, Any]]] = {}
    for name in impairments:
        impair, max_pct, label = IMPAIRMENTS[name]
        rows = []
        for i, level in enumerate(levels):
            if level == 0 and clean is not None:
                result = clean
            else:
                rng = np.random.default_rng([seed, i])
                result = score(impair(images, level, rng), f"{name} {100 * level:.0f} %")
            rows.append(
                {
                    "level": level,
                    "severity_pct": max_pct * level,
                    "severity_label": label,
                    **result,
                }
            )
            log(
                f"{name} at {max_pct * level:.1f} %: reference mIoU "
                f"{pct(result['reference_miou'])} %, artefact {pct(result['artifact_miou'])} %"
            )
        curves[name] = rows
    return curves


def write_outputs(report: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """robustness.json, robustness.html and robustness.png in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out_dir / "robustness.json",
        "html": out_dir / "robustness.html",
        "png": out_dir / "robustness.png",
    }
    paths["json"].write_text(json.dumps(report, indent=2), encoding="utf-8")
    paths["html"].write_text(render_robustness_html(report), encoding="utf-8")
    fig = robustness_curves(report["curves"])
    if fig is not None:
        paths["png"].write_bytes(png_bytes(fig))
    return paths
