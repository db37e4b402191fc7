"""``cmsnet-export predict``: an artefact on the team's own images, LabelMe files and videos.

The first thing a perception engineer does with a model is look at what it does on their own
camera frames and drive videos. Each frame is resized to the artefact's input as every training
and evaluation frame was (:func:`resize_image`), fed as the artefact's metadata says, and its
labels are brought back to the frame's own size, so the pictures line up with the source. A file
that cannot be read is one warning naming it; the other inputs go on, and the run ends with an
error listing the failures (non-zero exit) so a script notices.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from .artefact_metadata import ArtefactMetadata, resolve_metadata
from .data.kamino import resize_image
from .errors import CmsnetError, DataError
from .progress import progress_bar
from .render import colourise, disagreement, overlay

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
LABELME_SUFFIX = ".json"
Runtime = Literal["onnxruntime", "openvino"]


@dataclass
class Source:
    """One input: a still (image or LabelMe file) or a video, and where its outputs go."""

    path: Path
    stem: Path  # output name relative to --out, without suffix
    video: bool


@dataclass
class PredictResult:
    written: list[Path] = field(default_factory=list)
    frames: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    agreement: dict[str, float] = field(default_factory=dict)


def collect(inputs: Sequence[Path]) -> list[Source]:
    """Files and folders (searched recursively: a Kamino root is a folder of LabelMe files)."""
    wanted = (*IMAGE_SUFFIXES, *VIDEO_SUFFIXES, LABELME_SUFFIX)
    sources: list[Source] = []
    for given in inputs:
        if given.is_dir():
            found = sorted(p for p in given.rglob("*") if p.suffix.lower() in wanted)
            if not found:
                raise CmsnetError("no image, LabelMe or video file in this folder", given)
            base = given
        elif given.exists():
            found, base = [given], given.parent
        else:
            raise CmsnetError("no such file or folder", given)
        for p in found:
            rel = p.relative_to(base)
            sources.append(Source(p, rel.with_suffix(""), p.suffix.lower() in VIDEO_SUFFIXES))
    return sources


def read_still(path: Path) -> np.ndarray:
    """An RGB uint8 image from a jpg/png or a LabelMe file (its embedded or sibling image)."""
    if path.suffix.lower() == LABELME_SUFFIX:
        from .data.labelme import read_labelme

        return read_labelme(path).image
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError("cannot be read as an image (truncated or not an image file)", path)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    """Written beside its final name and renamed, so an interrupted run leaves no broken PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise CmsnetError("could not write the image", path)
    os.replace(tmp, path)
    return path


def make_predictor(
    path: Path, runtime: Runtime, metadata: ArtefactMetadata, threads: int, name: str
) -> Any:
    if runtime == "openvino":
        from .runtimes import OpenVinoPredictor

        return OpenVinoPredictor(path, threads, metadata=metadata)
    from .runtimes import OrtPredictor

    return OrtPredictor(path, threads=threads, name=name, metadata=metadata)


class Painter:
    """Labels for one frame (by one or two artefacts) → the pictures ``predict`` writes."""

    def __init__(self, predictors: list[Any], size: tuple[int, int], palette: np.ndarray):
        self.predictors, self.size, self.palette = predictors, size, palette

    def labels(self, image: np.ndarray) -> list[np.ndarray]:
        small = resize_image(image, self.size)[None]
        h, w = image.shape[:2]
        return [
            cv2.resize(
                p(small)[0].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST
            ).astype(np.int64)
            for p in self.predictors
        ]

    def panel(self, image: np.ndarray, labels: list[np.ndarray]) -> np.ndarray:
        """The overlay, or with a second artefact: overlay A | overlay B | disagreement."""
        views = [overlay(image, lb, palette=self.palette) for lb in labels]
        if len(labels) == 2:
            views.append(disagreement(image, labels[0], labels[1]))
        return np.concatenate(views, axis=1)


