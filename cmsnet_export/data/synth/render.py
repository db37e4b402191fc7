"""The Kamino-format scene generator: synthetic off-road frames a small CNN can learn.

Real Kamino cannot ship with the tool, yet every command (train, compress, evaluate) needs frames
with the same layout, file format and hard cases. This module writes scenes that mimic them:

* the Kamino folder tree, LabelMe 3.5.0 files with the JPEG embedded, sequence-style file names
  and a ``manifest.csv`` (condition, dust flag, by-sequence split);
* the dataset's hard case: a dirt track of almost the colour of the surrounding sand, told apart
  only by a slightly different hue, a smoother surface, tyre tracks and banks along its edges;
* objects of all nine classes, drawn as shaded silhouettes whose size follows the distance to
  the horizon, annotated as polygons with instance suffixes (``car-0``, ``dog-0``);
* day / evening / night / rain visibility and dust haze, in fractions recorded in
  ``generator.json``.

Everything derives from one seed (numpy ``Generator`` per sequence and per frame, OpenCV JPEG
encoding), so the same seed writes byte-identical files. Noise textures are made at low
resolution and upscaled, which keeps a 1920×1208 frame well under 0.3 s.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cmsnet_export.data.labelme import (
    polygon_pixels,
    render_order,
    strip_instance,
    write_labelme,
)
from cmsnet_export.errors import DataError

#: Bumped whenever the same seed would produce different files (cached samples are rebuilt).
GENERATOR_VERSION = "2"
GENERATOR_NAME = "cmsnet_export.data.synth"

#: Share of frames per visibility condition. Evening and night exist only off-road, as in Kamino.
CONDITION_FRACTIONS: dict[str, float] = {"day": 0.55, "evening": 0.15, "night": 0.15, "rain": 0.15}
#: Share of day and evening frames seen through dust raised by a vehicle ahead.
DUSTY_FRACTION = 0.2
VAL_FRACTION = 0.1
TEST_FRACTION = 0.2
#: Least frames of each condition in val and in test (when the condition has enough frames).
MIN_EVAL_FRAMES = 6
#: Terrain shares of day and rain sequences; off-road (the hard case) dominates as in Kamino.
TERRAIN_WEIGHTS: dict[str, float] = {"off-road": 0.55, "unpaved": 0.3, "paved": 0.15}
PLACES: dict[str, tuple[str, ...]] = {
    "off-road": ("cimatec-industrial",),
    "unpaved": ("estrada-sintetica", "trilha-sintetica"),
    "paved": ("avenida-sintetica",),
}
SEQUENCE_PREFIX = "synt"
SEQUENCE_LENGTH = (6, 14)
MIN_SIZE = (48, 64)

_GENERATED_FILES = ("manifest.csv", "README.md", "generator.json")


def generate(
    out_dir: str | Path,
    frames: int = 200,
    seed: int = 0,
    size: tuple[int, int] = (1208, 1920),
    jpeg_quality: int = 90,
    progress: bool = True,
) -> Path:
    """Write ``frames`` synthetic Kamino frames of ``size`` (height, width) into ``out_dir``.

    ``out_dir`` must be new, empty, or an earlier output of this generator (whose generated
    files are then replaced); anything else is refused so user data is never mixed in or
    overwritten. ``generator.json`` is written first, marked incomplete, and rewritten last, so
    an interrupted run is recognisable and can simply be repeated. Returns ``out_dir``.
    """
    out = Path(out_dir)
    frames, seed, jpeg_quality = _check_args(frames, seed, jpeg_quality)
    height, width = _check_gen_size(size)
    _prepare_out_dir(out)

    plan = _plan(frames, seed)
    meta: dict[str, Any] = {
        "generator": GENERATOR_NAME,
        "version": GENERATOR_VERSION,
        "seed": seed,
        "frames": frames,
        "size": [height, width],
        "jpeg_quality": jpeg_quality,
        "complete": False,
    }
    _write_json(out / "generator.json", meta)

    rows: list[tuple[str, str, str, str]] = []
    with _Progress(progress, frames) as advance:
        for seq in plan:
            world = _make_world(seq, seed, (height, width))
            for i in range(seq.length):
                rng = np.random.default_rng([seed, seq.number, 1, i])
                image, shapes = _render(world, i, rng)
                name = f"{seq.name}_{seq.first_index + i:06d}.json"
                rel = f"{seq.folder}/{name}"
                write_labelme(out / rel, image, shapes, embed=True, jpeg_quality=jpeg_quality)
                rows.append((rel, seq.condition, "yes" if seq.dusty else "no", seq.split))
                advance()
    rows.sort()
    manifest = "path,condition,dusty,split\n" + "".join(",".join(r) + "\n" for r in rows)
    (out / "manifest.csv").write_text(manifest, encoding="utf-8")

    meta.update(_summary(plan, rows))
    meta["complete"] = True
    (out / "README.md").write_text(_readme(meta), encoding="utf-8")
    _write_json(out / "generator.json", meta)
    return out


def read_generator_meta(folder: str | Path) -> dict[str, Any] | None:
    """The ``generator.json`` of an earlier output, or None if ``folder`` is not one."""
    path = Path(folder) / "generator.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(meta, dict) or meta.get("generator") != GENERATOR_NAME:
        return None
    return meta


# --------------------------------------------------------------------------------------------
# argument checks and the output folder


def _check_args(frames: Any, seed: Any, jpeg_quality: Any) -> tuple[int, int, int]:
    for name, value in (("frames", frames), ("seed", seed), ("jpeg_quality", jpeg_quality)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise DataError(f"{name} must be an integer, got {value!r}")
    if frames < 1:
        raise DataError(f"frames must be at least 1, got {frames}")
    if seed < 0:
        raise DataError(f"seed must be ≥ 0, got {seed}")
    if not 1 <= jpeg_quality <= 100:
        raise DataError(f"jpeg_quality must be 1…100, got {jpeg_quality}")
    return int(frames), int(seed), int(jpeg_quality)


def _check_gen_size(size: Sequence[int]) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise DataError(f"size must be (height, width), got {size!r}") from exc
    if height < MIN_SIZE[0] or width < MIN_SIZE[1]:
        raise DataError(f"size {height}×{width} (H×W) is below the minimum {MIN_SIZE}")
    return height, width


def _prepare_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise DataError("output exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if read_generator_meta(out) is None:
            raise DataError(
                "folder is not empty and is not an earlier output of the generator; "
                "choose a new or empty folder",
                out,
            )
        _remove_earlier_output(out)
    out.mkdir(parents=True, exist_ok=True)


def _remove_earlier_output(out: Path) -> None:
    """Delete what the generator wrote before (and only that), so no stale frame survives."""
    for terrain in PLACES:
        top = out / terrain
        if not top.is_dir():
            continue
        for path in top.rglob(f"{SEQUENCE_PREFIX}*_*.json"):
            path.unlink()
        for folder in sorted((p for p in top.rglob("*") if p.is_dir()), reverse=True):
            if not any(folder.iterdir()):
                folder.rmdir()
        if not any(top.iterdir()):
            top.rmdir()
    for name in _GENERATED_FILES:
        (out / name).unlink(missing_ok=True)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


class _Progress:
    """A rich progress bar when asked for, else a no-op; ``with`` yields an ``advance()``."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total, self._bar = enabled, total, None

    def __enter__(self) -> Callable[[], None]:
        if not self.enabled:
            return lambda: None
        from rich.progress import Progress

        self._bar = Progress(transient=False)
        self._bar.start()
        task = self._bar.add_task("generating Kamino-format frames", total=self.total)
        return lambda: self._bar.advance(task) if self._bar else None

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()


