"""The world of one sequence: palette, road geometry and objects, fixed across its frames.

Drawing the world once per sequence (from its own random stream) and only moving the camera
from frame to frame makes consecutive frames near duplicates, as in a real recording, which is
what makes splitting by sequence necessary.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import silhouettes
from .plan import SequencePlan
from .silhouettes import Colour, Part, jitter


@dataclass
class Thing:
    """An object of the sequence, placed on the road's coordinates."""

    cls: str  # annotation label before the instance suffix ("car", "dog", "moto", …)
    x: float  # lateral position relative to the road centre, metres
    z: float  # distance at frame 0, metres
    vz: float  # own speed along the road, metres per frame (away from the camera if > 0)
    parts: list[Part]
    height: float  # metres, for the minimum on-screen size


@dataclass
class World:
    """Everything that stays the same across the frames of one sequence."""

    seq: SequencePlan
    height: int
    width: int
    horizon: float  # fraction of the height
    half_width: float  # road half width, metres
    z_min: float  # distance of the bottom image row, metres
    ppm0: float  # pixels per metre at the bottom row
    curve: float  # horizontal shift of the vanishing point, fraction of the width
    curve_drift: float
    offset: float  # camera's lateral offset from the road centre, metres
    speed: float  # metres per frame
    wobble: np.ndarray  # (side, term, [amplitude, wavelength, phase])
    ground: Colour
    road: Colour
    sky_top: Colour
    sky_low: Colour
    foliage: Colour
    bank: float
    post_side: tuple[int, ...]
    post_spacing: float
    things: list[Thing] = field(default_factory=list)
    dust: float = 0.0
    exposure: float = 1.0


def make_world(seq: SequencePlan, seed: int, size: tuple[int, int]) -> World:
    """The world of ``seq`` for frames of ``size`` (height, width), from its own random stream."""
    rng = np.random.default_rng([seed, seq.number, 0])
    height, width = size
    ground, road, half_width = _surfaces(seq, rng)
    z_min = rng.uniform(3.5, 5.0)
    # Road spans 55–95 % of the bottom row.
    ppm0 = rng.uniform(0.55, 0.95) * width / (2 * half_width)
    world = World(
        seq=seq,
        height=height,
        width=width,
        horizon=rng.uniform(0.36, 0.46),
        half_width=half_width,
        z_min=z_min,
        ppm0=ppm0,
        curve=rng.uniform(-0.22, 0.22),
        curve_drift=rng.normal(0, 0.01),
        offset=rng.normal(0, 0.5),
        speed=rng.uniform(0.3, 1.2),
        wobble=np.stack(
            [
                rng.uniform(0.0, 0.07, (2, 3)),
                rng.uniform(6.0, 30.0, (2, 3)),
                rng.uniform(0, 2 * np.pi, (2, 3)),
            ],
            axis=-1,
        ),
        ground=ground,
        road=road,
        sky_top=jitter(rng, (88, 140, 214), 0.08),
        sky_low=jitter(rng, (196, 214, 232), 0.04),
        foliage=jitter(rng, (58, 88, 44), 0.12),
        bank=rng.uniform(0.5, 1.1),
        post_side=((-1,), (1,), (-1, 1))[int(rng.integers(3))],
        post_spacing=rng.uniform(4.0, 8.0),
        dust=rng.uniform(0.35, 0.6) if seq.dusty else 0.0,
        exposure=rng.uniform(0.9, 1.08),
    )
    world.things = _make_things(world, rng)
    return world


