"""Pose errors of an estimated camera set against the truth: a robust similarity alignment of the
camera centres (`umeyama` in RANSAC over triples), then per-image rotation and position errors.

Pure functions of camera sets, shared by SfM's report (tasks.evaluate), the comparison and the
benches.
"""
from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from data.cameras import CameraSet


def _stem(name: str) -> str:
    return Path(name).stem

def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991). Returns (s, R, t)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle (deg) of rotation matrices (..., 3, 3)."""
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(axis, axis=-1) / 2   # atan2 stays precise near 0 and 180 deg
    return np.degrees(np.arctan2(sin, cos))


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt


def _align(ce, ct, Re, Rt, threshold, max_iterations, rng):
    """Robust similarity (s, R, t, inliers) mapping estimated centres ce onto true centres ct."""
    n = len(ce)
    spread = np.sqrt(((ct - ct.mean(0)) ** 2).sum(1).mean())

    def spans_a_plane(x):
        sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
        return sv[0] > 0 and sv[1] > 1e-3 * sv[0]

    if n < 3 or not (spans_a_plane(ce) and spans_a_plane(ct)):
        # too few or collinear centres: the rotation comes from the orientations
        # (world_t_from_world_e = Rt^T Re, chordal mean), scale and shift from the centres
        R = _project_so3(sum(rt.T @ re for re, rt in zip(Re, Rt)))
        xs, xd = ce - ce.mean(0), ct - ct.mean(0)
        denom = (xs ** 2).sum()
        s = float(((xs @ R.T) * xd).sum() / denom) if denom > 0 else 1.0
        t = ct.mean(0) - s * R @ ce.mean(0)
        return s, R, t, np.ones(n, bool)
    if threshold is None:
        threshold = 0.05 * spread
    return robust_similarity(ce, ct, threshold, max_iterations, rng)


def pose_errors(estimated: CameraSet, truth: CameraSet, threshold: float | None = None,
                max_iterations: int = 1000, seed: int = 0) -> dict:
    """Pose errors of estimated cameras against ground truth, matched by name (file stem).

    Estimated centres are aligned to the true ones by a similarity found with RANSAC over
    3-point Umeyama fits (every triple when there are few) and refined on its inliers
    (`threshold` in truth units; default 5 % of the true centres' RMS spread). With fewer than
    three (or collinear) centres the rotation comes from the orientations instead. Errors are then
    taken for every matched image: rotation error = angle of R_true R_est_aligned^T (deg), position
    error = |aligned centre - true centre| (truth units).
    Returns registered (truth images present in `estimated`), num_truth, aligned_inliers, scale,
    transform ((s, R, t): x_truth = s R x_est + t; absent when no image matched),
    per_image {name: {rotation_error_deg, position_error}}, and median/max of both (None when no
    image matched; position errors need at least two).
    """
    est_index = {_stem(n): i for i, n in enumerate(estimated.names)}
    truth_names = [_stem(n) for n in truth.names]
    common = [n for n in truth_names if n in est_index]
    result = {"registered": len(common), "num_truth": len(truth_names), "aligned_inliers": 0,
              "scale": None, "per_image": {}, "missing": [n for n in truth_names if n not in est_index],
              "rotation_error_deg_median": None, "rotation_error_deg_max": None,
              "position_error_median": None, "position_error_max": None}
    if not common:
        return result
    ie = np.array([est_index[n] for n in common])
    it = np.array([truth_names.index(n) for n in common])
    ce, ct = estimated.centers[ie], truth.centers[it]
    Re, Rt = estimated.R[ie], truth.R[it]
    s, R, t, inliers = _align(ce, ct, Re, Rt, threshold, max_iterations, np.random.default_rng(seed))
    # camera orientation in the truth frame: R_e_aligned = R_e R^T
    rot_err = _rotation_angle_deg(Rt @ np.transpose(Re @ R.T, (0, 2, 1)))
    pos_err = np.linalg.norm(s * ce @ R.T + t - ct, axis=1)
    has_positions = len(common) >= 2
    for k, name in enumerate(common):
        result["per_image"][name] = {"rotation_error_deg": float(rot_err[k]),
                                     "position_error": float(pos_err[k]) if has_positions else None}
    result.update({
        "aligned_inliers": int(inliers.sum()), "scale": float(s), "transform": (s, R, t),
        "rotation_error_deg_median": float(np.median(rot_err)),
        "rotation_error_deg_max": float(rot_err.max()),
        "position_error_median": float(np.median(pos_err)) if has_positions else None,
        "position_error_max": float(pos_err.max()) if has_positions else None,
    })
    return result


def robust_similarity(src: np.ndarray, dst: np.ndarray, threshold: float, max_iterations: int = 2000,
                      rng: np.random.Generator | None = None):
    """Similarity (s, R, t, inliers) with dst ~ s R src + t, robust to outliers: `umeyama` on every
    triple (a random `max_iterations` of them where there are more), the one with the most points
    within `threshold` kept, then refitted on its inliers until they settle."""
    rng = np.random.default_rng(0) if rng is None else rng
    ce, ct = np.asarray(src, float), np.asarray(dst, float)
    n = len(ce)
    if math.comb(n, 3) > max_iterations:  # never list every triple of a large survey
        samples = [tuple(rng.choice(n, 3, replace=False)) for _ in range(max_iterations)]
    else:
        samples = list(itertools.combinations(range(n), 3))
    best_inliers, best_score = None, (-1, np.inf)
    for sample in samples:
        idx = list(sample)
        s, R, t = umeyama(ce[idx], ct[idx])
        err = np.linalg.norm(s * ce @ R.T + t - ct, axis=1)
        inliers = err < threshold
        score = (int(inliers.sum()), float(np.minimum(err, threshold).sum()))
        if score[0] > best_score[0] or (score[0] == best_score[0] and score[1] < best_score[1]):
            best_inliers, best_score = inliers, score
    inliers = best_inliers
    if inliers.sum() < 3:
        inliers = np.ones(n, bool)
    for _ in range(10):  # local optimisation: refit on the inliers until they settle
        s, R, t = umeyama(ce[inliers], ct[inliers])
        err = np.linalg.norm(s * ce @ R.T + t - ct, axis=1)
        new = err < threshold
        if new.sum() < 3 or np.array_equal(new, inliers):
            break
        inliers = new
    return s, R, t, inliers