# --------------------------------------------------------------------------------------------
# planning: which sequences, in which condition, terrain and split


@dataclass
class _Seq:
    number: int
    condition: str
    length: int
    terrain: str = ""
    place: str = ""
    dusty: bool = False
    split: str = ""
    first_index: int = 1

    @property
    def name(self) -> str:
        return f"{SEQUENCE_PREFIX}{self.number:03d}"

    @property
    def folder(self) -> str:
        return f"{self.terrain}/{self.condition}/{self.place}"


def _largest_remainder(total: int, shares: dict[str, float]) -> dict[str, int]:
    raw = {k: total * v / sum(shares.values()) for k, v in shares.items()}
    out = {k: math.floor(v) for k, v in raw.items()}
    rest = total - sum(out.values())
    for k in sorted(raw, key=lambda k: (out[k] - raw[k], list(shares).index(k)))[:rest]:
        out[k] += 1
    return out


def _split_budgets(count: int) -> dict[str, int]:
    """Frames of one condition per split: the split fractions, but at least
    :data:`MIN_EVAL_FRAMES` in val and in test once the condition can afford it for all three
    splits, so every condition is measured (and fitted) on frames of its own."""
    share = {
        "train": 1.0 - VAL_FRACTION - TEST_FRACTION,
        "val": VAL_FRACTION,
        "test": TEST_FRACTION,
    }
    out = _largest_remainder(count, share)
    if count >= 3 * MIN_EVAL_FRAMES:
        for split in ("val", "test"):
            out[split] = max(out[split], MIN_EVAL_FRAMES)
        out["train"] = count - out["val"] - out["test"]
    return out


def _cut(count: int, rng: np.random.Generator) -> list[int]:
    """Sequence lengths summing to ``count``, none shorter than the shortest sequence unless
    ``count`` itself is."""
    lengths = []
    while count > 0:
        length = int(rng.integers(SEQUENCE_LENGTH[0], SEQUENCE_LENGTH[1] + 1))
        length = count if count - length < SEQUENCE_LENGTH[0] else length
        lengths.append(length)
        count -= length
    return lengths


def _plan(frames: int, seed: int) -> list[_Seq]:
    """Sequences with condition, split, terrain and dust.

    Splits are drawn per condition (stratified) rather than over all sequences, and in val and
    test the first two day/rain sequences are unpaved and paved and one day/evening sequence is
    dusty: an accuracy budget fitted on val and reported on test then sees every condition and
    terrain in both (off-road is guaranteed by evening and night, which are only off-road).
    """
    rng = np.random.default_rng([seed, 0])
    seqs: list[_Seq] = []
    for condition, count in _largest_remainder(frames, CONDITION_FRACTIONS).items():
        for split, budget in _split_budgets(count).items():
            for length in _cut(budget, rng):
                seqs.append(_Seq(number=0, condition=condition, length=length, split=split))
    order = rng.permutation(len(seqs))
    seqs = [seqs[i] for i in order]
    terrains, weights = list(TERRAIN_WEIGHTS), np.array(list(TERRAIN_WEIGHTS.values()))
    forced = {s: ["unpaved", "paved"] for s in ("val", "test")}
    for n, seq in enumerate(seqs, start=1):
        seq.number = n
        if seq.condition in ("day", "rain"):
            pending = forced.get(seq.split)
            seq.terrain = (
                pending.pop(0)
                if pending
                else terrains[int(rng.choice(len(terrains), p=weights / weights.sum()))]
            )
        else:
            seq.terrain = "off-road"
        places = PLACES[seq.terrain]
        seq.place = places[int(rng.integers(len(places)))]
        seq.first_index = int(rng.integers(1, 600))
    # Dust comes in episodes: whole sequences, one in each of val and test, then chosen until
    # the share is reached.
    dusty_pool = [s for s in seqs if s.condition in ("day", "evening")]
    for split in ("val", "test"):
        candidates = [s for s in dusty_pool if s.split == split]
        if candidates:
            candidates[int(rng.integers(len(candidates)))].dusty = True
    target = DUSTY_FRACTION * sum(s.length for s in dusty_pool)
    dusty = sum(s.length for s in dusty_pool if s.dusty)
    for i in rng.permutation(len(dusty_pool)):
        seq = dusty_pool[i]
        if not seq.dusty and dusty + seq.length / 2 <= target:
            seq.dusty = True
            dusty += seq.length
    return seqs


def _summary(plan: Sequence[_Seq], rows: Sequence[tuple[str, str, str, str]]) -> dict[str, Any]:
    def count(index: int) -> dict[str, int]:
        out: dict[str, int] = {}
        for row in rows:
            out[row[index]] = out.get(row[index], 0) + 1
        return dict(sorted(out.items()))

    terrains: dict[str, int] = {}
    for seq in plan:
        terrains[seq.terrain] = terrains.get(seq.terrain, 0) + seq.length
    return {
        "condition_fractions": CONDITION_FRACTIONS,
        "dusty_fraction_of_day_and_evening": DUSTY_FRACTION,
        "terrain_weights_day_and_rain": TERRAIN_WEIGHTS,
        "split_fractions": {
            "train": round(1 - VAL_FRACTION - TEST_FRACTION, 6),
            "val": VAL_FRACTION,
            "test": TEST_FRACTION,
        },
        "split_by": "sequence, stratified by condition",
        "sequences": len(plan),
        "counts": {
            "condition": count(1),
            "dusty": count(2),
            "split": count(3),
            "terrain": dict(sorted(terrains.items())),
        },
    }


