"""One frame of a sequence: road, ground, posts, sky and trees, then objects and visibility.

The road outline is also the road annotation, so it is computed first and everything else is
painted around it. Textures are made at half resolution for frames 640 pixels wide or more and
upscaled; the road mask that composes ground and road stays at full resolution, so the painted
road edge is exactly the annotated one.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..labelme import polygon_pixels
from .geometry import FrameGeometry, clip_polygon
from .objects import add_objects
from .textures import smooth_noise, textured, to_u8, upscale
from .visibility import apply_visibility
from .world import World


def render_frame(
    world: World, frame: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """One frame: an H×W×3 uint8 RGB image and its LabelMe shapes (label, points) in file order."""
    geometry = FrameGeometry(world, frame)
    scale = geometry.width / 1920  # texture sizes are tuned at full Kamino width
    road = _road_outline(geometry, rng)
    noise = _draw_noise(geometry, rng, scale)
    image = _ground(geometry, road, noise)
    _posts(image, geometry)  # before the road, so the road always wins
    _road_surface(image, geometry, road, noise)
    _sky(image, geometry, rng)
    _tree_line(image, geometry, rng, noise)
    shapes = add_objects(image, geometry, world, frame, rng, road.polygon)
    return apply_visibility(image, geometry, world, rng, scale), shapes


@dataclass
class _Road:
    """The road's outline, which is also its annotation, and where it lies in the frame."""

    nearness: np.ndarray  # rows of the outline, from just below the frame to the far end
    far_end: float  # nearness of the far end, just below the horizon
    polygon: np.ndarray  # the annotation: pixels, clipped to the frame and rounded
    mask: np.ndarray  # H×W uint8, 1 on the road


@dataclass
class _Noise:
    """The frame's noise textures, made at 1/``step`` of the frame size."""

    step: int
    low: np.ndarray
    mid: np.ndarray
    grain: np.ndarray
    blur: int  # kernel that softens gain maps painted at this resolution

    @property
    def shape(self) -> tuple[int, int]:
        return self.low.shape[0], self.low.shape[1]


def _road_outline(geometry: FrameGeometry, rng: np.random.Generator) -> _Road:
    height, width = geometry.height, geometry.width
    far_end = float(np.clip(geometry.world.z_min / rng.uniform(45, 90), 0.02, 0.12))
    along = np.linspace(0.0, 1.0, 18)
    nearness = far_end + (1 - far_end) * (1 - along) ** 1.6  # denser at the far end, where it bends
    nearness[0] = 1.0 + 2 / height
    left, right = geometry.edge(nearness, -1), geometry.edge(nearness, 1)
    polygon = geometry.strip(nearness, left, right)
    polygon = np.rint(clip_polygon(polygon, width, height))
    mask = np.zeros((height, width), np.uint8)
    cv2.fillPoly(mask, [polygon_pixels(polygon)], 1)
    return _Road(nearness, far_end, polygon, mask)


