"""Depth backend "patchmatch-cuda": COLMAP's PatchMatch stereo on a CUDA GPU (optional).

Needs the CUDA build of the same bindings (`pip install pycolmap-cuda12` in place of `pycolmap`)
and an NVIDIA GPU; `check` says so in one line before any work where either is missing, and
nothing else in the pipeline needs it. Distorted cameras are undistorted first (PatchMatch works
in pinhole geometry) and the depth and normal maps sampled back at every original pixel, so
fusion and scoring are the same as for any backend. Each view is matched against the neighbours
our view selection chose; masked pixels lose their depth afterwards (PatchMatch has no masks).
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from data.cameras import CameraSet, image_rays
from data.io import InputError
from tasks.mvs.colmap_workspace import write_workspace
from tasks.mvs.depth import DepthResult

NAME = "patchmatch-cuda"


@dataclass(frozen=True)
class PatchMatchSettings:
    """COLMAP's PatchMatchOptions that users set (their defaults are COLMAP's)."""
    window_radius: int = 5
    num_iterations: int = 5
    geom_consistency: bool = True
    filter_min_ncc: float = 0.1
    filter_min_num_consistent: int = 2


Settings = PatchMatchSettings
PARAMETERS = {"mvs_patchmatch_window_radius": "window_radius", "mvs_patchmatch_iterations": "num_iterations"}


def check() -> None:
    import pycolmap
    if not getattr(pycolmap, "has_cuda", False):
        raise InputError("--mvs-backend patchmatch-cuda needs pycolmap built with CUDA and an NVIDIA GPU: on such "
                         "a machine run `pip uninstall pycolmap && pip install pycolmap-cuda12`, or choose "
                         "--mvs-backend sgbm (the CPU backend)")


def _pinhole(cameras: CameraSet) -> CameraSet:
    return CameraSet(list(cameras.names), cameras.K.copy(), np.zeros_like(cameras.dist),
                     cameras.cam_from_world.copy(), cameras.widths.copy(), cameras.heights.copy(),
                     cameras.image_ids)


def _undistorted(cameras: CameraSet, i: int, image: np.ndarray) -> np.ndarray:
    if not cameras.is_distorted(i):
        return image
    size = (int(cameras.widths[i]), int(cameras.heights[i]))
    K = cameras.K_opencv(i)
    mx, my = cv2.initUndistortRectifyMap(K, cameras.dist[i], None, K, size, cv2.CV_32FC1)
    return cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _back_to_original(cameras: CameraSet, i: int, array: np.ndarray) -> np.ndarray:
    """A map in pinhole geometry sampled at every original (distorted) pixel, nearest neighbour."""
    if not cameras.is_distorted(i):
        return array
    H, W = int(cameras.heights[i]), int(cameras.widths[i])
    rays = image_rays(cameras, i, H, W)
    K = cameras.K[i]
    u = (K[0, 0] * rays[..., 0] + K[0, 2] - 0.5).astype(np.float32)
    v = (K[1, 1] * rays[..., 1] + K[1, 2] - 0.5).astype(np.float32)
    return cv2.remap(array, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def depth_maps(cameras: CameraSet, images, masks, labels, sparse, neighbours: list[list[int]],
               settings: PatchMatchSettings, progress=None) -> list[DepthResult]:
    import pycolmap
    t0 = time.perf_counter()
    pinhole = _pinhole(cameras)
    ws = Path(tempfile.mkdtemp(prefix="mvs-patchmatch-"))
    try:
        names = write_workspace(ws, pinhole, [_undistorted(cameras, i, im) for i, im in enumerate(images)], sparse)
        lines = []
        for i, name in enumerate(names):
            lines += [name, ", ".join(names[j] for j in neighbours[i]) if neighbours[i] else "__auto__, 20"]
        (ws / "stereo" / "patch-match.cfg").write_text("\n".join(lines) + "\n")
        options = pycolmap.PatchMatchOptions()
        for key, value in dataclasses.asdict(settings).items():
            setattr(options, key, value)
        if progress is not None:
            progress(0, len(cameras), "PatchMatch on the GPU")
        pycolmap.patch_match_stereo(str(ws), options=options)
        kind = "geometric" if settings.geom_consistency else "photometric"
        results = []
        for i, name in enumerate(names):
            depth_map, normal_map = pycolmap.DepthMap(), pycolmap.NormalMap()
            depth_map.read(str(ws / "stereo" / "depth_maps" / f"{name}.{kind}.bin"))
            normal_map.read(str(ws / "stereo" / "normal_maps" / f"{name}.{kind}.bin"))
            depth = _back_to_original(cameras, i, np.asarray(depth_map.to_array(), np.float32))
            normals = _back_to_original(cameras, i, np.asarray(normal_map.to_array(), np.float32))
            depth[~(depth > 0)] = 0
            valid = int((depth > 0).sum())
            removed = 0
            if masks is not None and masks[i] is not None:
                removed = int((depth[masks[i]] > 0).sum())
                depth[masks[i]] = 0
            normals[depth == 0] = 0
            results.append(DepthResult(depth, normals, {
                "pairs": len(neighbours[i]), "valid": valid, "removed_by_mask": removed,
                "rejected_by_label": 0, "depth_pixels": int((depth > 0).sum()),
                "seconds": (time.perf_counter() - t0) / len(cameras)}))
            if progress is not None:
                progress(i + 1, len(cameras), f"depth map {cameras.names[i]}: {results[-1].stats['depth_pixels']} px")
        return results
    finally:
        shutil.rmtree(ws, ignore_errors=True)
