"""Keras/TensorFlow CMSNet weights → a zoo model, read with h5py alone (no TensorFlow).

The thesis's training code saves Keras weights as HDF5: Keras 2 ``save_weights`` (root attribute
``layer_names``; per layer a group whose ``weight_names`` attribute lists ``<layer>/<var>:0``
datasets), a Keras 2 full-model ``.h5`` (the same under ``model_weights/``), or Keras 3's
``.weights.h5`` (``layers/<class>[_n]/vars/<i>`` with the layer's name as an attribute; a
``.keras`` archive holds one as ``model.weights.h5``). Every variable is mapped by layer name onto
the zoo's tensors, its layout converted (Conv2D kernels HWIO → OIHW, DepthwiseConv2D kernels
(kh, kw, C, 1) → (C, 1, kh, kw)), and the network is built in the graph the thesis's code trains
(TensorFlow padding, its dilation pattern) at the input size given, since TensorFlow's padding
depends on it.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from .checkpoint import Checkpoint
from .data.labelme import CLASSES
from .errors import CheckpointError
from .models.cmsnet import ARRANGEMENTS, DEFAULT_INPUT, ArrangementConfig, CMSNet, arrangement
from .models.mobilenetv2 import BLOCKS

BN_VARS = {"gamma": "weight", "beta": "bias", "moving_mean": "running_mean", "moving_variance": "running_var"}  # fmt: skip
CONV_VARS = {"kernel": "weight", "depthwise_kernel": "weight", "bias": "bias"}
# Keras 3 numbers a layer's variables instead of naming them; this is their creation order,
# by the layer's class (the prefix of its group's name).
KERAS3_ORDER = {
    "batch_normalization": tuple(BN_VARS),
    "depthwise_conv2d": ("depthwise_kernel", "bias"),
    "conv2d": ("kernel", "bias"),
}

#: The pyramid branches' Keras names, in the zoo's branch order.
PYRAMID_LAYERS = {
    "gpp": {"pool": "spp_0_expand", "conv": "spp_1_expand"},
    "spp": {"pool1": "spp_0_expand", "pool2": "spp_1_expand", "pool3": "spp_2_expand", "conv": "spp_n_expand"},
    "aspp": {"rate1": "aspp_0_expand", "rate2": "aspp_1_expand", "rate3": "aspp_2_expand", "conv": "aspp_n_expand"},
}  # fmt: skip


@dataclass(frozen=True)
class KerasLayer:
    """One Keras layer with weights and the zoo module that takes them."""

    name: str
    module: str  # prefix of the zoo's state-dict names
    kind: str  # "conv" (Conv2D / DepthwiseConv2D) or "bn"


def keras_layers(config: ArrangementConfig) -> list[KerasLayer]:
    """The Keras layers of an arrangement, named as the thesis's model names them."""
    layers = [KerasLayer("Conv1", "backbone.stem.0", "conv")]
    layers.append(KerasLayer("bn_Conv1", "backbone.stem.1", "bn"))
    for index, (expansion, _, _) in enumerate(BLOCKS):
        prefix = "expanded_conv" if index == 0 else f"block_{index}"
        parts = (["expand"] if expansion != 1 else []) + ["depthwise", "project"]
        for position, part in enumerate(parts):
            module = f"backbone.blocks.{index}.conv.{position}"
            layers += _conv_bn(f"{prefix}_{part}", f"{prefix}_{part}_BN", module)
    for branch, name in PYRAMID_LAYERS[config.pyramid].items():
        conv = "pyramid.branches." + (f"{branch}.conv" if branch.startswith("pool") else branch)
        layers += _conv_bn(name, f"{name}_BN", conv)
    layers += _conv_bn("spp_concat_project", "spp_concat_project_BN", "projection")
    if config.shortcut:
        layers += _conv_bn("shotcut_2x_conv", "shotcut_2x_BN", "shortcut.conv")
    layers.append(KerasLayer("segmentation", "classifier", "conv"))
    return layers


def _conv_bn(conv: str, bn: str, module: str) -> list[KerasLayer]:
    return [KerasLayer(conv, f"{module}.0", "conv"), KerasLayer(bn, f"{module}.1", "bn")]


@dataclass
class KerasFile:
    """The weights of a Keras file: ``{layer: {variable: array}}`` and where they came from."""

    format: str
    weights: dict[str, dict[str, np.ndarray]]
    keras_version: str | None
    backend: str | None


def read_keras_weights(path: Path) -> KerasFile:
    """Every layer's variables, in any of the three layouts (or a ``.keras`` archive)."""
    try:
        with _open_h5(path) as (h5, archive_meta):
            if "layer_names" in h5.attrs or "layer_names0" in h5.attrs:
                return _read_keras2(h5, h5, "keras-h5")
            if "model_weights" in h5:
                return _read_keras2(h5, h5["model_weights"], "keras-h5-model")
            if "layers" in h5 and isinstance(h5["layers"], h5py.Group):
                return _read_keras3(h5, archive_meta)
            groups = ", ".join(sorted(h5)) or "none"
            raise CheckpointError(
                f"holds no Keras model weights (top-level groups: {groups}; an optimizer state "
                "or another HDF5 file?)",
                path,
            )
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"not a readable Keras weights file ({exc})", path) from None


