"""Checkpoints: safetensors weights plus a JSON sidecar that says what they are.

Weights are never unpickled: safetensors is the format, and a legacy ``.pt``/``.pth`` file is read
only when the caller allows it explicitly, and then with ``weights_only=True``.
The arrangement config is stored both in the safetensors header (so the weights alone describe
the network) and in the sidecar (with classes, normalisation, training data and metrics), including
the graph the weights were trained in (padding, dilation). A checkpoint that records no graph was
written before the graph modes existed, so it is read as :data:`LEGACY_GRAPH` (the shipped
``artifacts/checkpoints`` are such files and stay as they are).
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save

from .data.labelme import CLASSES
from .errors import CheckpointError
from .models.cmsnet import LEGACY_GRAPH, ArrangementConfig, CMSNet

NORMALISATION = {"scale": 1 / 127.5, "offset": -1.0, "formula": "x/127.5 - 1", "channels": "RGB"}


@dataclass
class Checkpoint:
    """A loaded checkpoint: the network (eval mode) and its sidecar metadata."""

    model: CMSNet
    config: ArrangementConfig
    class_names: list[str]
    path: Path
    meta: dict[str, Any] = field(default_factory=dict)


def sidecar_path(path: Path) -> Path:
    return path.with_suffix(".json")


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(
    model: CMSNet,
    path: str | Path,
    class_names: list[str] | tuple[str, ...] = CLASSES,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write ``path`` (safetensors) and its sidecar atomically."""
    path = Path(path)
    config = model.config
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    header = {"arrangement": config.model_dump_json(), "class_names": json.dumps(list(class_names))}
    data = canonical_header(save(tensors, metadata=header))
    _atomic_write(path, lambda tmp: tmp.write_bytes(data))
    sidecar = {
        "arrangement": config.name,
        "config": config.model_dump(),
        "graph": {"padding": config.padding, "dilation": config.dilation},
        "class_names": list(class_names),
        "input_size": list(config.input_size),
        "normalisation": NORMALISATION,
        **(meta or {}),
    }
    _atomic_write(sidecar_path(path), lambda tmp: tmp.write_text(json.dumps(sidecar, indent=2)))
    return path


def canonical_header(data: bytes) -> bytes:
    """The safetensors bytes with the header's metadata in sorted order.

    safetensors writes its metadata from a Rust HashMap, whose order is random per process, so
    the same network saved twice gave two files with different sha256 (and an artefact's
    metadata records its checkpoint's): sorted, a checkpoint is a function of its contents.
    The header keeps its length (the padding absorbs any difference), so offsets do not move.
    """
    (length,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + length])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    if len(text) > length:  # cannot happen for the same content; keep the file as written
        return data
    return data[:8] + text.ljust(length) + data[8 + length :]


def _read_tensors(path: Path, allow_pickle: bool) -> tuple[dict[str, torch.Tensor], dict]:
    if path.suffix in (".pt", ".pth"):
        if not allow_pickle:
            raise CheckpointError(
                "legacy PyTorch checkpoints are pickles and can run code; convert it to "
                "safetensors, or set model.allow_legacy_checkpoint: true to read it with weights_only=True",
                path,
            )
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many kinds for untrusted/corrupt pickles
            raise CheckpointError(f"cannot read legacy checkpoint: {exc}", path) from None
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        return dict(state), {}
    try:
        with safe_open(str(path), "pt") as handle:  # one read: tensors and header together
            header = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"not a readable safetensors file ({exc})", path) from None
    return tensors, header


def _recorded(path: Path, header: dict[str, str]) -> tuple[str | None, dict[str, Any]]:
    """The arrangement JSON ``path`` records (its header's, else its sidecar's) and the sidecar:
    one reading for :func:`load_checkpoint` and :func:`recorded_arrangement`."""
    sidecar: dict[str, Any] = {}
    if sidecar_path(path).is_file():
        try:
            sidecar = json.loads(sidecar_path(path).read_text())
        except json.JSONDecodeError as exc:
            raise CheckpointError(
                f"sidecar is not valid JSON ({exc})", sidecar_path(path)
            ) from None
    raw = header.get("arrangement") or (
        json.dumps(sidecar["config"]) if "config" in sidecar else None
    )
    return raw, sidecar


