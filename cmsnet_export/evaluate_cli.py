"""``cmsnet-export eval``: a checkpoint or an ONNX file on a split of a Kamino tree."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from .artefact_metadata import ArtefactMetadata
from .data.kamino import load_frames
from .data.sample import resolve_data
from .errors import CmsnetError
from .runtimes import OrtPredictor, Predictor, TorchPredictor
from .scoring import evaluate


def _predictor(
    model: Path, size: tuple[int, int] | None, metadata: ArtefactMetadata | None
) -> tuple[Predictor, tuple[int, int], list[str]]:
    if not model.is_file():
        raise CmsnetError("model file not found", model)
    if model.suffix == ".onnx":
        predictor = OrtPredictor(model, metadata=metadata)
        size = size or predictor.input_size()
        if size is None:
            raise CmsnetError("the graph has no static input size; give --input HxW", model)
        return predictor, size, predictor.metadata.class_names
    from .checkpoint import load_checkpoint

    ckpt = load_checkpoint(model)
    return TorchPredictor(ckpt.model), size or tuple(ckpt.config.input_size), ckpt.class_names  # type: ignore[return-value]


def evaluate_model(
    model: Path,
    data_root: Path | None,
    split: str,
    limit: int | None,
    size: tuple[int, int] | None,
    strict: bool,
    log: Callable[[str], None],
    metadata: ArtefactMetadata | None = None,
) -> dict[str, Any]:
    predictor, size, classes = _predictor(model, size, metadata)
    data = resolve_data(data_root, strict=strict)
    frames, images, labels = load_frames(data.split(split)[:limit], size, strict=strict, warn=log)
    result = evaluate({"model": predictor}, frames, images, labels, classes)["model"]
    return {
        "model": str(model),
        "data": data.source,
        "split": split,
        "input_size": list(size),
        **result.to_dict(),
    }


def print_evaluation(result: dict[str, Any], console: Console) -> None:
    def pct(v: float | None) -> str:
        return "absent" if v is None else f"{100 * v:.2f}"

    table = Table(
        title=f"{result['model']} on {result['data']} ({result['split']}, {result['frames']} frames)"
    )
    for col in ("class", "IoU %", "acc %", "pixels"):
        table.add_column(col)
    for name, s in result["per_class"].items():
        table.add_row(name, pct(s["iou"]), pct(s["acc"]), f"{s['pixels']:,}")
    console.print(table)
    cond = Table(title="per condition")
    for col in ("condition", "frames", "mIoU %", "headline mIoU %", "Pacc %"):
        cond.add_column(col)
    for tag, s in result["per_condition"].items():
        cond.add_row(tag, str(s["frames"]), pct(s["miou"]), pct(s["miou_headline"]), pct(s["pacc"]))
    console.print(cond)
    console.print(
        f"mIoU {pct(result['miou'])} %, headline mIoU {pct(result['miou_headline'])} %, "
        f"FWIoU {pct(result['fwiou'])} %, Pacc {pct(result['pacc'])} %, mCPacc {pct(result['mcpacc'])} %"
    )