@contextmanager
def _open_h5(path: Path) -> Iterator[tuple[h5py.File, dict[str, Any]]]:
    if not path.is_file():
        raise CheckpointError("Keras weights file not found", path)
    if zipfile.is_zipfile(path):  # a Keras 3 ``.keras`` archive
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            if "model.weights.h5" not in names:
                raise CheckpointError(
                    f"a zip archive without model.weights.h5 (it holds {', '.join(names[:5])})",
                    path,
                )
            meta = json.loads(archive.read("metadata.json")) if "metadata.json" in names else {}
            data = io.BytesIO(archive.read("model.weights.h5"))
        with h5py.File(data, "r") as h5:
            yield h5, {**meta, "format": "keras3-archive"}
        return
    with h5py.File(path, "r") as h5:
        yield h5, {}


def _str_list(group: h5py.Group, name: str) -> list[str]:
    """A list attribute, which Keras splits into ``name0``, ``name1``… when it is long."""
    if name in group.attrs:
        raw = list(group.attrs[name])
    else:
        raw, chunk = [], 0
        while f"{name}{chunk}" in group.attrs:
            raw += list(group.attrs[f"{name}{chunk}"])
            chunk += 1
    return [v.decode() if isinstance(v, bytes) else str(v) for v in raw]


def _attr(group: h5py.Group, name: str) -> str | None:
    value = group.attrs.get(name)
    return value.decode() if isinstance(value, bytes) else (None if value is None else str(value))


def _read_keras2(root: h5py.File, group: h5py.Group, fmt: str) -> KerasFile:
    weights: dict[str, dict[str, np.ndarray]] = {}
    for layer in _str_list(group, "layer_names"):
        variables = {}
        for weight_name in _str_list(group[layer], "weight_names"):
            short = weight_name.split("/")[-1].removesuffix(":0")
            variables[short] = np.asarray(group[layer][weight_name])
        if variables:
            weights[layer] = variables
    version = _attr(group, "keras_version") or _attr(root, "keras_version")
    backend = _attr(group, "backend") or _attr(root, "backend")
    return KerasFile(fmt, weights, version, backend)


def _read_keras3(h5: h5py.File, meta: dict[str, Any]) -> KerasFile:
    weights: dict[str, dict[str, np.ndarray]] = {}
    unnamed = []
    for path, group in h5["layers"].items():
        if "vars" not in group or not len(group["vars"]):
            continue
        name = _attr(group["vars"], "name")
        if name is None:
            unnamed.append(path)
            continue
        kind = next((k for k in KERAS3_ORDER if path.startswith(k)), None)
        if kind is None:
            raise ValueError(f"Keras 3 layer {name} ({path}) is of a class CMSNet does not use")
        values = [np.asarray(group["vars"][str(i)]) for i in range(len(group["vars"]))]
        if len(values) > len(KERAS3_ORDER[kind]):
            raise ValueError(f"Keras 3 layer {name} ({path}) has {len(values)} variables")
        weights[name] = dict(zip(KERAS3_ORDER[kind], values, strict=False))
    if unnamed:
        raise ValueError(
            f"Keras 3 layers without their layer name ({', '.join(unnamed[:3])}): this Keras "
            "version does not record names; load the model and save_weights with a newer Keras 3"
        )
    return KerasFile(
        meta.get("format", "keras3-weights-h5"), weights, meta.get("keras_version"), None
    )


def _wrong_arrangement(layers: set[str], config: ArrangementConfig) -> str | None:
    """What the file's layer names say about its pyramid and shortcut, if not ``config``'s."""
    if {"aspp_0_expand", "aspp_n_expand"} & layers:
        pyramid = "aspp"
    elif {"spp_2_expand", "spp_n_expand"} & layers:
        pyramid = "spp"
    elif "spp_0_expand" in layers:
        pyramid = "gpp"
    else:
        return None
    shortcut = "shotcut_2x_conv" in layers
    if (pyramid, shortcut) == (config.pyramid, config.shortcut):
        return None
    fits = [
        n for n, row in ARRANGEMENTS.items() if (row.pyramid, row.shortcut) == (pyramid, shortcut)
    ]
    return (
        f"the file holds a {pyramid.upper()} CMSNet{' with the stride-8 shortcut' if shortcut else ''}"
        f", not {config.name} ({config.pyramid.upper()}{', shortcut' if config.shortcut else ''}); "
        f"it fits {' or '.join(fits)}"
    )


def _few(names: list[str], limit: int = 6) -> str:
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _to_torch(var: str, value: np.ndarray) -> np.ndarray:
    """Keras layouts → PyTorch's: Conv2D HWIO → OIHW, DepthwiseConv2D (kh, kw, C, 1) → (C, 1, kh, kw)."""
    if var == "kernel":
        return value.transpose(3, 2, 0, 1)
    if var == "depthwise_kernel":
        return value.transpose(2, 3, 0, 1)
    return value


