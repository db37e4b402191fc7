"""Perspective for one frame: image rows ↔ distance, and the (curving) road centre per row.

Positions along the road are given by their *nearness* ``z_min / z``: 1 at the bottom image row
(distance ``z_min``), falling towards 0 at the horizon. Nearness is also how many times larger
than at the bottom row a metre appears, so pixels per metre are ``ppm0 · nearness``.
"""

from __future__ import annotations

import numpy as np

from .world import World


class FrameGeometry:
    """Where things on the road of ``world`` appear in its frame number ``frame``."""

    def __init__(self, world: World, frame: int) -> None:
        self.world = world
        self.height, self.width = world.height, world.width
        self.horizon_y = world.horizon * self.height
        self.travel = world.speed * frame
        self.curve = world.curve + world.curve_drift * frame

    def row(self, nearness: np.ndarray) -> np.ndarray:
        """Image row (y, pixels) of the road at ``nearness``."""
        return self.horizon_y + nearness * (self.height - self.horizon_y)

    def nearness(self, z: np.ndarray | float) -> np.ndarray:
        """Nearness of the distance ``z`` (metres)."""
        return np.asarray(self.world.z_min / np.maximum(z, 1e-6))

    def column(self, nearness: np.ndarray, lateral: np.ndarray | float) -> np.ndarray:
        """Image column (x, pixels) of a point ``lateral`` metres right of the road centre."""
        ppm = self.world.ppm0 * nearness
        centre = (
            self.width / 2 + self.curve * self.width * (1 - nearness) ** 2 - self.world.offset * ppm
        )
        return centre + lateral * ppm

    def edge(self, nearness: np.ndarray, side: int) -> np.ndarray:
        """Lateral position (metres) of the road edge on ``side`` (-1 left, +1 right)."""
        z = self.world.z_min / nearness + self.travel
        amplitude, wavelength, phase = self.world.wobble[(side + 1) // 2].T
        wobble = (amplitude[None] * np.sin(z[:, None] / wavelength[None] + phase[None])).sum(axis=1)
        return side * self.world.half_width * (1 + wobble)

    def strip(
        self, nearness: np.ndarray, inner: np.ndarray | float, outer: np.ndarray | float
    ) -> np.ndarray:
        """The polygon (pixels) between two lateral offsets, over the rows of ``nearness``."""
        left = np.stack([self.column(nearness, inner), self.row(nearness)], axis=1)
        right = np.stack([self.column(nearness, outer), self.row(nearness)], axis=1)
        return np.concatenate([left, right[::-1]])


def clip_polygon(poly: np.ndarray, width: float, height: float) -> np.ndarray:
    """Sutherland–Hodgman clip to [0, width]×[0, height], so annotations stay in the frame."""
    points = [tuple(p) for p in poly]
    for axis, bound, keep_below in (
        (0, 0.0, False),
        (0, width, True),
        (1, 0.0, False),
        (1, height, True),
    ):
        kept: list[tuple[float, float]] = []
        for i, cur in enumerate(points):
            prev = points[i - 1]
            cur_in = cur[axis] <= bound if keep_below else cur[axis] >= bound
            prev_in = prev[axis] <= bound if keep_below else prev[axis] >= bound
            if cur_in != prev_in:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                kept.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if cur_in:
                kept.append(cur)
        points = kept
        if not points:
            break
    return np.array(points, dtype=np.float64).reshape(-1, 2)
