"""Objects in one frame: projected silhouettes, their outlines as annotations, and painting.

The Kamino converter paints polygons in its own order (:func:`..labelme.render_order`), so
whichever polygon it paints last wins a pixel. The objects are therefore listed in an order for
which the converter's order is also the correct occlusion, and painted onto the image in exactly
that order: the picture and its label map then agree on every overlap.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import cv2
import numpy as np

from ..labelme import polygon_pixels, render_order, strip_instance
from .geometry import FrameGeometry
from .silhouettes import Colour, Part
from .world import World

Painter = Callable[[], None]


class _Placed(NamedTuple):
    z: float  # distance in this frame, metres
    cls: str
    outline: np.ndarray  # pixels
    paint: Painter


def add_objects(
    canvas: np.ndarray,
    geometry: FrameGeometry,
    world: World,
    frame: int,
    rng: np.random.Generator,
    road: np.ndarray,
) -> list[tuple[str, np.ndarray]]:
    """Paint the sequence's objects onto ``canvas``; return every shape, road first, as
    (label, polygon) in file order."""
    shapes = [("road", road, None), *_place_objects(canvas, geometry, world, frame, rng)]
    for _, _, paint in render_order(shapes, name=lambda item: strip_instance(item[0])):
        if paint is not None:
            paint()
    return [(label, points) for label, points, _ in shapes]


def _place_objects(
    canvas: np.ndarray,
    geometry: FrameGeometry,
    world: World,
    frame: int,
    rng: np.random.Generator,
) -> list[tuple[str, np.ndarray, Painter]]:
    """Project the sequence's objects; return (label, polygon, paint) in file order.

    File order lists the farthest car first (the converter paints the first car right above the
    road, under everything else), then all other objects nearest first (the converter paints
    them in reverse, i.e. far to near), so painting in the converter's order is also correct
    occlusion.
    """
    placed: list[_Placed] = []
    for thing in world.things:
        z = thing.z - geometry.travel + thing.vz * frame
        if z < world.z_min * 1.25:
            continue
        nearness = float(geometry.nearness(z))
        ppm = world.ppm0 * nearness
        if thing.height * ppm < 0.05 * geometry.height:  # too small to learn at CMSNet's size
            continue
        x = float(geometry.column(np.array(nearness), thing.x))
        y = float(geometry.row(np.array(nearness)))
        made = _sprite(canvas, thing.parts, x, y, ppm, rng)
        if made is not None:
            placed.append(_Placed(z, thing.cls, *made))
    return _in_file_order(placed)


def _in_file_order(placed: Sequence[_Placed]) -> list[tuple[str, np.ndarray, Painter]]:
    """The farthest car, then the rest nearest first, each labelled with its instance number."""
    cars = sorted((i for i, p in enumerate(placed) if p.cls == "car"), key=lambda i: -placed[i].z)
    first_car = cars[:1]
    rest = sorted((i for i in range(len(placed)) if i not in first_car), key=lambda i: placed[i].z)
    counters: dict[str, int] = {}
    ordered = []
    for i in first_car + rest:
        _, cls, outline, paint = placed[i]
        instance = counters.get(cls, 0)
        counters[cls] = instance + 1
        ordered.append((f"{cls}-{instance}", outline, paint))
    return ordered


def _sprite(
    canvas: np.ndarray,
    parts: Sequence[Part],
    x: float,
    y: float,
    ppm: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, Painter] | None:
    """Rasterise an object's parts standing at (x, y) pixels with ``ppm`` pixels per metre;
    return its outline polygon and a painter for the canvas, or None when it leaves the frame
    or has no usable outline."""
    height, width = canvas.shape[:2]
    projected = [
        (np.stack([x + polygon[:, 0] * ppm, y - polygon[:, 1] * ppm], 1), colour)
        for polygon, colour in parts
    ]
    corners = np.concatenate([polygon for polygon, _ in projected])
    x0, y0 = np.floor(corners.min(0)).astype(int) - 1
    x1, y1 = np.ceil(corners.max(0)).astype(int) + 2
    if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
        return None  # keep objects whole: clipped outlines would misdescribe them
    offset = np.array([x0, y0])
    local = [(polygon - offset, colour) for polygon, colour in projected]
    shape = (y1 - y0, x1 - x0)
    outline = _outline(local, shape)
    if outline is None:
        return None
    pixels = _shaded(local, shape, rng)
    inside = np.zeros(shape, np.uint8)
    cv2.fillPoly(inside, [outline.reshape(-1, 1, 2).astype(np.int32)], 1)
    paint = _painter(canvas, pixels, inside.astype(bool), (x0, y0, x1, y1), x)
    return (outline + offset).astype(np.float64), paint


def _outline(
    local: Sequence[tuple[np.ndarray, Colour]], shape: tuple[int, int]
) -> np.ndarray | None:
    """The simplified outer contour of the parts (the annotation), if it is a polygon."""
    mask = np.zeros(shape, np.uint8)
    for polygon, _ in local:
        cv2.fillPoly(mask, [polygon_pixels(polygon)], 255)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    contour = max(contours, key=cv2.contourArea)
    outline = cv2.approxPolyDP(contour, 0.8, True).reshape(-1, 2)
    return outline if len(outline) >= 3 else None


def _shaded(
    local: Sequence[tuple[np.ndarray, Colour]], shape: tuple[int, int], rng: np.random.Generator
) -> np.ndarray:
    """The parts' colours, lit from above and from a random side, as uint8 RGB."""
    sprite = np.empty((*shape, 3), np.float32)
    sprite[:] = (35, 35, 38)  # whatever the outline encloses beyond the parts (gaps, holes)
    for polygon, colour in local:
        cv2.fillPoly(sprite, [polygon_pixels(polygon)], colour)
    rows, columns = shape
    vertical = np.linspace(1.12, 0.78, rows, dtype=np.float32)[:, None]
    horizontal = np.linspace(0.92, 1.06, columns, dtype=np.float32)[None, :]
    if rng.random() < 0.5:
        horizontal = horizontal[:, ::-1]
    sprite *= (vertical * horizontal)[..., None]
    np.clip(sprite, 0, 255, out=sprite)
    return sprite.astype(np.uint8)


def _painter(
    canvas: np.ndarray,
    pixels: np.ndarray,
    inside: np.ndarray,
    box: tuple[int, int, int, int],
    x: float,
) -> Painter:
    """Paints a contact shadow on the ground, then the object's ``pixels`` within its outline."""
    x0, y0, x1, y1 = box
    height, width = canvas.shape[:2]
    shadow_w = max(2, int((x1 - x0) * 0.55))
    shadow_h = max(1, int((x1 - x0) * 0.08))

    def paint() -> None:
        ground = canvas[
            max(0, y1 - 2 - shadow_h) : min(height, y1 - 2 + shadow_h),
            max(0, int(x) - shadow_w) : min(width, int(x) + shadow_w),
        ]
        if ground.size:
            shadow = np.zeros(ground.shape[:2], np.float32)
            cy, cx = ground.shape[0] // 2, ground.shape[1] // 2
            cv2.ellipse(shadow, (cx, cy), (max(1, cx), max(1, cy)), 0, 0, 360, 0.45, -1)
            ground[:] = (ground * (1 - shadow[..., None])).astype(np.uint8)
        canvas[y0:y1, x0:x1][inside] = pixels[inside]

    return paint