def import_keras(
    path: str | Path,
    name: str,
    num_classes: int | None = None,
    input_size: tuple[int, int] = DEFAULT_INPUT,
) -> Checkpoint:
    """Build arrangement ``name`` from a Keras weights file; every mismatch names the layer."""
    path = Path(path)
    source = read_keras_weights(path)
    layers = keras_layers(arrangement(name))
    _check_layer_names(source, layers, name, path)
    classes = _classes(source, path)
    if num_classes is not None and num_classes != classes:
        raise CheckpointError(
            f"layer segmentation has {classes} classes, but {num_classes} were asked for", path
        )
    config = arrangement(name, num_classes=classes, input_size=input_size)
    model = CMSNet(config)
    state = model.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    layer_map: dict[str, str] = {}
    for layer in layers:
        for var, target, tensor in _layer_tensors(source, layer, state, config.name, path):
            tensors[target] = tensor
            layer_map[f"{layer.name}/{var}"] = target
    for key in state:
        if key.endswith("num_batches_tracked"):  # PyTorch's BN counter; Keras has none
            tensors[key] = torch.zeros((), dtype=torch.long)
    model.load_state_dict(tensors, strict=True)
    model.eval()
    provenance = {
        "format": source.format,
        "source": str(path.resolve()),
        "source_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "keras_version": source.keras_version,
        "backend": source.backend,
        "arrangement": config.name,
        "padding": config.padding,
        "dilation": config.dilation,
        "layer_map": layer_map,
    }
    class_names = (
        list(CLASSES) if classes == len(CLASSES) else [f"class_{i}" for i in range(classes)]
    )
    return Checkpoint(
        model=model,
        config=config,
        class_names=class_names,
        path=path,
        meta={"provenance": provenance},
    )


def _check_layer_names(source: KerasFile, layers: list[KerasLayer], name: str, path: Path) -> None:
    """The file holds exactly the arrangement's layers: a file of another arrangement is named
    as such, before any missing or extra layer is listed."""
    held = set(source.weights)
    why = _wrong_arrangement(held, arrangement(name))
    if why:
        raise CheckpointError(why, path)
    missing = [layer.name for layer in layers if layer.name not in held]
    if missing:
        raise CheckpointError(f"missing layer {_few(missing)} for {name.upper()}", path)
    unexpected = sorted(held - {layer.name for layer in layers})
    if unexpected:
        raise CheckpointError(f"unexpected layers {_few(unexpected)} for {name.upper()}", path)


def _layer_tensors(
    source: KerasFile,
    layer: KerasLayer,
    state: dict[str, torch.Tensor],
    arrangement_name: str,
    path: Path,
) -> list[tuple[str, str, torch.Tensor]]:
    """One Keras layer's variables as (variable, zoo key, tensor in PyTorch's layout), after
    checking the layer holds exactly the variables, shapes and finite values the zoo needs."""
    table = BN_VARS if layer.kind == "bn" else CONV_VARS
    held_vars = source.weights[layer.name]
    needed = {v for v, t in table.items() if f"{layer.module}.{t}" in state}
    if layer.kind == "conv":  # a conv needs one kernel, named after its class
        needed = {"bias"} & needed | ({"kernel", "depthwise_kernel"} & set(held_vars) or {"kernel"})
    for var in sorted(needed - set(held_vars)):
        raise CheckpointError(f"layer {layer.name}: variable {var} missing", path)
    for var in sorted(set(held_vars) - needed):
        raise CheckpointError(f"layer {layer.name}: unexpected variable {var}", path)
    out = []
    for var, value in held_vars.items():
        where = f"layer {layer.name}/{var}"
        target = f"{layer.module}.{table[var]}"
        array = _to_torch(var, value)
        if tuple(array.shape) != tuple(state[target].shape):
            needs = _keras_shape(var, tuple(state[target].shape))
            raise CheckpointError(
                f"{where}: shape {tuple(value.shape)} in the file, {arrangement_name} needs {needs}",
                path,
            )
        if not np.isfinite(array).all():
            raise CheckpointError(f"{where}: NaN or Inf in the weights", path)
        out.append((var, target, torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))))
    return out


def _keras_shape(var: str, torch_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The Keras shape of a zoo tensor, so a shape error shows both in one layout."""
    if var in ("kernel", "depthwise_kernel"):
        o, i, kh, kw = torch_shape
        return (kh, kw, i, o) if var == "kernel" else (kh, kw, o, i)
    return torch_shape


def _classes(source: KerasFile, path: Path) -> int:
    kernel = source.weights["segmentation"].get("kernel")
    if kernel is None or kernel.ndim != 4:
        raise CheckpointError("layer segmentation has no 4-D kernel", path)
    return int(kernel.shape[-1])
