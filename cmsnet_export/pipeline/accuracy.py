"""The artefact against the unmodified PyTorch network on the same eval frames: every metric,
its intervals, and the record ``cmsnet-export verify`` re-checks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from ..data.kamino import Frame
from ..metrics import miou_drop_pp
from ..onnx_graph import io_description
from ..recipe import Recipe
from ..runtimes import OrtPredictor, TorchPredictor
from ..scoring import condition_drops, evaluate
from ..steps import StepContext
from ..uncertainty import Counts, paired_intervals


@dataclass
class Predictors:
    """The unmodified PyTorch network and the artefact, at the recipe's threads, side by side."""

    reference: TorchPredictor
    artifact: OrtPredictor

    @classmethod
    def of(cls, recipe: Recipe, reference: Any, artifact: Path) -> Predictors:
        lat = recipe.report.latency
        return cls(
            TorchPredictor(reference, name="pytorch", threads=lat.threads),
            OrtPredictor(artifact, threads=lat.threads, providers=lat.providers),
        )


def measure_accuracy(
    recipe: Recipe,
    ctx: StepContext,
    predictors: Predictors,
    eval_frames: list[Frame],
    eval_images: np.ndarray,
    eval_labels: np.ndarray,
    report: dict[str, Any],
) -> dict[str, Any]:
    """The unmodified PyTorch model vs the artefact in ONNX Runtime, same frames; returns the
    evaluation results (report.html draws its examples from them)."""
    ref_predictor, art_predictor = predictors.reference, predictors.artifact
    graph_io = io_description(onnx.load(str(ctx.onnx_path), load_external_data=False))
    report["model"]["outputs"] = graph_io["outputs"]
    report["model"]["inputs"] = graph_io["inputs"]
    results = evaluate(
        {"reference": ref_predictor, "artifact": art_predictor},
        eval_frames,
        eval_images,
        eval_labels,
        ctx.class_names,
        keep_predictions=recipe.report.examples,
    )
    ref, art = results["reference"], results["artifact"]
    counts = Counts.paired(ref, art, ctx.class_names)
    iv = recipe.report.intervals
    report["accuracy"] = {
        "reference": ref.to_dict(),
        "artifact": art.to_dict(),
        "miou_drop_pp": miou_drop_pp(ref.overall.miou, art.overall.miou),
        "miou_headline_drop_pp": miou_drop_pp(ref.overall.miou_headline, art.overall.miou_headline),
        "per_condition_drop_pp": condition_drops(ref, art),
        "pixel_agreement": art.agreement,
        "per_condition_agreement": art.agreement_per_condition,
        "intervals": paired_intervals(counts, iv.confidence, iv.resamples, iv.seed),
        # what compare needs to pair two reports: the per-sequence confusion matrices
        "bootstrap": counts.to_dict(),
    }
    if art_predictor.labels_by:
        report["accuracy"]["artifact_labels"] = art_predictor.labels_by
        report["notes"].append(
            f"The artefact's labels here are computed {art_predictor.labels_by}: ONNX Runtime "
            "runs the file op by op, since its fused int8 kernels compute another network than "
            "the engine; its latency is the file's in ONNX Runtime."
        )
    report["verification"] = verification_record(
        art_predictor, eval_frames, eval_images, eval_labels, ctx.class_names
    )
    return results


VERIFY_FRAMES = 4


def verification_record(
    predictor: OrtPredictor,
    frames: Sequence[Frame],
    images: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
) -> dict[str, Any]:
    """The artefact's scores on the first few eval frames, for ``cmsnet-export verify``."""
    n = min(VERIFY_FRAMES, len(frames))
    scored = evaluate(
        {"artifact": predictor}, frames[:n], images[:n], labels[:n], class_names, progress=False
    )
    s = scored["artifact"].overall
    return {"frames": [f.rel for f in frames[:n]], "miou": s.miou, "pacc": s.pacc}
