"""Raster helpers: smooth noise made small and upscaled, and the one-pass colour shading.

Full-resolution noise and per-pixel float work would dominate the time of a 1920×1208 frame;
making noise at low resolution and shading with one ``cv2.transform`` keeps a frame well under
0.3 s.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np


def to_u8(values: np.ndarray) -> np.ndarray:
    """Float pixel values clipped to 0…255, as uint8."""
    return np.clip(values, 0, 255).astype(np.uint8)


def upscale(small: np.ndarray, width: int, height: int) -> np.ndarray:
    """``small`` resized to ``width``×``height`` with a smooth (cubic) kernel."""
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


def smooth_noise(rng: np.random.Generator, height: int, width: int, cell: int) -> np.ndarray:
    """Smooth noise with features about ``cell`` pixels wide, made small and upscaled (fast)."""
    rows, columns = max(2, height // cell + 2), max(2, width // cell + 2)
    return upscale(rng.standard_normal((rows, columns), dtype=np.float32), width, height)


def textured(
    colour: Sequence[float],
    low: np.ndarray,
    mid: np.ndarray,
    grain: np.ndarray,
    amp: tuple[float, float, float],
    gain: np.ndarray | None = None,
) -> np.ndarray:
    """colour × (1 + a·low + b·mid) × gain + c·grain, as one cv2.transform pass (fast)."""
    shade = cv2.scaleAdd(low, amp[0], cv2.scaleAdd(mid, amp[1], np.ones_like(low)))
    if gain is not None:
        shade = cv2.multiply(shade, gain)
    matrix = np.array([[c, amp[2]] for c in colour], dtype=np.float32)
    return cv2.transform(cv2.merge([shade, grain]), matrix)
