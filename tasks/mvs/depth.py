"""What every depth backend returns, and what any of them may use to finish a depth map.

Conventions: depth maps hold the z coordinate in the camera frame (0 = none); normal maps are
unit vectors in the camera frame, facing the camera (zeros where there is no depth).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from data.classes import NUM_CLASSES, UNLABELED, known_ids


@dataclass
class DepthResult:
    depth: np.ndarray                    # float32 HxW, camera z, 0 = none
    normals: np.ndarray                  # float32 HxWx3, camera frame, facing the camera
    stats: dict = field(default_factory=dict)
    # int16 HxW: for a depth that one stereo pair alone gave, that pair's other camera; -1 otherwise
    partner: np.ndarray | None = None


def refused_by_label(reference: np.ndarray, observations: list[tuple[np.ndarray, np.ndarray]],
                     refuse_ties: bool = True) -> list[np.ndarray]:
    """The label check: which of the other views' observations of the reference's items it refuses.

    `reference`: the reference view's class per item (a pixel, a point); `observations`: per other
    view, (items, class there), items unique within one view. An observation is refused where it
    and the reference are both labelled and differ, unless the other views outvote the reference:
    more observations share its class than share the reference's, the reference counting once
    (as many: refused with `refuse_ties`). A view whose map is wrong in a blob then loses its own
    observations there, not every other view's of the same surface too (bench/bench_noisy_labels.py
    measures what that keeps).
    """
    reference = known_ids(reference)
    votes = np.zeros((len(reference), NUM_CLASSES), np.uint16)
    votes[np.arange(len(reference)), reference] = 1
    observed = []
    for items, classes in observations:
        classes = known_ids(classes)
        votes[items, classes] += 1
        observed.append(classes)
    refused = []
    for (items, _), classes in zip(observations, observed):
        own, theirs = votes[items, reference[items]], votes[items, classes]
        reference_holds = theirs <= own if refuse_ties else theirs < own
        refused.append((reference[items] != UNLABELED) & (classes != UNLABELED) & (classes != reference[items])
                       & reference_holds)
    return refused


def normals_from_depth(depth: np.ndarray, rays: np.ndarray, window: int = 5) -> np.ndarray:
    """Camera-frame unit normals (HxWx3) from a depth map, facing the camera; zeros where none.

    The back-projected points are box-averaged over `window` pixels (valid ones only), then the
    normal is the cross product of central differences across the window.
    """
    H, W = depth.shape
    valid = (depth > 0).astype(np.float32)
    P = (rays * depth[..., None]).astype(np.float32)
    k = (window, window)
    wsum = cv2.boxFilter(valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    Ps = np.empty_like(P)
    for c in range(3):
        Ps[..., c] = cv2.boxFilter(P[..., c] * valid, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        Ps /= wsum[..., None]
    h = max(1, window // 2)
    du = np.zeros_like(Ps)
    dv = np.zeros_like(Ps)
    du[:, h:-h] = Ps[:, 2 * h:] - Ps[:, :-2 * h]
    dv[h:-h, :] = Ps[2 * h:, :] - Ps[:-2 * h, :]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm
    flip = np.sum(n * rays, axis=-1) > 0
    n[flip] *= -1
    # facing the camera where the neighbourhood is too sparse for differences
    fallback = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    n = np.where((~np.isfinite(n).all(axis=-1))[..., None], fallback, n)
    n[valid == 0] = 0
    return n.astype(np.float32)

