"""The bootstrap behind every interval: exact at its point, seeded, paired, and honest about
correlated frames (a simulation whose truth is known)."""

from __future__ import annotations

import functools
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cmsnet_export.data.kamino import Frame
from cmsnet_export.metrics import mean_iou, scores
from cmsnet_export.uncertainty import (
    Counts,
    PairedFigures,
    contains_zero,
    difference,
    interval,
    paired_intervals,
    single_intervals,
    unit_of,
)

CLASSES = ["background", "road", "car", "person", "truck"]
CONDITIONS = ("day", "evening", "night", "rain")


def _frames(sequences: int, per_sequence: int, split: str = "test") -> list[Frame]:
    frames = []
    for s in range(sequences):
        condition = CONDITIONS[s % 4]
        for i in range(per_sequence):
            rel = f"off-road/{condition}/place/sq{s:03d}_{i:06d}.json"
            frames.append(
                Frame(Path(rel), rel, condition, "off-road", s % 3 == 0, split, f"sq{s:03d}")
            )
    return frames


def _matrices(
    rng: np.random.Generator, flip: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame confusion matrices of a reference and an artefact on 20×20 frames: the
    reference labels 90 % of pixels right, the artefact relabels a share ``flip[i]`` of frame
    i's (give each sequence its own share: a drop that varies from sequence to sequence). A
    person in every frame; no truck in any."""
    n, k = len(flip), len(CLASSES)
    truth = rng.integers(0, 3, (n, 400))
    truth[:, :4] = 3
    pred = np.where(rng.random(truth.shape) < 0.9, truth, rng.integers(0, 5, truth.shape))
    moved = np.where(rng.random(truth.shape) < flip[:, None], (pred + 1) % 4, pred)

    def count(p: np.ndarray) -> np.ndarray:
        idx = truth * k + p + np.arange(n)[:, None] * k * k
        return np.bincount(idx.ravel(), minlength=n * k * k).reshape(n, k, k)

    return count(pred), count(moved), (moved == pred).sum(axis=1)


def _paired(
    frames: list[Frame], rng: np.random.Generator, flip: np.ndarray
) -> tuple[Counts, np.ndarray, np.ndarray, np.ndarray]:
    """The counts of :func:`_matrices`, with the matrices and agreements they were made from."""
    ref, art, agree = _matrices(rng, flip)
    counts = Counts.of(
        frames,
        {"reference": ref, "artifact": art},
        CLASSES,
        pixels=[400] * len(frames),
        agree=agree,
    )
    return counts, ref, art, agree


def _pair(frames: list[Frame], rng: np.random.Generator, flip: np.ndarray) -> Counts:
    return _paired(frames, rng, flip)[0]


def test_point_estimate_is_the_metric_and_storage_round_trips() -> None:
    frames = _frames(8, 3)
    counts, ref_frames, art_frames, agree = _paired(
        frames, np.random.default_rng(0), np.full(len(frames), 0.05)
    )
    ones = np.ones((1, len(counts.units)))
    # against the per-frame matrices the counts were made from, not the cells they keep
    ref = scores(ref_frames.sum(axis=0), CLASSES)
    assert counts.miou("reference", ones)[0] == pytest.approx(ref.miou, abs=1e-12)
    assert counts.miou("reference", ones, headline=True)[0] == pytest.approx(ref.miou_headline)
    night = [i for i, f in enumerate(frames) if f.condition == "night"]
    night_scores = scores(art_frames[night].sum(axis=0), CLASSES)
    assert counts.miou("artifact", ones, "night")[0] == pytest.approx(night_scores.miou)
    assert counts.agreement(ones)[0] == pytest.approx(agree.sum() / (400 * len(frames)))
    assert "truck" not in ref.counted  # absent from the truth: not averaged in either
    assert counts.unit == "sequence" and len(counts.units) == 8
    assert set(counts.strata) == set(CONDITIONS)
    again = Counts.from_dict(counts.to_dict(), ("reference", "artifact"))
    assert paired_intervals(again) == paired_intervals(counts)  # seeded: the same draw
    assert paired_intervals(counts, seed=1) != paired_intervals(counts)
    # a unit is a sequence within its folder; frames of one sequence are one cell per tag set
    assert unit_of(frames[0]) == "off-road/day/place/sq000"
    assert counts.cell_frames.sum() == len(frames)


def test_identical_predictors_have_a_zero_width_drop_and_ties() -> None:
    counts = _pair(_frames(8, 3), np.random.default_rng(1), np.zeros(24))
    iv = paired_intervals(counts)
    assert iv["miou_drop_pp"] == (0.0, 0.0) and iv["pixel_agreement"] == (1.0, 1.0)
    assert iv["miou_reference"][0] < iv["miou_reference"][1]  # the mIoU itself still varies
    other = _pair(_frames(8, 3), np.random.default_rng(1), np.full(24, 0.2))
    value, bounds = difference(other, counts, "miou")
    assert value < 0 and bounds is not None and bounds[1] < 0 and not contains_zero(bounds)
    assert contains_zero(difference(counts, counts, "miou")[1])
    elsewhere = _pair(_frames(9, 3), np.random.default_rng(1), np.zeros(27))
    assert difference(counts, elsewhere, "miou") is None  # other frames: no pairing


def test_each_conditions_agreement_has_its_own_interval() -> None:
    """Only rain's frames relabelled: rain's agreement interval lies below 1 and holds its
    measured share; the other conditions' are exactly 1, whatever the overall figure says."""
    frames = _frames(12, 3)
    flip = np.array([0.1 if f.condition == "rain" else 0.0 for f in frames])
    counts, _, _, agree = _paired(frames, np.random.default_rng(3), flip)
    iv = paired_intervals(counts)["per_condition_agreement"]
    assert all(iv[c] == (1.0, 1.0) for c in ("day", "evening", "night"))
    # the share measured from the per-frame counts, not from the cells Counts keeps
    rain = [i for i, f in enumerate(frames) if f.condition == "rain"]
    measured = agree[rain].sum() / (400 * len(rain))
    assert iv["rain"][0] <= measured <= iv["rain"][1] < 1.0
    ones = np.ones((1, len(counts.units)))
    assert counts.agreement(ones, "rain")[0] == pytest.approx(measured)


def test_one_sequence_gives_no_interval() -> None:
    """Resampling one sequence would always redraw it: a zero-width interval that is a lie."""
    frames = _frames(5, 3)  # day holds sequences 0 and 4; evening, night and rain one each
    iv = paired_intervals(_pair(frames, np.random.default_rng(2), np.linspace(0, 0.2, 15)))
    assert iv["per_condition_drop_pp"]["night"] is None
    assert iv["per_condition_drop_pp"]["day"] is not None
    assert iv["units_per_condition"] == {"day": 2, "dusty": 2, "evening": 1, "night": 1,
                                         "off-road": 5, "rain": 1}  # fmt: skip
    assert interval(np.array([np.nan] * 6 + [1.0] * 4)) is None  # mostly undefined: none


def _covers(by_frame: bool, trials: int = 100, sequences: int = 16, per: int = 4) -> float:
    """Share of simulated test sets whose 90 % interval of the drop contains the population's
    drop, when each sequence has its own drop (its frames share it: they are correlated)."""
    rng = np.random.default_rng(7)
    truth = _population_drop()
    frames = _frames(sequences, per)
    if by_frame:  # the mistake: every frame taken as independent
        frames = [Frame(f.path, f.rel, f.condition, f.terrain, f.dusty, f.split, f.rel) for f in frames]  # fmt: skip
    hits = 0
    for _ in range(trials):
        flips = np.clip(rng.normal(0.1, 0.06, sequences), 0, 1)
        counts = _pair(frames, rng, np.repeat(flips, per))
        bounds = interval(PairedFigures(counts, counts.weights(1000)).drop())
        hits += bounds is not None and bounds[0] <= truth <= bounds[1]
    return hits / trials


@functools.cache
def _population_drop() -> float:
    rng = np.random.default_rng(99)
    ref, art, _ = _matrices(rng, np.clip(rng.normal(0.1, 0.06, 5000), 0, 1))
    return float(100 * (mean_iou(ref.sum(axis=0)) - mean_iou(art.sum(axis=0))))


def test_intervals_over_sequences_are_honest_where_frames_are_not() -> None:
    """Nominal 90 %: resampling sequences (Rao–Wu within conditions) covers the true drop about
    that often; taking correlated frames as independent gives narrower intervals that miss
    it far more often (measured when written: 0.89 against 0.59)."""
    over_sequences = _covers(by_frame=False)
    over_frames = _covers(by_frame=True)
    assert 0.82 <= over_sequences <= 0.98, over_sequences
    assert over_frames <= over_sequences - 0.2, (over_frames, over_sequences)


def test_a_tag_missing_from_a_resample_is_undefined_not_zero_agreement() -> None:
    """Dust is held by one sequence of each of three conditions, so about 1 resample in 8 draws
    none of it: those resamples say nothing of dust's agreement. Counting them as 0 put the
    interval's lower end at 0 although every dusty frame agrees on ≥ 80 % of its pixels."""
    frames = _frames(8, 3)
    counts, _, _, agree = _paired(frames, np.random.default_rng(3), np.full(len(frames), 0.05))
    lowest = min(agree[i] / 400 for i, f in enumerate(frames) if f.dusty)
    assert lowest > 0.8
    resampled = counts.agreement(counts.weights(400, 0), "dusty")
    assert 0.05 < np.isnan(resampled).mean() < 0.25
    found = paired_intervals(counts)["per_condition_agreement"]["dusty"]
    assert found is not None and found[0] >= lowest - 1e-9


# ------------------------------------------------------------------ every field, recomputed


def _rao_wu(strata: list[str], resamples: int, seed: int) -> np.ndarray:
    """Rao and Wu's weights by a direct loop over the draw the docstring describes: per stratum
    (sorted; strata of one unit pooled under ""), n − 1 units drawn with replacement from the
    seeded generator, each draw weighing n / (n − 1)."""
    size = Counter(strata)
    pooled = [s if size[s] > 1 else "" for s in strata]
    rng = np.random.default_rng(seed)
    w = np.zeros((resamples, len(strata)))
    for stratum in sorted(set(pooled)):
        members = [i for i, s in enumerate(pooled) if s == stratum]
        n = len(members)
        m = max(1, n - 1)
        draws = rng.integers(0, n, size=(resamples, m))
        for r in range(resamples):
            for j in draws[r]:
                w[r, members[j]] += n / m
    return w


def _percentiles(values: list[float], units: int, confidence: float) -> tuple | None:
    finite = [v for v in values if np.isfinite(v)]
    if units < 2 or not finite or len(finite) < len(values) / 2:
        return None
    lo, hi = np.quantile(finite, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


class _Oracle:
    """Every figure recomputed from the frames (not the cells ``Counts`` keeps) in each
    resample, one resample at a time."""

    def __init__(self, frames, matrices, agree, resamples, seed):
        self.frames, self.m, self.agree = frames, matrices, agree
        self.units = sorted({unit_of(f) for f in frames})
        by_unit = {u: Counter(f.condition for f in frames if unit_of(f) == u) for u in self.units}
        self.strata = [by_unit[u].most_common(1)[0][0] for u in self.units]
        self.w = _rao_wu(self.strata, resamples, seed)
        self.index = [self.units.index(unit_of(f)) for f in frames]
        self.tags = sorted({t for f in frames for t in f.tags})

    def holders(self, tag: str | None) -> list[int]:
        return [i for i, f in enumerate(self.frames) if tag is None or tag in f.tags]

    def units_of(self, tag: str | None) -> int:
        return len({self.index[i] for i in self.holders(tag)})

    def miou(self, role: str, w: np.ndarray, tag=None, headline=False) -> list[float]:
        mask = [c in ("background", "road", "car", "person") for c in CLASSES]
        held = self.holders(tag)
        # each resample's matrix: every frame held, weighted by its unit's weight
        summed = np.einsum("rf,fij->rij", w[:, [self.index[i] for i in held]], self.m[role][held])
        counted = np.array(mask) if headline else np.ones(len(CLASSES), dtype=bool)
        truth, labelled = summed.sum(axis=2), summed.sum(axis=1)
        hits = np.diagonal(summed, axis1=1, axis2=2)
        out = []
        for t, p, d in zip(truth, labelled, hits, strict=True):
            present = (t > 0) & counted
            out.append(
                float(np.mean(d[present] / (t + p - d)[present])) if present.any() else np.nan
            )
        return out

    def drop(self, w: np.ndarray, tag=None, headline=False) -> list[float]:
        ref = self.miou("reference", w, tag, headline)
        art = self.miou("artifact", w, tag, headline)
        return [100 * (r - a) for r, a in zip(ref, art, strict=True)]

    def agreement(self, tag=None) -> list[float]:
        held = self.holders(tag)
        frame_w = self.w[:, [self.index[i] for i in held]]
        pixels, agreed = frame_w.sum(axis=1) * 400, frame_w @ self.agree[held]
        return [a / p if p > 0 else float("nan") for a, p in zip(agreed, pixels, strict=True)]


def _close(found, expected) -> bool:
    """Equal, floats to 1e-9 (relative), through dicts, tuples and lists."""
    if isinstance(expected, dict):
        return (
            isinstance(found, dict)
            and found.keys() == expected.keys()
            and all(_close(found[k], expected[k]) for k in expected)
        )
    if isinstance(expected, (tuple, list)):
        return (
            type(found) is type(expected)
            and len(found) == len(expected)
            and all(_close(a, b) for a, b in zip(found, expected, strict=True))
        )
    if isinstance(expected, float):
        return type(found) is float and found == pytest.approx(expected, rel=1e-9, abs=1e-12)
    return type(found) is type(expected) and found == expected


def _method(oracle: _Oracle, kind: str, confidence, resamples, seed) -> dict:
    return {
        "confidence": confidence,
        "method": f"{kind} over sequences, stratified by condition",
        "resamples": resamples,
        "seed": seed,
        "units": len(oracle.units),
        "units_per_condition": {t: oracle.units_of(t) for t in oracle.tags},
    }


def _design(
    sequences: int, per: int, seed: int = 4
) -> tuple[list[Frame], dict, np.ndarray, Counts]:
    """``sequences`` of ``per`` frames, conditions in turn, each sequence with its own share of
    relabelled pixels, trucks (no headline class) in the truth."""
    frames = _frames(sequences, per)
    n = len(frames)
    flip = np.repeat(0.02 + 0.13 * np.random.default_rng(seed + 1).random(sequences), per)
    ref, art, agree = _matrices(np.random.default_rng(seed), flip)
    ref[:, 4, 4] += np.arange(n) % 4 + 3
    ref[:, 4, 1] += 2
    art[:, 4, 4] += np.arange(n) % 3 + 1
    art[:, 4, 1] += np.arange(n) % 5 + 4
    matrices = {"reference": ref, "artifact": art}
    counts = Counts.of(frames, matrices, CLASSES, pixels=[400] * n, agree=agree)
    return frames, matrices, agree, counts


def _five_sequences(seed: int = 4) -> tuple[list[Frame], dict, np.ndarray, Counts]:
    """Day holds two sequences, evening, night and rain one each (pooled into one stratum);
    sequences 0 and 3 are dusty. Few distinct resamples: the seed barely moves a percentile."""
    return _design(5, 3, seed)


#: 3 sequences per condition: enough distinct resamples that the seed, the resample count and
#: one resample more or less each move the percentiles
CASES = [
    (lambda: _design(12, 2), {"confidence": 0.8, "resamples": 300, "seed": 3}, (0.8, 300, 3)),
    (lambda: _design(12, 2), {}, (0.9, 2000, 0)),
    (_five_sequences, {"confidence": 0.8, "resamples": 300, "seed": 3}, (0.8, 300, 3)),
]


def test_the_weights_are_rao_wu_per_stratum_with_singletons_pooled() -> None:
    _, _, _, counts = _five_sequences()
    # units sorted by name: day's sq000 and sq004, then evening, night, rain
    assert counts.strata == ["day", "day", "evening", "night", "rain"]
    for resamples, seed in ((300, 5), (2000, 0)):
        expected = _rao_wu(counts.strata, resamples, seed)
        assert np.allclose(counts.weights(resamples, seed), expected, rtol=0, atol=1e-12)
    assert np.allclose(counts.weights(), _rao_wu(counts.strata, 2000, 0), rtol=0, atol=1e-12)
    w = counts.weights(50, 1)
    # each stratum keeps its weight: day's 2 units sum to 2, the pooled 3 to 3
    assert np.allclose(w[:, :2].sum(axis=1), 2) and np.allclose(w[:, 2:].sum(axis=1), 3)
    # a stratum of two draws one unit at weight 2: never both
    assert set(np.unique(w[:, :2])) == {0.0, 2.0}


def test_single_intervals_in_full_against_a_direct_loop() -> None:
    for design, kwargs, (confidence, resamples, seed) in CASES:
        frames, matrices, agree, counts = design()
        oracle = _Oracle(frames, matrices, agree, resamples, seed)
        found = single_intervals(counts, "artifact", **kwargs)
        w, n = oracle.w, len(oracle.units)
        assert _close(
            found,
            {
                **_method(oracle, "bootstrap", confidence, resamples, seed),
                "miou": _percentiles(oracle.miou("artifact", w), n, confidence),
                "miou_headline": _percentiles(
                    oracle.miou("artifact", w, headline=True), n, confidence
                ),
                "per_condition_miou": {
                    t: _percentiles(oracle.miou("artifact", w, t), oracle.units_of(t), confidence)
                    for t in oracle.tags
                },
            },
        ), found
    assert found["per_condition_miou"]["night"] is None  # one night sequence: no interval
    assert found["miou_headline"] != found["miou"]  # truck is no headline class


def test_paired_intervals_in_full_against_a_direct_loop() -> None:
    for design, kwargs, (confidence, resamples, seed) in CASES:
        frames, matrices, agree, counts = design()
        oracle = _Oracle(frames, matrices, agree, resamples, seed)
        w, n = oracle.w, len(oracle.units)

        def iv(values, units=n, c=confidence):
            return _percentiles(values, units, c)

        found = paired_intervals(counts, **kwargs)
        assert _close(
            found,
            {
                **_method(oracle, "paired bootstrap", confidence, resamples, seed),
                "miou_reference": iv(oracle.miou("reference", w)),
                "miou_artifact": iv(oracle.miou("artifact", w)),
                "miou_drop_pp": iv(oracle.drop(w)),
                "miou_headline_drop_pp": iv(oracle.drop(w, headline=True)),
                "per_condition_drop_pp": {
                    t: iv(oracle.drop(w, t), oracle.units_of(t)) for t in oracle.tags
                },
                "pixel_agreement": iv(oracle.agreement()),
                "per_condition_agreement": {
                    t: iv(oracle.agreement(t), oracle.units_of(t)) for t in oracle.tags
                },
            },
        ), found
    assert found["miou_headline_drop_pp"] != found["miou_drop_pp"]
    assert found["per_condition_drop_pp"]["night"] is None
    assert found["per_condition_agreement"]["night"] is None
    # without the pixel counts of agreement: no agreement interval
    bare = Counts.of(frames, matrices, CLASSES, pixels=[400] * len(frames))
    found = paired_intervals(bare, resamples=100)
    assert found["pixel_agreement"] is None and found["per_condition_agreement"] == {}
    assert found["miou_drop_pp"] == paired_intervals(counts, resamples=100)["miou_drop_pp"]


def test_difference_in_full_against_a_direct_loop() -> None:
    for sequences, per, kwargs, (confidence, resamples, seed) in (
        (12, 2, {"confidence": 0.8, "resamples": 300, "seed": 3}, (0.8, 300, 3)),
        (12, 2, {}, (0.9, 2000, 0)),
        (5, 3, {"confidence": 0.8, "resamples": 300, "seed": 3}, (0.8, 300, 3)),
    ):
        frames, matrices, agree, a = _design(sequences, per, 4)
        _, other, other_agree, b = _design(sequences, per, 9)
        oa = _Oracle(frames, matrices, agree, resamples, seed)
        ob = _Oracle(frames, other, other_agree, resamples, seed)
        ones = np.ones((1, sequences))
        point = 100 * (oa.miou("artifact", ones)[0] - ob.miou("artifact", ones)[0])
        values = [
            100 * (x - y)
            for x, y in zip(oa.miou("artifact", oa.w), ob.miou("artifact", oa.w), strict=True)
        ]
        expected = (point, _percentiles(values, sequences, confidence))
        assert _close(difference(a, b, "miou", **kwargs), expected)
        point = oa.drop(ones)[0] - ob.drop(ones)[0]
        values = [x - y for x, y in zip(oa.drop(oa.w), ob.drop(oa.w), strict=True)]
        expected = (point, _percentiles(values, sequences, confidence))
        assert _close(difference(a, b, "miou_drop_pp", **kwargs), expected)
        point = 100 * float(agree.sum() - other_agree.sum()) / (400 * len(frames))
        values = [100 * (x - y) for x, y in zip(oa.agreement(), ob.agreement(), strict=True)]
        expected = (point, _percentiles(values, sequences, confidence))
        assert point != 0.0 and _close(difference(a, b, "pixel_agreement", **kwargs), expected)
    with pytest.raises(ValueError, match=r"^no paired difference for 'pixel_agreement'$"):
        bare = Counts.of(frames, matrices, CLASSES, pixels=[400] * len(frames))
        difference(bare, b, "pixel_agreement")  # no agreement counts to subtract
    with pytest.raises(ValueError, match=r"^no paired difference for 'pixels'$"):
        difference(a, b, "pixels")
    # one unit: a point difference, no interval
    lone = [f for f in frames if f.sequence == "sq000"]
    one = {r: m[:3] for r, m in matrices.items()}
    c1 = Counts.of(lone, one, CLASSES, pixels=[400] * 3)
    value, bounds = difference(c1, c1, "miou")
    assert (value, bounds) == (0.0, None)


def test_storage_keeps_every_field_and_only_same_units_pair() -> None:
    frames, matrices, agree, counts = _five_sequences()
    data = counts.to_dict()
    assert (data["unit"], data["strata"]) == ("sequence", "condition")
    assert (data["classes"], data["headline"]) == (CLASSES, CLASSES[:4])
    assert data["units"][:2] == [
        {"name": "off-road/day/place/sq000", "stratum": "day"},
        {"name": "off-road/day/place/sq004", "stratum": "day"},
    ]
    # sequence 0's frames are dusty: one cell of 3 frames
    first = data["cells"][0]
    assert first == {
        "unit": 0,
        "tags": ["day", "off-road", "dusty"],
        "frames": 3,
        "pixels": 1200,
        "agree": int(agree[:3].sum()),
        "reference": " ".join(str(v) for v in matrices["reference"][:3].sum(axis=0).ravel()),
        "artifact": " ".join(str(v) for v in matrices["artifact"][:3].sum(axis=0).ravel()),
    }
    assert len(data["cells"]) == 5
    for roles, source in ((("reference", "artifact"), counts), (("reference",), None)):
        again = Counts.from_dict(data, roles)
        source = source or counts
        for name in ("class_names", "headline", "units", "strata", "cell_tags"):
            assert getattr(again, name) == getattr(counts, name), name
        for name in ("cell_unit", "cell_frames", "cell_pixels", "agree"):
            found = getattr(again, name)
            assert found.dtype == np.int64 and np.array_equal(found, getattr(counts, name))
        assert list(again.matrices) == list(roles)
        for role in roles:
            m = again.matrices[role]
            assert m.dtype == np.int64 and m.shape == (5, 5, 5)
            assert np.array_equal(m, counts.matrices[role])
    bare = Counts.of(frames, matrices, CLASSES, pixels=[400] * len(frames))
    assert "agree" not in bare.to_dict()["cells"][0]
    assert Counts.from_dict(bare.to_dict(), ("artifact",)).agree is None
    empty = Counts.from_dict({**data, "cells": []}, ("artifact",))
    assert empty.agree is None and empty.matrices["artifact"].shape == (0, 5, 5)
    # pairing needs the same units, strata and classes
    assert counts.same_units(Counts.from_dict(data, ("artifact",)))
    for change in (
        {"units": [{**u, "name": u["name"] + "x"} for u in data["units"]]},
        {"units": [{**u, "stratum": "day"} for u in data["units"]]},
        {"classes": [c.upper() for c in CLASSES]},
    ):
        changed = Counts.from_dict({**data, **change}, ("artifact",))
        assert not counts.same_units(changed) and difference(counts, changed, "miou") is None


def test_frames_are_units_when_every_sequence_has_one_and_tags_count_units() -> None:
    frames, matrices, _, counts = _five_sequences()
    assert counts.unit == "sequence"
    assert counts.tags == ["day", "dusty", "evening", "night", "off-road", "rain"]
    assert counts.sequences_per_tag() == {
        "day": 2, "dusty": 2, "evening": 1, "night": 1, "off-road": 5, "rain": 1
    }  # fmt: skip
    single = [frames[0], frames[3], frames[6]]
    one = {r: m[[0, 3, 6]] for r, m in matrices.items()}
    assert Counts.of(single, one, CLASSES, pixels=[400] * 3).unit == "frame"
    # a sequence's stratum is its most common condition
    mixed = [
        Frame(f.path, f.rel, "night" if i == 0 else "rain", f.terrain, f.dusty, f.split, "sq")
        for i, f in enumerate(frames[:3])
    ]
    c = Counts.of(mixed, {r: m[:3] for r, m in matrices.items()}, CLASSES, pixels=[400] * 3)
    assert c.strata == ["rain"] and c.units == ["off-road/day/place/sq"]


def test_an_undefined_share_is_nan_without_a_warning() -> None:
    _, _, _, counts = _five_sequences()
    w = np.zeros((1, 5))
    w[0, 2] = 1.0  # evening's sequence only: no dusty frame drawn
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.isnan(counts.agreement(w, "dusty")[0])
        assert counts.agreement(w, "evening")[0] == pytest.approx(
            counts.agree[2] / counts.cell_pixels[2]
        )
    # a one-pixel frame drawn once is one pixel: defined, not undefined
    lone = _frames(2, 1)
    tiny = Counts.of(lone, {"artifact": np.zeros((2, 5, 5))}, CLASSES, pixels=[1, 1], agree=[1, 0])
    assert tiny.agreement(np.array([[1.0, 0.0], [0.0, 1.0]])).tolist() == [1.0, 0.0]


def test_interval_bounds_half_defined_and_ties_at_zero() -> None:
    values = np.array([np.nan] * 5 + [1.0, 2.0, 3.0, 4.0, 5.0])  # exactly half defined
    assert interval(values) == (
        float(np.percentile([1, 2, 3, 4, 5], 5)),
        float(np.percentile([1, 2, 3, 4, 5], 95)),
    )
    assert interval(values[1:]) is not None and interval(np.append(values, np.nan)) is None
    assert interval(np.array([np.nan, np.inf])) is None and interval(np.array([])) is None
    assert interval(np.arange(101.0), 0.8) == pytest.approx((10.0, 90.0))
    assert interval(np.arange(101.0)) == pytest.approx((5.0, 95.0))
    assert all(type(v) is float for v in interval(np.arange(11, dtype=np.float32)))
    assert contains_zero((0.0, 1.0)) and contains_zero((-1.0, 0.0)) and contains_zero((-1, 1))
    assert not contains_zero((1e-12, 1.0)) and not contains_zero((-1.0, -1e-12))
    assert not contains_zero(None)


def test_a_pair_is_counted_only_with_the_reference_scored_first() -> None:
    """``Counts.paired`` reads the artefact's agreement, which evaluate counts with the first
    predictor: with the reference second, the counts would pair the artefact with itself."""
    from cmsnet_export.scoring import evaluate

    frames = _frames(6, 2)
    rng = np.random.default_rng(0)
    labels = rng.integers(0, len(CLASSES), (len(frames), 8, 8)).astype(np.uint8)
    noisy = np.where(rng.random(labels.shape) < 0.3, 0, labels)
    # each image holds its own index, so a predictor knows which frame it is shown
    images = np.broadcast_to(
        np.arange(len(frames), dtype=np.uint8)[:, None, None, None], (len(frames), 8, 8, 3)
    )

    def truth(x: np.ndarray) -> np.ndarray:
        return labels[int(x[0, 0, 0, 0])][None]

    def flipped(x: np.ndarray) -> np.ndarray:
        return noisy[int(x[0, 0, 0, 0])][None]

    scored = evaluate(
        {"reference": truth, "artifact": flipped}, frames, images, labels, CLASSES, progress=False
    )
    counts = Counts.paired(scored["reference"], scored["artifact"], CLASSES)
    want = float((noisy == labels).mean())
    assert 0.6 < want < 0.9
    assert counts.agreement(np.ones((1, len(counts.units))))[0] == pytest.approx(want)
    with pytest.raises(ValueError, match="not the first predictor"):
        Counts.paired(scored["artifact"], scored["reference"], CLASSES)
