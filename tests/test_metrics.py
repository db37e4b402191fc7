"""Metrics against hand-computed confusion matrices, including absent classes."""

from __future__ import annotations

import numpy as np
import pytest

from cmsnet_export.metrics import ConfusionMatrix, miou_drop_pp, scores

NAMES = ["background", "road", "car", "person"]


def test_streaming_matrix_equals_hand_count() -> None:
    cm = ConfusionMatrix(4)
    cm.update(np.array([[0, 1], [1, 2]]), np.array([[0, 1], [2, 2]]))
    cm.update(np.array([1, 1, 255]), np.array([1, 0, 3]))  # 255 = ignored
    expected = np.zeros((4, 4), int)
    expected[0, 0] = 1
    expected[1, 1] = 2
    expected[1, 2] = 1
    expected[1, 0] = 1
    expected[2, 2] = 1
    np.testing.assert_array_equal(cm.matrix, expected)


def test_scores_by_hand() -> None:
    # rows: truth, cols: prediction
    n = np.array(
        [
            [50, 5, 0, 0],
            [10, 30, 0, 0],
            [0, 1, 4, 0],
            [0, 0, 0, 0],  # person: absent from truth and prediction
        ]
    )
    s = scores(n, NAMES)
    t = n.sum(1)
    iou_bg = 50 / (55 + 60 - 50)
    iou_road = 30 / (40 + 36 - 30)
    iou_car = 4 / (5 + 4 - 4)
    assert s.pacc == pytest.approx(84 / 100)
    assert s.per_class["background"].iou == pytest.approx(iou_bg)
    assert s.per_class["road"].iou == pytest.approx(iou_road)
    assert s.per_class["car"].iou == pytest.approx(iou_car)
    assert s.per_class["car"].acc == pytest.approx(4 / 5)
    assert s.per_class["person"].iou is None and s.per_class["person"].acc is None
    assert s.absent == ("person",)
    assert s.miou == pytest.approx((iou_bg + iou_road + iou_car) / 3)
    assert s.mcpacc == pytest.approx((50 / 55 + 30 / 40 + 4 / 5) / 3)
    assert s.fwiou == pytest.approx((t[0] * iou_bg + t[1] * iou_road + t[2] * iou_car) / 100)


def test_class_absent_from_truth_is_not_averaged_but_its_pixels_cost() -> None:
    n = np.array([[8, 0, 2, 0], [0, 5, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    s = scores(n, NAMES)
    assert s.per_class["car"].iou == 0.0  # predicted where there is none: a real error
    assert s.per_class["car"].acc is None  # no car pixels to be right about
    assert s.absent == ("person",)
    assert s.counted == ("background", "road")
    # the stray car pixels are background's loss (8 of 10), not a 0 % class of their own
    assert s.miou == pytest.approx((8 / 10 + 1.0) / 2)
    assert s.fwiou == pytest.approx((10 * 8 / 10 + 5 * 1.0) / 15)


def test_same_truth_same_classes_counted_whatever_is_predicted() -> None:
    """Two networks on the same frames average over the same classes: one predicting a few
    pixels of a class no frame contains is not scored on one more class than the other."""
    clean = np.array([[10, 0, 0, 0], [0, 10, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    stray = np.array([[9, 0, 0, 1], [0, 10, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
    a, b = scores(clean, NAMES), scores(stray, NAMES)
    assert a.counted == b.counted == ("background", "road")
    assert miou_drop_pp(a.miou, b.miou) == pytest.approx(100 * (1.0 - (0.9 + 1.0) / 2))


def test_headline_subset() -> None:
    names = [*NAMES, "cone"]
    n = np.diag([10, 10, 10, 0, 10])
    n[4, 0] = 10  # cone always wrong half the time
    s = scores(n, names, headline=("road", "car"))
    assert s.miou_headline == pytest.approx(1.0)
    assert s.miou < 1.0


def test_shape_mismatch_is_refused() -> None:
    with pytest.raises(ValueError, match="does not match"):
        scores(np.zeros((3, 3)), NAMES)


def test_miou_drop_in_percentage_points() -> None:
    assert miou_drop_pp(0.62, 0.6125) == pytest.approx(0.75)
    assert miou_drop_pp(0.5, 0.55) == pytest.approx(-5.0)  # a gain is a negative drop
    assert miou_drop_pp(None, 0.5) is None and miou_drop_pp(0.5, None) is None


def test_pixel_agreement_per_condition_counts_only_that_conditions_frames() -> None:
    """The issue's per-condition target (≥ 99.3 % in each) needs each condition's own share."""
    from pathlib import Path

    from cmsnet_export.data.kamino import Frame
    from cmsnet_export.scoring import evaluate

    frames = [
        Frame(Path(f"{c}_{i}.json"), f"{c}_{i}.json", c, "paved", False, "test", c)
        for c, i in (("day", 0), ("day", 1), ("night", 0))
    ]
    images = np.zeros((3, 2, 4, 3), np.uint8)
    images[2] = 1  # the night frame: the candidate gets 3 of its 8 pixels wrong
    labels = np.ones((3, 2, 4), np.int64)

    def truth(batch: np.ndarray) -> np.ndarray:
        return np.ones(batch.shape[:3], np.int64)

    def candidate(batch: np.ndarray) -> np.ndarray:
        out = truth(batch)
        if batch.max() == 1:
            out[0, 0, :3] = 0
        return out

    scored = evaluate({"truth": truth, "candidate": candidate}, frames, images, labels, NAMES,
                      progress=False)  # fmt: skip
    assert scored["candidate"].agreement == pytest.approx(21 / 24)
    assert scored["candidate"].agreement_per_condition == {
        "day": 1.0, "night": pytest.approx(5 / 8), "paved": pytest.approx(21 / 24)
    }  # fmt: skip