def _stored_config(
    raw: str | None, expected: ArrangementConfig | None, path: Path
) -> ArrangementConfig:
    """The recorded arrangement (a file recording no graph is :data:`LEGACY_GRAPH`'s), or
    ``expected`` when nothing is recorded."""
    if raw is None and expected is None:
        raise CheckpointError("no arrangement recorded in the file or its sidecar", path)
    try:
        recorded = json.loads(raw) if raw else None
        if not isinstance(recorded, dict | None):
            raise ValueError("not a JSON object")
        return (
            ArrangementConfig.model_validate({**LEGACY_GRAPH, **recorded})
            if recorded is not None
            else expected.model_copy(update=LEGACY_GRAPH)  # type: ignore[union-attr]
        )
    except ValueError as exc:  # json.JSONDecodeError and pydantic's ValidationError are both
        raise CheckpointError(f"recorded arrangement is invalid: {exc}", path) from None


def recorded_arrangement(path: str | Path) -> str | None:
    """The arrangement name a checkpoint records, read from its header or sidecar alone.

    A sweep validates dozens of variants before anything runs; reading the weights of each to
    learn that a variant pairs CM4 weights with ``model.arrangement: CM5`` would cost seconds per
    variant, the header costs nothing. ``None``: the file records none or cannot be read
    (:func:`load_checkpoint` says what is wrong with it when it runs).
    """
    path = Path(path)
    try:
        header: dict[str, str] = {}
        if path.suffix == ".safetensors":
            with safe_open(str(path), "pt") as handle:
                header = handle.metadata() or {}
        raw, _ = _recorded(path, header)
        return _stored_config(raw, None, path).name if raw else None
    except (CheckpointError, SafetensorError, OSError, ValueError):
        return None


def load_checkpoint(
    path: str | Path,
    expected: ArrangementConfig | None = None,
    allow_pickle: bool = False,
) -> Checkpoint:
    """Load, validate against the arrangement (names, shapes, finite values) and return eval mode."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("checkpoint not found", path)
    tensors, header = _read_tensors(path, allow_pickle)
    raw, sidecar = _recorded(path, header)
    stored = _stored_config(raw, expected, path)
    if expected is not None:
        differs = {
            key: (getattr(stored, key), getattr(expected, key))
            for key in ("backbone", "output_stride", "pyramid", "shortcut", "num_classes")
            if getattr(stored, key) != getattr(expected, key)
        }
        if differs:
            what = ", ".join(f"{k}: file has {a}, expected {b}" for k, (a, b) in differs.items())
            raise CheckpointError(f"checkpoint is for another arrangement ({what})", path)
    class_names = (
        json.loads(header["class_names"])
        if "class_names" in header
        else sidecar.get("class_names", list(CLASSES))
    )
    model = CMSNet(stored)
    _check_state(model, tensors, path)
    model.load_state_dict(tensors, strict=True)
    model.eval()
    return Checkpoint(
        model=model, config=stored, class_names=list(class_names), path=path, meta=sidecar
    )


def _check_state(model: CMSNet, tensors: dict[str, torch.Tensor], path: Path) -> None:
    wanted = model.state_dict()
    missing = sorted(set(wanted) - set(tensors))
    unexpected = sorted(set(tensors) - set(wanted))
    wrong = sorted(
        f"{k} {tuple(tensors[k].shape)} != {tuple(v.shape)}"
        for k, v in wanted.items()
        if k in tensors and tensors[k].shape != v.shape
    )
    problems = []
    if missing:
        problems.append(f"missing tensors {_few(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors {_few(unexpected)}")
    if wrong:
        problems.append(f"wrong shapes {_few(wrong)}")
    if problems:
        raise CheckpointError(
            f"does not match arrangement {model.config.name}: " + "; ".join(problems), path
        )
    bad = [
        k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
    if bad:
        raise CheckpointError(f"NaN or Inf in tensors {_few(bad)}", path)


def _few(names: list[str], limit: int = 5) -> str:
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more
