"""A CMSNet in Keras, built the way the thesis's training code builds it, for the import tests.

Written from the facts of issue 12 (not from the thesis's code): Keras's own MobileNetV2 (random
weights), its config edited to remove strides (the depthwise conv that loses its stride keeps its
rate and its ``ZeroPadding2D``; only the blocks after it are dilated), cut after
``block_16_project_BN``; the heads with the thesis's layer names; TF 2 bilinear resizes.
Works with Keras 2 (``tf_keras``) and Keras 3 (``keras``): pass the module.

Also runs as a script in a Keras 3 process (the main test process runs Keras 2):
``python keras_builder.py CM3 H W OUT_DIR FRAME.npy`` writes ``model.weights.h5``,
``model.keras`` and ``logits.npy``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

#: (output stride, pyramid, shortcut) of the thesis's arrangements.
ROWS = {
    "CM0": (8, "gpp", False), "CM1": (8, "spp", False), "CM2": (8, "aspp", False),
    "CM3": (16, "gpp", False), "CM4": (16, "spp", False), "CM5": (16, "aspp", False),
    "CM6": (16, "gpp", True), "CM7": (16, "spp", True), "CM8": (16, "aspp", True),
}  # fmt: skip


def build_backbone(keras: ModuleType, size: tuple[int, int], output_stride: int) -> Any:
    """Keras's MobileNetV2 at ``size``, its strides removed and later blocks dilated."""
    base = keras.applications.MobileNetV2(
        weights=None, include_top=False, input_shape=(*size, 3), alpha=1.0
    )
    config = base.get_config()
    removed = (6, 13) if output_stride == 8 else (13,)
    rates: dict[int, int] = {}
    rate = 1
    for block in range(1, 17):
        if block in removed:
            rate *= 2
        elif rate > 1:
            rates[block] = rate
    for layer in config["layers"]:
        name = layer["name"]
        if not name.endswith("_depthwise") or not name.startswith("block_"):
            continue
        block = int(name.split("_")[1])
        if block in removed:
            layer["config"]["strides"] = (1, 1)
        elif block in rates:
            layer["config"]["dilation_rate"] = (rates[block], rates[block])
    edited = keras.Model.from_config(config)
    return edited


def _conv_bn_relu(keras: ModuleType, x: Any, filters: int, name: str, **conv: Any) -> Any:
    L = keras.layers
    x = L.Conv2D(filters, conv.pop("kernel_size", 1), name=name, **conv)(x)
    x = L.BatchNormalization(name=f"{name}_BN")(x)
    return L.ReLU(name=f"{name}_relu")(x)


