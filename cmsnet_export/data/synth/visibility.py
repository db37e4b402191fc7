"""Visibility over a finished scene: evening, night and rain light, dust haze, sensor noise.

Light and haze vary smoothly, so they are one gain/offset map made at 1/16 resolution and
applied to the full frame in saturating uint8 arithmetic; only rain streaks and sensor noise
are drawn at full resolution.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import FrameGeometry
from .textures import smooth_noise, to_u8
from .world import World


def apply_visibility(
    canvas: np.ndarray,
    geometry: FrameGeometry,
    world: World,
    rng: np.random.Generator,
    scale: float,
) -> np.ndarray:
    """``canvas`` as the camera sees it in the sequence's condition (a new uint8 image)."""
    height, width = geometry.height, geometry.width
    ys = np.linspace(0, 1, max(4, height // 16), dtype=np.float32)[:, None]
    xs = np.linspace(0, 1, max(4, width // 16), dtype=np.float32)[None, :]
    gain, offset, noise_sigma = _lighting(world, rng, ys, xs)
    if world.dust:
        gain, offset = _dust(world, rng, ys, gain, offset)
    # Full-resolution work stays in saturating uint8 arithmetic (4× less memory traffic than
    # float32): gain in 1/128 steps, offset in whole grey levels, noise as int16.
    gain_full = cv2.resize(
        to_u8(np.rint(gain * 128)), (width, height), interpolation=cv2.INTER_LINEAR
    )
    image = cv2.multiply(canvas, gain_full, scale=1 / 128)
    if offset.any():
        image = cv2.add(image, cv2.resize(to_u8(np.rint(offset)), (width, height)))
    if world.seq.condition == "rain":
        image = _rain_streaks(image, rng, scale)
    sensor = np.rint(smooth_noise(rng, height, width, 2) * noise_sigma).astype(np.int16)
    image = cv2.add(image, cv2.merge([sensor, sensor, sensor]), dtype=cv2.CV_8U)
    return cv2.GaussianBlur(image, (3, 3), 0.7)


def _lighting(
    world: World, rng: np.random.Generator, ys: np.ndarray, xs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Gain and offset maps (rows × columns × RGB, over the ``ys``/``xs`` grid in 0…1) and the
    sensor noise σ of the sequence's condition."""
    condition, horizon = world.seq.condition, world.horizon
    gain = np.ones((ys.shape[0], xs.shape[1], 3), np.float32) * world.exposure
    offset = np.zeros((ys.shape[0], xs.shape[1], 3), np.float32)
    noise_sigma = 2.0
    if condition == "evening":
        warm = np.array([1.0, 0.78, 0.58], np.float32) * rng.uniform(0.6, 0.75)
        glow = np.exp(-(((ys - horizon) / 0.25) ** 2))[..., None]
        gain = gain * warm
        offset += glow * np.array([60, 30, 5], np.float32)
        noise_sigma = 4.0
    elif condition == "night":
        # headlights: light falls off from the bottom centre; the sky is nearly black
        falloff = ((xs - 0.5) / 0.5) ** 2 + ((1 - ys) / 0.55) ** 2
        beam = np.exp(-2.2 * falloff)[..., None] * np.array([1.0, 0.95, 0.8], np.float32)
        gain = gain * (0.05 + 0.95 * beam)
        offset += np.array([3, 4, 8], np.float32)
        noise_sigma = 9.0
    elif condition == "rain":
        contrast = rng.uniform(0.62, 0.75)
        gain = gain * contrast * np.array([0.95, 0.98, 1.03], np.float32)
        offset += (1 - contrast) * 128 * np.array([0.95, 0.98, 1.05], np.float32)
        noise_sigma = 3.5
    return gain, offset, noise_sigma


def _dust(
    world: World, rng: np.random.Generator, ys: np.ndarray, gain: np.ndarray, offset: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``gain`` and ``offset`` seen through haze that thickens with distance (towards the
    horizon) and drifts in clouds."""
    horizon = world.horizon
    depth = np.clip(1 - (ys - horizon) / (1 - horizon), 0, 1)
    depth = np.where(ys < horizon, 1.0, depth)
    rows, columns = gain.shape[:2]
    puffs = cv2.resize(rng.uniform(0.7, 1.3, (3, 5)).astype(np.float32), (columns, rows))
    opacity = np.clip(world.dust * (0.35 + 0.65 * depth) * puffs, 0, 0.9)[..., None]
    colour = np.array([206, 184, 150], np.float32) * (
        0.75 if world.seq.condition == "evening" else 1.0
    )
    return gain * (1 - opacity), offset * (1 - opacity) + opacity * colour


def _rain_streaks(image: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    height, width = image.shape[:2]
    layer: np.ndarray = np.zeros((height, width), np.uint8)
    count = int(500 * (height * width) / (1208 * 1920)) + 20
    xs = rng.uniform(0, width, count)
    ys = rng.uniform(0, height, count)
    lengths = rng.uniform(0.02, 0.07, count) * height
    slant = rng.normal(0.18, 0.04)
    thickness = max(1, round(2 * scale))
    for x, y, length in zip(xs, ys, lengths, strict=True):
        end = (int(x + slant * length), int(y + length))
        cv2.line(layer, (int(x), int(y)), end, 70, thickness)
    layer = cv2.blur(layer, (3, 3))
    return cv2.add(image, cv2.merge([layer, layer, layer]))
