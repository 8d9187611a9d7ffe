"""Depth backend "sgbm" (the default, CPU): rectified semi-global matching against each neighbour.

Each (reference, neighbour) pair is rectified with a rectification built here, not
`cv2.stereoRectify` (which can rotate by 30-50 degrees or flip the focal length when a camera
also moves forward): one rotation for both cameras whose x axis is the baseline from the
reference to the neighbour and whose z axis is the reference's own optical axis made
perpendicular to it. Disparities are then always positive (a neighbour on the left gives an
upside-down canvas instead of negative disparities), and the canvas is padded on the left by the
number of disparities, where SGBM leaves columns invalid. The disparity window comes from the
sparse points the reference sees (pair-specific percentiles, widened); a pair that needs more
than `max_disparities` is rectified at a smaller focal length. `cv2.StereoSGBM` disparities are
refined to sub-pixel by Gauss-Newton steps (SGBM's own sub-pixel values lock onto integers),
sampled back at every original reference pixel (through the distortion model) and turned into
depth in the reference camera: rectified depth f*B/D divided by the z component of the
rectified ray R1*K^-1*(u, v, 1). A pair that moves along the optical axis cannot be rectified
(`tasks.mvs.views.rectifiable`); its depth comes from a plane sweep (`tasks.mvs.sweep`). Pair
depths are kept where enough pairs agree, or where one pair alone found the surface (marked, for
fusion to confirm with one view more).

Masks (True = excluded): a pair's canvas holds the reference's unmasked pixels (and the rows
where the neighbour's image lies), so that SGBM does not match the sky; a masked reference pixel
gets no depth, and an estimate whose matched neighbour pixel is masked is dropped (both counted
as removed by mask). Labels act after matching: with `label_check`, an estimate is dropped when
the class at the reference pixel and the class at the matched neighbour pixel are both labelled
and differ and more of the pairs agree with the reference's class there than with the
neighbour's (counted as rejected by label; a tie is left to fusion, where every view that sees
the point votes).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from data.cameras import CameraSet, image_rays, pixel_rays, project_chunk
from tasks.mvs.depth import DepthResult, normals_from_depth, refused_by_label
from tasks.mvs.sweep import sweep_depth
from tasks.mvs.views import depth_range, rectifiable, rectifying_rotation, view_points
from tasks.threads import CORES, map_in_threads

NAME = "sgbm"
# depth maps computed at once: SGBM runs in OpenCV's threads, but a view's other steps (rectifying,
# refining, checking) in one, so two views keep two cores busy (bench/bench_mvs.py); more cores
# take more views, each holding its pairs' canvases
VIEW_THREADS = min(CORES, 8)
# SGBM runs in OpenCV's own threads: one view's call at a time (the other views' steps go on
# beside it), so that no two calls share OpenCV's pool (a rerun's report once differed with two)
_SGBM_ONE_AT_A_TIME = threading.Lock()
# rectified pixels kept around the reference's unmasked ones (`_pair_depth`'s canvas)
CANVAS_MARGIN = 16


@dataclass(frozen=True)
class SGBMSettings:
    """Settings of the "sgbm" backend (how the defaults were chosen: docs/ARCHITECTURE.md, "Dense
    matching").

    label_check: what it costs and gives with noisy label maps is measured by
    bench/bench_noisy_labels.py, and stated once, in README (`--mvs-label-check`).
    """
    # SGBM
    block_size: int = 5
    p1_factor: int = 8                   # P1 = p1_factor * block_size**2 (per channel)
    p2_factor: int = 32
    uniqueness_ratio: int = 5
    disp12_max_diff: int = 1             # left-right check, px
    speckle_window: int = 100
    speckle_range: int = 2
    sgbm_mode: int = cv2.StereoSGBM_MODE_SGBM_3WAY
    subpixel_iterations: int = 3         # Gauss-Newton refinement of SGBM's disparities (0: off)
    subpixel_window: int = 7
    # disparity range policy: from the sparse depth range (percentiles, widened by depth_margin),
    # rounded up to a multiple of 16, at most max_disparities
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    min_sparse_angle_deg: float = 1.0    # sparse points triangulated at a smaller angle are ignored
    depth_margin: float = 0.25
    max_disparities: int = 256
    min_pair_scale: float = 0.5          # a pair needing more disparities is rectified smaller, down to this
    vertical_stretch: float = 2.0        # rectified rows per original row (>1 helps grazing ground)
    # depth map filtering
    pair_depth_tol: float = 0.01         # relative depth agreement between neighbour pairs
    min_consistent_pairs: int = 2        # pairs that must agree (capped per pixel, see compute_depth_map)
    min_tri_angle_deg: float = 1.0       # per-pixel triangulation angle floor
    label_check: bool = True             # drop depths whose labels differ, unless outvoted (refused_by_label)
    clip_depth_range: bool = True        # drop depths outside the view's sparse depth range
    neighbour_mask_check: bool = True    # also drop depths whose match lands in the neighbour's mask
    normal_window: int = 5
    # a lone pair's depth that looks the same from both of its views (NCC over lone_window pixels,
    # each sampled at its own depth) stands as confirmed: surfaces that only two views see
    lone_min_ncc: float = 0.8            # (0: never)
    lone_window: int = 7
    # pairs that rectification cannot take (cameras moving forward): plane sweep (`tasks.mvs.sweep`)
    sweep_planes: int = 128
    sweep_scale: float = 0.5             # of the reference's size
    sweep_window: int = 7
    sweep_min_ncc: float = 0.6
    sweep_min_contrast: float = 0.3


Settings = SGBMSettings
PER_VIEW = True  # a depth map reads only its view's and its neighbours' images: blocks of views can be tasks
# MVS's Luigi parameters for this backend -> its settings
PARAMETERS = {"mvs_sgbm_block_size": "block_size", "mvs_consistent_pairs": "min_consistent_pairs"}


def check() -> None:
    """OpenCV's SGBM runs anywhere."""


def _border_uv(width: int, height: int, n: int = 16) -> np.ndarray:
    s = np.linspace(0, 1, n)
    top = np.stack([s * width, np.zeros(n)], 1)
    bottom = np.stack([s * width, np.full(n, height)], 1)
    left = np.stack([np.zeros(n), s * height], 1)
    right = np.stack([np.full(n, width), s * height], 1)
    return np.concatenate([top, bottom, left, right])


def _sgbm(params: SGBMSettings, num_disparities: int, channels: int) -> cv2.StereoSGBM:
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
                params: SGBMSettings, mask_i: np.ndarray | None = None) -> tuple[np.ndarray | None, dict]:
    """Depth in camera i (HxW float32, NaN = none) from the rectified pair (i, j); None if skipped.
    `mask_i` (True = excluded): pixels of camera i that need no depth."""
    H, W = rays_i.shape[:2]
    R_rect, tilt_i, tilt_j = rectifying_rotation(cameras, i, j)
    if not rectifiable(tilt_i, tilt_j):
        depth, info = _sweep_pair_depth(i, j, cameras, images, rays_i, drange, params)
        info["tilt_deg"] = (tilt_i, tilt_j)
        return depth, info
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

    # Rectified canvas: the reference's unmasked pixels (SGBM costs per canvas pixel, and masked
    # ones would be dropped), within the rows where the neighbour's image lies too, grown by
    # CANVAS_MARGIN px so that SGBM's paths reach the kept pixels as over the whole canvas.
    border = pixel_rays(cameras, i, _border_uv(W, H)) @ R1.T
    if np.any(border[:, 2] <= 1e-6):
        info["skipped"] = "reference border behind the rectified camera"
        return None, info
    q = rays_i @ R1.T                                    # (H, W, 3): every reference pixel, rectified
    qz = q[..., 2]
    fy = f * params.vertical_stretch                    # rows may be stretched: slanted ground
    kept = q if mask_i is None else q[~mask_i]
    if not len(kept):
        info["skipped"] = "reference wholly masked"
        return None, info
    kept = kept.reshape(-1, 3)
    bx, by = f * kept[:, 0] / kept[:, 2], fy * kept[:, 1] / kept[:, 2]
    ymin, ymax = by.min(), by.max()
    border_j = pixel_rays(cameras, j, _border_uv(int(cameras.widths[j]), int(cameras.heights[j]))) @ R2.T
    if np.all(border_j[:, 2] > 1e-6):                   # else the neighbour's rows are unbounded
        rows_j = fy * border_j[:, 1] / border_j[:, 2]
        ymin, ymax = max(ymin, rows_j.min()), min(ymax, rows_j.max())
    margin = CANVAS_MARGIN
    # keep the canvas bounded (at most twice the image size along either axis)
    xmin, xmax = max(bx.min() - margin, -2.0 * W * scale), min(bx.max() + margin, 2.0 * W * scale)
    ymin, ymax = ymin - margin, ymax + margin
    ymin = max(ymin, -2.0 * H * scale * params.vertical_stretch)
    ymax = min(ymax, 2.0 * H * scale * params.vertical_stretch)
    if ymax - ymin < 2 * margin + 1:
        info["skipped"] = "the neighbour sees none of the reference's rows"
        return None, info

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
    with _SGBM_ONE_AT_A_TIME:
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
    ur = (f * q[..., 0] / qz + cx1 - 0.5).astype(np.float32)
    vr = (fy * q[..., 1] / qz + cy - 0.5).astype(np.float32)
    d_lin = cv2.remap(disp, ur, vr, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    d_near = cv2.remap(disp, ur, vr, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    d = np.where(np.abs(d_lin - d_near) <= 1.0, d_lin, d_near)   # NaN where the linear sample touched none
    D = d - offset
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = (f * B / D) / qz
    depth[~(D > 0) | ~(qz > 0)] = np.nan
    _drop_narrow_angles(depth, i, j, cameras, rays_i, params.min_tri_angle_deg)
    return depth.astype(np.float32), info


def _sweep_pair_depth(i: int, j: int, cameras: CameraSet, images, rays_i: np.ndarray,
                      drange: tuple[float, float], params: SGBMSettings) -> tuple[np.ndarray, dict]:
    """Depth in camera i from a pair that moves along the optical axis, by plane sweep."""
    t0 = time.perf_counter()
    depth, info = sweep_depth(i, j, cameras, _gray(images[i]), _gray(images[j]), rays_i, drange,
                              depths=params.sweep_planes, scale=params.sweep_scale, window=params.sweep_window,
                              min_ncc=params.sweep_min_ncc, min_contrast=params.sweep_min_contrast)
    info["sweep_s"] = time.perf_counter() - t0
    _drop_narrow_angles(depth, i, j, cameras, rays_i, params.min_tri_angle_deg)
    return depth, info


def _drop_narrow_angles(depth: np.ndarray, i: int, j: int, cameras: CameraSet, rays_i: np.ndarray,
                        min_angle_deg: float) -> None:
    """NaN (in place) where the triangulation angle at the point between the two centres is
    below min_angle_deg: depth there is too uncertain to keep.

    With X = d r the point on ray r at depth d (camera i at the origin) and C camera j's centre,
    the angle's cosine is (X.X - X.C) / (|X| |C - X|): per pixel, from d, r.r and r.C alone."""
    if min_angle_deg <= 0:
        return
    c = cameras.R[i] @ (cameras.centers[j] - cameras.centers[i])          # camera j's centre in camera i
    rc = (rays_i[..., 0] * c[0] + rays_i[..., 1] * c[1] + rays_i[..., 2] * c[2]).astype(np.float32)
    rr = np.einsum("hwk,hwk->hw", rays_i, rays_i).astype(np.float32)
    with np.errstate(invalid="ignore"):
        xx, xc = depth * depth * rr, depth * rc
        cosine = (xx - xc) / np.sqrt(xx * np.maximum(float(c @ c) - 2.0 * xc + xx, 0.0))
        depth[cosine > math.cos(math.radians(min_angle_deg))] = np.nan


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
    image_and_gradient = cv2.merge([R, gR])              # one remap samples both
    for _ in range(iterations):
        sampled = cv2.remap(image_and_gradient, xs - d, ys, cv2.INTER_LINEAR)
        Rw, gw = sampled[..., 0], sampled[..., 1]
        num = cv2.boxFilter((L - Rw) * gw, -1, k, normalize=False)
        den = cv2.boxFilter(gw * gw, -1, k, normalize=False)
        d -= np.clip(num / np.maximum(den, 1e-6), -0.5, 0.5)   # d(residual)/dd = +R'(x - d)
    ok = valid & (np.abs(d - d0) <= 1.0) & (den > 1e-3)
    return np.where(ok, d, np.nan).astype(np.float32)


def compute_depth_map(i: int, neighbours: list[int], cameras: CameraSet, images, masks, labels,
                      params: SGBMSettings = SGBMSettings(), depth_range_i: tuple[float, float] | None = None,
                      sparse=None) -> DepthResult:
    """Depth and normal maps of camera i from rectified SGBM against each neighbour.

    Each pair's disparity range comes from the sparse points camera i sees (`sparse = (xyz,
    point_index, camera_index)`, see `view_points`): percentiles of their rectified disparities,
    widened by depth_margin. Without sparse points, `depth_range_i` = (dmin, dmax) is applied at
    sample rays over the whole image (wider). Each pair's disparity is computed where camera i is
    not masked (the rectified canvas holds its unmasked pixels and the rows the neighbour sees,
    `_pair_depth`) and converted to depth in camera i; masked pixels get none (removed by mask).
    Then, per pair, estimates are dropped in this order: the matched point falls outside the
    neighbour's image; the matched neighbour pixel is masked (neighbour_mask_check; removed by mask); the
    depth lies outside the view's sparse depth range (clip_depth_range); the class at the
    reference pixel and the class at the matched neighbour pixel are both labelled and differ, and
    more of the pairs' matched classes agree with the reference's than with the neighbour's
    (label_check, `refused_by_label`; a tie is left to fusion). Of the remaining per-pair depths,
    a pixel keeps the mean of those within pair_depth_tol of their median when at least
    min(min_consistent_pairs, pairs with an estimate there) agree (a pair the label check refused
    no longer counts: the pairs left there decide). A depth that one pair alone gave (surfaces
    that only one neighbour matches: ground seen past a corner, walls at an angle) is kept with
    that neighbour in `partner`, so that fusion asks one more view to confirm it and does not
    count the neighbour's own lone depth from the same pair (`tasks.mvs.fusion.fuse_depth_maps`)
    unless the neighbour's image confirms it photometrically (`lone_min_ncc`, `_verify_lone`):
    then it stands like a depth two pairs agree on.

    stats: pairs; valid (per-pair depth estimates at reference pixels before any of the drops
    above, each masked reference pixel counting as one that the mask removed:
    removed_by_mask_reference); removed_by_mask = removed_by_mask_reference +
    removed_by_mask_neighbour; removed_by_mask_pct = 100 * removed_by_mask / valid; rejected_outside; rejected_by_label; rejected_by_range;
    rejected_by_agreement (pixels with estimates whose pairs do not agree); lone_pair_pixels (kept
    from one pair); lone_pair_confirmed (of those, confirmed by NCC); depth_pixels (kept);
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
    estimates, paired = [], []
    observations = []                                      # (pair, reference pixels, class matched there)
    for j in neighbours:
        depth, info = _pair_depth(i, j, cameras, images, rays, depth_range_i, points, params, mask_i)
        stats["pair_info"].append(info)
        if depth is None:
            continue
        stats["pairs"] += 1
        if mask_i is not None:                               # not matched: each one an estimate the mask removed
            depth[mask_i] = np.nan
            stats["removed_by_mask_reference"] += stats["masked_pixels"]
            stats["valid"] += stats["masked_pixels"]
        ok = np.isfinite(depth)
        stats["valid"] += int(ok.sum())
        # matched pixel in the neighbour: project the 3D point
        idx = np.flatnonzero(ok)
        u, v, z = _project_from(cameras, i, j, rays.reshape(-1, 3)[idx] * depth.reshape(-1)[idx, None])
        Hj, Wj = images[j].shape[:2]
        inside = (z > 0) & (u >= 0) & (u < Wj) & (v >= 0) & (v < Hj)   # NaN compares false: outside
        cj = np.clip(np.nan_to_num(u, nan=0.0), 0, Wj - 1).astype(np.int64)   # floor where inside
        rj = np.clip(np.nan_to_num(v, nan=0.0), 0, Hj - 1).astype(np.int64)
        drop = ~inside                                       # matched outside the neighbour's image
        stats["rejected_outside"] += int(drop.sum())
        if params.neighbour_mask_check and masks is not None and masks[j] is not None:
            m_nb = masks[j][rj, cj] & ~drop
            stats["removed_by_mask_neighbour"] += int(m_nb.sum())
            drop |= m_nb
        stats["removed_by_mask"] = stats["removed_by_mask_reference"] + stats["removed_by_mask_neighbour"]
        if params.clip_depth_range and depth_range_i is not None:
            dz = depth.reshape(-1)[idx]
            out_of_range = ((dz < depth_range_i[0]) | (dz > depth_range_i[1])) & ~drop
            stats["rejected_by_range"] += int(out_of_range.sum())
            drop |= out_of_range
        if params.label_check and label_i is not None and labels[j] is not None:
            observations.append((len(estimates), idx[~drop], labels[j][rj[~drop], cj[~drop]]))
        flat = depth.reshape(-1)
        flat[idx[drop]] = np.nan
        estimates.append(depth)
        paired.append(j)

    if observations:
        # a tie (one pair against the reference) is left to fusion, where every view that sees
        # the point votes: refused here, the depth would be lost before they could
        refused = refused_by_label(label_i.reshape(-1), [(pixels, classes) for _, pixels, classes in observations],
                                   refuse_ties=False)
        for (p, pixels, _), bad in zip(observations, refused):
            estimates[p].reshape(-1)[pixels[bad]] = np.nan
            stats["rejected_by_label"] += int(bad.sum())
    out = np.zeros((H, W), dtype=np.float32)
    partner = None
    if estimates:
        stack = np.stack(estimates)                          # (P, H, W) NaN = none
        n_est = np.sum(np.isfinite(stack), axis=0)
        any_est = n_est > 0
        sub = stack[:, any_est]
        # the median of each pixel's estimates (NaN sorts last; numpy's nanmedian over so few
        # values per pixel takes masked arrays, several times slower)
        ordered = np.sort(sub, axis=0)
        count = n_est[any_est]
        med = 0.5 * (np.take_along_axis(ordered, ((count - 1) // 2)[None], 0)[0]
                     + np.take_along_axis(ordered, (count // 2)[None], 0)[0])
        with np.errstate(invalid="ignore"):
            agree = np.abs(sub - med[None]) <= params.pair_depth_tol * med[None]
        n_agree = agree.sum(axis=0)
        # pairs that must agree, capped at the pairs holding an estimate at this pixel: a surface
        # that one neighbour alone matches keeps that pair's depth, marked as lone for fusion
        need = np.minimum(max(1, params.min_consistent_pairs), n_est[any_est])
        keep = n_agree >= need
        mean = np.where(agree, sub, 0).sum(axis=0) / np.maximum(n_agree, 1)
        vals = np.where(keep, mean, 0).astype(np.float32)
        out[any_est] = vals
        lone_pair = keep & (n_agree == 1)
        partner = np.full((H, W), -1, np.int16)
        partner_vals = np.full(len(vals), -1, np.int16)
        partner_vals[lone_pair] = np.asarray(paired, np.int16)[np.argmax(agree[:, lone_pair], axis=0)]
        partner[any_est] = partner_vals
        stats["rejected_by_agreement"] = int((~keep).sum())
        stats["lone_pair_pixels"] = int(lone_pair.sum())
    if mask_i is not None:
        out[mask_i] = 0                                      # nothing survives in masked pixels
    if partner is not None and params.lone_min_ncc > 0:
        stats["lone_pair_confirmed"] = _verify_lone(i, out, partner, cameras, images, rays, params.lone_window,
                                              params.lone_min_ncc)
    stats["depth_pixels"] = int((out > 0).sum())
    stats["removed_by_mask_pct"] = 100.0 * stats["removed_by_mask"] / max(stats["valid"], 1)
    normals = normals_from_depth(out, rays, params.normal_window)
    stats["seconds"] = time.perf_counter() - t0
    return DepthResult(out, normals, stats, partner)


def _verify_lone(i: int, depth: np.ndarray, partner: np.ndarray, cameras: CameraSet, images, rays: np.ndarray,
                 window: int, min_ncc: float) -> int:
    """Lone-pair depths of view i that its partner's image confirms, unmarked in `partner` (in place).

    Every pixel of a `window` x `window` patch around a lone depth is back-projected at its own
    depth (the centre's where it has none or one more than 5 % away), projected into the partner
    and sampled there; the patch stands when the normalised cross-correlation of the two samplings
    is at least min_ncc: a wrong depth samples another patch. Returns how many stood.

    The partner is sampled once per pixel at the pixel's own depth (the patches overlap), and per
    patch only where the centre's depth stands in.
    """
    flat_partner, flat_depth = partner.reshape(-1), depth.reshape(-1)
    lone = np.flatnonzero((flat_partner >= 0) & (flat_depth > 0))
    if not len(lone):
        return 0
    H, W = depth.shape
    gray_i = _gray(images[i]).astype(np.float32).reshape(-1)
    flat_rays = rays.reshape(-1, 3)
    h = window // 2
    stood = np.zeros(len(lone), bool)
    for j in np.unique(flat_partner[lone]):
        of_j = flat_partner[lone] == j
        centres = lone[of_j]
        gray_j = _gray(images[j]).astype(np.float32)
        patches = np.zeros((H, W), np.uint8)
        patches.reshape(-1)[centres] = 1
        patches = cv2.dilate(patches, np.ones((window, window), np.uint8)).reshape(-1).astype(bool)
        with_depth = np.flatnonzero(patches & (flat_depth > 0))
        at_own_depth = np.zeros(H * W, np.float32)
        at_own_depth[with_depth] = _sample_partner(gray_j, cameras, i, int(j),
                                                   flat_rays[with_depth] * flat_depth[with_depth, None])
        r0, c0 = np.divmod(centres, W)
        d0 = flat_depth[centres]
        ref, nb = [], []
        for dr in range(-h, h + 1):
            for dc in range(-h, h + 1):
                q = np.clip(r0 + dr, 0, H - 1) * W + np.clip(c0 + dc, 0, W - 1)
                dq = flat_depth[q]
                at_centre = ~((dq > 0) & (np.abs(dq - d0) < 0.05 * d0))
                vals = at_own_depth[q]
                vals[at_centre] = _sample_partner(gray_j, cameras, i, int(j),
                                                  flat_rays[q[at_centre]] * d0[at_centre, None])
                ref.append(gray_i[q])
                nb.append(vals)
        a, b = np.stack(ref), np.stack(nb)
        a = a - a.mean(0)
        b = b - b.mean(0)
        ncc = (a * b).sum(0) / np.sqrt(np.maximum((a * a).sum(0) * (b * b).sum(0), 1e-6))
        stood[of_j] = ncc >= min_ncc
    flat_partner[lone[stood]] = -1
    return int(stood.sum())


def _project_from(cameras: CameraSet, i: int, j: int, points_i: np.ndarray):
    """(u, v, depth) in camera j of points (N, 3) given in camera i's frame: one `project_chunk`
    with camera i's world-from-camera pose folded into camera j's projection."""
    matrix, dist, K = cameras.projection(j)
    folded = matrix[:, :3] @ cameras.world_from_cam(i) + np.concatenate([np.zeros((3, 3)), matrix[:, 3:]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return project_chunk(np.ascontiguousarray(points_i, dtype=np.float64).reshape(-1, 1, 3), (folded, dist, K))


def _sample_partner(gray_j: np.ndarray, cameras: CameraSet, i: int, j: int, points_i: np.ndarray) -> np.ndarray:
    """Camera j's image (bilinear, border replicated) where it sees `points_i` (N, 3, camera i's frame)."""
    u, v, _ = _project_from(cameras, i, j, points_i)
    m = len(u)
    rows = max(1, -(-m // 1024))
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:m], my[:m] = u - 0.5, v - 0.5
    sampled = cv2.remap(gray_j, mx.reshape(rows, 1024), my.reshape(rows, 1024), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1)[:m]


def depth_maps(cameras: CameraSet, images, masks, labels, sparse, neighbours: list[list[int]],
               settings: SGBMSettings, progress=None, views: list[int] | None = None) -> list[DepthResult]:
    """The backend's entry: a depth map per camera of `views` (None: every camera) against its
    neighbours (`compute_depth_map`), in that order; an empty one where a camera has no neighbour
    or sees no well-triangulated sparse point. Each view reads only its own and its neighbours'
    images, masks and labels (sequences indexed by camera), and VIEW_THREADS views are computed
    at once. `progress(done, total, message)` after each view."""
    views = list(range(len(cameras))) if views is None else list(views)

    def one_view(i: int) -> DepthResult:
        H, W = int(cameras.heights[i]), int(cameras.widths[i])
        try:
            drange = depth_range(cameras, i, *sparse, settings.depth_percentiles, settings.depth_margin,
                                 settings.min_sparse_angle_deg)
        except ValueError:
            drange = None
        if drange is None or not neighbours[i]:
            return DepthResult(np.zeros((H, W), np.float32), np.zeros((H, W, 3), np.float32),
                               {"pairs": 0, "valid": 0, "removed_by_mask": 0, "rejected_by_label": 0,
                                "depth_pixels": 0, "seconds": 0.0})
        return compute_depth_map(i, neighbours[i], cameras, images, masks, labels, settings,
                                 depth_range_i=drange, sparse=sparse)

    results = []
    for done, (i, result) in enumerate(zip(views, map_in_threads(one_view, views, VIEW_THREADS)), 1):
        results.append(result)
        if progress is not None:
            progress(done, len(views), f"depth map {cameras.names[i]}: {result.stats['depth_pixels']} px")
    return results