def build_cmsnet(
    keras: ModuleType,
    arrangement: str,
    size: tuple[int, int],
    classes: int = 10,
    backbone: Any = None,
) -> tuple[Any, Any]:
    """(model with the softmax, the same model's logits at full resolution).

    ``backbone`` (from :func:`build_backbone`, at this size and output stride) is shared rather
    than built again: the arrangements of one stride differ only in their heads.
    """
    L = keras.layers
    output_stride, pyramid, shortcut = ROWS[arrangement]
    if backbone is None:
        backbone = build_backbone(keras, size, output_stride)
    x = backbone.get_layer("block_16_project_BN").output
    fh, fw, channels = (int(d) for d in x.shape[1:])
    branches = []
    if pyramid == "aspp":
        for i, rate in enumerate((6, 12, 18) if output_stride == 16 else (12, 24, 36)):
            branches.append(
                _conv_bn_relu(
                    keras,
                    x,
                    256,
                    f"aspp_{i}_expand",
                    kernel_size=3,
                    padding="same",
                    dilation_rate=rate,
                )
            )
        branches.append(_conv_bn_relu(keras, x, 256, "aspp_n_expand"))
    else:
        bins, width = ((1,), 256) if pyramid == "gpp" else ((1, 2, 3), channels // 4)
        for i, b in enumerate(bins):
            pooled = L.AveragePooling2D(
                (fh // b, fw // b), padding="valid", name=f"spp_{i}_average_pooling2d"
            )(x)
            y = _conv_bn_relu(keras, pooled, width, f"spp_{i}_expand")
            branches.append(L.Resizing(fh, fw, "bilinear", name=f"spp_{i}_resize_bilinear")(y))
        last = "spp_1_expand" if pyramid == "gpp" else "spp_n_expand"
        branches.append(_conv_bn_relu(keras, x, width, last))
    x = L.Concatenate(name="spp_concatenate")(branches)
    x = _conv_bn_relu(keras, x, 256, "spp_concat_project")
    if shortcut:
        low = backbone.get_layer("block_5_add").output
        x = L.Conv2D(int(low.shape[-1]), 1, name="shotcut_2x_conv")(x)
        x = L.BatchNormalization(name="shotcut_2x_BN")(x)
        x = L.Resizing(int(low.shape[1]), int(low.shape[2]), "bilinear", name="shotcut_2x_bilinear")(x)  # fmt: skip
        x = L.ReLU(name="shotcut_2x_relu")(x)
        x = L.Add(name="shotcut_2x_add")([x, low])
    x = L.Dropout(0.1, name="dropout")(x)
    x = L.Conv2D(classes, 1, name="segmentation")(x)
    logits = L.Resizing(*size, "bilinear", name="segmentation_bilinear")(x)
    probabilities = L.Softmax(name="logistic_softmax")(logits)
    model = keras.Model(backbone.input, probabilities, name="cmsnet")
    return model, keras.Model(backbone.input, logits)


def randomise(model: Any, seed: int, keep: Any = None) -> None:
    """Random weights, BatchNorm statistics included, at a scale that keeps activations O(1).

    The layers of ``keep`` (a shared backbone, randomised once) are left as they are.
    """
    rng = np.random.default_rng(seed)
    kept = {id(layer) for layer in keep.layers} if keep is not None else set()
    for layer in model.layers:
        values = layer.get_weights()
        if not values or id(layer) in kept:
            continue
        if type(layer).__name__ == "BatchNormalization":
            c = values[0].shape
            values = [
                rng.uniform(0.6, 1.4, c), rng.normal(0, 0.2, c),
                rng.normal(0, 0.2, c), rng.uniform(0.5, 2.0, c),
            ]  # fmt: skip
        else:
            kernel = values[0]
            fan_in = int(np.prod(kernel.shape[:-1])) if kernel.shape[-1] != 1 else 9
            values = [rng.normal(0, 1.0 / np.sqrt(fan_in), kernel.shape)] + [
                rng.normal(0, 0.1, v.shape) for v in values[1:]
            ]
        layer.set_weights([v.astype(np.float32) for v in values])


def spread_labels(model: Any, logits_model: Any, image: np.ndarray) -> None:
    """Scale and shift the classifier so every class wins somewhere on ``image``.

    Random weights give one class nearly everywhere, at logits far below 1; scaling them to order
    1 and centring each class's logits on the frame makes the argmax vary, so the label
    comparison tests something.
    """
    layer = model.get_layer("segmentation")
    kernel, bias = layer.get_weights()
    logits = np.asarray(logits_model.predict(image[None], verbose=0))[0] - bias
    scale = 1.0 / float(logits.std(axis=(0, 1)).mean())
    shift = np.median(logits, axis=(0, 1)) * scale
    layer.set_weights([(kernel * scale).astype(np.float32), (-shift).astype(np.float32)])


def _main(argv: list[str]) -> None:
    import keras

    name, h, w, out, frame = argv[0], int(argv[1]), int(argv[2]), Path(argv[3]), argv[4]
    image = np.load(frame)
    model, logits_model = build_cmsnet(keras, name, (h, w))
    randomise(model, seed=7)
    spread_labels(model, logits_model, image)
    model.save_weights(out / "model.weights.h5")
    model.save(out / "model.keras")
    np.save(out / "logits.npy", np.asarray(logits_model.predict(image[None], verbose=0))[0])
    (out / "keras_version").write_text(keras.__version__)


if __name__ == "__main__":
    _main(sys.argv[1:])