def _readme(meta: dict[str, Any]) -> str:
    counts = meta["counts"]
    return (
        "# Generated Kamino-format sample (synthetic, NOT real Kamino data)\n\n"
        f"Written by `{GENERATOR_NAME}` version {meta['version']} with seed {meta['seed']}: "
        f"{meta['frames']} frames of {meta['size'][1]}×{meta['size'][0]} (W×H) in "
        f"{meta['sequences']} sequences, as LabelMe 3.5.0 files with the JPEG embedded, in the "
        "Kamino folder layout. The same seed and version reproduce these files byte for byte.\n\n"
        "Scenes mimic Kamino's hard case (a dirt track of nearly the colour of the sand around "
        "it) with cones, cars, trucks, persons and occasionally buses, motorcycles, bicycles and "
        "animals. Metrics measured on these frames show whether a pipeline works; they say "
        "nothing about accuracy on real Kamino frames.\n\n"
        f"- condition fractions (target): {meta['condition_fractions']}\n"
        f"- dust on {meta['dusty_fraction_of_day_and_evening']:.0%} of day/evening frames "
        "(target)\n"
        f"- split by sequence, fractions {meta['split_fractions']}\n"
        f"- frames per condition: {counts['condition']}\n"
        f"- frames per dust flag: {counts['dusty']}\n"
        f"- frames per split: {counts['split']}\n"
        f"- frames per terrain: {counts['terrain']}\n\n"
        "`manifest.csv` lists every frame with its condition, dust flag and split; "
        "`generator.json` records all of the above.\n"
    )


# --------------------------------------------------------------------------------------------
# the world of one sequence: palette, road geometry and objects, fixed across its frames

_Colour = tuple[float, float, float]
_Part = tuple[np.ndarray, _Colour]  # polygon in metres (x right, y up), RGB colour


@dataclass
class _Thing:
    cls: str  # annotation label before the instance suffix ("car", "dog", "moto", …)
    x: float  # lateral position relative to the road centre, metres
    z: float  # distance at frame 0, metres
    vz: float  # own speed along the road, metres per frame (away from the camera if > 0)
    parts: list[_Part]
    height: float  # metres, for the minimum on-screen size


@dataclass
class _World:
    seq: _Seq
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
    ground: _Colour
    road: _Colour
    sky_top: _Colour
    sky_low: _Colour
    foliage: _Colour
    bank: float
    post_side: tuple[int, ...]
    post_spacing: float
    things: list[_Thing] = field(default_factory=list)
    dust: float = 0.0
    exposure: float = 1.0


def _jitter(rng: np.random.Generator, colour: Sequence[float], spread: float) -> _Colour:
    c = np.asarray(colour, dtype=np.float64) * (1 + rng.normal(0, spread))
    c = c + rng.normal(0, spread * 40, 3)
    return tuple(float(v) for v in np.clip(c, 0, 255))  # type: ignore[return-value]


def _make_world(seq: _Seq, seed: int, size: tuple[int, int]) -> _World:
    rng = np.random.default_rng([seed, seq.number, 0])
    height, width = size
    terrain = seq.terrain
    if terrain == "off-road":
        ground = _jitter(rng, (196, 176, 140), 0.06)
        # The hard case: the track is only a shade darker and redder than the sand around it.
        shade = rng.uniform(0.86, 0.93)
        road = (ground[0] * shade + 6, ground[1] * shade, ground[2] * shade - 6)
        half_width = rng.uniform(2.6, 4.0)
    elif terrain == "unpaved":
        ground = _jitter(rng, (96, 128, 62), 0.08)  # grass verges
        road = _jitter(rng, (160, 146, 126), 0.06)
        half_width = rng.uniform(2.4, 3.6)
    else:
        ground = _jitter(rng, (104, 134, 70), 0.08)
        road = _jitter(rng, (92, 92, 98), 0.08)
        half_width = rng.uniform(3.2, 4.6)
    road = tuple(float(np.clip(v, 0, 255)) for v in road)  # type: ignore[assignment]
    if seq.condition == "rain":
        road = tuple(v * 0.78 for v in road)  # type: ignore[assignment]  # wet surface
        ground = tuple(v * 0.88 for v in ground)  # type: ignore[assignment]
    z_min = rng.uniform(3.5, 5.0)
    # Road spans 55–95 % of the bottom row.
    ppm0 = rng.uniform(0.55, 0.95) * width / (2 * half_width)
    world = _World(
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
        road=road,  # type: ignore[arg-type]
        sky_top=_jitter(rng, (88, 140, 214), 0.08),
        sky_low=_jitter(rng, (196, 214, 232), 0.04),
        foliage=_jitter(rng, (58, 88, 44), 0.12),
        bank=rng.uniform(0.5, 1.1),
        post_side=((-1,), (1,), (-1, 1))[int(rng.integers(3))],
        post_spacing=rng.uniform(4.0, 8.0),
        dust=rng.uniform(0.35, 0.6) if seq.dusty else 0.0,
        exposure=rng.uniform(0.9, 1.08),
    )
    world.things = _make_things(world, rng)
    return world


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


def _make_things(world: _World, rng: np.random.Generator) -> list[_Thing]:
    things: list[_Thing] = []
    travel = world.speed * world.seq.length
    hw = world.half_width
    for cls, (p_any, mean) in _POPULATION.items():
        if rng.random() >= p_any:
            continue
        for _ in range(max(1, int(rng.poisson(mean)))):
            vz = 0.0
            if cls == "cone":
                x = rng.choice([-1, 1]) * rng.uniform(0.3, 1.0) * hw
                parts, h = _cone(rng)
            elif cls == "car":
                x = rng.uniform(-0.6, 0.6) * hw
                vz = rng.choice([0.0, rng.uniform(-0.4, 0.6)])
                parts, h = _car(rng)
            elif cls == "truck":
                x = rng.uniform(-0.5, 0.5) * hw
                vz = rng.choice([0.0, rng.uniform(-0.2, 0.4)])
                parts, h = _truck(rng)
            elif cls == "bus":
                x = rng.uniform(-0.4, 0.4) * hw
                parts, h = _bus(rng)
            elif cls == "person":
                x = rng.choice([-1, 1]) * rng.uniform(0.5, 1.5) * hw
                parts, h = _person(rng)
            elif cls == "moto":
                x = rng.uniform(-0.8, 0.8) * hw
                parts, h = _two_wheeler(rng, motor=True)
            elif cls == "bike":
                x = rng.choice([-1, 1]) * rng.uniform(0.6, 1.2) * hw
                parts, h = _two_wheeler(rng, motor=False)
            else:
                x = rng.choice([-1, 1]) * rng.uniform(0.5, 1.4) * hw
                cls = "dog" if rng.random() < 0.5 else "animal"
                parts, h = _animal(rng)
            # Far enough to be passed by, near enough to stay learnably large (see _objects).
            z_far = world.z_min * float(np.clip(h * world.ppm0 / (0.055 * world.height), 1.6, 7))
            z = rng.uniform(world.z_min * 1.4, z_far) + rng.uniform(0, travel)
            things.append(_Thing(cls, float(x), float(z), float(vz), parts, h))
    return things