def _draw_noise(geometry: FrameGeometry, rng: np.random.Generator, scale: float) -> _Noise:
    step = 2 if geometry.width >= 640 else 1
    rows, columns = -(-geometry.height // step), -(-geometry.width // step)
    return _Noise(
        step=step,
        low=smooth_noise(rng, rows, columns, max(4, int(120 * scale / step))),
        mid=smooth_noise(rng, rows, columns, max(2, int(24 * scale / step))),
        grain=smooth_noise(rng, rows, columns, max(1, int(3 * scale / step))),
        blur=max(3, int(9 * scale / step) | 1),
    )


def _ground(geometry: FrameGeometry, road: _Road, noise: _Noise) -> np.ndarray:
    """Sand or grass over the whole frame, with banks along both road edges: a lit and a shaded
    side, so the edges are visible but subtle."""
    world = geometry.world
    off_road = world.seq.terrain == "off-road"
    amp = (0.07, 0.06, 9.0) if off_road else (0.09, 0.1, 14.0)
    gain: np.ndarray = np.ones(noise.shape, np.float32)
    rows = road.nearness[road.nearness > road.far_end * 1.05]
    for side in (-1, 1):
        edge = geometry.edge(rows, side)
        bank = geometry.strip(rows, edge, edge + side * world.bank)
        lit = 1.08 if side < 0 else 0.86
        cv2.fillPoly(gain, [polygon_pixels(bank / noise.step)], lit if off_road else lit * 0.95)
        berm = geometry.strip(rows, edge, edge + side * 0.12)
        cv2.fillPoly(gain, [polygon_pixels(berm / noise.step)], 1.14)
    gain = cv2.blur(gain, (noise.blur, noise.blur))
    ground = textured(world.ground, noise.low, noise.mid, noise.grain, amp, gain)
    return upscale(to_u8(ground), geometry.width, geometry.height)


def _road_surface(image: np.ndarray, geometry: FrameGeometry, road: _Road, noise: _Noise) -> None:
    """The road: smoother than the ground, with tyre tracks (dirt) or markings (asphalt), and a
    puddle sheen when wet."""
    world = geometry.world
    paved = world.seq.terrain == "paved"
    amp = (0.05, 0.02, 4.0) if not paved else (0.04, 0.02, 5.0)
    gain = _markings(geometry, road, noise) if paved else _tyre_tracks(geometry, road, noise)
    if world.seq.condition == "rain":
        gain *= 1 + 0.25 * np.clip(noise.mid, 0, None)
    surface = textured(world.road, noise.low * 0.8 + 0.2, noise.mid, noise.grain, amp, gain)
    cv2.copyTo(upscale(to_u8(surface), geometry.width, geometry.height), road.mask, image)


def _markings(geometry: FrameGeometry, road: _Road, noise: _Noise) -> np.ndarray:
    """Gain map of an asphalt road: two solid edge lines and a dashed centre line."""
    world = geometry.world
    gain = np.ones(noise.shape, np.float32)
    rows = road.nearness[road.nearness > road.far_end * 1.02]
    for x in (-world.half_width + 0.35, world.half_width - 0.35):
        line = geometry.strip(rows, x - 0.07, x + 0.07)
        cv2.fillPoly(gain, [polygon_pixels(line / noise.step)], 2.3)
    first = (-geometry.travel) % 9.0
    for z in np.arange(world.z_min + first, world.z_min / road.far_end, 9.0):
        dash = geometry.strip(geometry.nearness(np.array([z, z + 3.0])), -0.07, 0.07)
        cv2.fillPoly(gain, [polygon_pixels(dash / noise.step)], 2.3)
    return gain


def _tyre_tracks(geometry: FrameGeometry, road: _Road, noise: _Noise) -> np.ndarray:
    """Gain map of a dirt road: two darker tyre tracks and a lighter crown between them."""
    gain = np.ones(noise.shape, np.float32)
    rows = road.nearness[road.nearness > road.far_end * 1.02]
    for centre in (-0.85, 0.85):
        track = geometry.strip(rows, centre - 0.22, centre + 0.22)
        cv2.fillPoly(gain, [polygon_pixels(track / noise.step)], 0.88)
    crown = geometry.strip(rows, -0.35, 0.35)
    cv2.fillPoly(gain, [polygon_pixels(crown / noise.step)], 1.05)
    return cv2.blur(gain, (noise.blur, noise.blur))


def _posts(image: np.ndarray, geometry: FrameGeometry) -> None:
    """Pickets (red/white stakes off-road) or wooden fence posts at a fixed spacing."""
    red = (200, 40, 35)
    white = (235, 235, 230)
    wood = (112, 86, 62)
    world = geometry.world
    striped = world.seq.terrain == "off-road"
    z_far = min(45.0, world.z_min / 0.08)
    z = world.z_min * 1.05 + (-geometry.travel) % world.post_spacing
    while z < z_far:
        nearness = float(geometry.nearness(z))
        ppm = world.ppm0 * nearness
        for side in world.post_side:
            edge = float(geometry.edge(np.array([nearness]), side)[0])
            x = float(geometry.column(np.array(nearness), edge + side * (world.bank + 0.8)))
            y = float(geometry.row(np.array(nearness)))
            post_w, post_h = max(1.0, 0.12 * ppm), 1.1 * ppm
            x0, x1 = round(x - post_w / 2), round(x + post_w / 2)
            if striped:
                for stripe in range(4):
                    bottom, top = y - post_h * stripe / 4, y - post_h * (stripe + 1) / 4
                    colour = red if stripe % 2 else white
                    cv2.rectangle(image, (x0, int(top)), (x1, int(bottom)), colour, -1)
            else:
                cv2.rectangle(image, (x0, int(y - post_h)), (x1, int(y)), wood, -1)
        z += world.post_spacing


def _sky(image: np.ndarray, geometry: FrameGeometry, rng: np.random.Generator) -> None:
    """A vertical gradient with soft clouds above the horizon (overcast grey in rain)."""
    world, width = geometry.world, geometry.width
    horizon_row = round(float(geometry.horizon_y))
    # the sky is smooth: made at 1/8 resolution and upscaled
    rows, columns = max(2, horizon_row // 8), max(2, width // 8)
    fade = np.linspace(0, 1, rows, dtype=np.float32)[:, None, None]
    top = np.asarray(world.sky_top, np.float32)
    bottom = np.asarray(world.sky_low, np.float32)
    if world.seq.condition == "rain":
        top, bottom = np.array([150, 156, 165], np.float32), np.array([185, 188, 192], np.float32)
    sky = top * (1 - fade) + bottom * fade
    clouds = cv2.resize(
        rng.standard_normal((4, 8), dtype=np.float32),
        (columns, rows),
        interpolation=cv2.INTER_CUBIC,
    )
    clouds = np.clip(clouds - 0.3, 0, None)[..., None]
    sky = sky + clouds * (255 - sky) * 0.45
    image[:horizon_row] = cv2.resize(
        to_u8(sky), (width, horizon_row), interpolation=cv2.INTER_LINEAR
    )


def _tree_line(
    image: np.ndarray, geometry: FrameGeometry, rng: np.random.Generator, noise: _Noise
) -> None:
    """A tree line whose top undulates; bushes reach a little below the horizon at the sides."""
    height, width, horizon_y = geometry.height, geometry.width, geometry.horizon_y
    corners = 48
    xs = np.linspace(-width * 0.02, width * 1.02, corners)
    tree_height = height * rng.uniform(0.05, 0.14)
    bumps = np.abs(rng.normal(0, 1, corners)) * tree_height * 0.5 + tree_height
    tops = horizon_y - bumps
    bottom = np.array([[width * 1.02, horizon_y + 1], [-width * 0.02, horizon_y + 1]])
    outline = np.concatenate([np.stack([xs, tops], 1), bottom])
    band = int(horizon_y) + 1  # never below the horizon: the road may reach up to it
    mask = np.zeros((band, width), np.uint8)
    cv2.fillPoly(mask, [polygon_pixels(outline)], 1)
    low_band = -(-band // noise.step)
    low, mid = noise.low[:low_band], noise.mid[:low_band]
    foliage = textured(geometry.world.foliage, mid, low, mid * 3, (0.15, 0.25, 10.0))
    cv2.copyTo(upscale(to_u8(foliage), width, band), mask, image[:band])
