"""One LabelMe file → an RGB image and a class-id label map, rendered like the Kamino converter.

Kamino ships LabelMe 3.5.0 JSON files (polygons plus, usually, the JPEG embedded as base64). The
dataset's own converter (``json2png.py`` in the dataset repository) decides which polygon wins
where polygons overlap, so a reader that renders in another order produces different ground
truth. :func:`read_labelme` therefore reproduces that order exactly (see :func:`render_order`).

Every way a file can be broken surfaces as :class:`~cmsnet_export.errors.DataError` naming the
file, so callers can skip it with a warning instead of crashing on a traceback.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from ..errors import DataError

#: Class names in class-id order (id 0 … 9); model outputs and metrics use these ids.
CLASSES: tuple[str, ...] = (
    "background",
    "road",
    "car",
    "person",
    "truck",
    "bus",
    "cone",
    "motorcycle",
    "animal",
    "bicycle",
)
CLASS_IDS: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

#: Kamino's annotation labels (after the instance suffix is stripped) → class names. Kamino
#: annotates dogs separately from other animals and uses short names for two-wheelers.
DEFAULT_LABEL_MAP: Mapping[str, str] = {
    "road": "road",
    "car": "car",
    "person": "person",
    "truck": "truck",
    "bus": "bus",
    "cone": "cone",
    "moto": "motorcycle",
    "animal": "animal",
    "dog": "animal",
    "bike": "bicycle",
}

#: LabelMe version written by :func:`write_labelme`; the one the Kamino files carry.
LABELME_VERSION = "3.5.0"
# The colours LabelMe 3.5.0 stored in every Kamino file (RGBA); readers ignore them.
_LINE_COLOR = [0, 255, 0, 128]
_FILL_COLOR = [255, 0, 0, 128]

_INSTANCE_SUFFIX = re.compile(r"-\d+$")
# Annotation coordinates this far outside any camera frame can only come from a broken file (and
# would overflow int32 once rounded for cv2.fillPoly).
_MAX_COORD = 1e6
# cv2.imdecode would otherwise rotate by EXIF orientation; the dataset's converter (PIL via
# LabelMe 3.x) used the pixels as stored.
_IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION

_T = TypeVar("_T")

Shape = tuple[str, np.ndarray]
"""A class name and its polygon as an N×2 float array of (x, y) pixel coordinates."""


@dataclass(eq=False)
class LabelmeFrame:
    """A decoded annotation: what the model sees and what it should predict."""

    image: np.ndarray
    """H×W×3 uint8, RGB (not OpenCV's BGR: torch pipelines and the converter use RGB)."""
    label: np.ndarray
    """H×W uint8 class ids (indices into :data:`CLASSES`); unlabelled pixels are 0."""
    path: Path
    shapes: tuple[Shape, ...] = ()
    """The polygons in file order, labels already mapped to class names (for diagnostics)."""


def strip_instance(label: str) -> str:
    """``car-0`` → ``car``: Kamino numbers instances, semantic segmentation ignores them."""
    return _INSTANCE_SUFFIX.sub("", label.strip())


def resolve_label_map(label_map: Mapping[str, str] | None = None) -> dict[str, str]:
    """The default mapping extended/overridden by ``label_map``, checked once up front.

    Checking here (instead of per shape) means a typo in a user's mapping is reported as such,
    not as a confusing "unknown label" in some frame.
    """
    merged = dict(DEFAULT_LABEL_MAP)
    if label_map:
        for raw, cls in label_map.items():
            if cls not in CLASS_IDS:
                raise DataError(
                    f"label map sends {raw!r} to {cls!r}, which is not a class "
                    f"(classes: {', '.join(CLASSES)})"
                )
            merged[strip_instance(str(raw))] = cls
    return merged


def render_order(shapes: Sequence[_T], name: Callable[[_T], str] | None = None) -> list[_T]:
    """The order in which the Kamino converter paints shapes, later ones on top.

    The converter moves the first ``car`` to the end, then the first ``road`` to the end, and
    reverses the list: the road is painted first (bottom), then that car, then all other shapes
    in reverse file order, so the first remaining shape in the file ends up on top. ``name``
    gives an item's label with the instance suffix stripped (default: its first element); the
    scene generator orders its own records with this very function, so it paints exactly what
    the reader will label.
    """
    name_of: Callable[[_T], str] = name or (lambda item: item[0])  # type: ignore[index]
    order = list(shapes)
    for cls in ("car", "road"):
        index = next((i for i, item in enumerate(order) if name_of(item) == cls), None)
        if index is not None:
            order.append(order.pop(index))
    order.reverse()
    return order


def polygon_pixels(points: np.ndarray) -> np.ndarray:
    """Integer vertices exactly as the renderer uses them (shared so drawings match labels)."""
    return np.rint(np.asarray(points, dtype=np.float64)).astype(np.int32).reshape(-1, 1, 2)


def render_label(
    shapes: Sequence[Shape], size: tuple[int, int], order_by: Sequence[str] | None = None
) -> np.ndarray:
    """Paint ``shapes`` (file order) into an H×W uint8 class-id map in the converter's order.

    The converter picks "the first car" and "the road" by the annotation label (suffix
    stripped), not by the class it maps to; ``order_by`` gives those labels when they differ from
    the class names (a custom label map), else the class names are used.
    """
    height, width = size
    keys = list(order_by) if order_by is not None else [name for name, _ in shapes]
    if len(keys) != len(shapes):
        raise ValueError("order_by must give one label per shape")
    label = np.zeros((height, width), dtype=np.uint8)
    for i in render_order(range(len(shapes)), name=keys.__getitem__):
        name, points = shapes[i]
        cv2.fillPoly(label, [polygon_pixels(points)], int(CLASS_IDS[name]))
    return label


def read_labelme(path: str | Path, label_map: Mapping[str, str] | None = None) -> LabelmeFrame:
    """Read one LabelMe file into an RGB image and its class-id label map.

    ``label_map`` maps annotation labels (instance suffix stripped) to names in :data:`CLASSES`
    and extends or overrides :data:`DEFAULT_LABEL_MAP`. Raises :class:`DataError` naming the file
    for anything that makes the frame unusable: unreadable or truncated JSON, an image that does
    not decode or whose size disagrees with ``imageHeight``/``imageWidth``, a missing sibling
    image, an unknown label, or a polygon that is not at least three numeric points.
    """
    path = Path(path)
    mapping = resolve_label_map(label_map)
    data = _load_json(path)
    shapes, raw_labels = _parse_shapes(data, path, mapping)
    image = _load_image(data, path)
    height, width = image.shape[:2]
    for key, actual in (("imageHeight", height), ("imageWidth", width)):
        declared = data.get(key)
        if declared is None:
            continue
        if isinstance(declared, bool) or not isinstance(declared, (int, float)):
            raise DataError(f"{key} is {declared!r}, not a number", path)
        if declared != actual:
            raise DataError(
                f"image is {width}×{height} (W×H) but the file declares "
                f"{data.get('imageWidth')}×{data.get('imageHeight')}",
                path,
            )
    label = render_label(shapes, (height, width), order_by=raw_labels)
    return LabelmeFrame(image=image, label=label, path=path, shapes=tuple(shapes))


def read_shapes(path: str | Path, label_map: Mapping[str, str] | None = None) -> list[Shape]:
    """Only the polygons of a LabelMe file (class names, file order), without decoding the image.

    Useful for statistics over many files, where decoding 1920×1208 JPEGs would dominate.
    """
    path = Path(path)
    return _parse_shapes(_load_json(path), path, resolve_label_map(label_map))[0]


def write_labelme(
    path: str | Path,
    image_rgb: np.ndarray,
    shapes: Iterable[tuple[str, np.ndarray | Sequence[Sequence[float]]]],
    embed: bool = True,
    jpeg_quality: int = 90,
) -> Path:
    """Write a LabelMe 3.5.0 file shaped like Kamino's own (same keys, no imageHeight/Width).

    Used by the scene generator and to build test fixtures, so that both exercise the very reader
    path real files take. With ``embed=False`` the JPEG is written beside the JSON and
    ``imageData`` is null, the other layout LabelMe produces. Labels are written verbatim (keep
    instance suffixes such as ``car-0``); integer-valued points are written as integers.
    """
    path = Path(path)
    image_rgb = np.asarray(image_rgb)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise DataError(f"image must be H×W×3 uint8 RGB, got {image_rgb.dtype} {image_rgb.shape}")
    ok, encoded = cv2.imencode(
        ".jpg",
        cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)],
    )
    if not ok:
        raise DataError("could not encode the image as JPEG", path)
    jpeg = encoded.tobytes()
    image_name = path.with_suffix(".jpg").name
    out_shapes = []
    for label, points in shapes:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        as_list = [
            [int(v) if float(v).is_integer() else round(float(v), 2) for v in p] for p in pts
        ]
        out_shapes.append(
            {
                "label": label,
                "line_color": None,
                "fill_color": None,
                "points": as_list,
                "shape_type": "polygon",
            }
        )
    document: dict[str, Any] = {
        "imagePath": image_name,
        "flags": {},
        "version": LABELME_VERSION,
        "imageData": base64.b64encode(jpeg).decode("ascii") if embed else None,
        "shapes": out_shapes,
        "lineColor": list(_LINE_COLOR),
        "fillColor": list(_FILL_COLOR),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    if not embed:
        path.with_name(image_name).write_bytes(jpeg)
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


# --------------------------------------------------------------------------------------------
# parsing helpers: each turns one kind of breakage into a DataError that names the file


def _load_json(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"cannot read file ({exc.strerror or exc})", path) from exc
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not valid JSON, truncated or corrupt ({exc})", path) from exc
    except RecursionError as exc:
        raise DataError("not a LabelMe file (JSON nested too deeply)", path) from exc
    if not isinstance(data, dict):
        raise DataError(f"not a LabelMe file (top level is {type(data).__name__})", path)
    return data


def _parse_shapes(
    data: Mapping[str, Any], path: Path, mapping: Mapping[str, str]
) -> tuple[list[Shape], list[str]]:
    """The shapes as (class, points) plus their suffix-stripped labels, both in file order."""
    raw_shapes = data.get("shapes")
    if not isinstance(raw_shapes, list):
        raise DataError("not a LabelMe file (no 'shapes' list)", path)
    shapes: list[Shape] = []
    raw_labels: list[str] = []
    for index, shape in enumerate(raw_shapes):
        where = f"shape {index}"
        if not isinstance(shape, dict):
            raise DataError(f"{where} is not an object", path)
        raw_label = shape.get("label")
        if not isinstance(raw_label, str):
            raise DataError(f"{where} has no text label", path)
        name = strip_instance(raw_label)
        cls = mapping.get(name)
        if cls is None:
            raise DataError(
                f"unknown label {raw_label!r} ({where}); map it to a class with a label map "
                f"(known labels: {', '.join(sorted(mapping))})",
                path,
            )
        where = f"{where} ({raw_label!r})"
        points = _parse_points(shape.get("points"), path, where)
        shape_type = shape.get("shape_type") or "polygon"
        if shape_type == "rectangle" and len(points) == 2:
            (x0, y0), (x1, y1) = points
            points = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
        elif shape_type != "polygon":
            raise DataError(f"{where} is a {shape_type!r}, only polygons are supported", path)
        if len(points) < 3:
            raise DataError(f"{where} is a polygon with {len(points)} point(s), needs 3", path)
        shapes.append((cls, points))
        raw_labels.append(name)
    return shapes, raw_labels


def _parse_points(raw: Any, path: Path, where: str) -> np.ndarray:
    if not isinstance(raw, list):
        raise DataError(f"{where} has no list of points", path)
    out = np.empty((len(raw), 2), dtype=np.float64)
    for i, point in enumerate(raw):
        if not (isinstance(point, list) and len(point) == 2):
            raise DataError(f"{where}: point {i} is {point!r}, not [x, y]", path)
        for j, value in enumerate(point):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise DataError(f"{where}: point {i} is {point!r}, not numeric", path)
            if abs(value) > _MAX_COORD or not math.isfinite(value):  # (big ints: abs first)
                raise DataError(f"{where}: point {i} is {point!r}, out of range", path)
            out[i, j] = value
    return out


def _load_image(data: Mapping[str, Any], path: Path) -> np.ndarray:
    image_data = data.get("imageData")
    if image_data:
        if not isinstance(image_data, str):
            raise DataError("imageData is not a base64 string", path)
        try:
            encoded = base64.b64decode("".join(image_data.split()), validate=True)
        except (binascii.Error, ValueError) as exc:
            raise DataError(f"imageData is not valid base64 ({exc})", path) from exc
        source = "embedded image"
    else:
        image_path = _sibling_image(data.get("imagePath"), path)
        try:
            encoded = image_path.read_bytes()
        except OSError as exc:
            raise DataError(
                f"cannot read image {image_path} ({exc.strerror or exc})", path
            ) from exc
        source = f"image {image_path.name}"
    if encoded[:2] == b"\xff\xd8" and not encoded.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
        # libjpeg would "decode" a cut-off JPEG by padding it with grey: reject it instead.
        raise DataError(f"{source} is a truncated JPEG", path)
    try:
        bgr = cv2.imdecode(np.frombuffer(encoded, dtype=np.uint8), _IMREAD_FLAGS)
    except cv2.error as exc:  # e.g. a header declaring an absurd size
        raise DataError(f"{source} does not decode as an image ({exc.err})", path) from exc
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.size == 0:
        raise DataError(f"{source} does not decode as an image", path)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _sibling_image(image_path: Any, path: Path) -> Path:
    """Where LabelMe put the image when it did not embed it: ``imagePath``, relative to the JSON."""
    if not isinstance(image_path, str) or not image_path.strip():
        raise DataError("no embedded image (imageData is null) and no imagePath", path)
    relative = Path(image_path.replace("\\", "/"))
    candidates = [path.parent / relative, path.parent / relative.name]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise DataError(f"no embedded image and the image file {candidates[0]} is missing", path)
