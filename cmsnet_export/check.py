"""Does the artefact give the same labels in every runtime it may be deployed with?

Like Polygraphy's backend comparison: the same eval frames go through ONNX Runtime on the CPU
(the runtime the report measured, so the reference here) and through every other runtime present
on this machine — OpenVINO on the CPU when the ``openvino`` package is installed, ONNX Runtime's
CUDA and TensorRT execution providers when this onnxruntime build has them. Each runtime's labels
are compared pixel by pixel with the reference's. A converter or kernel bug (an op OpenVINO
fuses differently, a TensorRT precision fallback) shows up as disagreement long before anyone
looks at mIoU, so the agreement has a threshold and falling below it fails the check.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .artefact_metadata import ArtefactMetadata, resolve_metadata
from .bench import sha256
from .data.kamino import Frame, load_frames, spread
from .data.sample import resolve_data
from .errors import CmsnetError
from .latency import time_predictors
from .runtimes import OpenVinoPredictor, OrtPredictor, to_labels
from .scoring import Evaluation, evaluate

REFERENCE = "onnxruntime-cpu"
#: Every runtime the check knows, in the order they are reported.
RUNTIMES: tuple[str, ...] = (
    REFERENCE,
    "openvino-cpu",
    "onnxruntime-cuda",
    "onnxruntime-tensorrt",
)
_ORT_PROVIDERS = {
    "onnxruntime-cuda": ["CUDAExecutionProvider"],
    "onnxruntime-tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider"],
}


def available_runtimes() -> dict[str, str | None]:
    """Each known runtime → ``None`` when usable here, else why not (for the report)."""
    import onnxruntime as ort

    providers = ort.get_available_providers()
    out: dict[str, str | None] = {REFERENCE: None}
    try:
        import openvino  # noqa: F401
    except ImportError:
        out["openvino-cpu"] = (
            "the openvino package is not installed (pip install 'cmsnet-export[openvino]')"
        )
    else:
        out["openvino-cpu"] = None
    for name, wanted in _ORT_PROVIDERS.items():
        missing = [p for p in wanted if p not in providers]
        out[name] = (
            f"this onnxruntime build has no {missing[0]} (installed providers: {', '.join(providers)})"
            if missing
            else None
        )
    return out


def make_predictor(
    name: str, path: Path, threads: int, metadata: ArtefactMetadata | None = None
) -> OrtPredictor | OpenVinoPredictor:
    if name == "openvino-cpu":
        return OpenVinoPredictor(path, threads, metadata=metadata)
    predictor = OrtPredictor(
        path, threads=threads, providers=_ORT_PROVIDERS.get(name), name=name, metadata=metadata
    )
    if name != REFERENCE:
        used = predictor.session.get_providers()
        if used[0] != _ORT_PROVIDERS[name][0]:
            raise CmsnetError(f"{name}: ONNX Runtime fell back to {used[0]}", path)
    return predictor


class _Recording:
    """A predictor that keeps each frame's raw output, for the largest-difference column."""

    def __init__(self, predictor: Any) -> None:
        self.predictor, self.name = predictor, predictor.name
        self.raws: list[np.ndarray] = []

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        raw = np.asarray(self.predictor.raw(self.predictor.prepare(frames)))
        self.raws.append(raw)
        return to_labels(raw, frames.shape[1:3])


def agreement_report(
    scored: Mapping[str, Evaluation],
    raws: Mapping[str, list[np.ndarray]],
    threshold: float,
    reference: str = REFERENCE,
) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Per runtime: pixel agreement with ``reference`` (overall and worst frame), the largest raw
    output difference when outputs are floats, and mIoU against the ground truth; plus one failure
    message per runtime below ``threshold``. ``scored`` comes from :func:`evaluate` with
    ``reference`` first and every prediction kept.
    """
    ref = scored[reference].predictions
    out: dict[str, dict[str, Any]] = {}
    failures = []
    for name, result in scored.items():
        per_frame = [float((p == r).mean()) for p, r in zip(result.predictions, ref, strict=True)]
        agreement = float(result.agreement or 0.0)
        passed = agreement >= threshold
        out[name] = {
            "agreement": agreement,
            "min_frame_agreement": min(per_frame) if per_frame else None,
            "max_abs_diff": _max_abs_diff(raws.get(name), raws[reference]),
            "miou": result.overall.miou,
            "passed": passed,
        }
        if not passed:
            failures.append(
                f"{name} agrees with {reference} on {100 * agreement:.3f} % of pixels, below the "
                f"threshold {100 * threshold:.3f} % (worst frame {100 * min(per_frame):.3f} %)"
            )
    return out, failures


def _max_abs_diff(outputs: list[np.ndarray] | None, reference: list[np.ndarray]) -> float | None:
    """The largest |difference| between two runtimes' float outputs (None for label outputs)."""
    if outputs is None or not all(
        np.issubdtype(a.dtype, np.floating) and a.shape == b.shape
        for a, b in zip(outputs, reference, strict=True)
    ):
        return None
    return max(
        float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
        for a, b in zip(outputs, reference, strict=True)
    )


