"""Two-view plane-sweep depth, for the pairs that rectified stereo cannot take.

A camera that moves along its own optical axis (a street walked with a phone, a corridor, a
drone flying forward) has its epipole inside the image: no planar rectification keeps both
images in front of the cameras, so the "sgbm" backend hands such pairs here (Collins 1996; Gallup
et al. 2007 for streets). Both images are undistorted at `scale` of the reference's size; for each
of `depths` fronto-parallel planes of the reference, spaced evenly in inverse depth over the
view's sparse depth range, the neighbour is warped into the reference by the plane's homography
and compared by zero-mean normalised cross-correlation over `window` pixels. Each pixel keeps the
plane of highest correlation, refined by a parabola through its neighbours, where the correlation
reaches `min_ncc`, the reference has texture there and the peak stands out (`min_contrast` above
the pixel's mean correlation over all planes). Near the epipole every plane warps alike: the
triangulation-angle floor of the caller removes those pixels.
"""
from __future__ import annotations

import cv2
import numpy as np

from data.cameras import CameraSet


def _pinhole(cameras: CameraSet, k: int, scale: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Camera k's matrix (OpenCV pixel centres) and size at `scale` of its own size, no distortion."""
    w = max(1, round(int(cameras.widths[k]) * scale))
    h = max(1, round(int(cameras.heights[k]) * scale))
    K = cameras.K[k].copy()
    K[0, :] *= w / int(cameras.widths[k])
    K[1, :] *= h / int(cameras.heights[k])
    K[:2, 2] -= 0.5
    return K, (w, h)


def _undistorted(cameras: CameraSet, k: int, gray: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera k's image resampled to the pinhole K at `size`, blurred first where that shrinks it
    (remap has no area filter: the NCC would compare aliased patterns)."""
    image = gray.astype(np.float32)
    shrink = K[0, 0] / cameras.K[k][0, 0]
    if shrink < 0.8:
        image = cv2.GaussianBlur(image, (0, 0), 0.5 * np.sqrt(1.0 / shrink ** 2 - 1.0))
    mx, my = cv2.initUndistortRectifyMap(cameras.K_opencv(k), cameras.dist[k], np.eye(3), K, size, cv2.CV_32FC1)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)


def sweep_depth(i: int, j: int, cameras: CameraSet, gray_i: np.ndarray, gray_j: np.ndarray,
                rays_i: np.ndarray, depth_range: tuple[float, float], *, depths: int, scale: float,
                window: int, min_ncc: float, min_contrast: float, min_std: float = 2.0
                ) -> tuple[np.ndarray, dict]:
    """Depth in camera i (HxW float32 camera z, NaN = none) from the neighbour j by plane sweep;
    `rays_i` (HxWx3, z = 1) are camera i's pixel rays, `depth_range` = (dmin, dmax) the depths to
    sweep, the rest as the module says (their defaults are the "sgbm" backend's settings),
    `min_std` the grey-level standard deviation over the window below which a reference pixel has
    too little texture to match."""
    K_i, size_i = _pinhole(cameras, i, scale)
    K_j, size_j = _pinhole(cameras, j, scale)
    ref = _undistorted(cameras, i, gray_i, K_i, size_i)
    nb = _undistorted(cameras, j, gray_j, K_j, size_j)
    nb_valid = np.isfinite(nb).astype(np.float32)
    nb = np.nan_to_num(nb)
    ref_valid = np.isfinite(ref)
    ref = np.nan_to_num(ref)
    box = (window, window)
    mean_r = cv2.blur(ref, box)
    var_r = np.maximum(cv2.blur(ref * ref, box) - mean_r ** 2, 0.0)
    textured = ref_valid & (var_r >= min_std ** 2)

    R_rel = cameras.R[j] @ cameras.R[i].T                    # X_j = R_rel X_i + t_rel
    t_rel = cameras.t[j] - R_rel @ cameras.t[i]
    dmin, dmax = depth_range
    inverse = np.linspace(1.0 / dmax, 1.0 / dmin, depths)    # even steps in disparity
    n = np.array([0.0, 0.0, 1.0])
    K_i_inv = np.linalg.inv(K_i)
    w, h = size_i
    # depth in j of the reference pixel's point on plane d: d * (R_rel[2] . ray) + t_rel[2]; a plane
    # behind j warps a mirrored image into the frame, so those pixels are not compared there
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray_z = (R_rel[2] @ (K_i_inv @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]))).reshape(h, w)
    volume = np.full((depths, h, w), -1.0, np.float32)
    for k, inv_d in enumerate(inverse):
        H = K_j @ (R_rel + np.outer(t_rel, n) * inv_d) @ K_i_inv       # reference pixel -> neighbour pixel
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        warped = cv2.warpPerspective(nb, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        inside = cv2.warpPerspective(nb_valid, H, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=0)
        mean_n = cv2.blur(warped, box)
        var_n = np.maximum(cv2.blur(warped * warped, box) - mean_n ** 2, 0.0)
        cov = cv2.blur(ref * warped, box) - mean_r * mean_n
        ncc = cov / np.sqrt(np.maximum(var_r * var_n, 1e-6))
        covered = cv2.blur(inside, box) > 0.999                          # the whole window lands in j
        in_front = ray_z / inv_d + t_rel[2] > 0
        volume[k] = np.where(covered & textured & in_front, ncc, -1.0)

    best = np.argmax(volume, axis=0)
    rows, cols = np.indices((h, w))
    peak = volume[best, rows, cols]
    measured = volume > -1.0
    mean_ncc = np.where(measured, volume, 0).sum(0) / np.maximum(measured.sum(0), 1)
    ok = (peak >= min_ncc) & (peak - mean_ncc >= min_contrast) & (best > 0) & (best < depths - 1)
    before = volume[np.clip(best - 1, 0, depths - 1), rows, cols]
    after = volume[np.clip(best + 1, 0, depths - 1), rows, cols]
    curvature = before - 2 * peak + after
    shift = np.where(curvature < 0, 0.5 * (before - after) / np.minimum(curvature, -1e-6), 0.0)
    step = inverse[1] - inverse[0] if depths > 1 else 0.0
    inv_depth = inverse[best] + np.clip(shift, -0.5, 0.5) * step
    sweep = np.where(ok & (inv_depth > 0), 1.0 / np.maximum(inv_depth, 1e-12), np.nan).astype(np.float32)

    # back at every original reference pixel: where its ray meets the undistorted working image
    u = (K_i[0, 0] * rays_i[..., 0] + K_i[0, 2]).astype(np.float32)
    v = (K_i[1, 1] * rays_i[..., 1] + K_i[1, 2]).astype(np.float32)
    depth = cv2.remap(sweep, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    info = {"neighbour": j, "method": "plane sweep", "planes": depths, "scale": scale,
            "matched_share": float(ok.mean())}
    return depth, info
