"""Fusion: depth maps of every view into one cloud, whichever backend made them.

`fuse_depth_maps` (method "own", the default): every depth pixel is reprojected into the other
views and kept when at least `min_views` views (itself included) hold a consistent depth; the
consistent observations are averaged into one point and consumed, so a surface seen by many views
is not repeated once per view. `fuse_depth_maps_colmap` (method "colmap") runs
`pycolmap.stereo_fusion` on the same maps instead (measured with the former SGBM defaults on the
built-in scene: less complete, F 0.81 against 0.84).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from data.cameras import CameraSet, image_rays, project_chunk
from tasks.mvs.colmap_workspace import write_workspace
from tasks.mvs.depth import refused_by_label
from tasks.threads import CORES, map_in_threads

FUSION_METHODS = ("own", "colmap")
# views checked at once for a source view's points (numpy and OpenCV release the GIL on such arrays)
FUSION_THREADS = min(CORES, 4)


@dataclass(frozen=True)
class FusionSettings:
    method: str = "own"                  # one of FUSION_METHODS
    depth_tol: float = 0.015             # relative depth consistency when reprojecting
    normal_deg: float = 0.0              # max normal disagreement (0: not checked)
    min_views: int = 2                   # views (the source included) that must agree
    label_check: bool = True             # labelled views with another class do not support a point, unless outvoting it
    stride: int = 1                      # take every k-th pixel of each depth map as a source
    max_views: int = 20                  # views checked per source view (those sharing most sparse points)


@dataclass
class DenseCloud:
    xyz: np.ndarray                      # float32 (N, 3) world
    rgb: np.ndarray                      # uint8 (N, 3)
    normals: np.ndarray                  # float32 (N, 3) world
    stats: dict = field(default_factory=dict)
    support: np.ndarray | None = None    # uint16 (N,) views that agreed on each point

    def __len__(self) -> int:
        return len(self.xyz)


class WorldMaps:
    """World points and normals of depth-map pixels, computed where fusion asks for them.

    Holding both for every view (24 bytes a pixel) doubled fusion's memory on a survey; the rays
    they start from are kept once per distinct camera (intrinsics and size), which SfM shares
    between the images of one camera (where every view has a camera of its own, the rays weigh
    what the two maps did). The arithmetic is that of whole maps, row by row."""

    def __init__(self, cameras: CameraSet, depths, normals):
        self.cameras, self.depths, self.camera_normals = cameras, depths, normals
        self._rays: dict[tuple, np.ndarray] = {}

    def rays(self, k: int) -> np.ndarray:
        h, w = int(self.cameras.heights[k]), int(self.cameras.widths[k])
        key = (self.cameras.K[k].tobytes(), self.cameras.dist[k].tobytes(), h, w)
        if key not in self._rays:
            self._rays[key] = image_rays(self.cameras, k, h, w).reshape(-1, 3)
        return self._rays[key]

    def points(self, k: int, pixels: np.ndarray) -> np.ndarray:
        """float64 (len(pixels), 3) world points of view k's flat pixel indices."""
        camera_points = self.rays(k)[pixels] * self.depths[k].reshape(-1)[pixels, None]
        return _transform(camera_points, self.cameras.world_from_cam(k))

    def normals(self, k: int, pixels: np.ndarray) -> np.ndarray:
        """float64 (len(pixels), 3) world normals of view k's flat pixel indices."""
        return _transform(self.camera_normals[k].reshape(-1, 3)[pixels].astype(np.float64), self.cameras.R[k].T)


def _transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """`matrix` (3x3 or 3x4) applied to (N, 3) float64 rows: `cv2.transform`, several times faster
    than numpy's matmul on such rows, without BLAS threads (see `data.cameras.project_chunk`)."""
    return cv2.transform(np.ascontiguousarray(points).reshape(-1, 1, 3), matrix).reshape(-1, 3)


