"""A Kamino tree → frames with condition, dust flag and split; loading and preprocessing.

Scanning only lists files (the real tree holds ~11.5k frames of ~100 kB–1 MB each), so it is
cheap enough to run on every command; files are decoded and validated when loaded, where a broken
frame is skipped with a warning that names it (or refused under ``strict``).

Splits are made by *sequence*: consecutive frames of one recording are near duplicates, so
splitting frame by frame would leak test frames into training.
"""

from __future__ import annotations

import csv
import logging
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

import cv2
import numpy as np

from ..errors import DataError
from .labelme import read_labelme

logger = logging.getLogger("cmsnet_export.data")

CONDITIONS: tuple[str, ...] = ("day", "evening", "night", "rain")
TERRAINS: tuple[str, ...] = ("off-road", "unpaved", "paved")
SPLITS: tuple[str, ...] = ("train", "val", "test")
#: Used when neither the manifest nor the folder names say (a non-Kamino layout).
UNKNOWN = "unknown"
#: CMSNet's input size (height, width): the Kamino frames at 0.4×, as in the thesis.
DEFAULT_SIZE: tuple[int, int] = (483, 769)

# Root-level JSON files that describe a tree rather than being frames.
_NOT_FRAMES = frozenset({"generator.json"})
_YES = frozenset({"yes", "y", "true", "1"})
_NO = frozenset({"no", "n", "false", "0", ""})


@dataclass(frozen=True)
class Frame:
    """One annotated frame, located but not yet read."""

    path: Path
    """The LabelMe ``.json`` file."""
    rel: str
    """``path`` relative to the root, posix style (stable across machines, used in reports)."""
    condition: str
    """day | evening | night | rain."""
    terrain: str
    """off-road | unpaved | paved."""
    dusty: bool
    split: str
    """train | val | test."""
    sequence: str
    """The file name before its last ``_`` (``avlnortk001``): frames of one recording."""

    @property
    def tags(self) -> tuple[str, ...]:
        """The groups this frame counts in for per-condition metrics."""
        return (self.condition, self.terrain, *(("dusty",) if self.dusty else ()))


@dataclass
class KaminoSet:
    """The frames of one Kamino tree (or generated sample) and where they came from."""

    root: Path
    frames: list[Frame]
    source: str = ""
    """Human-readable origin for reports, e.g. ``kamino root /data/kamino``."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form facts for reports (manifest used, list files, split seed)."""

    def split(self, name: str) -> list[Frame]:
        """The frames of one split; an empty split is an error (nothing to train/evaluate on)."""
        frames = [f for f in self.frames if f.split == name]
        if not frames:
            raise DataError(f"split {name!r} has no frames", self.root)
        return frames

    def counts(self) -> dict[str, Any]:
        """Frames per split and per tag (and per tag within each split), for reports."""
        by_split: dict[str, Counter[str]] = defaultdict(Counter)
        for f in self.frames:
            by_split[f.split].update(f.tags)
        tags: Counter[str] = Counter(t for f in self.frames for t in f.tags)
        return {
            "total": len(self.frames),
            "split": {s: sum(1 for f in self.frames if f.split == s) for s in SPLITS},
            "tag": dict(sorted(tags.items())),
            "split_tag": {s: dict(sorted(by_split[s].items())) for s in SPLITS},
        }


_Item = TypeVar("_Item")


def spread(frames: Sequence[_Item], n: int) -> list[_Item]:
    """``n`` frames evenly spaced over ``frames`` (all of them when there are fewer).

    For anything that looks at a few frames of a split (a check, a search, a refit, early
    stopping): a split lists its conditions and sequences one after another, and consecutive
    frames of one sequence are near duplicates, so the first ``n`` would measure one scene of one
    condition ``n`` times.
    """
    if n >= len(frames):
        return list(frames)
    picks = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in picks]


def sequence_of(name: str) -> str:
    """``avlnortk001_000050.json`` → ``avlnortk001`` (a name without ``_`` is its own sequence)."""
    stem = PurePosixPath(name).stem
    return stem.rsplit("_", 1)[0] if "_" in stem else stem


