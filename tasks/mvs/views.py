"""View selection for dense matching: which cameras pair up, and at what depths to look.

Per reference view, `select_neighbours` picks the cameras that share the most sparse points at
a useful triangulation angle, taking pairs whose rectification would tilt the reference
strongly (cameras moving forward/backward) only where no others are at hand;
`overlapping_views` lists the cameras fusion checks;
`view_points` and `depth_range` bound each view's depths by the sparse points it sees well.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.cameras import CameraSet


@dataclass(frozen=True)
class ViewSelection:
    """Which neighbours each depth map is matched against (see `select_neighbours`)."""
    n_neighbours: int = 3
    min_angle_deg: float = 2.0           # triangulation angle of shared sparse points
    max_angle_deg: float = 20.0
    ideal_angle_deg: float = 6.0         # angles below this count proportionally less
    max_tilt_deg: float = 40.0           # largest rectifying tilt of the reference's optical axis
    max_neighbour_tilt_deg: float = 70.0 # ... and of the neighbour's
    fallback_max_angle_deg: float = 40.0 # wider pairs, taken only where too few qualify


def tracks_by_camera(point_index, camera_index, n_cameras) -> list[np.ndarray]:
    point_index = np.asarray(point_index, dtype=np.int64)
    camera_index = np.asarray(camera_index, dtype=np.int64)
    return [np.unique(point_index[camera_index == c]) for c in range(n_cameras)]


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def rectifying_rotation(cameras: CameraSet, i: int, j: int) -> tuple[np.ndarray, float, float]:
    """World-to-rectified rotation with x along the baseline i -> j; tilts of both optical axes.

    The rectified optical axis is the reference's own axis made perpendicular to the baseline,
    which tilts the reference as little as possible (its canvas stays compact); the neighbour is
    resampled into the same frame, where both cameras see any point at the same depth and scale.
    """
    C = cameras.centers
    x = C[j] - C[i]
    x = x / np.linalg.norm(x)
    zi, zj = cameras.R[i][2], cameras.R[j][2]          # optical axes in world coordinates
    z = zi - np.dot(zi, x) * x
    if np.linalg.norm(z) < 1e-9:                        # baseline along the optical axis
        return np.eye(3), 90.0, 90.0
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    R_rect = np.stack([x, y, z])
    return R_rect, float(angle_deg(zi, z)), float(angle_deg(zj, z))


def rectifiable(tilt_i: float, tilt_j: float, selection: ViewSelection = ViewSelection()) -> bool:
    """Whether rectified stereo takes a pair whose rectification tilts the reference's optical
    axis by tilt_i and the neighbour's by tilt_j (degrees; `rectifying_rotation`): cameras moving
    mainly forward or backward do not, and are matched by plane sweep (`tasks.mvs.sweep`)."""
    return tilt_i <= selection.max_tilt_deg and tilt_j <= selection.max_neighbour_tilt_deg


def select_neighbours(cameras: CameraSet, sparse_xyz, point_index, camera_index,
                      selection: ViewSelection = ViewSelection(), min_shared_points: int = 8,
                      views: list[int] | None = None) -> list[list[int] | None]:
    """Neighbours of every camera of `views` (None: every camera), best first, by the sparse
    points they share with it; None for the cameras left out (each camera costs a pass over all
    the others: a block of views asks for its own).

    A candidate j of reference i scores the sum over their shared sparse points of
    min(angle / ideal_angle, 1), where angle is the triangulation angle at the point between the
    two projection centres; only points with min_angle_deg <= angle <= max_angle_deg count, and
    at least min_shared_points of them are needed. Where fewer than n_neighbours candidates
    qualify (sparse camera sets), the rest are filled with candidates whose points lie up to
    fallback_max_angle_deg, scored the same way. Candidates that rectified stereo cannot take
    (`rectifiable`: cameras moving mainly forward or backward) come last, by the same scores,
    only where the others are still too few: a street walked with a phone has no other pairs.
    Where the chosen all lie on one side of the reference (in its image plane) and a rectifiable
    candidate lies on the other, the last chosen gives way to the best of those: a surface that
    one side's views cannot see past an edge is seen from the other, and a fourth neighbour on the
    same side added little (docs/ARCHITECTURE.md, "Dense matching").
    Returns up to n_neighbours camera indices per camera (the names are `selection`'s fields).
    """
    n = len(cameras)
    xyz = np.asarray(sparse_xyz, dtype=np.float64).reshape(-1, 3)
    seen = tracks_by_camera(point_index, camera_index, n)
    C = cameras.centers
    sel = selection
    ideal = max(sel.ideal_angle_deg, 1e-9)
    result: list[list[int] | None] = [None] * n
    for i in (range(n) if views is None else views):
        primary, fallback, forward = [], [], []
        for j in range(n):
            if j == i or np.linalg.norm(C[j] - C[i]) < 1e-12:
                continue
            shared = np.intersect1d(seen[i], seen[j], assume_unique=True)
            if len(shared) < min_shared_points:
                continue
            _, tilt_i, tilt_j = rectifying_rotation(cameras, i, j)
            X = xyz[shared]
            angle = angle_deg(X - C[i], X - C[j])
            weight = np.minimum(angle / ideal, 1.0)
            ok = (angle >= sel.min_angle_deg) & (angle <= sel.max_angle_deg)
            wide = (angle >= sel.min_angle_deg) & (angle <= max(sel.fallback_max_angle_deg, sel.max_angle_deg))
            if not rectifiable(tilt_i, tilt_j, sel):
                if wide.sum() >= min_shared_points:
                    forward.append((float(weight[wide].sum()), j))
            elif ok.sum() >= min_shared_points:
                primary.append((float(weight[ok].sum()), j))
            elif wide.sum() >= min_shared_points:
                fallback.append((float(weight[wide].sum()), j))
        def best_first(tier):
            return [j for _, j in sorted(tier, key=lambda s: (-s[0], s[1]))]
        rectifiable_ranked = best_first(primary) + best_first(fallback)
        chosen = (rectifiable_ranked + best_first(forward))[:sel.n_neighbours]
        beside = [j for j in rectifiable_ranked if j not in chosen]
        if len(chosen) >= 2 and beside:
            side = _baseline_side(cameras, i, chosen[0])
            if all(_baseline_side(cameras, i, j) @ side > 0 for j in chosen):
                other = next((j for j in beside if _baseline_side(cameras, i, j) @ side < 0), None)
                if other is not None:
                    chosen[-1] = other
        result[i] = chosen
    return result


def _baseline_side(cameras: CameraSet, i: int, j: int) -> np.ndarray:
    """The unit direction, in camera i's image plane, from camera i towards camera j."""
    toward = (cameras.R[i] @ (cameras.centers[j] - cameras.centers[i]))[:2]
    return toward / max(float(np.linalg.norm(toward)), 1e-12)


def overlapping_views(n_cameras: int, point_index, camera_index, max_views: int = 20,
                      min_shared_points: int = 8) -> list[list[int]]:
    """Per camera, the cameras sharing at least min_shared_points sparse points, most first."""
    seen = tracks_by_camera(point_index, camera_index, n_cameras)
    result = []
    for i in range(n_cameras):
        shared = [(len(np.intersect1d(seen[i], seen[j], assume_unique=True)), j)
                  for j in range(n_cameras) if j != i]
        shared = sorted((s for s in shared if s[0] >= min_shared_points), key=lambda s: (-s[0], s[1]))
        result.append([j for _, j in shared[:max_views]])
    return result


def view_points(cameras: CameraSet, i: int, sparse_xyz, point_index, camera_index,
                min_angle_deg: float = 1.0) -> np.ndarray:
    """The sparse points (K, 3) that camera i sees and that are triangulated well enough.

    A point counts when it lies in front of camera i and its ray from camera i makes at least
    min_angle_deg with the ray from some other camera of its track: points at (near) infinity,
    such as features matched on clouds, would otherwise blow up the depth range.
    """
    xyz = np.asarray(sparse_xyz, dtype=np.float64).reshape(-1, 3)
    point_index = np.asarray(point_index, dtype=np.int64)
    camera_index = np.asarray(camera_index, dtype=np.int64)
    mine = np.unique(point_index[camera_index == i])
    if len(mine) == 0:
        return np.zeros((0, 3))
    C = cameras.centers
    in_mine = np.isin(point_index, mine) & (camera_index != i)
    p, c = point_index[in_mine], camera_index[in_mine]
    angle = angle_deg(xyz[p] - C[i], xyz[p] - C[c]) if len(p) else np.zeros(0)
    best = np.zeros(len(xyz))
    np.maximum.at(best, p, angle)
    _, z = cameras.project(i, xyz[mine])
    keep = mine[(z > 0) & (best[mine] >= min_angle_deg)]
    return xyz[keep]


def depth_range(cameras: CameraSet, i: int, sparse_xyz, point_index, camera_index,
                percentiles: tuple[float, float] = (1.0, 99.0), margin: float = 0.25,
                min_angle_deg: float = 1.0) -> tuple[float, float]:
    """Depth range (dmin, dmax) of camera i from the sparse points it sees.

    The given percentiles of the depths of `view_points` (points seen by i and triangulated with
    at least min_angle_deg), widened by `margin`: (dmin / (1 + margin), dmax * (1 + margin)).
    Raises ValueError when camera i sees no such point.
    """
    X = view_points(cameras, i, sparse_xyz, point_index, camera_index, min_angle_deg)
    if len(X) == 0:
        raise ValueError(f"camera {cameras.names[i]} sees no well-triangulated sparse point: "
                         "no depth range for MVS")
    _, z = cameras.project(i, X)
    lo, hi = np.percentile(z, percentiles)
    return float(lo / (1.0 + margin)), float(hi * (1.0 + margin))