def predict(
    artifact: Path,
    inputs: Sequence[Path],
    out_dir: Path,
    runtime: Runtime = "onnxruntime",
    overlays: bool = False,
    video: bool = False,
    compare: Path | None = None,
    threads: int = 2,
    metadata: ArtefactMetadata | None = None,
    warn: Callable[[str], None] = print,
) -> PredictResult:
    """Colourised labels (and overlays, comparison panels, overlay videos) for every input."""
    metadata = metadata or resolve_metadata(artifact)
    size = metadata.input.size
    if size is None:
        raise CmsnetError("the artefact's metadata gives no input size", artifact)
    predictors = [make_predictor(artifact, runtime, metadata, threads, artifact.stem)]
    if compare is not None:
        other = resolve_metadata(compare)
        if other.input.size != size:
            raise CmsnetError(
                f"takes {other.input.size} frames, {artifact} takes {size}; compare like with like",
                compare,
            )
        predictors.append(make_predictor(compare, runtime, other, threads, compare.stem))
    palette = np.array([c.colour for c in metadata.classes], dtype=np.uint8)
    painter = Painter(predictors, size, palette)
    sources = collect(inputs)
    result = PredictResult()
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with progress_bar() as bar:
        stills = sum(not s.video for s in sources)
        task = bar.add_task("predicting", total=stills or None, info="")
        for source in sources:
            try:
                if source.video:
                    _predict_video(source, out_dir, painter, video, overlays, result, bar, task)
                else:
                    _predict_still(source, out_dir, painter, overlays, result)
            except CmsnetError as exc:
                result.failed[str(source.path)] = exc.message
                warn(f"warning: {source.path}: {exc.message}")
            elapsed = time.perf_counter() - started
            bar.update(task, completed=result.frames, info=f"{result.frames / elapsed:.1f} FPS")
    summary = {
        "artifact": str(artifact),
        "compare": str(compare) if compare else None,
        "runtime": runtime,
        "frames": result.frames,
        "seconds": round(time.perf_counter() - started, 2),
        "written": [str(p.relative_to(out_dir)) for p in result.written],
        "agreement": result.agreement,
        "failed": result.failed,
    }
    (out_dir / "predict.json").write_text(json.dumps(summary, indent=2))
    return result


def _predict_still(
    source: Source, out: Path, painter: Painter, overlays: bool, result: PredictResult
) -> None:
    image = read_still(source.path)
    labels = painter.labels(image)
    result.frames += 1
    stem = out / source.stem
    result.written.append(
        _write_png(stem.with_name(stem.name + ".labels.png"), colourise(labels[0], painter.palette))
    )
    if overlays or len(labels) == 2:
        kind = ".compare.png" if len(labels) == 2 else ".overlay.png"
        result.written.append(
            _write_png(stem.with_name(stem.name + kind), painter.panel(image, labels))
        )
    if len(labels) == 2:
        result.agreement[str(source.stem)] = float((labels[0] == labels[1]).mean())


def _frames(path: Path) -> tuple[Iterator[np.ndarray], float, int]:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataError("OpenCV cannot open this video", path)
    fps = capture.get(cv2.CAP_PROP_FPS) or 25.0
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)

    def frames() -> Iterator[np.ndarray]:
        try:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    return
                yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        finally:
            capture.release()

    return frames(), fps, count


def _predict_video(
    source: Source,
    out: Path,
    painter: Painter,
    as_video: bool,
    overlays: bool,
    result: PredictResult,
    bar: Any,
    task: Any,
) -> None:
    """With ``as_video``: one overlay video at the source frame rate; else PNGs per frame."""
    frames, fps, count = _frames(source.path)
    stem = out / source.stem
    final = stem.with_name(stem.name + ".overlay.mp4")
    tmp = final.with_name(f".{final.stem}.tmp.mp4")
    writer = None
    seen, agree = 0, 0.0
    total = next(t.total for t in bar.tasks if t.id == task) or 0
    bar.update(task, total=total + count if count else None)
    started = time.perf_counter()
    try:
        for i, image in enumerate(frames):
            labels = painter.labels(image)
            seen += 1
            if len(labels) == 2:
                agree += float((labels[0] == labels[1]).mean())
            if as_video:
                panel = painter.panel(image, labels)
                if writer is None:
                    final.parent.mkdir(parents=True, exist_ok=True)
                    h, w = panel.shape[:2]
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
                writer.write(cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
            else:
                frame_stem = stem / f"frame_{i:06d}"
                result.written.append(
                    _write_png(
                        frame_stem.with_suffix(".labels.png"),
                        colourise(labels[0], painter.palette),
                    )
                )
                if overlays or len(labels) == 2:
                    result.written.append(
                        _write_png(
                            frame_stem.with_suffix(".overlay.png"), painter.panel(image, labels)
                        )
                    )
            elapsed = time.perf_counter() - started
            bar.update(task, completed=result.frames + seen, info=f"{seen / elapsed:.1f} FPS")
    finally:
        if writer is not None:
            writer.release()
    result.frames += seen
    if not seen:
        tmp.unlink(missing_ok=True)
        raise DataError("the video holds no frame OpenCV can decode", source.path)
    if writer is not None:
        os.replace(tmp, final)
        result.written.append(final)
    if len(painter.predictors) == 2:
        result.agreement[str(source.stem)] = agree / seen