def split_by_sequence(
    sizes: Mapping[str, int],
    seed: int = 0,
    val_fraction: float = 0.1,
    test_fraction: float = 0.2,
    splits: Sequence[str] = SPLITS,
) -> dict[str, str]:
    """Assign whole sequences to splits so that frame shares approach the fractions.

    ``sizes`` maps sequence → frame count. Sequences are visited in a seeded random order and
    each goes to the split furthest below its target frame count; when there are enough
    sequences every split with a positive share gets at least one (the one closest in size to
    its target), so ``val`` never comes out empty by accident. ``splits`` restricts the choice
    (used when list files fix some splits), with the fractions renormalised over what is left.
    """
    _check_fractions(val_fraction, test_fraction)
    share = {
        "train": 1.0 - val_fraction - test_fraction,
        "val": val_fraction,
        "test": test_fraction,
    }
    active = [s for s in SPLITS if s in splits and share[s] > 0] or list(splits)
    total_share = sum(share[s] for s in active) or 1.0
    names = sorted(sizes)
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    total = sum(sizes.values())
    target = {s: share[s] / total_share * total for s in active}
    count = dict.fromkeys(active, 0)
    out: dict[str, str] = {}
    # Seed each split with one sequence, smallest shares first (a greedy pass would starve
    # them), picking the sequence closest in size to the split's target so that one long
    # sequence cannot swamp a small split (ties: the seeded order).
    remaining = list(order)
    seeding = sorted(active, key=lambda s: share[s]) if len(order) >= len(active) else []
    for split in seeding:
        best = min(
            range(len(remaining)), key=lambda i: (abs(sizes[remaining[i]] - target[split]), i)
        )
        seq = remaining.pop(best)
        out[seq] = split
        count[split] += sizes[seq]
    for seq in remaining:
        split = max(active, key=lambda s: (target[s] - count[s], -SPLITS.index(s)))
        out[seq] = split
        count[split] += sizes[seq]
    return out