def check(
    onnx_path: str | Path,
    data_root: Path | None,
    frames: int = 8,
    runtimes: Sequence[str] | None = None,
    threshold: float = 0.995,
    iterations: int = 5,
    threads: int = 2,
    split: str = "test",
    size: tuple[int, int] | None = None,
    log: Callable[[str], None] = lambda _: None,
    metadata: ArtefactMetadata | None = None,
) -> dict[str, Any]:
    """Run the artefact in every runtime present (or those in ``runtimes``) on the same frames.

    Returns the agreement, mIoU and latency of each runtime, the runtimes that are not available
    and why, and ``passed`` (every runtime's agreement ≥ ``threshold``; ``failures`` says which
    were not). The reference, ONNX Runtime CPU, is checked too, so a threshold above 1 always
    fails (a way to test the failure path).
    """
    path = Path(onnx_path)
    if not path.is_file():
        raise CmsnetError("ONNX file not found", path)
    if frames < 1 or iterations < 1:
        raise CmsnetError("frames and iterations must be ≥ 1")
    present = available_runtimes()
    chosen = _chosen(runtimes, present)
    metadata = metadata or resolve_metadata(path)
    predictors, broken = _load_predictors(chosen, path, threads, metadata)
    size = size or predictors[REFERENCE].input_size()
    if size is None:
        raise CmsnetError("the graph has no static input size; give the size to check at", path)
    data = resolve_data(data_root)
    kept, images, labels = load_frames(spread(data.split(split), frames), size, warn=log)
    log(f"checking {len(kept)} frames at {size[0]}×{size[1]} in {', '.join(predictors)}")
    results, failures = _agreement(
        predictors, kept, images, labels, metadata.class_names, threshold
    )
    for name, latency in _latency(predictors, images[:1], iterations, threads).items():
        results[name] |= {"runtime": latency["runtime"], "latency": latency}
    for name, message in broken.items():
        results[name] = {"error": message, "passed": False}
        failures.append(f"{name} cannot run the artefact: {message}")
    return {
        "artifact": str(path),
        "artifact_sha256": sha256(path),
        "data": data.source,
        "split": split,
        "frames": [f.rel for f in kept],
        "input_size": list(size),
        "threshold": threshold,
        "reference": REFERENCE,
        "runtimes": results,
        "unavailable": {n: why for n, why in present.items() if why and n not in predictors},
        "passed": not failures,
        "failures": failures,
        "notes": [] if len(predictors) > 1 else [ALONE],
    }


#: The note of a check that had nothing to compare the reference with.
ALONE = (
    "only ONNX Runtime CPU is present here, so no other runtime was compared; install "
    "openvino (the [openvino] extra) or onnxruntime-gpu for a real comparison"
)


def _chosen(requested: Sequence[str] | None, present: dict[str, str | None]) -> list[str]:
    """The runtimes to run, reference first: those requested (each must be usable here), or
    every one present."""
    if not requested:
        return [r for r in RUNTIMES if present[r] is None]
    unknown = [r for r in requested if r not in RUNTIMES]
    if unknown:
        raise CmsnetError(f"unknown runtimes {unknown}; known: {', '.join(RUNTIMES)}")
    absent = [f"{r} ({present[r]})" for r in requested if present[r]]
    if absent:
        raise CmsnetError(f"requested runtimes are not available here: {'; '.join(absent)}")
    return [r for r in RUNTIMES if r in requested or r == REFERENCE]


def _load_predictors(
    chosen: Sequence[str], path: Path, threads: int, metadata: ArtefactMetadata
) -> tuple[dict[str, OrtPredictor | OpenVinoPredictor], dict[str, str]]:
    """Each chosen runtime's predictor, and why each that could not load the artefact did not
    (a finding of the check, not a usage error; the reference must load)."""
    predictors = {REFERENCE: make_predictor(REFERENCE, path, threads, metadata)}
    broken: dict[str, str] = {}
    for name in chosen[1:]:
        try:
            predictors[name] = make_predictor(name, path, threads, metadata)
        except CmsnetError as exc:
            broken[name] = exc.message
    return predictors, broken


def _agreement(
    predictors: Mapping[str, OrtPredictor | OpenVinoPredictor],
    frames: Sequence[Frame],
    images: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    threshold: float,
) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Every runtime scored on the same frames, its raw outputs kept, then compared."""
    recording = {n: _Recording(p) for n, p in predictors.items()}
    scored = evaluate(
        recording, frames, images, labels, class_names, keep_predictions=len(frames), progress=False
    )
    return agreement_report(scored, {n: r.raws for n, r in recording.items()}, threshold)


def _latency(
    predictors: Mapping[str, OrtPredictor | OpenVinoPredictor],
    frame: np.ndarray,
    iterations: int,
    threads: int,
) -> dict[str, dict[str, Any]]:
    """Every runtime timed on the same frame, interleaved (batch 1, one warm-up run)."""
    return time_predictors(predictors, frame, iterations, warmup=1, threads=threads).stats