# --------------------------------------------------------------------------------------------
# object silhouettes, in metres with the origin at the bottom centre


def _poly(*points: tuple[float, float]) -> np.ndarray:
    return np.array(points, dtype=np.float64)


def _box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return _poly((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def _disc(cx: float, cy: float, r: float, n: int = 14) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def _scaled(c: Sequence[float], f: float) -> _Colour:
    return (min(255.0, c[0] * f), min(255.0, c[1] * f), min(255.0, c[2] * f))


_TYRE: _Colour = (28, 28, 30)
_GLASS: _Colour = (40, 52, 66)
_VEHICLE_COLOURS = (
    (200, 30, 30),
    (30, 70, 190),
    (235, 235, 235),
    (150, 152, 158),
    (25, 25, 28),
    (20, 120, 60),
    (230, 200, 30),
)


def _cone(rng: np.random.Generator) -> tuple[list[_Part], float]:
    h = rng.uniform(0.8, 1.05)
    orange = _jitter(rng, (250, 105, 15), 0.04)
    return [
        (_box(-0.3, 0, 0.3, 0.07), _scaled(orange, 0.7)),
        (_poly((-0.22, 0.06), (0.22, 0.06), (0.05, h), (-0.05, h)), orange),
        (
            _poly((-0.16, 0.42 * h), (0.16, 0.42 * h), (0.11, 0.6 * h), (-0.11, 0.6 * h)),
            (245, 245, 240),
        ),
    ], h


def _car(rng: np.random.Generator) -> tuple[list[_Part], float]:
    body = _jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    if rng.random() < 0.65:  # seen from behind
        h = rng.uniform(1.35, 1.6)
        return [
            (_box(-0.85, 0, -0.5, 0.35), _TYRE),
            (_box(0.5, 0, 0.85, 0.35), _TYRE),
            (_poly((-0.9, 0.18), (0.9, 0.18), (0.92, 0.85), (-0.92, 0.85)), body),
            (_poly((-0.78, 0.85), (0.78, 0.85), (0.62, h), (-0.62, h)), body),
            (_poly((-0.66, 0.9), (0.66, 0.9), (0.55, h - 0.06), (-0.55, h - 0.06)), _GLASS),
            (_box(-0.86, 0.58, -0.6, 0.72), (210, 20, 20)),
            (_box(0.6, 0.58, 0.86, 0.72), (210, 20, 20)),
            (_box(-0.2, 0.3, 0.2, 0.42), (235, 235, 235)),
            (_box(-0.9, 0.18, 0.9, 0.3), _scaled(body, 0.55)),
        ], h
    h = rng.uniform(1.35, 1.55)
    d = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_poly((-2.1, 0.25), (2.1, 0.25), (2.15, 0.8), (-2.1, 0.85)), body),
        (_poly((-1.5 * d, 0.85), (1.0 * d, 0.85), (0.5 * d, h), (-1.1 * d, h)), body),
        (
            _poly((-1.35 * d, 0.9), (0.85 * d, 0.9), (0.45 * d, h - 0.07), (-1.0 * d, h - 0.07)),
            _GLASS,
        ),
        (_disc(-1.35, 0.33, 0.33), _TYRE),
        (_disc(1.35, 0.33, 0.33), _TYRE),
        (_disc(-1.35, 0.33, 0.14), (150, 150, 150)),
        (_disc(1.35, 0.33, 0.14), (150, 150, 150)),
    ], h


def _truck(rng: np.random.Generator) -> tuple[list[_Part], float]:
    cargo = _jitter(
        rng, ((235, 235, 230), (220, 180, 30), (180, 40, 30))[int(rng.integers(3))], 0.05
    )
    h = rng.uniform(3.0, 3.6)
    if rng.random() < 0.6:  # from behind: a tall box on dual wheels
        return [
            (_box(-1.15, 0, -0.45, 0.55), _TYRE),
            (_box(0.45, 0, 1.15, 0.55), _TYRE),
            (_box(-1.25, 0.45, 1.25, 0.75), (50, 50, 50)),
            (_box(-1.25, 0.75, 1.25, h), cargo),
            (_box(-0.02, 0.8, 0.02, h - 0.1), _scaled(cargo, 0.6)),
            (_box(-1.2, 0.5, -0.95, 0.68), (220, 30, 20)),
            (_box(0.95, 0.5, 1.2, 0.68), (220, 30, 20)),
        ], h
    cab = _jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    d = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_box(-3.6, 0.45, 3.6, 0.8), (50, 50, 50)),
        (_box(-3.6, 0.8, 1.6, h) if d > 0 else _box(-1.6, 0.8, 3.6, h), cargo),
        (
            _poly((1.7 * d, 0.8), (3.7 * d, 0.8), (3.7 * d, 2.0), (3.2 * d, 2.8), (1.7 * d, 2.8)),
            cab,
        ),
        (_poly((2.9 * d, 2.0), (3.55 * d, 2.0), (3.15 * d, 2.6), (2.9 * d, 2.6)), _GLASS),
        (_disc(-2.6 * d, 0.5, 0.5), _TYRE),
        (_disc(-1.5 * d, 0.5, 0.5), _TYRE),
        (_disc(2.6 * d, 0.5, 0.5), _TYRE),
    ], h


