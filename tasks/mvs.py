"""MVS stage, pure core: a dense point cloud on the CPU from registered cameras.

1. Neighbours (`select_neighbours`): per reference view, the cameras that share the most sparse
   points at a useful triangulation angle (2-20 degrees, ideal 6 or more), leaving out pairs
   whose rectification would tilt the reference strongly (cameras moving forward/backward).
2. Depth maps (`compute_depth_map`): each (reference, neighbour) pair is rectified with a
   rectification built here, not `cv2.stereoRectify` (which can rotate by 30-50 degrees or flip
   the focal length when a camera also moves forward): one rotation for both cameras whose x
   axis is the baseline from the reference to the neighbour and whose z axis is the reference's
   own optical axis made perpendicular to it. Disparities are then always positive (a
   neighbour on the left gives an upside-down canvas instead of negative disparities), and the
   canvas is padded on the left by the number of disparities, where SGBM leaves columns
   invalid. The disparity window comes from the sparse points the reference sees (pair-specific
   percentiles, widened); a pair that needs more than `max_disparities` is rectified at a
   smaller focal length. `cv2.StereoSGBM` disparities are refined to sub-pixel by Gauss-Newton
   steps (SGBM's own sub-pixel values lock onto integers), sampled back at every original
   reference pixel (through the distortion model) and turned into depth in the reference camera:
   rectified depth f*B/D divided by the z component of the rectified ray R1*K^-1*(u, v, 1).
   Pair depths are kept where the pairs agree.
3. Fusion (`fuse_depth_maps`): every depth pixel is reprojected into the other views and kept
   when at least `min_views` views (itself included) hold a consistent depth; the consistent
   observations are averaged into one point and consumed, so a surface seen by many views is
   not repeated once per view. `fuse_depth_maps_colmap` runs `pycolmap.stereo_fusion` on the
   same maps instead (measured: less complete, see MVSParams.fusion).

Masks (True = excluded) and labels act after matching: disparity is computed on the whole
image, then a depth estimate is dropped when its reference pixel or its matched neighbour pixel
is masked (counted as removed by mask), or, with `label_check` (see MVSParams for what it buys
and costs), when the class at the reference pixel and the class at the matched neighbour pixel
are both labelled and differ (counted as rejected by label).

Conventions: cameras are `data.cameras.CameraSet` (COLMAP pixel convention, top-left pixel
centre at (0.5, 0.5), OpenCV distortion). Depth maps hold the z coordinate in the camera frame
(0 = none); normal maps are unit vectors in the camera frame, facing the camera.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import luigi
import numpy as np
from luigi.util import inherits

from data.cameras import CameraSet, image_rays, pixel_rays
from data.classes import UNLABELED
from data.io import read_json, write_json
from data.ply import write_ply
from tasks.base import Stage
from tasks.params import at_least, checked
from tasks.ingest import Ingest, IngestedImages
from tasks.mask import Mask, MaskSet
from tasks.segment import Segment, SegmentedImages
from tasks.sfm import SfM, SparseModel

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class MVSParams:
    """Parameters of dense matching and fusion.

    Defaults measured on the synthetic scene (12 views, 960x720, sky masked, exact cameras):
    F-score 0.84 at tau = 1 % of the scene (accuracy 0.998, completeness 0.73), 0.3 % of the
    points outside the scene box (all on the road in front of it, none in the sky), ~20-30 s on
    2 cores. Where more ground matters more than points outside the box:
    min_consistent_pairs=1, min_views=3 (F 0.90, 1.7 % outside); sgbm_mode=MODE_SGBM_3WAY is
    about twice as fast (F 0.86, 2.2 % outside). fusion="colmap": F 0.81.
    """
    # neighbour selection
    n_neighbours: int = 2
    min_angle_deg: float = 2.0           # triangulation angle of shared sparse points
    max_angle_deg: float = 20.0
    ideal_angle_deg: float = 6.0         # angles below this count proportionally less
    max_tilt_deg: float = 40.0           # largest rectifying tilt of the reference's optical axis
    max_neighbour_tilt_deg: float = 70.0 # ... and of the neighbour's
    fallback_max_angle_deg: float = 40.0 # wider pairs, taken only where too few qualify
    # resolution
    max_image_size: int = 1024           # stereo runs on images downscaled to this longest side (0: as given)
    # SGBM
    block_size: int = 5
    p1_factor: int = 8                   # P1 = p1_factor * block_size**2 (per channel)
    p2_factor: int = 32
    uniqueness_ratio: int = 10
    disp12_max_diff: int = 1             # left-right check, px
    speckle_window: int = 100
    speckle_range: int = 2
    sgbm_mode: int = cv2.StereoSGBM_MODE_SGBM
    subpixel_iterations: int = 3         # Gauss-Newton refinement of SGBM's disparities (0: off)
    subpixel_window: int = 7
    # disparity range policy: from the sparse depth range (percentiles, widened by depth_margin),
    # rounded up to a multiple of 16, at most max_disparities
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    min_sparse_angle_deg: float = 1.0    # sparse points triangulated at a smaller angle are ignored
    depth_margin: float = 0.25
    max_disparities: int = 256
    min_pair_scale: float = 0.5          # a pair needing more disparities is rectified smaller, down to this
    vertical_stretch: float = 1.0        # rectified rows per original row (>1 helps grazing ground)
    # depth map filtering
    pair_depth_tol: float = 0.01         # relative depth agreement between neighbour pairs
    min_consistent_pairs: int = 2        # pairs that must agree (capped at the pairs available)
    min_tri_angle_deg: float = 1.0       # per-pixel triangulation angle floor
    # Measured on training seed 7: with the shipped model the checks keep the dense labels right
    # (accuracy 0.915 against 0.892 without) for 1 % of completeness (0.618 against 0.625); with
    # its ground-truth labels they change nothing (F 0.770 both); with label maps 30 % wrong they
    # cost 28 % of the completeness (0.455 against 0.650): turn them off for noisy labels.
    label_check: bool = True
    clip_depth_range: bool = True        # drop depths outside the view's sparse depth range
    neighbour_mask_check: bool = True    # also drop depths whose match lands in the neighbour's mask
    # fusion
    fusion: str = "own"                  # "own" (fuse_depth_maps) or "colmap" (pycolmap.stereo_fusion)
    fusion_depth_tol: float = 0.01       # relative depth consistency when reprojecting
    fusion_normal_deg: float = 0.0       # max normal disagreement in fusion (0: not checked)
    min_views: int = 2                   # views (the source included) that must agree
    fusion_label_check: bool = True      # labelled views with another class do not support a point
    fusion_stride: int = 1               # take every k-th pixel of each depth map as a source
    fusion_max_views: int = 20           # views checked per source view (those sharing most sparse points)
    normal_window: int = 5


@dataclass
class DepthResult:
    depth: np.ndarray                    # float32 HxW, camera z, 0 = none
    normals: np.ndarray                  # float32 HxWx3, camera frame, facing the camera
    stats: dict = field(default_factory=dict)


@dataclass
class DenseCloud:
    xyz: np.ndarray                      # float32 (N, 3) world
    rgb: np.ndarray                      # uint8 (N, 3)
    normals: np.ndarray                  # float32 (N, 3) world
    stats: dict = field(default_factory=dict)
    support: np.ndarray | None = None    # uint16 (N,) views that agreed on each point

    def __len__(self) -> int:
        return len(self.xyz)


# --------------------------------------------------------------------------- geometry helpers

def _tracks_by_camera(point_index, camera_index, n_cameras) -> list[np.ndarray]:
    point_index = np.asarray(point_index, dtype=np.int64)
    camera_index = np.asarray(camera_index, dtype=np.int64)
    return [np.unique(point_index[camera_index == c]) for c in range(n_cameras)]


def _border_uv(width: int, height: int, n: int = 16) -> np.ndarray:
    s = np.linspace(0, 1, n)
    top = np.stack([s * width, np.zeros(n)], 1)
    bottom = np.stack([s * width, np.full(n, height)], 1)
    left = np.stack([np.zeros(n), s * height], 1)
    right = np.stack([np.full(n, width), s * height], 1)
    return np.concatenate([top, bottom, left, right])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def _rectifying_rotation(cameras: CameraSet, i: int, j: int) -> tuple[np.ndarray, float, float]:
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
    return R_rect, float(_angle_deg(zi, z)), float(_angle_deg(zj, z))


# --------------------------------------------------------------------------- neighbours, ranges

def select_neighbours(cameras: CameraSet, sparse_xyz, point_index, camera_index, n_neighbours: int = 2,
                      min_angle_deg: float = 2.0, max_angle_deg: float = 20.0,
                      ideal_angle_deg: float = 6.0, max_tilt_deg: float = 40.0,
                      max_neighbour_tilt_deg: float = 70.0, fallback_max_angle_deg: float = 40.0,
                      min_shared_points: int = 8) -> list[list[int]]:
    """Neighbours of every camera, best first, by the sparse points they share with it.

    A candidate j of reference i scores the sum over their shared sparse points of
    min(angle / ideal_angle, 1), where angle is the triangulation angle at the point between the
    two projection centres; only points with min_angle_deg <= angle <= max_angle_deg count, and
    at least min_shared_points of them are needed. Where fewer than n_neighbours candidates
    qualify (sparse camera sets), the rest are filled with candidates whose points lie up to
    fallback_max_angle_deg, scored the same way. Candidates whose rectification would tilt the
    reference's optical axis by more than max_tilt_deg, or the neighbour's by more than
    max_neighbour_tilt_deg (cameras moving mainly forward or backward), are left out.
    Returns up to n_neighbours camera indices per camera.
    """
    n = len(cameras)
    xyz = np.asarray(sparse_xyz, dtype=np.float64).reshape(-1, 3)
    seen = _tracks_by_camera(point_index, camera_index, n)
    C = cameras.centers
    ideal = max(ideal_angle_deg, 1e-9)
    result: list[list[int]] = []
    for i in range(n):
        primary, fallback = [], []
        for j in range(n):
            if j == i or np.linalg.norm(C[j] - C[i]) < 1e-12:
                continue
            shared = np.intersect1d(seen[i], seen[j], assume_unique=True)
            if len(shared) < min_shared_points:
                continue
            _, tilt_i, tilt_j = _rectifying_rotation(cameras, i, j)
            if tilt_i > max_tilt_deg or tilt_j > max_neighbour_tilt_deg:
                continue
            X = xyz[shared]
            angle = _angle_deg(X - C[i], X - C[j])
            weight = np.minimum(angle / ideal, 1.0)
            ok = (angle >= min_angle_deg) & (angle <= max_angle_deg)
            wide = (angle >= min_angle_deg) & (angle <= max(fallback_max_angle_deg, max_angle_deg))
            if ok.sum() >= min_shared_points:
                primary.append((float(weight[ok].sum()), j))
            elif wide.sum() >= min_shared_points:
                fallback.append((float(weight[wide].sum()), j))
        primary.sort(key=lambda s: (-s[0], s[1]))
        fallback.sort(key=lambda s: (-s[0], s[1]))
        result.append([j for _, j in (primary + fallback)[:n_neighbours]])
    return result


def overlapping_views(n_cameras: int, point_index, camera_index, max_views: int = 20,
                      min_shared_points: int = 8) -> list[list[int]]:
    """Per camera, the cameras sharing at least min_shared_points sparse points, most first."""
    seen = _tracks_by_camera(point_index, camera_index, n_cameras)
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
    angle = _angle_deg(xyz[p] - C[i], xyz[p] - C[c]) if len(p) else np.zeros(0)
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


# --------------------------------------------------------------------------- depth maps

def _sgbm(params: MVSParams, num_disparities: int, channels: int) -> cv2.StereoSGBM:
    b = params.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=b,
        P1=params.p1_factor * channels * b * b, P2=params.p2_factor * channels * b * b,
        disp12MaxDiff=params.disp12_max_diff, uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=params.speckle_window, speckleRange=params.speckle_range,
        mode=params.sgbm_mode)


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _pair_depth(i: int, j: int, cameras: CameraSet, images, rays_i: np.ndarray,
                drange: tuple[float, float] | None, points: np.ndarray | None,
                params: MVSParams) -> tuple[np.ndarray | None, dict]:
    """Depth in camera i (HxW float32, NaN = none) from the rectified pair (i, j); None if skipped."""
    H, W = rays_i.shape[:2]
    R_rect, tilt_i, tilt_j = _rectifying_rotation(cameras, i, j)
    R1 = R_rect @ cameras.R[i].T                       # camera i -> rectified
    R2 = R_rect @ cameras.R[j].T
    B = float(np.linalg.norm(cameras.centers[j] - cameras.centers[i]))
    f = float(0.5 * (cameras.K[i][0, 0] + cameras.K[i][1, 1]))
    info = {"neighbour": j, "tilt_deg": (tilt_i, tilt_j)}

    # Disparity range D = f B / z_rect: from the sparse points the reference sees (percentiles,
    # widened by depth_margin), else from the depth range at sample rays over the image.
    gu, gv = np.meshgrid(np.linspace(0, W, 7), np.linspace(0, H, 7))
    q = pixel_rays(cameras, i, np.stack([gu.ravel(), gv.ravel()], 1)) @ R1.T
    if np.any(q[:, 2] <= 1e-6):
        info["skipped"] = "reference image reaches behind the rectified camera"
        return None, info
    if points is not None and len(points) >= 10:
        z_rect = (points - cameras.centers[i]) @ R_rect[2]
        D = f * B / z_rect[z_rect > 0]
        lo, hi = np.percentile(D, params.depth_percentiles)
        D_lo, D_hi = float(lo / (1.0 + params.depth_margin)), float(hi * (1.0 + params.depth_margin))
    else:
        dmin, dmax = drange
        D_lo = float(np.min(f * B / (dmax * q[:, 2])))
        D_hi = float(np.max(f * B / (dmin * q[:, 2])))
    info["disparity_range"] = (D_lo, D_hi)
    # Too wide a range: rectify at a smaller focal length (down to min_pair_scale), then clamp
    # the window around the middle of the range.
    scale = 1.0
    if D_hi - D_lo + 2.0 > params.max_disparities:
        scale = max(params.min_pair_scale, (params.max_disparities - 2.0) / (D_hi - D_lo + 2.0))
        f, D_lo, D_hi = f * scale, D_lo * scale, D_hi * scale
        if D_hi - D_lo + 2.0 > params.max_disparities:
            info["disparities_clamped"] = D_hi - D_lo
            excess = D_hi - D_lo + 2.0 - params.max_disparities
            D_lo, D_hi = D_lo + excess / 2, D_hi - excess / 2
    info["scale"] = scale
    num = max(16, int(math.ceil((D_hi - D_lo + 2.0) / 16.0) * 16))
    offset = 1.0 - D_lo                                 # SGBM disparity d = D + offset, d >= 1
    pad = num + params.block_size                       # SGBM leaves the first num columns invalid

    # Rectified canvas of the reference image.
    border = pixel_rays(cameras, i, _border_uv(W, H)) @ R1.T
    if np.any(border[:, 2] <= 1e-6):
        info["skipped"] = "reference border behind the rectified camera"
        return None, info
    fy = f * params.vertical_stretch                    # rows may be stretched: slanted ground
    bx, by = f * border[:, 0] / border[:, 2], fy * border[:, 1] / border[:, 2]
    # keep the canvas bounded (at most twice the image size along either axis)
    xmin, xmax = max(bx.min(), -2.0 * W * scale), min(bx.max(), 2.0 * W * scale)
    ymin = max(by.min(), -2.0 * H * scale * params.vertical_stretch)
    ymax = min(by.max(), 2.0 * H * scale * params.vertical_stretch)

    cx1 = -xmin + pad
    cy = -ymin
    cx2 = cx1 - offset
    width = int(math.ceil(xmax - xmin)) + pad
    height = int(math.ceil(ymax - ymin))
    K1 = np.array([[f, 0, cx1 - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])     # OpenCV pixel centres
    K2 = np.array([[f, 0, cx2 - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    m1x, m1y = cv2.initUndistortRectifyMap(cameras.K_opencv(i), cameras.dist[i], R1, K1, (width, height),
                                           cv2.CV_32FC1)
    m2x, m2y = cv2.initUndistortRectifyMap(cameras.K_opencv(j), cameras.dist[j], R2, K2, (width, height),
                                           cv2.CV_32FC1)
    g1, g2 = _gray(images[i]), _gray(images[j])
    if scale < 0.8:                                     # anti-alias before resampling smaller
        sigma = 0.5 * math.sqrt(1.0 / scale ** 2 - 1.0)
        g1 = cv2.GaussianBlur(g1, (0, 0), sigma)
        g2 = cv2.GaussianBlur(g2, (0, 0), sigma)
    left = cv2.remap(g1, m1x, m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    right = cv2.remap(g2, m2x, m2y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    t0 = time.perf_counter()
    raw = _sgbm(params, num, 1).compute(left, right)
    info["sgbm_s"] = time.perf_counter() - t0
    info["num_disparities"] = num
    info["canvas"] = (width, height)
    disp = raw.astype(np.float32) / 16.0
    disp[raw <= 0] = np.nan
    if params.subpixel_iterations > 0:
        t0 = time.perf_counter()
        disp = refine_disparity(left, right, disp, params.subpixel_window, params.subpixel_iterations)
        info["refine_s"] = time.perf_counter() - t0

    # Sample at every original reference pixel.
    q = rays_i @ R1.T                                    # (H, W, 3)
    qz = q[..., 2]
    ur = (f * q[..., 0] / qz + cx1 - 0.5).astype(np.float32)
    vr = (fy * q[..., 1] / qz + cy - 0.5).astype(np.float32)
    d_lin = cv2.remap(disp, ur, vr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    d_near = cv2.remap(disp, ur, vr, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    d = np.where(np.abs(d_lin - d_near) <= 1.0, d_lin, d_near)   # NaN where the linear sample touched none
    D = d - offset
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = (f * B / D) / qz
    depth[~(D > 0) | ~(qz > 0)] = np.nan
    # triangulation angle floor: angle at the point between the two centres
    if params.min_tri_angle_deg > 0:
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(depth)
            Xc = rays_i * depth[..., None]                     # in camera i
            to_i = -Xc
            Cj_in_i = cameras.R[i] @ (cameras.centers[j] - cameras.centers[i])
            to_j = Cj_in_i[None, None, :] - Xc
            ang = np.full((H, W), np.nan)
            ang[ok] = _angle_deg(to_i[ok], to_j[ok])
            depth[ok & (ang < params.min_tri_angle_deg)] = np.nan
    return depth.astype(np.float32), info


def refine_disparity(left: np.ndarray, right: np.ndarray, disp: np.ndarray, window: int = 7,
                     iterations: int = 3, highpass: int = 7) -> np.ndarray:
    """Sub-pixel disparity by Gauss-Newton steps on the windowed squared difference.

    SGBM's parabola fit locks disparities towards integers (a quarter-pixel shift is reported as
    0.06 px, three quarters as 1.0), a bias of up to 1 % of depth at 30 px of disparity. Here,
    with both rectified images high-passed (minus their local mean), each step moves d to
    minimise sum_window (L(x) - R(x - d))^2. Pixels that move more than a pixel from SGBM's value
    are dropped (NaN), as are those without gradient.
    """
    L = left.astype(np.float32)
    R = right.astype(np.float32)
    L -= cv2.blur(L, (highpass, highpass))
    R -= cv2.blur(R, (highpass, highpass))
    gR = np.zeros_like(R)
    gR[:, 1:-1] = 0.5 * (R[:, 2:] - R[:, :-2])
    H, W = L.shape
    xs = np.broadcast_to(np.arange(W, dtype=np.float32)[None, :], (H, W))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W)))
    valid = np.isfinite(disp)
    d0 = np.where(valid, disp, 0).astype(np.float32)
    d = d0.copy()
    k = (window, window)
    den = None
    for _ in range(iterations):
        mx = xs - d
        Rw = cv2.remap(R, mx, ys, cv2.INTER_LINEAR)
        gw = cv2.remap(gR, mx, ys, cv2.INTER_LINEAR)
        num = cv2.boxFilter((L - Rw) * gw, -1, k, normalize=False)
        den = cv2.boxFilter(gw * gw, -1, k, normalize=False)
        d -= np.clip(num / np.maximum(den, 1e-6), -0.5, 0.5)   # d(residual)/dd = +R'(x - d)
    ok = valid & (np.abs(d - d0) <= 1.0) & (den > 1e-3)
    return np.where(ok, d, np.nan).astype(np.float32)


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


def compute_depth_map(i: int, neighbours: list[int], cameras: CameraSet, images, masks, labels,
                      params: MVSParams = MVSParams(), depth_range_i: tuple[float, float] | None = None,
                      sparse=None) -> DepthResult:
    """Depth and normal maps of camera i from rectified SGBM against each neighbour.

    Each pair's disparity range comes from the sparse points camera i sees (`sparse = (xyz,
    point_index, camera_index)`, see `view_points`): percentiles of their rectified disparities,
    widened by depth_margin. Without sparse points, `depth_range_i` = (dmin, dmax) is applied at
    sample rays over the whole image (wider). Each pair's disparity is computed on the whole image
    and converted to depth in camera i; then, per pair, estimates are dropped in this order:
    the reference pixel is masked (removed by mask); the matched point falls outside the
    neighbour's image; the matched neighbour pixel is masked (neighbour_mask_check; removed by
    mask); the class at the reference pixel and the class at the matched neighbour pixel are both
    labelled and differ (label_check); the depth lies outside the view's sparse depth range
    (clip_depth_range). Of the remaining per-pair depths, a pixel keeps the mean of those within
    pair_depth_tol of their median when at least min(min_consistent_pairs, pairs computed) agree.

    stats: pairs; valid (per-pair depth estimates at reference pixels, before any of the drops
    above, i.e. disparity computed on the whole image); removed_by_mask =
    removed_by_mask_reference + removed_by_mask_neighbour; removed_by_mask_pct = 100 *
    removed_by_mask / valid; rejected_outside; rejected_by_label; rejected_by_range;
    rejected_by_agreement (pixels with estimates whose pairs do not agree); depth_pixels (kept);
    masked_pixels; depth_range; seconds; pair_info (per pair: tilt, disparity window, scale,
    SGBM seconds).
    """
    t0 = time.perf_counter()
    H, W = images[i].shape[:2]
    mask_i = masks[i] if masks is not None else None
    label_i = labels[i] if labels is not None else None
    points = None
    if sparse is not None:
        points = view_points(cameras, i, *sparse, min_angle_deg=params.min_sparse_angle_deg)
        if depth_range_i is None and len(points):
            _, z = cameras.project(i, points)
            lo, hi = np.percentile(z, params.depth_percentiles)
            depth_range_i = (float(lo / (1 + params.depth_margin)), float(hi * (1 + params.depth_margin)))
    if depth_range_i is None and (points is None or len(points) < 10):
        raise ValueError(f"compute_depth_map: camera {cameras.names[i]} needs depth_range_i or sparse="
                         "(xyz, point_index, camera_index) with points it sees")
    rays = image_rays(cameras, i, H, W)
    stats = {"pairs": 0, "valid": 0, "removed_by_mask": 0, "removed_by_mask_reference": 0,
             "removed_by_mask_neighbour": 0, "rejected_outside": 0, "rejected_by_label": 0,
             "rejected_by_range": 0,
             "rejected_by_agreement": 0,
             "depth_pixels": 0, "masked_pixels": int(mask_i.sum()) if mask_i is not None else 0,
             "depth_range": None if depth_range_i is None else tuple(depth_range_i), "pair_info": []}
    estimates = []
    for j in neighbours:
        depth, info = _pair_depth(i, j, cameras, images, rays, depth_range_i, points, params)
        stats["pair_info"].append(info)
        if depth is None:
            continue
        stats["pairs"] += 1
        ok = np.isfinite(depth)
        stats["valid"] += int(ok.sum())
        # matched pixel in the neighbour: project the 3D point
        idx = np.flatnonzero(ok)
        Xc = rays.reshape(-1, 3)[idx] * depth.reshape(-1)[idx, None]
        Xw = (Xc - cameras.t[i]) @ cameras.R[i]               # R^T (Xc - t)
        uv, z = cameras.project(j, Xw)
        cj = np.floor(uv[:, 0]).astype(np.int64)
        rj = np.floor(uv[:, 1]).astype(np.int64)
        Hj, Wj = images[j].shape[:2]
        inside = (z > 0) & (cj >= 0) & (cj < Wj) & (rj >= 0) & (rj < Hj)
        cj, rj = np.clip(cj, 0, Wj - 1), np.clip(rj, 0, Hj - 1)
        drop = np.zeros(len(idx), dtype=bool)
        if mask_i is not None:
            drop = mask_i.reshape(-1)[idx].copy()
            stats["removed_by_mask_reference"] += int(drop.sum())
        outside = ~inside & ~drop                            # matched outside the neighbour's image
        stats["rejected_outside"] += int(outside.sum())
        drop |= outside
        if params.neighbour_mask_check and masks is not None and masks[j] is not None:
            m_nb = masks[j][rj, cj] & ~drop
            stats["removed_by_mask_neighbour"] += int(m_nb.sum())
            drop |= m_nb
        stats["removed_by_mask"] = stats["removed_by_mask_reference"] + stats["removed_by_mask_neighbour"]
        if params.label_check and label_i is not None and labels[j] is not None:
            li = label_i.reshape(-1)[idx]
            lj = labels[j][rj, cj]
            bad = (li != UNLABELED) & (lj != UNLABELED) & (li != lj) & ~drop
            stats["rejected_by_label"] += int(bad.sum())
            drop |= bad
        if params.clip_depth_range and depth_range_i is not None:
            dz = depth.reshape(-1)[idx]
            out_of_range = ((dz < depth_range_i[0]) | (dz > depth_range_i[1])) & ~drop
            stats["rejected_by_range"] += int(out_of_range.sum())
            drop |= out_of_range
        flat = depth.reshape(-1)
        flat[idx[drop]] = np.nan
        estimates.append(depth)

    out = np.zeros((H, W), dtype=np.float32)
    if estimates:
        stack = np.stack(estimates)                          # (P, H, W) NaN = none
        n_est = np.sum(np.isfinite(stack), axis=0)
        any_est = n_est > 0
        sub = stack[:, any_est]
        with np.errstate(invalid="ignore"):
            if len(estimates) == 1:
                med = sub[0]
            elif len(estimates) == 2:
                med = np.nanmean(sub, axis=0)
            else:
                med = np.nanmedian(sub, axis=0)
            agree = np.abs(sub - med[None]) <= params.pair_depth_tol * med[None]
        n_agree = agree.sum(axis=0)
        need = max(1, min(params.min_consistent_pairs, len(estimates)))
        keep = n_agree >= need
        mean = np.where(agree, sub, 0).sum(axis=0) / np.maximum(n_agree, 1)
        vals = np.where(keep, mean, 0).astype(np.float32)
        out[any_est] = vals
        stats["rejected_by_agreement"] = int((~keep).sum())
    if mask_i is not None:
        out[mask_i] = 0                                      # nothing survives in masked pixels
    stats["depth_pixels"] = int((out > 0).sum())
    stats["removed_by_mask_pct"] = 100.0 * stats["removed_by_mask"] / max(stats["valid"], 1)
    normals = normals_from_depth(out, rays, params.normal_window)
    stats["seconds"] = time.perf_counter() - t0
    return DepthResult(out, normals, stats)


# --------------------------------------------------------------------------- fusion

def fuse_depth_maps(cameras: CameraSet, depths, normals, images, labels=None,
                    params: MVSParams = MVSParams(), candidates: list[list[int]] | None = None) -> DenseCloud:
    """Merge depth maps into one cloud by multi-view consistency.

    Views are visited in order; each not-yet-consumed depth pixel of a view (every
    fusion_stride-th pixel) is back-projected and reprojected into every other view. A view
    supports it when the depth it holds at the reprojected pixel is within fusion_depth_tol
    (relative) of the reprojected depth (and, with fusion_label_check, its label there agrees
    when both are labelled; with fusion_normal_deg > 0, its normal agrees). A point is kept when
    1 + supporting views >= min_views; its position, colour and normal are the means over the
    source and supporting observations, and the supporting pixels are consumed so that they do
    not start points of their own. `candidates[i]` limits the views checked for view i (all
    others when None; `overlapping_views` gives those that share sparse points).

    stats: source_pixels, kept, rejected_by_views, rejected_by_label (supports refused by
    label), points, seconds.
    """
    t0 = time.perf_counter()
    n = len(cameras)
    Hs = [d.shape[0] for d in depths]
    Ws = [d.shape[1] for d in depths]
    R, t = cameras.R, cameras.t
    # world points, world normals per view (full maps, computed once)
    world = []
    world_n = []
    for k in range(n):
        Xc = image_rays(cameras, k, Hs[k], Ws[k]) * depths[k][..., None]
        world.append(((Xc - t[k]) @ R[k]).astype(np.float32))
        world_n.append((normals[k] @ R[k]).astype(np.float32) if normals is not None else None)
    used = [np.zeros(d.shape, dtype=bool) for d in depths]
    cos_tol = math.cos(math.radians(params.fusion_normal_deg)) if params.fusion_normal_deg > 0 else None
    out_xyz, out_rgb, out_n, out_support = [], [], [], []
    stats = {"source_pixels": 0, "kept": 0, "rejected_by_views": 0, "rejected_by_label": 0}
    stride = max(1, int(params.fusion_stride))
    for i in range(n):
        valid = (depths[i] > 0) & ~used[i]
        if stride > 1:
            grid = np.zeros_like(valid)
            grid[::stride, ::stride] = True
            valid &= grid
        idx = np.flatnonzero(valid)
        if len(idx) == 0:
            continue
        stats["source_pixels"] += len(idx)
        X = world[i].reshape(-1, 3)[idx].astype(np.float64)
        acc = X.copy()
        col = images[i].reshape(-1, 3)[idx].astype(np.float64)
        nrm = world_n[i].reshape(-1, 3)[idx].astype(np.float64) if normals is not None else None
        count = np.ones(len(idx), dtype=np.int64)
        li = labels[i].reshape(-1)[idx] if (labels is not None and labels[i] is not None) else None
        consumed = []
        for k in (range(n) if candidates is None else candidates[i]):
            if k == i:
                continue
            uv, z = cameras.project(k, X)
            c = np.floor(uv[:, 0]).astype(np.int64)
            r = np.floor(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (c >= 0) & (c < Ws[k]) & (r >= 0) & (r < Hs[k])
            if not inside.any():
                continue
            sel = np.flatnonzero(inside)
            pix = r[sel] * Ws[k] + c[sel]
            dk = depths[k].reshape(-1)[pix]
            ok = (dk > 0) & (np.abs(dk - z[sel]) <= params.fusion_depth_tol * z[sel])
            if cos_tol is not None and normals is not None:
                nk = world_n[k].reshape(-1, 3)[pix]
                ok &= np.sum(nk * nrm[sel], axis=1) >= cos_tol
            if params.fusion_label_check and li is not None and labels[k] is not None:
                lk = labels[k].reshape(-1)[pix]
                bad = ok & (li[sel] != UNLABELED) & (lk != UNLABELED) & (li[sel] != lk)
                stats["rejected_by_label"] += int(bad.sum())
                ok &= ~bad
            sel, pix = sel[ok], pix[ok]
            if len(sel) == 0:
                continue
            acc[sel] += world[k].reshape(-1, 3)[pix]
            col[sel] += images[k].reshape(-1, 3)[pix]
            if nrm is not None:
                nrm[sel] += world_n[k].reshape(-1, 3)[pix]
            count[sel] += 1
            consumed.append((k, sel, pix))
        keep = count >= params.min_views
        stats["rejected_by_views"] += int((~keep).sum())
        used[i].reshape(-1)[idx] = True
        for k, sel, pix in consumed:
            used[k].reshape(-1)[pix[keep[sel]]] = True
        cnt = count[keep, None].astype(np.float64)
        out_xyz.append((acc[keep] / cnt).astype(np.float32))
        out_rgb.append(np.clip(np.rint(col[keep] / cnt), 0, 255).astype(np.uint8))
        if nrm is not None:
            nn = nrm[keep]
            nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
            out_n.append(nn.astype(np.float32))
        out_support.append(np.minimum(count[keep], 65535).astype(np.uint16))
    if out_xyz:
        xyz = np.concatenate(out_xyz)
        rgb = np.concatenate(out_rgb)
        nrm_all = np.concatenate(out_n) if out_n else np.zeros_like(xyz)
        support = np.concatenate(out_support)
    else:
        xyz = np.zeros((0, 3), np.float32)
        rgb = np.zeros((0, 3), np.uint8)
        nrm_all = np.zeros((0, 3), np.float32)
        support = np.zeros(0, np.uint16)
    stats["kept"] = stats["points"] = len(xyz)
    stats["seconds"] = time.perf_counter() - t0
    return DenseCloud(xyz, rgb, nrm_all, stats, support)


def _write_colmap_text_model(folder, cameras: CameraSet, names: list[str], sparse_xyz, point_index,
                             camera_index) -> None:
    """A COLMAP text model whose points carry their tracks (stereo_fusion reads overlaps from them)."""
    import os
    os.makedirs(folder, exist_ok=True)
    xyz = np.asarray(sparse_xyz, dtype=np.float64).reshape(-1, 3)
    point_index = np.asarray(point_index, dtype=np.int64)
    camera_index = np.asarray(camera_index, dtype=np.int64)
    cam_lines, img_lines = [], []
    obs: dict[int, list[tuple[int, int]]] = {}
    for k in range(len(cameras)):
        K = cameras.K[k]
        cam_lines.append(f"{k + 1} PINHOLE {int(cameras.widths[k])} {int(cameras.heights[k])} "
                         + _num(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        pts = point_index[camera_index == k]
        uv, _ = cameras.project(k, xyz[pts]) if len(pts) else (np.zeros((0, 2)), None)
        q = _rotation_to_quaternion(cameras.R[k])
        t = cameras.t[k]
        img_lines.append(f"{k + 1} {_num(*q, *t)} {k + 1} {names[k]}")
        img_lines.append(" ".join(f"{_num(u, v)} {p + 1}" for (u, v), p in zip(uv, pts)))
        for idx2d, p in enumerate(pts):
            obs.setdefault(int(p), []).append((k + 1, idx2d))
    pt_lines = []
    for p, track in sorted(obs.items()):
        if len(track) < 2:
            continue
        X = xyz[p]
        pt_lines.append(f"{p + 1} {_num(*X)} 128 128 128 0.5 "
                        + " ".join(f"{a} {b}" for a, b in track))
    (Path(folder) / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (Path(folder) / "images.txt").write_text("\n".join(img_lines) + "\n")
    (Path(folder) / "points3D.txt").write_text("\n".join(pt_lines) + "\n")


def _num(*values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = math.copysign(x, R[2, 1] - R[1, 2])
    y = math.copysign(y, R[0, 2] - R[2, 0])
    z = math.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def fuse_depth_maps_colmap(cameras: CameraSet, depths, normals, images, sparse_xyz, point_index, camera_index,
                           params: MVSParams = MVSParams(), workdir=None) -> DenseCloud:
    """The alternative fusion: COLMAP's `pycolmap.stereo_fusion` on our depth and normal maps.

    Builds a COLMAP workspace (images/, sparse/ with the sparse points and their tracks,
    stereo/depth_maps, stereo/normal_maps as `<name>.png.geometric.bin`, stereo/fusion.cfg) in
    `workdir` (a temporary folder when None) and fuses with max_reproj_error 2 px,
    max_depth_error = fusion_depth_tol, min_num_pixels = min_views and a loose normal check
    (normals from depth differences are too noisy for its default 10 degrees). Pinhole cameras
    only (the depth maps of distorted cameras are not in undistorted image geometry).
    """
    import shutil
    import tempfile
    import pycolmap
    from data.io import write_png
    if any(cameras.is_distorted(k) for k in range(len(cameras))):
        raise ValueError("fuse_depth_maps_colmap needs undistorted (pinhole) cameras; use fuse_depth_maps")
    t0 = time.perf_counter()
    own_tmp = workdir is None
    ws = Path(tempfile.mkdtemp(prefix="mvs-colmap-")) if own_tmp else Path(workdir)
    try:
        names = [f"{name}.png" for name in cameras.names]
        for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps"):
            (ws / sub).mkdir(parents=True, exist_ok=True)
        text = ws / "sparse_text"
        _write_colmap_text_model(text, cameras, names, sparse_xyz, point_index, camera_index)
        pycolmap.Reconstruction(str(text)).write_binary(str(ws / "sparse"))
        for k, name in enumerate(names):
            write_png(ws / "images" / name, images[k])
            d = depths[k].astype(np.float32)
            valid = d[d > 0]
            lo, hi = (float(valid.min()), float(valid.max())) if len(valid) else (0.0, 1.0)
            pycolmap.DepthMap.from_array(d, lo, hi).write(str(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
            pycolmap.NormalMap.from_array(normals[k].astype(np.float32)).write(
                str(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin"))
        (ws / "stereo" / "fusion.cfg").write_text("\n".join(names) + "\n")
        options = pycolmap.StereoFusionOptions()
        options.min_num_pixels = int(params.min_views)
        options.max_depth_error = float(params.fusion_depth_tol)
        options.max_normal_error = float(params.fusion_normal_deg) if params.fusion_normal_deg > 0 else 90.0
        options.max_reproj_error = 2.0
        out = ws / "fused"
        out.mkdir(exist_ok=True)
        pycolmap.stereo_fusion(str(out), str(ws), input_type="geometric", options=options)
        ply = out / "fused.ply" if (out / "fused.ply").exists() else None
        if ply is None:
            candidates = sorted(out.glob("*.ply"))
            ply = candidates[0] if candidates else None
        if ply is not None:
            from data.ply import ply_rgb, ply_xyz, read_ply
            v = read_ply(ply)
            xyz = ply_xyz(v).astype(np.float32)
            rgb = ply_rgb(v)
            rgb = rgb if rgb is not None else np.zeros((len(xyz), 3), np.uint8)
            nrm = (np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(np.float32) if "nx" in v
                   else np.zeros_like(xyz))
        else:
            rec = pycolmap.Reconstruction(str(out))
            pts = list(rec.points3D.values())
            xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
            rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
            nrm = np.zeros_like(xyz)
    finally:
        if own_tmp:
            shutil.rmtree(ws, ignore_errors=True)
    stats = {"points": len(xyz), "kept": len(xyz), "backend": "colmap", "seconds": time.perf_counter() - t0}
    return DenseCloud(xyz, rgb, nrm, stats, None)


# --------------------------------------------------------------------------- whole stage

def _downscale(cameras: CameraSet, images, masks, labels, max_size: int):
    """Cameras and per-view arrays downscaled so that the longest side is at most max_size."""
    if max_size <= 0:
        return cameras, images, masks, labels, 1.0
    longest = max(max(im.shape[:2]) for im in images)
    if longest <= max_size:
        return cameras, images, masks, labels, 1.0
    s = max_size / longest
    K = cameras.K.copy()
    widths, heights = [], []
    new_images, new_masks, new_labels = [], [], []
    for k, im in enumerate(images):
        h, w = im.shape[:2]
        size = (max(1, round(w * s)), max(1, round(h * s)))
        sx, sy = size[0] / w, size[1] / h
        K[k][0, :] *= sx
        K[k][1, :] *= sy
        K[k][2] = (0, 0, 1)
        widths.append(size[0])
        heights.append(size[1])
        new_images.append(cv2.resize(im, size, interpolation=cv2.INTER_AREA))
        m = masks[k] if masks is not None else None
        new_masks.append(None if m is None else
                         cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0)
        lab = labels[k] if labels is not None else None
        new_labels.append(None if lab is None else cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST))
    scaled = CameraSet(list(cameras.names), K, cameras.dist.copy(), cameras.cam_from_world.copy(),
                       np.array(widths), np.array(heights), cameras.image_ids)
    return scaled, new_images, new_masks, new_labels, s


def run_mvs(cameras: CameraSet, images, masks, labels, sparse_xyz, point_index, camera_index,
            params: MVSParams = MVSParams(), progress: Progress | None = None) -> DenseCloud:
    """Depth maps for every camera, then fusion: the MVS stage without I/O.

    images: RGB uint8 per camera (same order as `cameras`); masks: bool (True = excluded) or
    None; labels: uint8 class ids or None; sparse points with their tracks as parallel arrays
    (point_index, camera_index). `progress(done, n + 1, message)` is called after each of the n
    depth maps, as fusion starts, and after it: fusion counts as the last item.

    stats (cloud.stats): dense_points; valid_depth_estimates (per-pair depth estimates at
    reference pixels, disparity computed on the whole image, summed over views and pairs);
    removed_by_mask (those whose reference pixel, or matched neighbour pixel, is masked);
    removed_by_mask_pct = 100 * removed_by_mask / valid_depth_estimates; rejected_by_label
    (depth estimates whose matched pixel has another class); rejected_by_label_fusion (view
    supports refused in fusion for the same reason); rejected_by_agreement; depth_pixels;
    neighbours (name -> neighbour names); per_view; fusion; depth_seconds, fusion_seconds,
    seconds. Raises ValueError when the arrays do not match the cameras.
    """
    t0 = time.perf_counter()
    n = len(cameras)
    if masks is None:
        masks = [None] * n
    if labels is None:
        labels = [None] * n
    if not (len(images) == len(masks) == len(labels) == n):
        raise ValueError(f"run_mvs: {n} cameras but {len(images)} images, {len(masks)} masks, "
                         f"{len(labels)} label maps")
    for k in range(n):
        size = (int(cameras.heights[k]), int(cameras.widths[k]))
        for what, arr in (("image", images[k]), ("mask", masks[k]), ("label map", labels[k])):
            if arr is not None and tuple(arr.shape[:2]) != size:
                raise ValueError(f"run_mvs: {what} of {cameras.names[k]} is {arr.shape[1]}x{arr.shape[0]} "
                                 f"but its camera is {size[1]}x{size[0]}")
    cams, imgs, msks, labs, scale = _downscale(cameras, images, masks, labels, params.max_image_size)
    neighbours = select_neighbours(cams, sparse_xyz, point_index, camera_index, params.n_neighbours,
                                   params.min_angle_deg, params.max_angle_deg, params.ideal_angle_deg,
                                   params.max_tilt_deg, params.max_neighbour_tilt_deg,
                                   params.fallback_max_angle_deg)
    depths, normals, per_view = [], [], []
    for i in range(n):
        H, W = imgs[i].shape[:2]
        try:
            drange = depth_range(cams, i, sparse_xyz, point_index, camera_index,
                                 params.depth_percentiles, params.depth_margin, params.min_sparse_angle_deg)
        except ValueError:
            drange = None
        if drange is None or not neighbours[i]:
            res = DepthResult(np.zeros((H, W), np.float32), np.zeros((H, W, 3), np.float32),
                              {"pairs": 0, "valid": 0, "removed_by_mask": 0, "rejected_by_label": 0,
                               "depth_pixels": 0, "seconds": 0.0})
        else:
            res = compute_depth_map(i, neighbours[i], cams, imgs, msks, labs, params, depth_range_i=drange,
                                    sparse=(sparse_xyz, point_index, camera_index))
        depths.append(res.depth)
        normals.append(res.normals)
        per_view.append(res.stats)
        if progress is not None:
            progress(i + 1, n + 1, f"depth map {cams.names[i]}: {res.stats['depth_pixels']} px")
    t_depth = time.perf_counter() - t0
    if progress is not None:
        progress(n, n + 1, "fusing depth maps")
    if params.fusion == "colmap":
        cloud = fuse_depth_maps_colmap(cams, depths, normals, imgs, sparse_xyz, point_index, camera_index, params)
    else:
        overlaps = overlapping_views(n, point_index, camera_index, params.fusion_max_views)
        cloud = fuse_depth_maps(cams, depths, normals, imgs, labs, params, candidates=overlaps)
    valid = sum(s["valid"] for s in per_view)
    removed = sum(s["removed_by_mask"] for s in per_view)
    cloud.stats = {
        "dense_points": len(cloud),
        "views": n,
        "scale": scale,
        "neighbours": {cams.names[i]: [cams.names[j] for j in nb] for i, nb in enumerate(neighbours)},
        "valid_depth_estimates": valid,
        "removed_by_mask": removed,
        "removed_by_mask_pct": 100.0 * removed / max(valid, 1),
        "rejected_by_label": sum(s["rejected_by_label"] for s in per_view),
        "rejected_by_label_fusion": cloud.stats.get("rejected_by_label", 0),
        "rejected_by_agreement": sum(s.get("rejected_by_agreement", 0) for s in per_view),
        "depth_pixels": sum(s["depth_pixels"] for s in per_view),
        "per_view": {cams.names[i]: {k: s.get(k) for k in ("pairs", "valid", "removed_by_mask", "rejected_by_label",
                                                           "depth_pixels", "seconds")}
                     for i, s in enumerate(per_view)},
        "fusion": cloud.stats,
        "depth_seconds": t_depth,
        "fusion_seconds": cloud.stats["seconds"],
        "seconds": time.perf_counter() - t0,
    }
    if progress is not None:
        progress(n + 1, n + 1, f"{len(cloud)} dense points")
    return cloud


# --------------------------------------------------------------------------- the Luigi task
DENSE_PLY, MVS_STATS = "dense.ply", "mvs.json"


class DenseResult:
    """Read access to an MVS folder: the dense cloud (PLY) and the stage's statistics."""

    def __init__(self, mvs_dir: Path):
        self.dir = Path(mvs_dir)

    @property
    def ply_path(self) -> Path:
        return self.dir / DENSE_PLY

    def stats(self) -> dict:
        return read_json(self.dir / MVS_STATS)


@inherits(SfM, Mask)
class MVS(Stage):
    """A dense point cloud on the CPU: masked, label-checked, fused."""
    stage = "mvs"
    publishes = {"dense_ply": DENSE_PLY}
    reads_upstream_params = ("semantic",)
    mvs_neighbours = checked(luigi.IntParameter, "mvs_neighbours", MVSParams.n_neighbours, at_least(1), "2",
                             description="neighbour views per depth map")
    mvs_image_size = checked(luigi.IntParameter, "mvs_image_size", MVSParams.max_image_size, at_least(0), "1024",
                             description="longest image side for dense stereo (0: as ingested)")
    mvs_label_check = checked(luigi.BoolParameter, "mvs_label_check", MVSParams.label_check, example="false",
                              parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                              description="reject depths whose labels disagree between views")

    def requires(self):
        return {"ingest": self.clone(Ingest), "segment": self.clone(Segment),
                "mask": self.clone(Mask), "sfm": self.clone(SfM)}

    def settings(self) -> MVSParams:
        use_labels = self.semantic and self.mvs_label_check
        return MVSParams(n_neighbours=self.mvs_neighbours, max_image_size=self.mvs_image_size,
                         label_check=use_labels, fusion_label_check=use_labels)

    def build(self, out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        segmentation = SegmentedImages(self.input_dir("segment"))
        sparse = SparseModel(self.input_dir("sfm"))
        names = sparse.cameras.names
        masks = MaskSet(self.input_dir("mask"))
        params = self.settings()
        use_labels = params.label_check
        with self.step("depth maps + fusion") as progress:
            cloud = run_mvs(sparse.cameras, [images.read(n) for n in names],
                            [masks.mask(n) for n in names],
                            [segmentation.labels(n) for n in names] if use_labels else None,
                            sparse.points_xyz, sparse.track_point_index, sparse.track_camera_index,
                            params, progress=progress)
        write_ply(out_dir / DENSE_PLY, cloud.xyz, cloud.rgb, normals=cloud.normals)
        write_json(out_dir / MVS_STATS, cloud.stats)
        return {"dense_points": len(cloud), "removed_by_mask_pct": cloud.stats.get("removed_by_mask_pct")}
