"""Which sequences a sample holds: condition, terrain, place, dust flag and split of each.

The plan is drawn from the seed alone (never from the frame size), so a small rendering of the
same plan has exactly the frames, conditions and splits of a full-size one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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


@dataclass
class SequencePlan:
    """One recording to generate: its frames share a world (palette, road, objects)."""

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


def plan_sequences(frames: int, seed: int) -> list[SequencePlan]:
    """Sequences with condition, split, terrain and dust.

    Splits are drawn per condition (stratified) rather than over all sequences, and in val and
    test the first two day/rain sequences are unpaved and paved and one day/evening sequence is
    dusty: an accuracy budget fitted on val and reported on test then sees every condition and
    terrain in both (off-road is guaranteed by evening and night, which are only off-road).
    """
    rng = np.random.default_rng([seed, 0])
    sequences: list[SequencePlan] = []
    for condition, count in _largest_remainder(frames, CONDITION_FRACTIONS).items():
        for split, budget in _split_budgets(count).items():
            for length in _cut(budget, rng):
                sequences.append(
                    SequencePlan(number=0, condition=condition, length=length, split=split)
                )
    order = rng.permutation(len(sequences))
    sequences = [sequences[i] for i in order]
    _place(sequences, rng)
    _raise_dust(sequences, rng)
    return sequences


def _largest_remainder(total: int, shares: dict[str, float]) -> dict[str, int]:
    raw = {key: total * share / sum(shares.values()) for key, share in shares.items()}
    counts = {key: math.floor(value) for key, value in raw.items()}
    rest = total - sum(counts.values())
    by_remainder = sorted(raw, key=lambda key: (counts[key] - raw[key], list(shares).index(key)))
    for key in by_remainder[:rest]:
        counts[key] += 1
    return counts


def _split_budgets(count: int) -> dict[str, int]:
    """Frames of one condition per split: the split fractions, but at least
    :data:`MIN_EVAL_FRAMES` in val and in test once the condition can afford it for all three
    splits, so every condition is measured (and fitted) on frames of its own."""
    share = {
        "train": 1.0 - VAL_FRACTION - TEST_FRACTION,
        "val": VAL_FRACTION,
        "test": TEST_FRACTION,
    }
    budgets = _largest_remainder(count, share)
    if count >= 3 * MIN_EVAL_FRAMES:
        for split in ("val", "test"):
            budgets[split] = max(budgets[split], MIN_EVAL_FRAMES)
        budgets["train"] = count - budgets["val"] - budgets["test"]
    return budgets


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


def _place(sequences: list[SequencePlan], rng: np.random.Generator) -> None:
    """Number the sequences and give each a terrain, a place and a first frame index."""
    terrains, weights = list(TERRAIN_WEIGHTS), np.array(list(TERRAIN_WEIGHTS.values()))
    forced = {split: ["unpaved", "paved"] for split in ("val", "test")}
    for number, seq in enumerate(sequences, start=1):
        seq.number = number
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


def _raise_dust(sequences: list[SequencePlan], rng: np.random.Generator) -> None:
    """Dust comes in episodes: whole sequences, one in each of val and test, then chosen until
    the share is reached."""
    dusty_pool = [seq for seq in sequences if seq.condition in ("day", "evening")]
    for split in ("val", "test"):
        candidates = [seq for seq in dusty_pool if seq.split == split]
        if candidates:
            candidates[int(rng.integers(len(candidates)))].dusty = True
    target = DUSTY_FRACTION * sum(seq.length for seq in dusty_pool)
    dusty = sum(seq.length for seq in dusty_pool if seq.dusty)
    for i in rng.permutation(len(dusty_pool)):
        seq = dusty_pool[i]
        if not seq.dusty and dusty + seq.length / 2 <= target:
            seq.dusty = True
            dusty += seq.length
