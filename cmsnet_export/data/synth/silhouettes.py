"""Object silhouettes: each class drawn as coloured polygons in metres, origin at the bottom centre.

A silhouette is a list of parts (polygon, RGB colour) and the object's height; the renderer
projects the parts at the object's distance, so one drawing serves every size on screen. Colours
vary per object (:func:`jitter`), shapes by a view (from behind or from the side) and a facing.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Colour = tuple[float, float, float]
Part = tuple[np.ndarray, Colour]
"""A polygon in metres (x right, y up) and its RGB colour."""


def jitter(rng: np.random.Generator, colour: Sequence[float], spread: float) -> Colour:
    """``colour`` varied in brightness and hue by about ``spread``, clipped to 0…255."""
    varied = np.asarray(colour, dtype=np.float64) * (1 + rng.normal(0, spread))
    varied = varied + rng.normal(0, spread * 40, 3)
    red, green, blue = (float(v) for v in np.clip(varied, 0, 255))
    return red, green, blue


def _poly(*points: tuple[float, float]) -> np.ndarray:
    return np.array(points, dtype=np.float64)


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return _poly((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def _disc(cx: float, cy: float, radius: float, corners: int = 14) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, corners, endpoint=False)
    return np.stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)], axis=1)


def _scaled(colour: Sequence[float], factor: float) -> Colour:
    return (
        min(255.0, colour[0] * factor),
        min(255.0, colour[1] * factor),
        min(255.0, colour[2] * factor),
    )


_TYRE: Colour = (28, 28, 30)
_GLASS: Colour = (40, 52, 66)
_VEHICLE_COLOURS = (
    (200, 30, 30),
    (30, 70, 190),
    (235, 235, 235),
    (150, 152, 158),
    (25, 25, 28),
    (20, 120, 60),
    (230, 200, 30),
)


def cone(rng: np.random.Generator) -> tuple[list[Part], float]:
    height = rng.uniform(0.8, 1.05)
    orange = jitter(rng, (250, 105, 15), 0.04)
    return [
        (_box(-0.3, 0, 0.3, 0.07), _scaled(orange, 0.7)),
        (_poly((-0.22, 0.06), (0.22, 0.06), (0.05, height), (-0.05, height)), orange),
        (
            _poly(
                (-0.16, 0.42 * height),
                (0.16, 0.42 * height),
                (0.11, 0.6 * height),
                (-0.11, 0.6 * height),
            ),
            (245, 245, 240),
        ),
    ], height


def car(rng: np.random.Generator) -> tuple[list[Part], float]:
    body = jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    if rng.random() < 0.65:  # seen from behind
        height = rng.uniform(1.35, 1.6)
        return [
            (_box(-0.85, 0, -0.5, 0.35), _TYRE),
            (_box(0.5, 0, 0.85, 0.35), _TYRE),
            (_poly((-0.9, 0.18), (0.9, 0.18), (0.92, 0.85), (-0.92, 0.85)), body),
            (_poly((-0.78, 0.85), (0.78, 0.85), (0.62, height), (-0.62, height)), body),
            (
                _poly((-0.66, 0.9), (0.66, 0.9), (0.55, height - 0.06), (-0.55, height - 0.06)),
                _GLASS,
            ),
            (_box(-0.86, 0.58, -0.6, 0.72), (210, 20, 20)),
            (_box(0.6, 0.58, 0.86, 0.72), (210, 20, 20)),
            (_box(-0.2, 0.3, 0.2, 0.42), (235, 235, 235)),
            (_box(-0.9, 0.18, 0.9, 0.3), _scaled(body, 0.55)),
        ], height
    height = rng.uniform(1.35, 1.55)
    facing = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_poly((-2.1, 0.25), (2.1, 0.25), (2.15, 0.8), (-2.1, 0.85)), body),
        (
            _poly(
                (-1.5 * facing, 0.85),
                (1.0 * facing, 0.85),
                (0.5 * facing, height),
                (-1.1 * facing, height),
            ),
            body,
        ),
        (
            _poly(
                (-1.35 * facing, 0.9),
                (0.85 * facing, 0.9),
                (0.45 * facing, height - 0.07),
                (-1.0 * facing, height - 0.07),
            ),
            _GLASS,
        ),
        (_disc(-1.35, 0.33, 0.33), _TYRE),
        (_disc(1.35, 0.33, 0.33), _TYRE),
        (_disc(-1.35, 0.33, 0.14), (150, 150, 150)),
        (_disc(1.35, 0.33, 0.14), (150, 150, 150)),
    ], height


def truck(rng: np.random.Generator) -> tuple[list[Part], float]:
    cargo = jitter(
        rng, ((235, 235, 230), (220, 180, 30), (180, 40, 30))[int(rng.integers(3))], 0.05
    )
    height = rng.uniform(3.0, 3.6)
    if rng.random() < 0.6:  # from behind: a tall box on dual wheels
        return [
            (_box(-1.15, 0, -0.45, 0.55), _TYRE),
            (_box(0.45, 0, 1.15, 0.55), _TYRE),
            (_box(-1.25, 0.45, 1.25, 0.75), (50, 50, 50)),
            (_box(-1.25, 0.75, 1.25, height), cargo),
            (_box(-0.02, 0.8, 0.02, height - 0.1), _scaled(cargo, 0.6)),
            (_box(-1.2, 0.5, -0.95, 0.68), (220, 30, 20)),
            (_box(0.95, 0.5, 1.2, 0.68), (220, 30, 20)),
        ], height
    cab = jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    facing = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_box(-3.6, 0.45, 3.6, 0.8), (50, 50, 50)),
        (_box(-3.6, 0.8, 1.6, height) if facing > 0 else _box(-1.6, 0.8, 3.6, height), cargo),
        (
            _poly(
                (1.7 * facing, 0.8),
                (3.7 * facing, 0.8),
                (3.7 * facing, 2.0),
                (3.2 * facing, 2.8),
                (1.7 * facing, 2.8),
            ),
            cab,
        ),
        (
            _poly(
                (2.9 * facing, 2.0), (3.55 * facing, 2.0), (3.15 * facing, 2.6), (2.9 * facing, 2.6)
            ),
            _GLASS,
        ),
        (_disc(-2.6 * facing, 0.5, 0.5), _TYRE),
        (_disc(-1.5 * facing, 0.5, 0.5), _TYRE),
        (_disc(2.6 * facing, 0.5, 0.5), _TYRE),
    ], height


def bus(rng: np.random.Generator) -> tuple[list[Part], float]:
    paint = jitter(rng, ((30, 90, 200), (240, 180, 20), (30, 150, 90))[int(rng.integers(3))], 0.05)
    height = rng.uniform(3.0, 3.3)
    if rng.random() < 0.5:
        return [
            (_box(-1.1, 0, -0.5, 0.5), _TYRE),
            (_box(0.5, 0, 1.1, 0.5), _TYRE),
            (_box(-1.27, 0.3, 1.27, height), paint),
            (_box(-1.1, 1.7, 1.1, height - 0.25), _GLASS),
            (_box(-1.2, 0.55, -0.9, 0.85), (230, 40, 20)),
            (_box(0.9, 0.55, 1.2, 0.85), (230, 40, 20)),
            (_box(-1.27, 1.45, 1.27, 1.6), (245, 245, 245)),
        ], height
    parts: list[Part] = [(_box(-5.5, 0.3, 5.5, height), paint)]
    for x in np.arange(-5.0, 5.0, 1.4):
        parts.append((_box(x, 1.6, x + 1.15, height - 0.3), _GLASS))
    parts += [(_disc(-3.8, 0.5, 0.5), _TYRE), (_disc(3.6, 0.5, 0.5), _TYRE)]
    return parts, height


def person(rng: np.random.Generator) -> tuple[list[Part], float]:
    height = rng.uniform(1.6, 1.85)
    shirt = ((250, 200, 20), (250, 120, 20), (40, 90, 200), (200, 40, 40), (240, 240, 240))
    top = jitter(rng, shirt[int(rng.integers(len(shirt)))], 0.04)
    legs = jitter(rng, ((40, 45, 70), (30, 30, 30), (90, 75, 60))[int(rng.integers(3))], 0.05)
    skin = jitter(rng, ((224, 180, 150), (170, 120, 90), (110, 75, 55))[int(rng.integers(3))], 0.04)
    scale = height / 1.75
    return [
        (
            _poly(
                (-0.2 * scale, 0),
                (-0.05 * scale, 0),
                (0, 0.7 * scale),
                (0.05 * scale, 0),
                (0.2 * scale, 0),
                (0.17 * scale, 0.92 * scale),
                (-0.17 * scale, 0.92 * scale),
            ),
            legs,
        ),
        (
            _poly(
                (-0.2 * scale, 0.88 * scale),
                (0.2 * scale, 0.88 * scale),
                (0.25 * scale, 1.47 * scale),
                (-0.25 * scale, 1.47 * scale),
            ),
            top,
        ),
        (_box(-0.29 * scale, 0.95 * scale, -0.2 * scale, 1.45 * scale), top),
        (_box(0.2 * scale, 0.95 * scale, 0.29 * scale, 1.45 * scale), top),
        (_box(-0.05 * scale, 1.44 * scale, 0.05 * scale, 1.55 * scale), skin),
        (_disc(0, 1.63 * scale, 0.12 * scale, 12), skin),
    ], height


def two_wheeler(rng: np.random.Generator, motor: bool) -> tuple[list[Part], float]:
    paint = jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    radius = 0.32 if motor else 0.34
    half_base = 0.7 if motor else 0.55
    parts: list[Part] = [
        (_disc(-half_base, radius, radius), _TYRE),
        (_disc(half_base, radius, radius), _TYRE),
        (_disc(-half_base, radius, radius * 0.55), (90, 90, 95)),
        (_disc(half_base, radius, radius * 0.55), (90, 90, 95)),
    ]
    if motor:
        parts += [
            (
                _poly(
                    (-half_base, radius),
                    (-0.35, 0.75),
                    (0.45, 0.8),
                    (half_base, radius),
                    (0.2, 0.35),
                ),
                paint,
            ),
            (_box(-0.45, 0.75, 0.15, 0.88), (30, 30, 30)),
            (_poly((0.45, 0.8), (0.6, 1.05), (0.7, 1.05), (0.58, 0.75)), (60, 60, 60)),
        ]
        return parts, 1.1
    parts += [
        (
            _poly(
                (-half_base, radius),
                (-0.1, 0.85),
                (0.45, 0.85),
                (half_base, radius),
                (0.05, radius),
            ),
            paint,
        ),
        (_box(-0.2, 0.85, 0.05, 0.95), (30, 30, 30)),
        (_poly((0.4, 0.85), (0.5, 1.05), (0.62, 1.05), (0.5, 0.82)), (60, 60, 60)),
    ]
    return parts, 1.05


def animal(rng: np.random.Generator) -> tuple[list[Part], float]:
    fur = jitter(rng, ((140, 95, 55), (60, 45, 35), (215, 200, 175))[int(rng.integers(3))], 0.06)
    scale = rng.uniform(0.8, 1.3)
    facing = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_box(-0.42 * scale, 0, -0.32 * scale, 0.35 * scale), _scaled(fur, 0.8)),
        (_box(0.3 * scale, 0, 0.4 * scale, 0.35 * scale), _scaled(fur, 0.8)),
        (
            _poly(
                (-0.5 * scale, 0.3 * scale),
                (0.45 * scale, 0.3 * scale),
                (0.5 * scale, 0.62 * scale),
                (-0.5 * scale, 0.62 * scale),
            ),
            fur,
        ),
        (
            _poly(
                (0.35 * facing * scale, 0.5 * scale),
                (0.7 * facing * scale, 0.62 * scale),
                (0.75 * facing * scale, 0.8 * scale),
                (0.45 * facing * scale, 0.85 * scale),
            ),
            fur,
        ),
        (
            _poly(
                (-0.5 * facing * scale, 0.55 * scale),
                (-0.72 * facing * scale, 0.78 * scale),
                (-0.66 * facing * scale, 0.82 * scale),
                (-0.45 * facing * scale, 0.62 * scale),
            ),
            _scaled(fur, 0.9),
        ),
    ], 0.85 * scale


# --------------------------------------------------------------------------------------------