def scan_kamino(
    root: str | Path,
    *,
    manifest: Path | None = None,
    lists: Mapping[str, Path] | None = None,
    seed: int = 0,
    val_fraction: float = 0.1,
    test_fraction: float = 0.2,
    strict: bool = False,
) -> KaminoSet:
    """List the frames of a Kamino tree with their condition, terrain, dust flag and split.

    ``manifest`` (default ``root/manifest.csv`` when present) is a CSV with ``path`` and any of
    ``condition``, ``terrain``, ``dusty`` (yes/no) and ``split``; when given, its rows are the
    frames. ``lists`` maps split names to list files (one relative ``.jpg``/``.json`` path per
    line, like the dataset's ``*-test_subset.txt``) and overrides the manifest's split. Frames
    without a split get a seeded split by sequence. Nothing is decoded here; entries that point
    at missing files are dropped with a warning (an error under ``strict``).
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError("Kamino root does not exist or is not a folder", root)
    _check_fractions(val_fraction, test_fraction)
    if manifest is None and (root / "manifest.csv").is_file():
        manifest = root / "manifest.csv"
    rows = _listed_rows(root, manifest, strict)
    splits = _given_splits(rows, lists, strict)
    missing = [rel for rel in rows if rel not in splits]
    free = [s for s in SPLITS if s not in set(lists or ())]
    if missing and not free:
        logger.warning("%d frame(s) are in none of the list files and are ignored", len(missing))
        rows = {rel: row for rel, row in rows.items() if rel in splits}
    elif missing:
        missing = _split_the_rest(
            splits, missing, free, not lists, seed, val_fraction, test_fraction
        )
    return KaminoSet(
        root=root,
        frames=_frames(root, rows, splits),
        source=f"kamino root {root}",
        extra={
            "manifest": str(manifest) if manifest else None,
            "lists": {k: str(v) for k, v in (lists or {}).items()},
            "split_seed": seed if missing else None,
        },
    )


def _listed_rows(root: Path, manifest: Path | None, strict: bool) -> dict[str, dict[str, str]]:
    """The frames of the tree and what is known of them: the manifest's rows when there is one
    (unlisted files are ignored, with a warning), else every LabelMe file with nothing known."""
    on_disk = _list_json(root)
    rows: dict[str, dict[str, str]]
    if manifest is not None:
        rows = _read_manifest(Path(manifest), root, on_disk, strict)
        unlisted = len(set(on_disk) - set(rows))
        if unlisted:
            logger.warning(
                "%d .json file(s) under %s are not in %s and are ignored", unlisted, root, manifest
            )
    else:
        rows = {rel: {} for rel in on_disk}
    if not rows:
        raise DataError("no LabelMe .json frame found", manifest or root)
    return rows


def _given_splits(
    rows: Mapping[str, Mapping[str, str]], lists: Mapping[str, Path] | None, strict: bool
) -> dict[str, str]:
    """The splits the list files give when there are any, else those of the manifest."""
    if not lists:
        return {rel: row["split"] for rel, row in rows.items() if row.get("split")}
    splits: dict[str, str] = {}
    for split_name, list_path in lists.items():
        split_name = _check_split(split_name, Path(list_path))
        for rel in _read_list(Path(list_path), rows, strict):
            splits[rel] = split_name
    return splits


def _split_the_rest(
    splits: dict[str, str],
    missing: Sequence[str],
    free: Sequence[str],
    follow_sequences: bool,
    seed: int,
    val_fraction: float,
    test_fraction: float,
) -> list[str]:
    """Give the ``missing`` frames a split (in ``splits``); return those split by the seed.

    With ``follow_sequences`` (a manifest that splits only some frames of a sequence), a frame
    first takes its sequence's split, or near-duplicates of test frames would land in training.
    The others get a seeded split by sequence over the ``free`` splits.
    """
    rest = list(missing)
    if follow_sequences:
        known: dict[str, Counter[str]] = defaultdict(Counter)
        for rel, split in splits.items():
            known[sequence_of(rel)][split] += 1
        for rel in [r for r in rest if sequence_of(r) in known]:
            splits[rel] = known[sequence_of(rel)].most_common(1)[0][0]
        rest = [rel for rel in rest if rel not in splits]
    sizes = Counter(sequence_of(rel) for rel in rest)
    by_sequence = split_by_sequence(sizes, seed, val_fraction, test_fraction, free)
    for rel in rest:
        splits[rel] = by_sequence[sequence_of(rel)]
    return rest


def _frames(
    root: Path, rows: Mapping[str, Mapping[str, str]], splits: Mapping[str, str]
) -> list[Frame]:
    """The frames in path order, tagged from the manifest or else from their folder names."""
    frames: list[Frame] = []
    unknown = 0
    for rel in sorted(rows):
        row = rows[rel]
        condition = row.get("condition") or _from_path(rel, CONDITIONS)
        terrain = row.get("terrain") or _from_path(rel, TERRAINS)
        unknown += UNKNOWN in (condition, terrain)
        frames.append(
            Frame(
                path=root / rel,
                rel=rel,
                condition=condition,
                terrain=terrain,
                dusty=row.get("dusty") == "yes",
                split=splits[rel],
                sequence=sequence_of(rel),
            )
        )
    if unknown:
        logger.warning(
            "%d frame(s) under %s have no condition/terrain in the manifest or folder names; "
            "they are tagged %r",
            unknown,
            root,
            UNKNOWN,
        )
    return frames


def load_frame(
    frame: Frame,
    size: tuple[int, int] | None = DEFAULT_SIZE,
    label_map: Mapping[str, str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode one frame and resize it to ``size`` (height, width); ``None`` keeps the original.

    The image as :func:`resize_image` does it; the label by nearest neighbour so class ids
    never blend.
    """
    decoded = read_labelme(frame.path, label_map)
    image, label = decoded.image, decoded.label
    if size is None:
        return image, label
    height, width = _check_size(size)
    if (height, width) == image.shape[:2]:
        return image, label
    label = cv2.resize(label, (width, height), interpolation=cv2.INTER_NEAREST)
    return resize_image(image, (height, width)), label


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A camera frame at ``size`` (height, width), resampled as every frame the models saw was:
    area averaging when shrinking (no aliasing on the 2.5× Kamino reduction), bilinear when
    enlarging."""
    height, width = size
    if (height, width) == image.shape[:2]:
        return image
    shrinking = height <= image.shape[0] and width <= image.shape[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


def normalise(image: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 → 3×H×W float32 in [-1, 1] (x/127.5 − 1), the CMSNet input convention."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise DataError(f"expected an H×W×3 image, got shape {image.shape}")
    return np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32) / 127.5 - 1.0


def normalise_batch(images: np.ndarray) -> np.ndarray:
    """N×H×W×3 uint8 → N×3×H×W float32 in [-1, 1], as :func:`normalise` per image."""
    if images.ndim != 4 or images.shape[3] != 3:
        raise DataError(f"expected an N×H×W×3 batch, got shape {images.shape}")
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32) / 127.5 - 1.0


def iter_frames(
    frames: Iterable[Frame],
    size: tuple[int, int] | None = DEFAULT_SIZE,
    *,
    strict: bool = False,
    label_map: Mapping[str, str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> Iterator[tuple[Frame, np.ndarray, np.ndarray]]:
    """Yield ``(frame, image, label)``, skipping broken files with a warning that names them.

    Under ``strict`` the first broken file's :class:`DataError` propagates instead. ``warn``
    receives ``skipping <path>: <reason>`` (default: a warning on the ``cmsnet_export.data``
    logger). If no frame at all was usable, :class:`DataError` is raised at the end: silently
    evaluating on nothing would report meaningless numbers.
    """
    if size is not None:
        size = _check_size(size)
    warn = warn or logger.warning
    seen: list[Frame] = []
    usable = 0
    for frame in frames:
        seen.append(frame)
        try:
            image, label = load_frame(frame, size, label_map)
        except DataError as exc:
            if strict:
                raise
            warn(f"skipping {frame.path}: {exc.message}")
            continue
        usable += 1
        yield frame, image, label
    if not usable:
        raise _no_usable_frame(seen)


def load_frames(
    frames: Iterable[Frame],
    size: tuple[int, int] | None = DEFAULT_SIZE,
    strict: bool = False,
    label_map: Mapping[str, str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> tuple[list[Frame], np.ndarray, np.ndarray]:
    """All usable frames at once: (frames, N×H×W×3 uint8 images, N×H×W uint8 labels).

    Needs a fixed ``size`` unless all frames share one; meant for evaluation/calibration subsets,
    not the whole 11.5k-frame tree (that would not fit in memory at full size).
    """
    kept: list[Frame] = []
    images: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    for frame, image, label in iter_frames(
        frames, size, strict=strict, label_map=label_map, warn=warn
    ):
        if images and image.shape != images[0].shape:
            raise DataError(
                f"frame is {image.shape[1]}×{image.shape[0]} but earlier ones are "
                f"{images[0].shape[1]}×{images[0].shape[0]}; give a size to resize to",
                frame.path,
            )
        kept.append(frame)
        images.append(image)
        labels.append(label)
    return kept, np.stack(images), np.stack(labels)


# --------------------------------------------------------------------------------------------


def _check_fractions(val_fraction: float, test_fraction: float) -> None:
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise DataError(
            f"split fractions val={val_fraction}, test={test_fraction} must be ≥ 0 and leave "
            "some frames for training"
        )


def _check_size(size: Sequence[int]) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in size)
    except (TypeError, ValueError) as exc:
        raise DataError(f"size must be (height, width), got {size!r}") from exc
    if height < 1 or width < 1:
        raise DataError(f"size must be positive (height, width), got {size!r}")
    return height, width


def _check_split(name: str, where: str | Path) -> str:
    name = name.strip().lower()
    name = {"validation": "val", "valid": "val"}.get(name, name)
    if name not in SPLITS:
        raise DataError(f"split {name!r} is not one of {', '.join(SPLITS)}", where)
    return name


def _from_path(rel: str, choices: Sequence[str]) -> str:
    return next((part for part in PurePosixPath(rel).parts[:-1] if part in choices), UNKNOWN)


def _list_json(root: Path) -> list[str]:
    out = []
    for path in root.rglob("*.json"):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue  # editor/notebook droppings, half-written temporary folders
        if len(rel.parts) == 1 and rel.name in _NOT_FRAMES:
            continue
        if path.is_file():
            out.append(rel.as_posix())
    return sorted(out)


def _normalise_rel(entry: str) -> str:
    rel = entry.strip().replace("\\", "/")
    while rel.startswith("./"):
        rel = rel[2:]
    if rel.lower().endswith((".jpg", ".jpeg", ".png")):
        rel = rel.rsplit(".", 1)[0] + ".json"
    return rel


def _read_manifest(
    manifest: Path, root: Path, on_disk: Sequence[str], strict: bool
) -> dict[str, dict[str, str]]:
    try:
        text = manifest.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read manifest ({exc})", manifest) from exc
    reader = csv.DictReader(text.splitlines())
    fields = [f.strip().lower() for f in reader.fieldnames or []]
    if "path" not in fields:
        raise DataError("manifest has no 'path' column", manifest)
    present = set(on_disk)
    rows: dict[str, dict[str, str]] = {}
    dropped = 0
    for line_no, raw in enumerate(reader, start=2):
        row = {k.strip().lower(): (v or "").strip() for k, v in raw.items() if k is not None}
        where = f"{manifest}:{line_no}"
        rel = _normalise_rel(row.get("path", ""))
        if not rel:
            continue
        cond = row.get("condition", "").lower()
        if cond and cond not in CONDITIONS:
            raise DataError(f"condition {cond!r} is not one of {', '.join(CONDITIONS)}", where)
        terrain = row.get("terrain", "").lower()
        if terrain and terrain not in TERRAINS:
            raise DataError(f"terrain {terrain!r} is not one of {', '.join(TERRAINS)}", where)
        dusty = row.get("dusty", "").lower()
        if dusty not in _YES | _NO:
            raise DataError(f"dusty must be yes or no, got {dusty!r}", where)
        split = row.get("split", "")
        entry = {
            "condition": cond,
            "terrain": terrain,
            "dusty": "yes" if dusty in _YES else "no",
            "split": _check_split(split, where) if split else "",
        }
        if rel not in present and not (root / rel).is_file():
            if strict:
                raise DataError(f"manifest lists {rel}, which does not exist", where)
            dropped += 1
            continue
        rows[rel] = entry
    if dropped:
        logger.warning("%d manifest row(s) of %s point at missing files", dropped, manifest)
    return rows


def _read_list(list_path: Path, rows: Mapping[str, Any], strict: bool) -> list[str]:
    try:
        lines = list_path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read list file ({exc})", list_path) from exc
    by_name: dict[str, list[str]] = defaultdict(list)
    for rel in rows:
        by_name[PurePosixPath(rel).name].append(rel)
    found, missing = [], 0
    for line_no, line in enumerate(lines, start=1):
        rel = _normalise_rel(line)
        if not rel or rel.startswith("#"):
            continue
        if rel not in rows:
            # Bare file names are accepted when they are unambiguous.
            named = by_name.get(PurePosixPath(rel).name, [])
            if "/" not in rel and len(named) == 1:
                rel = named[0]
            else:
                if strict:
                    raise DataError(
                        f"lists {line.strip()!r}, which is not a frame of the tree",
                        f"{list_path}:{line_no}",
                    )
                missing += 1
                continue
        found.append(rel)
    if missing:
        logger.warning("%d entr(y/ies) of %s are not frames of the tree", missing, list_path)
    return found


def _no_usable_frame(frames: Sequence[Frame]) -> DataError:
    """The error naming the Kamino root the frames came from (the file a user has to look at)."""
    if not frames:
        return DataError("no usable frame in an empty frame list")
    first = frames[0]
    root = first.path.parents[len(PurePosixPath(first.rel).parts) - 1]
    splits = sorted({f.split for f in frames})
    return DataError(
        f"no usable frame (split {', '.join(splits)}; {len(frames)} frame(s) tried)", root
    )
