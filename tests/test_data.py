"""Tests for cmsnet_export.data: LabelMe reading, Kamino scanning, the generator, the sample.

Fixtures are built with ``write_labelme`` at a few dozen pixels so the whole file runs in seconds;
the real Kamino frames are read in place through the ``kamino_root`` fixtures (never copied).
"""

from __future__ import annotations

import base64
import io
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image, ImageDraw

from cmsnet_export.data import (
    CLASS_IDS,
    GENERATOR_VERSION,
    SAMPLE_NOTICE,
    KaminoSet,
    builtin_sample,
    generate,
    iter_frames,
    load_frame,
    load_frames,
    normalise,
    normalise_batch,
    read_labelme,
    render_label,
    resolve_data,
    scan_kamino,
    sequence_of,
    spread,
    write_labelme,
)
from cmsnet_export.errors import DataError

H, W = 60, 80
SMALL = (120, 192)  # generator size used in tests (H, W)
LOGGER = "cmsnet_export.data"


def image(seed: int = 0, h: int = H, w: int = W) -> np.ndarray:
    """A smooth random RGB image (smooth so JPEG keeps it recognisable)."""
    small = np.random.default_rng(seed).integers(0, 256, (4, 4, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def rect(x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def frame_file(path: Path, shapes=None, **kw) -> Path:
    shapes = shapes if shapes is not None else [("road", rect(0, 30, W - 1, H - 1))]
    return write_labelme(path, image(), shapes, **kw)


def edit_json(path: Path, change) -> Path:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    return path


# ------------------------------------------------------------------------------------------
# LabelMe rendering


def test_render_order_matches_the_kamino_converter(tmp_path: Path) -> None:
    # File order: person, road, car-0, truck, cone, car-1. The converter moves the first car
    # to the end, then the road, then reverses: road, car-0, car-1, cone, truck, person.
    shapes = [
        ("person-0", rect(0, 0, 15, 30)),
        ("road", rect(0, 20, 79, 59)),
        ("car-0", rect(10, 25, 50, 55)),
        ("truck-0", rect(30, 30, 45, 40)),
        ("cone-0", rect(55, 25, 70, 50)),
        ("car-1", rect(60, 40, 75, 58)),
    ]
    label = read_labelme(frame_file(tmp_path / "f.json", shapes)).label
    ids = CLASS_IDS
    assert label[50, 5] == ids["road"]  # road alone: painted first
    assert label[45, 20] == ids["car"]  # the first car lies on the road
    assert label[35, 35] == ids["truck"]  # later in the file than car-0, yet above it
    assert label[45, 65] == ids["cone"]  # cone (before car-1 in the file) is above car-1
    assert label[55, 72] == ids["car"]  # car-1 where nothing covers it
    assert label[27, 12] == ids["person"]  # first in the file: on top of everything
    assert label[5, 5] == ids["person"]
    assert label[10, 40] == ids["background"]


def test_render_without_car_or_road_is_reverse_file_order(tmp_path: Path) -> None:
    shapes = [("cone-0", rect(0, 0, 40, 40)), ("person-0", rect(20, 20, 60, 59))]
    label = read_labelme(frame_file(tmp_path / "f.json", shapes)).label
    assert label[30, 30] == CLASS_IDS["cone"]


def test_instance_suffixes_and_default_mapping(tmp_path: Path) -> None:
    shapes = [
        ("dog-0", rect(0, 0, 9, 9)),
        ("moto-12", rect(20, 0, 29, 9)),
        ("bike-3", rect(40, 0, 49, 9)),
        ("animal", rect(60, 0, 69, 9)),
        ("car", rect(0, 40, 9, 49)),
        ("bus-1", rect(20, 40, 29, 49)),
    ]
    frame = read_labelme(frame_file(tmp_path / "f.json", shapes))
    label = frame.label
    assert label[5, 5] == CLASS_IDS["animal"]
    assert label[5, 25] == CLASS_IDS["motorcycle"]
    assert label[5, 45] == CLASS_IDS["bicycle"]
    assert label[5, 65] == CLASS_IDS["animal"]
    assert label[45, 5] == CLASS_IDS["car"]
    assert label[45, 25] == CLASS_IDS["bus"]
    assert [name for name, _ in frame.shapes] == [
        "animal",
        "motorcycle",
        "bicycle",
        "animal",
        "car",
        "bus",
    ]


def test_embedded_and_sibling_images_read_the_same(tmp_path: Path) -> None:
    embedded = read_labelme(frame_file(tmp_path / "a" / "x_000001.json"))
    sibling_json = frame_file(tmp_path / "b" / "x_000001.json", embed=False)
    assert json.loads(sibling_json.read_text())["imageData"] is None
    assert (tmp_path / "b" / "x_000001.jpg").is_file()
    sibling = read_labelme(sibling_json)
    assert embedded.image.shape == (H, W, 3) and embedded.image.dtype == np.uint8
    np.testing.assert_array_equal(embedded.image, sibling.image)
    np.testing.assert_array_equal(embedded.label, sibling.label)


def test_image_is_rgb(tmp_path: Path) -> None:
    red = np.zeros((H, W, 3), np.uint8)
    red[..., 0] = 255
    frame = read_labelme(write_labelme(tmp_path / "r.json", red, [("road", rect(0, 0, 9, 9))]))
    assert frame.image[..., 0].mean() > 240 and frame.image[..., 2].mean() < 15


def test_version_absent_and_declared_size_accepted(tmp_path: Path) -> None:
    path = edit_json(frame_file(tmp_path / "f.json"), lambda d: d.pop("version"))
    read_labelme(path)
    path = edit_json(path, lambda d: d.update(imageHeight=H, imageWidth=W))
    assert read_labelme(path).label.shape == (H, W)


def test_unknown_label_names_file_and_label(tmp_path: Path) -> None:
    path = frame_file(tmp_path / "f.json", [("tractor-2", rect(0, 0, 9, 9))])
    with pytest.raises(DataError) as err:
        read_labelme(path)
    assert err.value.path == str(path)
    assert "tractor-2" in str(err.value)
    label = read_labelme(path, label_map={"tractor": "truck"}).label
    assert label[5, 5] == CLASS_IDS["truck"]
    with pytest.raises(DataError, match="not a class"):
        read_labelme(path, label_map={"tractor": "tractor"})


def test_label_map_overrides_default(tmp_path: Path) -> None:
    path = frame_file(tmp_path / "f.json", [("dog-0", rect(0, 0, 9, 9))])
    assert read_labelme(path, label_map={"dog": "background"}).label.max() == 0


def test_render_order_follows_labels_not_mapped_classes(tmp_path: Path) -> None:
    # Like the converter, only a shape *labelled* car is moved; "automobile" mapped to car is
    # painted in plain reverse file order (so, first in the file, it ends up on top).
    shapes = [("automobile-0", rect(0, 0, 40, 40)), ("cone-0", rect(20, 20, 60, 59))]
    path = frame_file(tmp_path / "f.json", shapes)
    assert read_labelme(path, label_map={"automobile": "car"}).label[30, 30] == CLASS_IDS["car"]


def test_polygons_outside_the_image_are_fine(tmp_path: Path) -> None:
    shapes = [("road", rect(-50, 40, 200, 200)), ("cone-0", rect(500, 500, 600, 600))]
    label = read_labelme(frame_file(tmp_path / "f.json", shapes)).label
    assert (label[40:] == CLASS_IDS["road"]).all() and (label[:40] == 0).all()


def test_fractional_triangle_fills_exactly_the_hand_rasterised_pixels(tmp_path: Path) -> None:
    """Rectangles on integer corners cannot tell rounding from truncation nor a filled polygon
    from its bounding box: a triangle with fractional vertices, counted pixel by pixel, can."""
    # vertices round to (10, 10), (30, 10), (10, 30): the pixels with x, y >= 10 and x + y <= 40
    triangle = np.array([[10.4, 9.6], [29.6, 10.4], [9.6, 30.4]])
    label = read_labelme(frame_file(tmp_path / "f.json", [("car-0", triangle)])).label
    y, x = np.mgrid[:H, :W]
    inside = (x >= 10) & (y >= 10) & (x + y <= 40)
    np.testing.assert_array_equal(label, np.where(inside, CLASS_IDS["car"], 0))


# ------------------------------------------------------------------------------------------
# corrupt inputs


def _truncate(path: Path) -> None:
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])


def _cut_jpeg(data: dict) -> None:
    jpeg = base64.b64decode(data["imageData"])
    data["imageData"] = base64.b64encode(jpeg[: len(jpeg) // 2]).decode()


CORRUPTIONS = {
    "truncated json": ("json", _truncate),
    "not json": ("json", lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n garbage")),
    "bad base64": ("data", lambda d: d.update(imageData="!!!not base64!!!")),
    "not an image": ("data", lambda d: d.update(imageData=base64.b64encode(b"hello").decode())),
    "truncated jpeg": ("data", _cut_jpeg),
    "two-point polygon": ("data", lambda d: d["shapes"][0].update(points=[[0, 0], [5, 5]])),
    "non-numeric point": (
        "data",
        lambda d: d["shapes"][0].update(points=[["a", 1], [2, 3], [4, 5]]),
    ),
    "nan point": ("data", lambda d: d["shapes"][0]["points"].append([float("nan"), 1])),
    "height mismatch": ("data", lambda d: d.update(imageHeight=H + 1, imageWidth=W)),
    "width mismatch": ("data", lambda d: d.update(imageHeight=H, imageWidth=W - 1)),
    "no shapes": ("data", lambda d: d.pop("shapes")),
    "circle shape": ("data", lambda d: d["shapes"][0].update(shape_type="circle")),
    "top level list": ("json", lambda p: p.write_text("[1, 2, 3]")),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_corrupt_file_is_a_data_error_naming_it(tmp_path: Path, kind: str) -> None:
    path = frame_file(tmp_path / "f.json")
    target, change = CORRUPTIONS[kind]
    if target == "json":
        change(path)
    else:
        edit_json(path, change)
    with pytest.raises(DataError) as err:
        read_labelme(path)
    assert err.value.path == str(path)
    assert err.value.message


def test_missing_sibling_image(tmp_path: Path) -> None:
    path = frame_file(tmp_path / "f.json", embed=False)
    (tmp_path / "f.jpg").unlink()
    with pytest.raises(DataError, match="missing") as err:
        read_labelme(path)
    assert err.value.path == str(path)


def make_tree(root: Path, n_good: int = 2, n_bad: int = 1) -> list[Path]:
    folder = root / "off-road" / "day" / "cimatec-industrial"
    paths = []
    for i in range(n_good + n_bad):
        path = frame_file(folder / f"seqa001_{i:06d}.json")
        if i >= n_good:
            _truncate(path)
        paths.append(path)
    return paths


def test_iter_frames_skips_corrupt_with_a_warning(tmp_path: Path, caplog) -> None:
    paths = make_tree(tmp_path, n_good=2, n_bad=1)
    frames = scan_kamino(tmp_path).frames
    assert len(frames) == 3  # scanning lists files, it does not validate them
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        got = list(iter_frames(frames, (30, 40)))
    assert [f.path for f, _, _ in got] == paths[:2]
    assert any(r.getMessage().startswith(f"skipping {paths[2]}: ") for r in caplog.records)
    messages: list[str] = []
    list(iter_frames(frames, None, warn=messages.append))
    assert len(messages) == 1 and str(paths[2]) in messages[0]
    with pytest.raises(DataError) as err:
        list(iter_frames(frames, (30, 40), strict=True))
    assert err.value.path == str(paths[2])


def test_zero_usable_frames_is_an_error(tmp_path: Path) -> None:
    make_tree(tmp_path, n_good=0, n_bad=2)
    frames = scan_kamino(tmp_path).frames
    with pytest.raises(
        DataError, match=r"no usable frame \(split train; 2 frame\(s\) tried\)"
    ) as err:
        list(iter_frames(frames, None, warn=lambda _: None))
    assert err.value.path == str(tmp_path)
    with pytest.raises(DataError, match="no usable frame"):
        list(iter_frames([], None))


def test_load_frames_and_resizing(tmp_path: Path) -> None:
    make_tree(tmp_path, n_good=3, n_bad=1)
    frames = scan_kamino(tmp_path).frames
    kept, images, labels = load_frames(frames, (30, 40), warn=lambda _: None)
    assert len(kept) == 3
    assert images.shape == (3, 30, 40, 3) and images.dtype == np.uint8
    assert labels.shape == (3, 30, 40) and labels.dtype == np.uint8
    assert set(np.unique(labels)) <= {0, CLASS_IDS["road"]}
    big_image, big_label = load_frame(kept[0], (120, 160))
    assert big_image.shape == (120, 160, 3) and big_label.shape == (120, 160)
    assert set(np.unique(big_label)) == {0, CLASS_IDS["road"]}
    full_image, _ = load_frame(kept[0], None)
    assert full_image.shape == (H, W, 3)


def test_resized_labels_are_nearest_neighbour_class_ids(tmp_path: Path) -> None:
    """Road (1) beside bicycle (9): any blending would invent ids between them (bus, cone…);
    at twice the size nearest neighbour is each source pixel repeated 2×2."""
    shapes = [("bike-0", rect(20, 10, 50, 40)), ("road", rect(0, 30, W - 1, H - 1))]
    frame_file(tmp_path / "off-road" / "day" / "x" / "seqa001_000000.json", shapes)
    (frame,) = scan_kamino(tmp_path).frames
    _, label = load_frame(frame, (2 * H, 2 * W))
    source = read_labelme(frame.path).label
    assert set(np.unique(source)) == {0, CLASS_IDS["road"], CLASS_IDS["bicycle"]}
    np.testing.assert_array_equal(label, source.repeat(2, axis=0).repeat(2, axis=1))


def test_normalise() -> None:
    img = np.zeros((4, 5, 3), np.uint8)
    img[0, 0] = 255
    out = normalise(img)
    assert out.shape == (3, 4, 5) and out.dtype == np.float32
    assert out.min() == -1.0 and out.max() == 1.0
    batch = normalise_batch(np.stack([img, img]))
    assert batch.shape == (2, 3, 4, 5)
    np.testing.assert_array_equal(batch[1], out)
    with pytest.raises(DataError):
        normalise(np.zeros((4, 5), np.uint8))


# ------------------------------------------------------------------------------------------
# the real Kamino frames


def _decoded_by_pil(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A Kamino file decoded without the reader: the embedded JPEG by PIL, and the polygons
    filled by PIL in file order (road first, then the car on it: the converter's order here)."""
    doc = json.loads(path.read_text())
    image_pil = np.asarray(Image.open(io.BytesIO(base64.b64decode(doc["imageData"]))))
    canvas = Image.new("L", (image_pil.shape[1], image_pil.shape[0]), 0)
    for shape in doc["shapes"]:
        cls = CLASS_IDS[shape["label"].split("-")[0]]
        ImageDraw.Draw(canvas).polygon([tuple(p) for p in shape["points"]], fill=cls)
    return image_pil.astype(np.int16), np.asarray(canvas)


def test_real_kamino_frames(kamino_root: Path) -> None:
    data = scan_kamino(kamino_root)
    assert len(data.frames) == 2
    for frame in data.frames:
        assert (frame.condition, frame.terrain, frame.dusty, frame.split) == (
            "day",
            "unpaved",
            False,
            "train",
        )
        assert frame.sequence.startswith("avlnortk00")
        decoded = read_labelme(frame.path)
        assert decoded.image.shape == (1208, 1920, 3)  # 1920×1208 (W×H)
        road_share = (decoded.label == CLASS_IDS["road"]).mean()
        assert 0.05 < road_share < 0.7
        image_pil, label_pil = _decoded_by_pil(frame.path)
        # libjpeg builds may round a few values apart; a flip or a channel swap moves every pixel
        assert np.abs(decoded.image.astype(np.int16) - image_pil).mean() < 0.5
        assert (decoded.label != label_pil).mean() < 0.001  # edge pixels only
    assert data.counts()["tag"] == {"day": 2, "unpaved": 2}


def test_real_kamino_car_sits_on_the_road(kamino_root: Path) -> None:
    path = kamino_root / "unpaved/day/estrada-dos-tropeiros/avlnortk002_000530.json"
    frame = read_labelme(path)
    assert [name for name, _ in frame.shapes] == ["road", "car"]
    road_alone = render_label([s for s in frame.shapes if s[0] == "road"], frame.label.shape)
    car_id = CLASS_IDS["car"]
    car = frame.label == car_id
    assert car.sum() > 1000
    # Render order: nothing is painted over the car (the road lies under it).
    car_alone = render_label([s for s in frame.shapes if s[0] == "car"], frame.label.shape)
    assert (frame.label[car_alone == car_id] == car_id).all()
    # Kamino annotates the car standing at the far end of the road: its lowest pixel is at most
    # 2 % of the height above the road's top, and it spans most of the road's far end.
    ys, xs = np.nonzero(car)
    rys, rxs = np.nonzero(road_alone)
    gap = rys.min() - ys.max()
    assert -np.ptp(ys) < gap <= 0.02 * frame.label.shape[0]
    far = rxs[rys <= rys.min() + 10]
    overlap = min(xs.max(), far.max()) - max(xs.min(), far.min())
    assert overlap > 0.5 * np.ptp(far)


def test_real_corrupt_frame_is_skipped(kamino_corrupt_root: Path, caplog) -> None:
    frames = scan_kamino(kamino_corrupt_root).frames
    bad = kamino_corrupt_root / "unpaved/day/jaua/jt_000541.json"
    assert [f.path for f in frames] == [bad]
    with (
        caplog.at_level(logging.WARNING, logger=LOGGER),
        pytest.raises(DataError, match="no usable frame"),
    ):
        list(iter_frames(frames, (48, 77)))
    assert any(f"skipping {bad}: " in r.getMessage() for r in caplog.records)
    with pytest.raises(DataError) as err:
        list(iter_frames(frames, (48, 77), strict=True))
    assert err.value.path == str(bad)


def test_real_and_generated_files_have_the_same_keys(kamino_root: Path, synth_dirs) -> None:
    real = json.loads(
        (kamino_root / "unpaved/day/estrada-dos-tropeiros/avlnortk001_000050.json").read_text()
    )
    generated = json.loads(next(synth_dirs[0].rglob("synt*.json")).read_text())
    assert set(generated) == set(real)
    assert set(generated["shapes"][0]) == set(real["shapes"][0])
    assert generated["lineColor"] == real["lineColor"]
    assert generated["fillColor"] == real["fillColor"]


# ------------------------------------------------------------------------------------------
# scanning and splits


def empty_tree(root: Path, sequences: int = 10, per_sequence: int = 3) -> None:
    """Files that are never decoded: scanning must not read them."""
    for s in range(sequences):
        cond = ("day", "night", "rain", "evening")[s % 4]
        folder = root / "off-road" / cond / "cimatec-industrial"
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(per_sequence):
            (folder / f"sq{s:03d}_{i:06d}.json").write_text("")


def test_seeded_split_is_by_sequence_and_deterministic(tmp_path: Path) -> None:
    empty_tree(tmp_path)
    a = scan_kamino(tmp_path, seed=3)
    b = scan_kamino(tmp_path, seed=3)
    assert [(f.rel, f.split) for f in a.frames] == [(f.rel, f.split) for f in b.frames]
    by_seq: dict[str, set[str]] = {}
    for f in a.frames:
        by_seq.setdefault(f.sequence, set()).add(f.split)
    assert all(len(s) == 1 for s in by_seq.values())
    assert {f.split for f in a.frames} == {"train", "val", "test"}
    assert {f.condition for f in a.frames} == {"day", "night", "rain", "evening"}
    assert {f.terrain for f in a.frames} == {"off-road"}
    seeds = {tuple(f.split for f in scan_kamino(tmp_path, seed=s).frames) for s in range(6)}
    assert len(seeds) > 1


def test_spread_picks_frames_across_the_split(tmp_path: Path) -> None:
    empty_tree(tmp_path, sequences=6)
    frames = scan_kamino(tmp_path).frames
    picked = spread(frames, 3)
    assert picked == [frames[0], frames[round((len(frames) - 1) / 2)], frames[-1]]
    assert len({sequence_of(Path(f.rel).name) for f in picked}) == 3  # three scenes, not one
    assert spread(frames, len(frames) + 5) == frames


def test_split_lists_and_empty_split(tmp_path: Path) -> None:
    empty_tree(tmp_path, sequences=6)
    listed = [
        "off-road/day/cimatec-industrial/sq000_000000.jpg",
        "./off-road/day/cimatec-industrial/sq000_000001.json",
    ]
    (tmp_path / "day-test_subset.txt").write_text("\n".join(listed) + "\n\n")
    data = scan_kamino(tmp_path, lists={"test": tmp_path / "day-test_subset.txt"})
    test = data.split("test")
    assert [f.rel for f in test] == [
        "off-road/day/cimatec-industrial/sq000_000000.json",
        "off-road/day/cimatec-industrial/sq000_000001.json",
    ]
    assert {f.split for f in data.frames} - {"test"} <= {"train", "val"}
    empty = KaminoSet(root=tmp_path, frames=[f for f in data.frames if f.split != "val"])
    with pytest.raises(DataError, match=r"split 'val' has no frames") as err:
        empty.split("val")
    assert err.value.path == str(tmp_path)


def test_manifest_gives_condition_dust_and_split(tmp_path: Path) -> None:
    empty_tree(tmp_path, sequences=2)
    rel = "off-road/day/cimatec-industrial/sq000_000000.json"
    (tmp_path / "manifest.csv").write_text(f"path,condition,dusty,split\n{rel},evening,yes,test\n")
    data = scan_kamino(tmp_path)
    assert len(data.frames) == 1  # the manifest's rows are the frames
    f = data.frames[0]
    assert (f.condition, f.terrain, f.dusty, f.split) == ("evening", "off-road", True, "test")
    assert f.tags == ("evening", "off-road", "dusty")
    (tmp_path / "manifest.csv").write_text(f"path,condition,dusty,split\n{rel},day,maybe,test\n")
    with pytest.raises(DataError, match="dusty") as err:
        scan_kamino(tmp_path)
    assert "manifest.csv:2" in str(err.value)


def test_manifest_partial_split_keeps_sequences_together(tmp_path: Path) -> None:
    empty_tree(tmp_path, sequences=6)
    rels = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.json"))
    lines = [f"{rel},,no,{'test' if rel.endswith('sq001_000000.json') else ''}" for rel in rels]
    (tmp_path / "manifest.csv").write_text("path,condition,dusty,split\n" + "\n".join(lines))
    data = scan_kamino(tmp_path)
    assert {f.split for f in data.frames if f.sequence == "sq001"} == {"test"}
    assert len({f.split for f in data.frames}) > 1


def test_scan_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        scan_kamino(tmp_path / "nope")
    with pytest.raises(DataError, match="no LabelMe"):
        scan_kamino(tmp_path)
    with pytest.raises(DataError, match="does not exist"):
        resolve_data(tmp_path / "nope")


# ------------------------------------------------------------------------------------------
# the generator


@pytest.fixture(scope="module")
def synth_dirs(tmp_path_factory) -> tuple[Path, Path, Path]:
    base = tmp_path_factory.mktemp("synth")
    a = generate(base / "a", frames=6, seed=0, size=SMALL, progress=False)
    b = generate(base / "b", frames=6, seed=0, size=SMALL, progress=False)
    c = generate(base / "c", frames=6, seed=1, size=SMALL, progress=False)
    return a, b, c


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_generator_is_deterministic_per_seed(synth_dirs) -> None:
    a, b, c = synth_dirs
    files_a = tree_bytes(a)
    assert files_a == tree_bytes(b)
    assert files_a != tree_bytes(c)
    assert {"manifest.csv", "README.md", "generator.json"} <= set(files_a)
    assert sum(name.endswith(".json") and "synt" in name for name in files_a) == 6


def test_generated_frames_read_back(synth_dirs) -> None:
    root = synth_dirs[0]
    meta = json.loads((root / "generator.json").read_text())
    assert meta["complete"] and meta["seed"] == 0 and meta["frames"] == 6
    assert sum(meta["counts"]["condition"].values()) == 6
    data = scan_kamino(root)
    assert len(data.frames) == 6
    for frame in data.frames:
        assert frame.rel.split("/")[0] in ("off-road", "unpaved", "paved")
        if frame.condition in ("evening", "night"):
            assert frame.terrain == "off-road"
        parts = frame.path.stem.split("_")
        assert parts[0].startswith("synt") and len(parts[1]) == 6
    got = list(iter_frames(data.frames, None, strict=True))
    assert len(got) == 6
    for _, img, label in got:
        assert img.shape == (*SMALL, 3)
        assert 0.05 < (label == CLASS_IDS["road"]).mean() < 0.8
    # the manifest's split is by sequence
    by_seq: dict[str, set[str]] = {}
    for f in data.frames:
        by_seq.setdefault(f.sequence, set()).add(f.split)
    assert all(len(s) == 1 for s in by_seq.values())


def test_generated_json_keys_match_labelme_350(synth_dirs) -> None:
    doc = json.loads(next(synth_dirs[0].rglob("synt*.json")).read_text())
    assert set(doc) == {
        "imagePath",
        "flags",
        "version",
        "imageData",
        "shapes",
        "lineColor",
        "fillColor",
    }
    assert doc["version"] == "3.5.0" and doc["imageData"]
    assert doc["shapes"][0]["label"] == "road"


def test_generator_objects_are_labelled(tmp_path: Path) -> None:
    root = generate(tmp_path / "g", frames=14, seed=2, size=SMALL, progress=False)
    labels = set()
    for path in root.rglob("synt*.json"):
        labels |= {s["label"] for s in json.loads(path.read_text())["shapes"]}
    assert "road" in labels
    assert any("-" in label for label in labels)  # instance suffixes like car-0


def test_generator_argument_and_folder_checks(tmp_path: Path, synth_dirs) -> None:
    with pytest.raises(DataError, match="frames"):
        generate(tmp_path / "x", frames=0, size=SMALL, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not empty"):
        generate(foreign, frames=1, size=SMALL, progress=False)
    assert (foreign / "notes.txt").read_text() == "mine"
    # an earlier output may be regenerated; stale frames do not survive
    again = tmp_path / "again"
    generate(again, frames=6, seed=0, size=SMALL, progress=False)
    generate(again, frames=2, seed=5, size=SMALL, progress=False)
    assert len(list(again.rglob("synt*.json"))) == 2
    assert len(scan_kamino(again).frames) == 2


# ------------------------------------------------------------------------------------------
# the built-in sample


def test_builtin_sample_is_cached_and_announced(tmp_path: Path, monkeypatch, caplog) -> None:
    monkeypatch.setenv("CMSNET_CACHE", str(tmp_path / "cache"))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        data = builtin_sample(frames=6, seed=0, size=SMALL, progress=False)
    assert data.source == "built-in sample (generated, seed 0, 6 frames)"
    assert len(data.frames) == 6
    assert any(SAMPLE_NOTICE in r.getMessage() for r in caplog.records)
    folder = tmp_path / "cache" / f"sample-v{GENERATOR_VERSION}-s0-n6-120x192"
    assert data.root == folder
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]  # no temp left

    def fail(*args, **kwargs):
        raise AssertionError("regenerated a cached sample")

    monkeypatch.setattr("cmsnet_export.data.sample.generate", fail)
    again = resolve_data(None, frames=6, seed=0, size=SMALL, progress=False)
    assert [f.rel for f in again.frames] == [f.rel for f in data.frames]


# ------------------------------------------------------------------------------------------
# property: nothing but DataError ever escapes the reader

_TINY_JPEG = base64.b64encode(
    cv2.imencode(".jpg", np.full((8, 8, 3), 120, np.uint8))[1].tobytes()
).decode()
_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
_points = st.lists(
    st.lists(st.integers(-20, 40) | st.floats(allow_nan=True) | st.text(max_size=2), max_size=3),
    max_size=6,
)
_shape = st.fixed_dictionaries(
    {
        "label": st.sampled_from(["road", "car-0", "dog-1", "moto", "unknown-3", ""])
        | _json_values,
        "points": _points | _json_values,
    },
    optional={"shape_type": st.sampled_from(["polygon", "rectangle", "circle", None])},
)
_document = st.fixed_dictionaries(
    {
        "shapes": st.lists(_shape, max_size=4) | _json_values,
        "imageData": st.sampled_from([_TINY_JPEG, None, "", "@@", _TINY_JPEG[:40]]) | _json_values,
    },
    optional={
        "imagePath": st.sampled_from(["missing.jpg", "", "../x.jpg"]) | _json_values,
        "imageHeight": st.sampled_from([8, 9]) | _json_values,
        "imageWidth": st.sampled_from([8, 7]) | _json_values,
        "version": st.just("3.5.0"),
    },
)


@settings(
    max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(content=st.binary(max_size=200) | _document.map(lambda d: json.dumps(d).encode()))
def test_reader_raises_only_data_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "h.json"
    path.write_bytes(content)
    try:
        frame = read_labelme(path)
    except DataError as err:
        assert err.path == str(path)
    else:
        assert frame.label.shape == frame.image.shape[:2]


EVAL_TAGS = ("day", "evening", "night", "rain", "dusty", "off-road", "unpaved", "paved")
CONDITIONS = ("day", "evening", "night", "rain")


def test_builtin_sample_holds_every_condition_in_val_and_test(tmp_path: Path) -> None:
    """The recipes' default sample, as the reader counts it: a budget fitted on val and reported
    on test sees ≥ 10 frames of every condition and terrain in each, on ≥ 12 sequences (≥ 3 per
    condition), and no sequence lies in two splits (the plan does not depend on the frame size,
    so a small rendering of the same plan is read back)."""
    from cmsnet_export.data.synth import MIN_EVAL_FRAMES, plan_sequences
    from cmsnet_export.data.synth.plan import MIN_EVAL_SEQUENCES
    from cmsnet_export.recipe import DataRef
    from cmsnet_export.uncertainty import unit_of

    ref = DataRef()
    root = generate(
        tmp_path / "s",
        frames=ref.sample_frames,
        seed=ref.sample_seed,
        size=(48, 64),
        progress=False,
    )
    data = scan_kamino(root)
    counts = data.counts()["split_tag"]
    for split in ("val", "test"):
        assert min(counts[split].get(t, 0) for t in EVAL_TAGS) >= MIN_EVAL_FRAMES, counts[split]
        frames = data.split(split)
        assert len({unit_of(f) for f in frames}) >= 12
        for condition in CONDITIONS:
            units = {unit_of(f) for f in frames if f.condition == condition}
            assert len(units) >= MIN_EVAL_SEQUENCES, (split, condition)
    assert counts["train"]["day"] > counts["test"]["day"] > counts["val"]["day"]
    # consecutive frames of one sequence never end up in two splits (val and test above all)
    splits_of: dict[str, set[str]] = {}
    for f in data.frames:
        splits_of.setdefault(unit_of(f), set()).add(f.split)
    assert all(len(s) == 1 for s in splits_of.values())
    assert len(splits_of) == len(plan_sequences(ref.sample_frames, ref.sample_seed))
    # not one lucky seed: the plan guarantees it for any seed at this size
    for seed in range(10):
        per_split: dict[str, dict[str, int]] = {"val": {}, "test": {}, "train": {}}
        sequences: dict[str, dict[str, int]] = {"val": {}, "test": {}, "train": {}}
        for seq in plan_sequences(ref.sample_frames, seed):
            for tag in (seq.condition, seq.terrain, *(("dusty",) if seq.dusty else ())):
                per_split[seq.split][tag] = per_split[seq.split].get(tag, 0) + seq.length
                sequences[seq.split][tag] = sequences[seq.split].get(tag, 0) + 1
        for split in ("val", "test"):
            assert min(per_split[split].get(t, 0) for t in EVAL_TAGS) >= MIN_EVAL_FRAMES, seed
            assert min(sequences[split][c] for c in CONDITIONS) >= MIN_EVAL_SEQUENCES, seed