def fuse_depth_maps(cameras: CameraSet, depths, normals, images, labels=None,
                    params: FusionSettings = FusionSettings(), candidates: list[list[int]] | None = None,
                    partners=None) -> DenseCloud:
    """Merge depth maps into one cloud by multi-view consistency.

    Views are visited in order; each not-yet-consumed depth pixel of a view (every `stride`-th
    pixel) is back-projected and reprojected into every other view. A view supports it when the
    depth it holds at the reprojected pixel is within depth_tol (relative) of the reprojected
    depth (and, with label_check, its label there agrees when both are labelled, or the supporting
    views outvote the source's label: `refused_by_label`; with normal_deg > 0, its normal agrees).
    A point is kept when 1 + supporting views >= min_views; its position, colour and normal are
    the means over the source and supporting observations, and the pixels whose depth agrees
    (supporting or refused by label) are consumed so that they do not start points of their own.
    `candidates[i]` limits the views checked for view i (all others when None; `overlapping_views`
    gives those that share sparse points). `partners[i]` (the backends' `DepthResult.partner`,
    None: none) marks depths that one stereo pair alone gave: such a point needs one supporting
    view more, and the lone depth of its own partner from the same pair does not support it (the
    two are one measurement, wrong together).

    stats: source_pixels, kept, rejected_by_views, rejected_by_label (supports refused by
    label), points, seconds.
    """
    t0 = time.perf_counter()
    n = len(cameras)
    Hs = [int(h) for h in cameras.heights]
    Ws = [int(w) for w in cameras.widths]
    world = WorldMaps(cameras, depths, normals)
    used = [np.zeros((h, w), dtype=bool) for h, w in zip(Hs, Ws)]
    cos_tol = math.cos(math.radians(params.normal_deg)) if params.normal_deg > 0 else None
    out_xyz, out_rgb, out_n, out_support = [], [], [], []
    stats = {"source_pixels": 0, "kept": 0, "rejected_by_views": 0, "rejected_by_label": 0}
    stride = max(1, int(params.stride))
    for i in range(n):
        if depths[i].shape != used[i].shape:
            raise ValueError(f"fusion: the depth map of {cameras.names[i]} is {depths[i].shape[1]}x"
                             f"{depths[i].shape[0]} but its camera is {Ws[i]}x{Hs[i]}")
        valid = (depths[i] > 0) & ~used[i]
        if stride > 1:
            grid = np.zeros_like(valid)
            grid[::stride, ::stride] = True
            valid &= grid
        idx = np.flatnonzero(valid)
        if len(idx) == 0:
            continue
        stats["source_pixels"] += len(idx)
        X = world.points(i, idx)
        X_rows = X.reshape(-1, 1, 3)
        acc = X.copy()
        col = images[i].reshape(-1, 3)[idx].astype(np.float64)
        nrm = world.normals(i, idx) if normals is not None else None
        count = np.ones(len(idx), dtype=np.int64)
        li = labels[i].reshape(-1)[idx] if (labels is not None and labels[i] is not None) else None
        # the pair's other camera for a depth one pair alone gave, -1 otherwise (None: not known)
        lone_i = partners[i].reshape(-1)[idx] if (partners is not None and partners[i] is not None) else None

        def support_of(k: int):
            """(k, source items, view k's pixels) where view k holds a consistent depth, or None."""
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                u, v, z = project_chunk(X_rows, cameras.projection(k))
            # NaN (a point in camera k's own plane) compares false: outside
            sel = np.flatnonzero((z > 0) & (u >= 0) & (u < Ws[k]) & (v >= 0) & (v < Hs[k]))
            if not len(sel):
                return None
            z = z[sel]
            pix = v[sel].astype(np.int64) * Ws[k] + u[sel].astype(np.int64)   # floor: both are >= 0
            dk = depths[k].reshape(-1)[pix]
            ok = (dk > 0) & (np.abs(dk - z) <= params.depth_tol * z)
            if cos_tol is not None and normals is not None:
                nk = world.normals(k, pix)
                ok &= np.sum(nk * nrm[sel], axis=1) >= cos_tol
            if lone_i is not None and partners[k] is not None:
                # the two lone depths of one stereo pair, each from the other, are one measurement
                same_pair = (lone_i[sel] == k) & (partners[k].reshape(-1)[pix] == i)
                ok &= ~same_pair
            return (k, sel[ok], pix[ok]) if ok.any() else None

        others = [k for k in (range(n) if candidates is None else candidates[i]) if k != i]
        supports = [s for s in map_in_threads(support_of, others, FUSION_THREADS) if s is not None]
        agreeing = supports                                     # the label check refuses some; all are consumed
        if params.label_check and li is not None:
            supports = list(supports)
            labelled = [s for s, (k, _, _) in enumerate(supports) if labels[k] is not None]
            refused = refused_by_label(li, [(supports[s][1], labels[supports[s][0]].reshape(-1)[supports[s][2]])
                                            for s in labelled])
            for s, bad in zip(labelled, refused):
                k, sel, pix = supports[s]
                supports[s] = (k, sel[~bad], pix[~bad])
                stats["rejected_by_label"] += int(bad.sum())
        for k, sel, pix in supports:
            acc[sel] += world.points(k, pix)
            col[sel] += images[k].reshape(-1, 3)[pix]
            if nrm is not None:
                nrm[sel] += world.normals(k, pix)
            count[sel] += 1
        need = params.min_views if lone_i is None else params.min_views + (lone_i >= 0)  # lone: one view more
        keep = count >= need
        stats["rejected_by_views"] += int((~keep).sum())
        used[i].reshape(-1)[idx] = True
        for k, sel, pix in agreeing:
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


def fuse_depth_maps_colmap(cameras: CameraSet, depths, normals, images, sparse,
                           params: FusionSettings = FusionSettings(), workdir=None) -> DenseCloud:
    """The alternative fusion: COLMAP's `pycolmap.stereo_fusion` on our depth and normal maps.

    Builds a COLMAP workspace (images/, sparse/ with the sparse points and their tracks,
    stereo/depth_maps, stereo/normal_maps as `<name>.png.geometric.bin`, stereo/fusion.cfg) in
    `workdir` (a temporary folder when None) and fuses with max_reproj_error 2 px,
    max_depth_error = depth_tol, min_num_pixels = min_views and a loose normal check
    (normals from depth differences are too noisy for its default 10 degrees). Pinhole cameras
    only (the depth maps of distorted cameras are not in undistorted image geometry).
    """
    import shutil
    import tempfile
    import pycolmap
    t0 = time.perf_counter()
    own_tmp = workdir is None
    ws = Path(tempfile.mkdtemp(prefix="mvs-colmap-")) if own_tmp else Path(workdir)
    try:
        names = write_workspace(ws, cameras, images, sparse)
        for k, name in enumerate(names):
            d = depths[k].astype(np.float32)
            valid = d[d > 0]
            lo, hi = (float(valid.min()), float(valid.max())) if len(valid) else (0.0, 1.0)
            pycolmap.DepthMap.from_array(d, lo, hi).write(str(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
            pycolmap.NormalMap.from_array(normals[k].astype(np.float32)).write(
                str(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin"))
        (ws / "stereo" / "fusion.cfg").write_text("\n".join(names) + "\n")
        options = pycolmap.StereoFusionOptions()
        options.min_num_pixels = int(params.min_views)
        options.max_depth_error = float(params.depth_tol)
        options.max_normal_error = float(params.normal_deg) if params.normal_deg > 0 else 90.0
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
