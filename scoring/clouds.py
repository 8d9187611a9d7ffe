"""Scoring point clouds against a ground-truth surface: distances, accuracy, completeness, F-score.

The Tanks-and-Temples protocol: accuracy is the share of points within tau of the truth,
completeness the share of the truth within tau of the points, F their harmonic mean. Tau is a
share of the object's size (`object_size`: the diagonal of the box holding most of the object's
ground-truth points, not of the ground plane around it), at several values, so that errors the
size of a window recess show; and fixed metric values where the scene is metric.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from data.classes import CLASS_ID, CLASS_NAMES, NUM_CLASSES, UNLABELED

# The contract's `fscore`/`tau` are at 1 % of the object's size; stricter ones see recesses.
TAU_FRACTION = 0.01
TAU_FRACTIONS = (0.0025, 0.005, TAU_FRACTION)
METRIC_TAUS_M = (0.02, 0.05, 0.10, 0.20)
OBJECT_CLASSES = tuple(CLASS_ID[c] for c in ("building", "window", "door"))
_OBJECT_PERCENTILES = (1.0, 99.0)


def object_size(xyz: np.ndarray, labels: np.ndarray | None = None) -> float | None:
    """Diagonal of the box holding the 1st to 99th percentile of the object's points: those
    labelled building, window or door where labels say so, else all of them."""
    if labels is not None:
        on_object = np.isin(labels, OBJECT_CLASSES)
        if on_object.sum() >= 100:
            xyz = xyz[on_object]
    if len(xyz) < 2:
        return None
    lo, hi = np.percentile(xyz, _OBJECT_PERCENTILES, axis=0)
    return float(np.linalg.norm(hi - lo))


def neighbour_search(reference: np.ndarray):
    """A k-nearest-neighbour index over (non-empty) reference points, built once for any number of
    queries: `search(query, k)` -> distances (Q, k) float64 and indices (Q, k) int64."""
    tree = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(reference, np.float32)))
    tree.knn_index()

    def search(query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        indices, sq_dist = tree.knn_search(o3d.core.Tensor(np.asarray(query, np.float32)), k)
        return np.sqrt(sq_dist.numpy().astype(np.float64)), indices.numpy().astype(np.int64)

    return search


def nearest_distances(query: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each query point to its nearest reference point, and that point's index."""
    if len(reference) == 0 or len(query) == 0:
        return np.full(len(query), np.inf), np.full(len(query), -1, dtype=np.int64)
    distances, indices = neighbour_search(reference)(query, 1)
    return distances[:, 0], indices[:, 0]


def _scores(to_truth: np.ndarray, to_points: np.ndarray, tau: float) -> dict:
    accuracy = float(np.mean(to_truth <= tau)) if len(to_truth) else 0.0
    completeness = float(np.mean(to_points <= tau)) if len(to_points) else 0.0
    fscore = 2 * accuracy * completeness / (accuracy + completeness) if accuracy + completeness else 0.0
    return {"accuracy": accuracy, "completeness": completeness, "fscore": fscore, "tau": tau}


def cloud_scores(points: np.ndarray, truth: np.ndarray, tau: float, scored: np.ndarray | None = None) -> dict:
    """Accuracy (share of points within tau of the truth), completeness (share of the truth within
    tau of the points) and their harmonic mean, the F-score of the Tanks-and-Temples protocol.
    `scored` (bool per point) limits accuracy to the evaluation volume; completeness uses all."""
    if len(points) == 0:
        return _scores(np.zeros(0), np.full(len(truth), np.inf), tau)
    scored_points = points if scored is None else points[scored]
    return _scores(nearest_distances(scored_points, truth)[0], nearest_distances(truth, points)[0], tau)