def _surfaces(seq: SequencePlan, rng: np.random.Generator) -> tuple[Colour, Colour, float]:
    """Ground colour, road colour and road half width (metres) for the sequence's terrain."""
    if seq.terrain == "off-road":
        ground = jitter(rng, (196, 176, 140), 0.06)
        # The hard case: the track is only a shade darker and redder than the sand around it.
        shade = rng.uniform(0.86, 0.93)
        road = (ground[0] * shade + 6, ground[1] * shade, ground[2] * shade - 6)
        half_width = rng.uniform(2.6, 4.0)
    elif seq.terrain == "unpaved":
        ground = jitter(rng, (96, 128, 62), 0.08)  # grass verges
        road = jitter(rng, (160, 146, 126), 0.06)
        half_width = rng.uniform(2.4, 3.6)
    else:
        ground = jitter(rng, (104, 134, 70), 0.08)
        road = jitter(rng, (92, 92, 98), 0.08)
        half_width = rng.uniform(3.2, 4.6)
    road = _map_colour(road, lambda v: float(np.clip(v, 0, 255)))
    if seq.condition == "rain":
        road = _map_colour(road, lambda v: v * 0.78)  # wet surface
        ground = _map_colour(ground, lambda v: v * 0.88)
    return ground, road, half_width


def _map_colour(colour: Colour, change: Callable[[float], float]) -> Colour:
    red, green, blue = colour
    return change(red), change(green), change(blue)


# Per class: (probability a sequence has any, mean count when it does).
_POPULATION: dict[str, tuple[float, float]] = {
    "cone": (0.6, 3.0),
    "car": (0.55, 1.3),
    "person": (0.5, 1.6),
    "truck": (0.25, 1.0),
    "bus": (0.08, 1.0),
    "moto": (0.1, 1.0),
    "bike": (0.08, 1.0),
    "animal": (0.1, 1.0),
}


def _make_things(world: World, rng: np.random.Generator) -> list[Thing]:
    things: list[Thing] = []
    travel = world.speed * world.seq.length
    for cls, (p_any, mean) in _POPULATION.items():
        if rng.random() >= p_any:
            continue
        for _ in range(max(1, int(rng.poisson(mean)))):
            label, x, vz, parts, height = _draw_thing(cls, world.half_width, rng)
            # Far enough to be passed by, near enough to stay learnably large (see objects):
            # ``reach`` is the distance, in bottom-row distances, where it shrinks to 5.5 % of
            # the frame height.
            reach = height * world.ppm0 / (0.055 * world.height)
            z_far = world.z_min * float(np.clip(reach, 1.6, 7))
            z = rng.uniform(world.z_min * 1.4, z_far) + rng.uniform(0, travel)
            things.append(Thing(label, float(x), float(z), float(vz), parts, height))
    return things


def _draw_thing(
    cls: str, half_width: float, rng: np.random.Generator
) -> tuple[str, float, float, list[Part], float]:
    """(label, lateral position, own speed, parts, height) of one object of class ``cls``:
    vehicles on the road, some of them moving; people, cones and animals nearer its edges."""
    label, vz = cls, 0.0
    if cls == "cone":
        x = rng.choice([-1, 1]) * rng.uniform(0.3, 1.0) * half_width
        parts, height = silhouettes.cone(rng)
    elif cls == "car":
        x = rng.uniform(-0.6, 0.6) * half_width
        vz = rng.choice([0.0, rng.uniform(-0.4, 0.6)])
        parts, height = silhouettes.car(rng)
    elif cls == "truck":
        x = rng.uniform(-0.5, 0.5) * half_width
        vz = rng.choice([0.0, rng.uniform(-0.2, 0.4)])
        parts, height = silhouettes.truck(rng)
    elif cls == "bus":
        x = rng.uniform(-0.4, 0.4) * half_width
        parts, height = silhouettes.bus(rng)
    elif cls == "person":
        x = rng.choice([-1, 1]) * rng.uniform(0.5, 1.5) * half_width
        parts, height = silhouettes.person(rng)
    elif cls == "moto":
        x = rng.uniform(-0.8, 0.8) * half_width
        parts, height = silhouettes.two_wheeler(rng, motor=True)
    elif cls == "bike":
        x = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2) * half_width
        parts, height = silhouettes.two_wheeler(rng, motor=False)
    else:
        x = rng.choice([-1, 1]) * rng.uniform(0.5, 1.4) * half_width
        label = "dog" if rng.random() < 0.5 else "animal"
        parts, height = silhouettes.animal(rng)
    return label, float(x), float(vz), parts, height