def _bus(rng: np.random.Generator) -> tuple[list[_Part], float]:
    paint = _jitter(rng, ((30, 90, 200), (240, 180, 20), (30, 150, 90))[int(rng.integers(3))], 0.05)
    h = rng.uniform(3.0, 3.3)
    if rng.random() < 0.5:
        return [
            (_box(-1.1, 0, -0.5, 0.5), _TYRE),
            (_box(0.5, 0, 1.1, 0.5), _TYRE),
            (_box(-1.27, 0.3, 1.27, h), paint),
            (_box(-1.1, 1.7, 1.1, h - 0.25), _GLASS),
            (_box(-1.2, 0.55, -0.9, 0.85), (230, 40, 20)),
            (_box(0.9, 0.55, 1.2, 0.85), (230, 40, 20)),
            (_box(-1.27, 1.45, 1.27, 1.6), (245, 245, 245)),
        ], h
    parts: list[_Part] = [(_box(-5.5, 0.3, 5.5, h), paint)]
    for x in np.arange(-5.0, 5.0, 1.4):
        parts.append((_box(x, 1.6, x + 1.15, h - 0.3), _GLASS))
    parts += [(_disc(-3.8, 0.5, 0.5), _TYRE), (_disc(3.6, 0.5, 0.5), _TYRE)]
    return parts, h


def _person(rng: np.random.Generator) -> tuple[list[_Part], float]:
    h = rng.uniform(1.6, 1.85)
    shirt = ((250, 200, 20), (250, 120, 20), (40, 90, 200), (200, 40, 40), (240, 240, 240))
    top = _jitter(rng, shirt[int(rng.integers(len(shirt)))], 0.04)
    legs = _jitter(rng, ((40, 45, 70), (30, 30, 30), (90, 75, 60))[int(rng.integers(3))], 0.05)
    skin = _jitter(
        rng, ((224, 180, 150), (170, 120, 90), (110, 75, 55))[int(rng.integers(3))], 0.04
    )
    s = h / 1.75
    return [
        (
            _poly(
                (-0.2 * s, 0),
                (-0.05 * s, 0),
                (0, 0.7 * s),
                (0.05 * s, 0),
                (0.2 * s, 0),
                (0.17 * s, 0.92 * s),
                (-0.17 * s, 0.92 * s),
            ),
            legs,
        ),
        (
            _poly(
                (-0.2 * s, 0.88 * s),
                (0.2 * s, 0.88 * s),
                (0.25 * s, 1.47 * s),
                (-0.25 * s, 1.47 * s),
            ),
            top,
        ),
        (_box(-0.29 * s, 0.95 * s, -0.2 * s, 1.45 * s), top),
        (_box(0.2 * s, 0.95 * s, 0.29 * s, 1.45 * s), top),
        (_box(-0.05 * s, 1.44 * s, 0.05 * s, 1.55 * s), skin),
        (_disc(0, 1.63 * s, 0.12 * s, 12), skin),
    ], h


def _two_wheeler(rng: np.random.Generator, motor: bool) -> tuple[list[_Part], float]:
    paint = _jitter(rng, _VEHICLE_COLOURS[int(rng.integers(len(_VEHICLE_COLOURS)))], 0.05)
    r = 0.32 if motor else 0.34
    wb = 0.7 if motor else 0.55
    parts: list[_Part] = [
        (_disc(-wb, r, r), _TYRE),
        (_disc(wb, r, r), _TYRE),
        (_disc(-wb, r, r * 0.55), (90, 90, 95)),
        (_disc(wb, r, r * 0.55), (90, 90, 95)),
    ]
    if motor:
        parts += [
            (_poly((-wb, r), (-0.35, 0.75), (0.45, 0.8), (wb, r), (0.2, 0.35)), paint),
            (_box(-0.45, 0.75, 0.15, 0.88), (30, 30, 30)),
            (_poly((0.45, 0.8), (0.6, 1.05), (0.7, 1.05), (0.58, 0.75)), (60, 60, 60)),
        ]
        return parts, 1.1
    parts += [
        (_poly((-wb, r), (-0.1, 0.85), (0.45, 0.85), (wb, r), (0.05, r)), paint),
        (_box(-0.2, 0.85, 0.05, 0.95), (30, 30, 30)),
        (_poly((0.4, 0.85), (0.5, 1.05), (0.62, 1.05), (0.5, 0.82)), (60, 60, 60)),
    ]
    return parts, 1.05


def _animal(rng: np.random.Generator) -> tuple[list[_Part], float]:
    fur = _jitter(rng, ((140, 95, 55), (60, 45, 35), (215, 200, 175))[int(rng.integers(3))], 0.06)
    s = rng.uniform(0.8, 1.3)
    d = 1.0 if rng.random() < 0.5 else -1.0
    return [
        (_box(-0.42 * s, 0, -0.32 * s, 0.35 * s), _scaled(fur, 0.8)),
        (_box(0.3 * s, 0, 0.4 * s, 0.35 * s), _scaled(fur, 0.8)),
        (
            _poly(
                (-0.5 * s, 0.3 * s), (0.45 * s, 0.3 * s), (0.5 * s, 0.62 * s), (-0.5 * s, 0.62 * s)
            ),
            fur,
        ),
        (
            _poly(
                (0.35 * d * s, 0.5 * s),
                (0.7 * d * s, 0.62 * s),
                (0.75 * d * s, 0.8 * s),
                (0.45 * d * s, 0.85 * s),
            ),
            fur,
        ),
        (
            _poly(
                (-0.5 * d * s, 0.55 * s),
                (-0.72 * d * s, 0.78 * s),
                (-0.66 * d * s, 0.82 * s),
                (-0.45 * d * s, 0.62 * s),
            ),
            _scaled(fur, 0.9),
        ),
    ], 0.85 * s


# --------------------------------------------------------------------------------------------
# rendering one frame


def _u8(values: np.ndarray) -> np.ndarray:
    return np.clip(values, 0, 255).astype(np.uint8)


def _up(small: np.ndarray, width: int, height: int) -> np.ndarray:
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)