def scores_at_taus(points: np.ndarray, truth: np.ndarray, taus, box=None, truth_labels: np.ndarray | None = None,
                   per_class_tau: float | None = None) -> list[dict]:
    """`cloud_scores` at each tau from one nearest-neighbour pass each way; with `box` (min, max),
    accuracy counts the points inside the box grown by that tau (the evaluation volume). With
    `truth_labels`, the score at `per_class_tau` also has `per_class` (`per_class_scores`) from
    the same pass."""
    to_truth, nearest = nearest_distances(points, truth) if len(points) else (np.zeros(0), np.zeros(0, np.int64))
    to_points = nearest_distances(truth, points)[0] if len(points) else np.full(len(truth), np.inf)
    out = []
    for tau in taus:
        scored = np.ones(len(points), bool) if box is None else inside_box(points, box[0], box[1], tau)
        score = _scores(to_truth[scored], to_points, float(tau))
        if truth_labels is not None and tau == per_class_tau:
            score["per_class"] = per_class_scores(to_truth[scored], truth_labels[nearest[scored]], to_points,
                                                  truth_labels, float(tau))
        out.append(score)
    return out


def per_class_scores(to_truth: np.ndarray, nearest_class: np.ndarray, to_points: np.ndarray,
                     truth_labels: np.ndarray, tau: float) -> dict:
    """Accuracy and completeness per ground-truth class: completeness over the truth points of a
    class, accuracy over the points whose nearest truth point has that class (so it says where
    the wrong points sit); classes absent from the truth are left out."""
    out = {}
    for c in np.unique(truth_labels):
        if c == UNLABELED or c >= NUM_CLASSES:
            continue
        mine = nearest_class == c
        score = _scores(to_truth[mine], to_points[truth_labels == c], tau)
        if not mine.any():   # no point to be accurate: not 0
            score["accuracy"] = score["fscore"] = None
        out[CLASS_NAMES[c]] = {**{k: score[k] for k in ("accuracy", "completeness", "fscore")},
                               "points": int(mine.sum()), "truth_points": int((truth_labels == c).sum())}
    return out


def label_confusion(points: np.ndarray, labels: np.ndarray, truth: np.ndarray, truth_labels: np.ndarray,
                    tau: float, truth_subset: np.ndarray | None = None) -> np.ndarray | None:
    """(C, C) counts of labelled points by the nearest ground-truth point's class (rows) and their
    own (columns); points farther than tau from any ground truth (nothing to compare with) are
    left out, and with `truth_subset` (bool per ground-truth point) those whose nearest ground
    truth is outside it. None when no labelled point is near the truth."""
    labelled = labels != UNLABELED
    if not labelled.any() or len(truth) == 0:
        return None
    distance, nearest = nearest_distances(points[labelled], truth)
    return confusion_near_truth(labels[labelled], distance, nearest, truth_labels, tau, truth_subset)


def confusion_near_truth(labels: np.ndarray, distance: np.ndarray, nearest: np.ndarray, truth_labels: np.ndarray,
                         tau: float, truth_subset: np.ndarray | None = None) -> np.ndarray | None:
    """`label_confusion` from each point's distance to its nearest ground-truth point and that
    point's index (`nearest_distances`), so that several labellings of one cloud share one search."""
    near = (labels != UNLABELED) & (distance <= tau)
    if truth_subset is not None:
        near &= truth_subset[nearest]
    if not near.any():
        return None
    confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    np.add.at(confusion, (truth_labels[nearest[near]].astype(np.int64), labels[near].astype(np.int64)), 1)
    return confusion


def class_borders(truth: np.ndarray, truth_labels: np.ndarray, radius: float) -> np.ndarray:
    """Which ground-truth points lie at a class border: a point of another class within `radius`
    (where labels would bleed if they bled)."""
    borders = np.zeros(len(truth), bool)
    for label in np.unique(truth_labels):
        own = truth_labels == label
        if own.all():
            break
        borders[own] = nearest_distances(truth[own], truth[~own])[0] <= radius
    return borders


def inside_box(points: np.ndarray, bbox_min, bbox_max, margin: float = 0.0) -> np.ndarray:
    """Which points lie in the scene's box grown by margin."""
    lo, hi = np.asarray(bbox_min) - margin, np.asarray(bbox_max) + margin
    return np.all((points >= lo) & (points <= hi), axis=1)
