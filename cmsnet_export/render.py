"""Label maps drawn as pictures: the class palette, colourised labels, overlays, disagreement.

One place for the report's example strip and for ``predict``, so a class has the same colour in
every picture the project makes (and in the artefact's metadata, which records the palette).
numpy only: it runs wherever the predictions are made.
"""

from __future__ import annotations

import numpy as np

#: The colour each class (in label order, as in the reader) is drawn in (RGB 0–255).
PALETTE: np.ndarray = np.array(
    [
        (40, 40, 40),  # background: dark grey, so classes stand out against it
        (128, 64, 128),  # road: the Cityscapes purple people recognise
        (0, 0, 142),  # car
        (220, 20, 60),  # person
        (0, 60, 100),  # truck
        (0, 160, 160),  # bus
        (250, 170, 30),  # cone
        (119, 11, 32),  # motorcycle
        (120, 200, 60),  # animal
        (255, 0, 230),  # bicycle
    ],
    dtype=np.uint8,
)


def colourise(labels: np.ndarray, palette: np.ndarray = PALETTE) -> np.ndarray:
    """H×W class ids → H×W×3 uint8 RGB; ids outside the palette (ignore labels) are white."""
    ids = np.asarray(labels).astype(np.int64)
    out = np.full((*ids.shape, 3), 255, dtype=np.uint8)
    valid = (ids >= 0) & (ids < len(palette))
    out[valid] = palette[ids[valid]]
    return out


def overlay(
    image: np.ndarray, labels: np.ndarray, alpha: float = 0.5, palette: np.ndarray = PALETTE
) -> np.ndarray:
    """The image with its colourised labels blended in (``alpha`` of the label colour).

    Background pixels are left as they are, so the scene stays readable and the classes
    that matter (road, cars, people) stand out.
    """
    colours = colourise(labels, palette).astype(np.float32)
    out = image.astype(np.float32)
    mask = np.asarray(labels) != 0
    out[mask] = (1 - alpha) * out[mask] + alpha * colours[mask]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def disagreement(image: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The image dimmed to grey with pixels where ``a`` ≠ ``b`` in bright red."""
    grey = (image.astype(np.float32).mean(axis=2, keepdims=True) * 0.4).astype(np.uint8)
    out = np.repeat(grey, 3, axis=2)
    out[np.asarray(a) != np.asarray(b)] = (255, 30, 30)
    return out