def _noise(rng: np.random.Generator, height: int, width: int, cell: int) -> np.ndarray:
    """Smooth noise with features about ``cell`` pixels wide, made small and upscaled (fast)."""
    h, w = max(2, height // cell + 2), max(2, width // cell + 2)
    return _up(rng.standard_normal((h, w), dtype=np.float32), width, height)


class _Geometry:
    """Perspective for one frame: rows ↔ distance, and the (curving) road centre per row."""

    def __init__(self, world: _World, frame: int) -> None:
        self.w = world
        self.H, self.W = world.height, world.width
        self.yh = world.horizon * self.H
        self.travel = world.speed * frame
        self.curve = world.curve + world.curve_drift * frame

    def y(self, k: np.ndarray) -> np.ndarray:
        return self.yh + k * (self.H - self.yh)

    def k_of_z(self, z: np.ndarray | float) -> np.ndarray:
        return np.asarray(self.w.z_min / np.maximum(z, 1e-6))

    def x(self, k: np.ndarray, lateral: np.ndarray | float) -> np.ndarray:
        ppm = self.w.ppm0 * k
        centre = self.W / 2 + self.curve * self.W * (1 - k) ** 2 - self.w.offset * ppm
        return centre + lateral * ppm

    def edge(self, k: np.ndarray, side: int) -> np.ndarray:
        """Lateral position (metres) of the road edge on ``side`` (-1 left, +1 right)."""
        z = self.w.z_min / k + self.travel
        a, lam, ph = self.w.wobble[(side + 1) // 2].T
        wob = (a[None] * np.sin(z[:, None] / lam[None] + ph[None])).sum(axis=1)
        return side * self.w.half_width * (1 + wob)

    def strip(self, k: np.ndarray, inner: np.ndarray, outer: np.ndarray) -> np.ndarray:
        left = np.stack([self.x(k, inner), self.y(k)], axis=1)
        right = np.stack([self.x(k, outer), self.y(k)], axis=1)
        return np.concatenate([left, right[::-1]])


def _clip_polygon(poly: np.ndarray, width: float, height: float) -> np.ndarray:
    """Sutherland–Hodgman clip to [0, width]×[0, height], so annotations stay in the frame."""
    pts = [tuple(p) for p in poly]
    for axis, bound, keep_below in (
        (0, 0.0, False),
        (0, width, True),
        (1, 0.0, False),
        (1, height, True),
    ):
        out: list[tuple[float, float]] = []
        for i, cur in enumerate(pts):
            prev = pts[i - 1]
            cur_in = cur[axis] <= bound if keep_below else cur[axis] >= bound
            prev_in = prev[axis] <= bound if keep_below else prev[axis] >= bound
            if cur_in != prev_in:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if cur_in:
                out.append(cur)
        pts = out
        if not pts:
            break
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def _render(
    world: _World, frame: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """One frame: an H×W×3 uint8 RGB image and its LabelMe shapes (label, points) in file order."""
    g = _Geometry(world, frame)
    H, W = g.H, g.W
    yh = round(float(g.yh))
    cond, terrain = world.seq.condition, world.seq.terrain
    scale = W / 1920  # texture sizes are tuned at full Kamino width

    # --- road outline (also the annotation), far end just below the horizon
    k_end = float(np.clip(world.z_min / rng.uniform(45, 90), 0.02, 0.12))
    t = np.linspace(0.0, 1.0, 18)
    k = k_end + (1 - k_end) * (1 - t) ** 1.6  # denser towards the far end, where it bends
    k[0] = 1.0 + 2 / H
    left, right = g.edge(k, -1), g.edge(k, 1)
    road_poly = g.strip(k, left, right)
    road_poly = np.rint(_clip_polygon(road_poly, W, H))
    road_px = polygon_pixels(road_poly)
    road_mask = np.zeros((H, W), np.uint8)
    cv2.fillPoly(road_mask, [road_px], 1)

    # --- ground (sand / grass) and road surface textures, float32 RGB, made at half resolution
    # (then upscaled) for speed; the road mask that composes them stays at full resolution
    hs = 2 if W >= 640 else 1
    Hs, Ws = -(-H // hs), -(-W // hs)
    low = _noise(rng, Hs, Ws, max(4, int(120 * scale / hs)))
    mid = _noise(rng, Hs, Ws, max(2, int(24 * scale / hs)))
    grain = _noise(rng, Hs, Ws, max(1, int(3 * scale / hs)))
    ground_amp = (0.07, 0.06, 9.0) if terrain == "off-road" else (0.09, 0.1, 14.0)

    # banks along both edges: a lit and a shaded side, so edges are visible but subtle
    gain = np.ones((Hs, Ws), np.float32)
    kb = k[k > k_end * 1.05]
    for side in (-1, 1):
        e = g.edge(kb, side)
        bank = g.strip(kb, e, e + side * world.bank)
        lit = 1.08 if side < 0 else 0.86
        cv2.fillPoly(
            gain, [polygon_pixels(bank / hs)], lit if terrain == "off-road" else lit * 0.95
        )
        berm = g.strip(kb, e, e + side * 0.12)
        cv2.fillPoly(gain, [polygon_pixels(berm / hs)], 1.14)
    kernel = max(3, int(9 * scale / hs) | 1)
    gain = cv2.blur(gain, (kernel, kernel))
    image = _up(_u8(_textured(world.ground, low, mid, grain, ground_amp, gain)), W, H)

    # fence posts / pickets outside the banks, drawn before the road so the road always wins
    _posts(image, g, world)

    # road surface: smoother than the ground, with tyre tracks (dirt) or markings (asphalt)
    road_amp = (0.05, 0.02, 4.0) if terrain != "paved" else (0.04, 0.02, 5.0)
    rgain = np.ones((Hs, Ws), np.float32)
    kt = k[k > k_end * 1.02]
    if terrain == "paved":
        for x in (-world.half_width + 0.35, world.half_width - 0.35):
            cv2.fillPoly(rgain, [polygon_pixels(g.strip(kt, x - 0.07, x + 0.07) / hs)], 2.3)
        z0 = (-g.travel) % 9.0
        for z in np.arange(world.z_min + z0, world.z_min / k_end, 9.0):
            kd = g.k_of_z(np.array([z, z + 3.0]))
            cv2.fillPoly(rgain, [polygon_pixels(g.strip(kd, -0.07, 0.07) / hs)], 2.3)
    else:
        for centre in (-0.85, 0.85):
            track = g.strip(kt, centre - 0.22, centre + 0.22)
            cv2.fillPoly(rgain, [polygon_pixels(track / hs)], 0.88)
        cv2.fillPoly(rgain, [polygon_pixels(g.strip(kt, -0.35, 0.35) / hs)], 1.05)
        rgain = cv2.blur(rgain, (kernel, kernel))
    if cond == "rain":
        rgain *= 1 + 0.25 * np.clip(mid, 0, None)  # puddle sheen on the wet road
    surface = _up(_u8(_textured(world.road, low * 0.8 + 0.2, mid, grain, road_amp, rgain)), W, H)
    cv2.copyTo(surface, road_mask, image)

    # --- sky and vegetation above the horizon
    _sky_and_vegetation(image, g, world, rng, low, mid, yh, hs)
    canvas = image

    # --- objects, painted in exactly the order the label renderer will paint them
    shapes = _objects(canvas, g, world, frame, rng)
    shapes = [("road", road_poly, None), *shapes]
    for _, _, paint in _paint_order(shapes):
        if paint is not None:
            paint()
    shapes_out = [(label, points) for label, points, _ in shapes]

    # --- visibility: one gain/offset map made at low resolution, then sensor noise
    out = _visibility(canvas, g, world, rng, scale)
    return out, shapes_out


def _textured(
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


def _posts(image: np.ndarray, g: _Geometry, world: _World) -> None:
    """Pickets (red/white stakes off-road) or wooden fence posts at a fixed spacing."""
    red = (200, 40, 35)
    white = (235, 235, 230)
    wood = (112, 86, 62)
    striped = world.seq.terrain == "off-road"
    z_far = min(45.0, world.z_min / 0.08)
    z = world.z_min * 1.05 + (-g.travel) % world.post_spacing
    while z < z_far:
        kz = float(g.k_of_z(z))
        ppm = world.ppm0 * kz
        for side in world.post_side:
            lateral = float(g.edge(np.array([kz]), side)[0]) + side * (world.bank + 0.8)
            x = float(g.x(np.array(kz), lateral))
            y = float(g.y(np.array(kz)))
            pw, ph = max(1.0, 0.12 * ppm), 1.1 * ppm
            x0, x1 = round(x - pw / 2), round(x + pw / 2)
            if striped:
                for j in range(4):
                    ya, yb = y - ph * j / 4, y - ph * (j + 1) / 4
                    cv2.rectangle(image, (x0, int(yb)), (x1, int(ya)), red if j % 2 else white, -1)
            else:
                cv2.rectangle(image, (x0, int(y - ph)), (x1, int(y)), wood, -1)
        z += world.post_spacing


def _sky_and_vegetation(
    image: np.ndarray,
    g: _Geometry,
    world: _World,
    rng: np.random.Generator,
    low: np.ndarray,
    mid: np.ndarray,
    yh: int,
    hs: int,
) -> None:
    H, W = g.H, g.W
    # the sky is smooth: made at 1/8 resolution and upscaled
    sh, sw = max(2, yh // 8), max(2, W // 8)
    rows = np.linspace(0, 1, sh, dtype=np.float32)[:, None, None]
    top = np.asarray(world.sky_top, np.float32)
    bottom = np.asarray(world.sky_low, np.float32)
    if world.seq.condition == "rain":
        top, bottom = np.array([150, 156, 165], np.float32), np.array([185, 188, 192], np.float32)
    sky = top * (1 - rows) + bottom * rows
    clouds = cv2.resize(
        rng.standard_normal((4, 8), dtype=np.float32), (sw, sh), interpolation=cv2.INTER_CUBIC
    )
    clouds = np.clip(clouds - 0.3, 0, None)[..., None]
    sky = sky + clouds * (255 - sky) * 0.45
    image[:yh] = cv2.resize(_u8(sky), (W, yh), interpolation=cv2.INTER_LINEAR)
    # a tree line whose top undulates; bushes reach a little below the horizon at the sides
    n = 48
    xs = np.linspace(-W * 0.02, W * 1.02, n)
    height = H * rng.uniform(0.05, 0.14)
    bumps = np.abs(rng.normal(0, 1, n)) * height * 0.5 + height
    tops = g.yh - bumps
    poly = np.concatenate(
        [np.stack([xs, tops], 1), np.array([[W * 1.02, g.yh + 1], [-W * 0.02, g.yh + 1]])]
    )
    band = int(g.yh) + 1  # never below the horizon: the road may reach up to it
    mask = np.zeros((band, W), np.uint8)
    cv2.fillPoly(mask, [polygon_pixels(poly)], 1)
    bs = -(-band // hs)
    foliage = _textured(world.foliage, mid[:bs], low[:bs], mid[:bs] * 3, (0.15, 0.25, 10.0))
    cv2.copyTo(_up(_u8(foliage), W, band), mask, image[:band])


# --- objects


def _objects(
    canvas: np.ndarray, g: _Geometry, world: _World, frame: int, rng: np.random.Generator
) -> list[tuple[str, np.ndarray, Callable[[], None] | None]]:
    """Project the sequence's objects; return (label, polygon, paint) in file order.

    File order lists the farthest car first (the converter paints the first car right above the
    road, under everything else), then all other objects nearest first (the converter paints
    them in reverse, i.e. far to near), so painting in the converter's order is also correct
    occlusion.
    """
    H = g.H
    placed: list[tuple[float, str, np.ndarray, Callable[[], None]]] = []
    for thing in world.things:
        z = thing.z - g.travel + thing.vz * frame
        if z < world.z_min * 1.25:
            continue
        kz = float(g.k_of_z(z))
        ppm = world.ppm0 * kz
        if thing.height * ppm < 0.05 * H:  # too small to learn at CMSNet's input size
            continue
        x = float(g.x(np.array(kz), thing.x))
        y = float(g.y(np.array(kz)))
        made = _sprite(canvas, thing.parts, x, y, ppm, rng)
        if made is not None:
            placed.append((z, thing.cls, *made))
    cars = sorted((i for i, p in enumerate(placed) if p[1] == "car"), key=lambda i: -placed[i][0])
    first_car = cars[:1]
    rest = sorted((i for i in range(len(placed)) if i not in first_car), key=lambda i: placed[i][0])
    counters: dict[str, int] = {}
    out = []
    for i in first_car + rest:
        _, cls, poly, paint = placed[i]
        n = counters.get(cls, 0)
        counters[cls] = n + 1
        out.append((f"{cls}-{n}", poly, paint))
    return out


def _sprite(
    canvas: np.ndarray,
    parts: Sequence[_Part],
    x: float,
    y: float,
    ppm: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, Callable[[], None]] | None:
    """Rasterise an object's parts; return its outline polygon and a painter for the canvas."""
    H, W = canvas.shape[:2]
    px = [(np.stack([x + p[:, 0] * ppm, y - p[:, 1] * ppm], 1), c) for p, c in parts]
    allp = np.concatenate([p for p, _ in px])
    x0, y0 = np.floor(allp.min(0)).astype(int) - 1
    x1, y1 = np.ceil(allp.max(0)).astype(int) + 2
    if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
        return None  # keep objects whole: clipped outlines would misdescribe them
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    offset = np.array([x0, y0])
    for p, _ in px:
        cv2.fillPoly(mask, [polygon_pixels(p - offset)], 255)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    contour = max(contours, key=cv2.contourArea)
    outline = cv2.approxPolyDP(contour, 0.8, True).reshape(-1, 2)
    if len(outline) < 3:
        return None
    outline_mask = np.zeros_like(mask)
    cv2.fillPoly(outline_mask, [outline.reshape(-1, 1, 2).astype(np.int32)], 1)
    sprite = np.empty((y1 - y0, x1 - x0, 3), np.float32)
    sprite[:] = (35, 35, 38)  # whatever the outline encloses beyond the parts (gaps, holes)
    for p, c in px:
        cv2.fillPoly(sprite, [polygon_pixels(p - offset)], c)
    # shading: lit from above and one side
    hh, ww = sprite.shape[:2]
    vert = np.linspace(1.12, 0.78, hh, dtype=np.float32)[:, None]
    horiz = np.linspace(0.92, 1.06, ww, dtype=np.float32)[None, :]
    if rng.random() < 0.5:
        horiz = horiz[:, ::-1]
    sprite *= (vert * horiz)[..., None]
    np.clip(sprite, 0, 255, out=sprite)
    sprite_u8 = sprite.astype(np.uint8)
    where = outline_mask.astype(bool)
    shadow_w = max(2, int((x1 - x0) * 0.55))
    shadow_h = max(1, int((x1 - x0) * 0.08))

    def paint() -> None:
        # a contact shadow on the ground, then the object itself
        roi = canvas[
            max(0, y1 - 2 - shadow_h) : min(H, y1 - 2 + shadow_h),
            max(0, int(x) - shadow_w) : min(W, int(x) + shadow_w),
        ]
        if roi.size:
            sh = np.zeros(roi.shape[:2], np.float32)
            cy, cx = roi.shape[0] // 2, roi.shape[1] // 2
            cv2.ellipse(sh, (cx, cy), (max(1, cx), max(1, cy)), 0, 0, 360, 0.45, -1)
            roi[:] = (roi * (1 - sh[..., None])).astype(np.uint8)
        canvas[y0:y1, x0:x1][where] = sprite_u8[where]

    return (outline + offset).astype(np.float64), paint


def _paint_order(
    shapes: list[tuple[str, np.ndarray, Callable[[], None] | None]],
) -> list[tuple[str, np.ndarray, Callable[[], None] | None]]:
    """The label renderer's order, applied to (label, polygon, painter) triples."""
    return render_order(shapes, name=lambda item: strip_instance(item[0]))


# --- visibility conditions


def _visibility(
    canvas: np.ndarray, g: _Geometry, world: _World, rng: np.random.Generator, scale: float
) -> np.ndarray:
    H, W = g.H, g.W
    cond = world.seq.condition
    h, w = max(4, H // 16), max(4, W // 16)
    ys = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    xs = np.linspace(0, 1, w, dtype=np.float32)[None, :]
    yh = world.horizon
    gain = np.ones((h, w, 3), np.float32) * world.exposure
    offset = np.zeros((h, w, 3), np.float32)
    noise_sigma = 2.0
    if cond == "evening":
        warm = np.array([1.0, 0.78, 0.58], np.float32) * rng.uniform(0.6, 0.75)
        glow = np.exp(-(((ys - yh) / 0.25) ** 2))[..., None]
        gain = gain * warm
        offset += glow * np.array([60, 30, 5], np.float32)
        noise_sigma = 4.0
    elif cond == "night":
        # headlights: light falls off from the bottom centre; the sky is nearly black
        e = ((xs - 0.5) / 0.5) ** 2 + ((1 - ys) / 0.55) ** 2
        beam = np.exp(-2.2 * e)[..., None] * np.array([1.0, 0.95, 0.8], np.float32)
        gain = gain * (0.05 + 0.95 * beam)
        offset += np.array([3, 4, 8], np.float32)
        noise_sigma = 9.0
    elif cond == "rain":
        contrast = rng.uniform(0.62, 0.75)
        gain = gain * contrast * np.array([0.95, 0.98, 1.03], np.float32)
        offset += (1 - contrast) * 128 * np.array([0.95, 0.98, 1.05], np.float32)
        noise_sigma = 3.5
    if world.dust:
        # haze thickens with distance (towards the horizon) and drifts in clouds
        depth = np.clip(1 - (ys - yh) / (1 - yh), 0, 1)
        depth = np.where(ys < yh, 1.0, depth)
        puffs = cv2.resize(rng.uniform(0.7, 1.3, (3, 5)).astype(np.float32), (w, h))
        a = np.clip(world.dust * (0.35 + 0.65 * depth) * puffs, 0, 0.9)[..., None]
        dust = np.array([206, 184, 150], np.float32) * (0.75 if cond == "evening" else 1.0)
        offset = offset * (1 - a) + a * dust
        gain = gain * (1 - a)
    # Full-resolution work stays in saturating uint8 arithmetic (4× less memory traffic than
    # float32): gain in 1/128 steps, offset in whole grey levels, noise as int16.
    gain_full = cv2.resize(_u8(np.rint(gain * 128)), (W, H), interpolation=cv2.INTER_LINEAR)
    img = cv2.multiply(canvas, gain_full, scale=1 / 128)
    if offset.any():
        img = cv2.add(img, cv2.resize(_u8(np.rint(offset)), (W, H)))
    if cond == "rain":
        img = _rain_streaks(img, rng, scale)
    sensor = np.rint(_noise(rng, H, W, 2) * noise_sigma).astype(np.int16)
    img = cv2.add(img, cv2.merge([sensor, sensor, sensor]), dtype=cv2.CV_8U)
    return cv2.GaussianBlur(img, (3, 3), 0.7)


def _rain_streaks(img: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    H, W = img.shape[:2]
    layer = np.zeros((H, W), np.uint8)
    n = int(500 * (H * W) / (1208 * 1920)) + 20
    xs = rng.uniform(0, W, n)
    ys = rng.uniform(0, H, n)
    length = rng.uniform(0.02, 0.07, n) * H
    slant = rng.normal(0.18, 0.04)
    thickness = max(1, round(2 * scale))
    for x, y, ln in zip(xs, ys, length, strict=True):
        cv2.line(layer, (int(x), int(y)), (int(x + slant * ln), int(y + ln)), 70, thickness)
    layer = cv2.blur(layer, (3, 3))
    return cv2.add(img, cv2.merge([layer, layer, layer]))
