"""Exact answers of the segmentation scorer on tiny hand-made label maps."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from data.classes import CLASS_NAMES, NUM_CLASSES
from scoring.segmentation import confusion_matrix, save_confusion_png, segmentation_scores

B, W, D, S, V = 1, 2, 3, 4, 5  # building, window, door, sky, vegetation


def test_confusion_rows_are_truth_and_unlabeled_truth_is_skipped():
    truth = np.array([[B, B, W], [W, 0, S]], np.uint8)
    pred = np.array([[B, W, W], [B, S, S]], np.uint8)
    m = confusion_matrix(pred, truth)
    assert m.shape == (NUM_CLASSES, NUM_CLASSES) and m.dtype == np.int64
    expected = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    expected[B, B] = expected[B, W] = expected[W, W] = expected[W, B] = expected[S, S] = 1
    np.testing.assert_array_equal(m, expected)  # the pixel with truth 0 (predicted sky) is gone


def test_confusion_ignore_nothing_counts_unlabeled_truth():
    m = confusion_matrix(np.array([S, B]), np.array([0, B]), ignore=())
    assert m[0, S] == 1 and m[B, B] == 1 and m.sum() == 2


def test_confusion_matches_a_plain_loop_on_random_maps():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, NUM_CLASSES, (37, 53))
    pred = rng.integers(0, NUM_CLASSES, (37, 53))
    expected = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for t, p in zip(truth.ravel(), pred.ravel()):
        if t != 0:
            expected[t, p] += 1
    np.testing.assert_array_equal(confusion_matrix(pred, truth), expected)


def test_confusion_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="prediction holds class ids \\[9\\]"):
        confusion_matrix(np.array([9, 1]), np.array([1, 1]))
    with pytest.raises(ValueError, match="truth holds class ids \\[255\\]"):
        confusion_matrix(np.array([1, 1]), np.array([255, 1]))


def test_scores_exact_values():
    truth = np.array([[B, B, W], [W, 0, S]])
    pred = np.array([[B, W, W], [B, S, S]])
    scores = segmentation_scores(confusion_matrix(pred, truth))
    assert scores["accuracy"] == pytest.approx(3 / 5)
    assert scores["macro_classes"] == ["building", "window", "sky"]
    for key in ("precision", "recall", "f1"):
        assert scores[key] == pytest.approx(2 / 3)
    building = scores["per_class"]["building"]
    assert building == pytest.approx({"precision": 0.5, "recall": 0.5, "f1": 0.5, "iou": 1 / 3, "support": 2})
    assert scores["per_class"]["sky"] == pytest.approx({"precision": 1, "recall": 1, "f1": 1, "iou": 1, "support": 1})
    assert scores["per_class"]["door"] == {"precision": None, "recall": None, "f1": None, "iou": None, "support": 0}
    assert set(scores["per_class"]) == set(CLASS_NAMES[1:])


def test_scores_missed_and_spurious_classes():
    # building: 3 pixels, 2 found, 1 predicted "unlabeled"; a door predicted as vegetation.
    truth = np.array([B, B, B, D])
    pred = np.array([B, B, 0, V])
    scores = segmentation_scores(confusion_matrix(pred, truth))
    assert scores["accuracy"] == pytest.approx(0.5)
    per = scores["per_class"]
    assert per["building"] == pytest.approx({"precision": 1.0, "recall": 2 / 3, "f1": 0.8, "iou": 2 / 3, "support": 3})
    assert per["door"] == {"precision": None, "recall": 0.0, "f1": 0.0, "iou": 0.0, "support": 1}
    assert per["vegetation"] == {"precision": 0.0, "recall": None, "f1": 0.0, "iou": 0.0, "support": 0}
    assert scores["macro_classes"] == ["building", "door", "vegetation"]
    assert scores["precision"] == pytest.approx(1 / 3)   # (1 + 0 + 0) / 3
    assert scores["recall"] == pytest.approx(2 / 9)      # (2/3 + 0 + 0) / 3
    assert scores["f1"] == pytest.approx(0.8 / 3)


def test_scores_of_nothing_are_none_not_nan():
    scores = segmentation_scores(np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64))
    assert scores["accuracy"] is None and scores["f1"] is None and scores["precision"] is None
    assert all(v["f1"] is None and v["support"] == 0 for v in scores["per_class"].values())
    text = json.dumps(scores)  # plain JSON, no NaN anywhere
    assert "NaN" not in text


def test_scores_on_a_subset_of_classes():
    truth = np.array([B, B, S, S])
    pred = np.array([B, S, S, S])
    scores = segmentation_scores(confusion_matrix(pred, truth), classes=[S])
    assert list(scores["per_class"]) == ["sky"]
    assert scores["accuracy"] == pytest.approx(1.0)  # over sky's truth pixels only
    assert scores["per_class"]["sky"]["precision"] == pytest.approx(2 / 3)  # a building pixel called sky


def test_scores_values_are_plain_python():
    rng = np.random.default_rng(1)
    scores = segmentation_scores(confusion_matrix(rng.integers(0, 8, 500), rng.integers(0, 8, 500)))
    for value in (scores["accuracy"], scores["f1"], *(v["iou"] for v in scores["per_class"].values())):
        assert value is None or (type(value) is float and math.isfinite(value))
    assert all(type(v["support"]) is int for v in scores["per_class"].values())


def test_confusion_png_is_a_readable_picture(tmp_path):
    truth = np.array([B, B, B, D, S, S])
    pred = np.array([B, B, 0, V, S, B])
    path = tmp_path / "sub" / "confusion.png"
    save_confusion_png(confusion_matrix(pred, truth), path)
    image = cv2.imread(str(path))
    assert image is not None and image.ndim == 3
    assert 300 < image.shape[1] < 1200 and 300 < image.shape[0] < 1200
    # An "unlabeled" column appears when something was predicted unlabeled: the picture grows.
    plain = tmp_path / "plain.png"
    save_confusion_png(confusion_matrix(np.array([B, S]), np.array([B, S])), plain)
    assert cv2.imread(str(plain)).shape[1] < image.shape[1]
    empty = tmp_path / "empty.png"
    save_confusion_png(np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64), empty)
    assert cv2.imread(str(empty)) is not None
