"""MVS stage, pure core: a dense point cloud on the CPU from registered cameras, in three phases.

1. View selection (`tasks.mvs.views`): each view's neighbours and depth range from the sparse model.
2. Depth maps from the chosen backend (`tasks.mvs.backends`): "sgbm" on the CPU by default,
   "patchmatch-cuda" (COLMAP's PatchMatch) where CUDA is at hand.
3. Fusion (`tasks.mvs.fusion`): the depth maps of every view into one cloud by multi-view
   consistency, the same for every backend.

Conventions: cameras are `data.cameras.CameraSet` (COLMAP pixel convention, top-left pixel
centre at (0.5, 0.5), OpenCV distortion); masks True = excluded; labels uint8 class ids.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from data.cameras import CameraSet
from tasks.mvs.backends import DEFAULT_BACKEND, backend
from tasks.mvs.backends.sgbm import SGBMSettings
from tasks.mvs.fusion import DenseCloud, FusionSettings, fuse_depth_maps, fuse_depth_maps_colmap
from tasks.mvs.views import ViewSelection, overlapping_views, select_neighbours

Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class MVSParams:
    """Everything dense matching computes with: resolution, view selection, the backend and its
    settings (`depth`, that backend's Settings), fusion. How the defaults were chosen, with the
    figures and the command: docs/ARCHITECTURE.md, "Dense matching".
    """
    max_image_size: int = 1024           # stereo runs on images downscaled to this longest side (0: as given)
    views: ViewSelection = field(default_factory=ViewSelection)
    backend: str = DEFAULT_BACKEND
    depth: object = field(default_factory=SGBMSettings)
    fusion: FusionSettings = field(default_factory=FusionSettings)


# the per-view figures the stage keeps (`mvs.json`'s per_view) and sums (its totals)
PER_VIEW_STATS = ("pairs", "valid", "removed_by_mask", "rejected_by_label", "rejected_by_agreement",
                  "lone_pair_pixels", "depth_pixels", "seconds")


def view_figures(stats: dict) -> dict:
    """One view's PER_VIEW_STATS from its depth map's statistics: a figure that the backend does not
    count, or that a view without a depth map (no neighbour, no sparse point) lacks, is 0."""
    return {k: stats.get(k) or 0 for k in PER_VIEW_STATS}


class ViewArrays(Sequence):
    """Each view's arrays (a dict per view, from `load(k)`) loaded when asked for, the `capacity`
    most recently used kept (None: every one): so that a block's depth maps and fusion hold the
    views they work on, not the survey's. `column(key)` is the sequence of one array of every
    view (None where a view has none), which the backends and fusion index like a list."""

    def __init__(self, count: int, load: Callable[[int], dict], capacity: int | None = None):
        self.count, self.load, self.capacity = int(count), load, capacity
        self._held: OrderedDict[int, dict] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, k: int) -> dict:
        if not 0 <= k < self.count:
            raise IndexError(k)
        with self._lock:  # depth maps are computed in threads (one load per view, not one per thread)
            if k in self._held:
                self._held.move_to_end(k)
                return self._held[k]
            arrays = self.load(k)
            self._held[k] = arrays
            if self.capacity is not None:
                while len(self._held) > max(self.capacity, 1):
                    self._held.popitem(last=False)
            return arrays

    def column(self, key: str) -> "Sequence":
        return _Column(self, key)


class _Column(Sequence):
    """One array of every view of a sequence of per-view dicts."""

    def __init__(self, views: Sequence, key: str):
        self.views, self.key = views, key

    def __len__(self) -> int:
        return len(self.views)

    def __getitem__(self, k: int):
        return self.views[k].get(self.key)


@dataclass
class ViewPlan:
    """The cameras at stereo resolution (`scale` of the given ones) and the neighbours of the
    views planned (None for the others): what depth maps and fusion compute with, the same for a
    block of views as for all."""
    cameras: CameraSet
    scale: float
    neighbours: list[list[int] | None]


def scaled_cameras(cameras: CameraSet, max_size: int) -> tuple[CameraSet, float]:
    """Cameras downscaled so that the longest image side is at most max_size (0: as given)."""
    longest = int(max(max(cameras.widths), max(cameras.heights))) if len(cameras) else 0
    if max_size <= 0 or longest <= max_size:
        return cameras, 1.0
    s = max_size / longest
    K = cameras.K.copy()
    widths, heights = [], []
    for k in range(len(cameras)):
        w, h = int(cameras.widths[k]), int(cameras.heights[k])
        size = (max(1, round(w * s)), max(1, round(h * s)))
        K[k][0, :] *= size[0] / w
        K[k][1, :] *= size[1] / h
        K[k][2] = (0, 0, 1)
        widths.append(size[0])
        heights.append(size[1])
    scaled = CameraSet(list(cameras.names), K, cameras.dist.copy(), cameras.cam_from_world.copy(),
                       np.array(widths), np.array(heights), cameras.image_ids)
    return scaled, s


def scaled_view(cameras: CameraSet, k: int, image, mask=None, label=None) -> dict:
    """View k's image, mask (True = excluded) and label map at its camera's size in `cameras`."""
    size = (int(cameras.widths[k]), int(cameras.heights[k]))
    same = tuple(image.shape[:2]) == (size[1], size[0])
    return {"image": image if same else cv2.resize(image, size, interpolation=cv2.INTER_AREA),
            "mask": None if mask is None else (mask if same else cv2.resize(
                mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0),
            "label": None if label is None else (label if same else cv2.resize(
                label, size, interpolation=cv2.INTER_NEAREST))}


def plan_views(cameras: CameraSet, sparse, params: MVSParams = MVSParams(), views: list[int] | None = None
               ) -> ViewPlan:
    """Stereo resolution and the neighbours of `views` (None: every view) from the cameras and
    the sparse model (`sparse` = xyz, point_index, camera_index), before any image is read."""
    cams, scale = scaled_cameras(cameras, params.max_image_size)
    return ViewPlan(cams, scale, select_neighbours(cams, *sparse, params.views, views=views))


def per_view_backend(params: MVSParams) -> bool:
    """Whether the backend computes depth maps a few views at a time (each from its own and its
    neighbours' images: `PER_VIEW`), so that a block of views can be one task."""
    return bool(getattr(backend(params.backend), "PER_VIEW", False))


def checked_backend(params: MVSParams):
    """The backend module of `params`, after its own check (can it run here?) and a check that
    `params.depth` is its Settings (ValueError)."""
    depth_backend = backend(params.backend)
    if not isinstance(params.depth, depth_backend.Settings):
        raise ValueError(f"MVS: backend {params.backend!r} takes {depth_backend.Settings.__name__}, "
                         f"not {type(params.depth).__name__}")
    depth_backend.check()
    return depth_backend


def view_depth_maps(plan: ViewPlan, views: list[int] | None, inputs: Sequence, sparse,
                    params: MVSParams = MVSParams(), progress: Progress | None = None) -> list:
    """The backend's depth maps (`DepthResult`s) of `views` (None: every view, the only choice
    for a backend that is not `per_view_backend`); `inputs[k]` is view k's `scaled_view` dict."""
    depth_backend = checked_backend(params)
    columns = [_Column(inputs, key) for key in ("image", "mask", "label")]
    extra = {}
    if views is not None:
        if not per_view_backend(params):
            raise ValueError(f"backend {params.backend!r} computes every view's depth map at once")
        extra["views"] = list(views)
    return depth_backend.depth_maps(plan.cameras, *columns, sparse, plan.neighbours, params.depth, progress, **extra)


def fuse_views(plan: ViewPlan, depths, normals, images, labels, partners, sparse,
               params: MVSParams = MVSParams()) -> DenseCloud:
    """Fusion of every view's depth map (sequences indexed by view, lists or `ViewArrays`
    columns), by our method or COLMAP's."""
    cams, fusion = plan.cameras, params.fusion
    if fusion.method == "colmap":  # it cannot ask a lone pair's depths for one view more: left out
        confirmed = _Confirmed(depths, partners)
        return fuse_depth_maps_colmap(cams, confirmed, normals, images, sparse, fusion)
    overlaps = overlapping_views(len(cams), sparse[1], sparse[2], fusion.max_views)
    return fuse_depth_maps(cams, depths, normals, images, labels if fusion.label_check else None,
                           fusion, candidates=overlaps, partners=partners)


class _Confirmed(Sequence):
    """Depth maps less the depths one pair alone gave (COLMAP's fusion cannot confirm them)."""

    def __init__(self, depths, partners):
        self.depths, self.partners = depths, partners

    def __len__(self) -> int:
        return len(self.depths)

    def __getitem__(self, k: int):
        d, partner = self.depths[k], self.partners[k]
        return d if partner is None else np.where(partner < 0, d, 0).astype(d.dtype)


def view_neighbours(plan: ViewPlan) -> dict[str, list[str]]:
    """The planned views' neighbours by name."""
    names = plan.cameras.names
    return {names[i]: [names[j] for j in nb] for i, nb in enumerate(plan.neighbours) if nb is not None}


def mvs_stats(plan: ViewPlan, per_view: list[dict], neighbours: dict[str, list[str]], cloud: DenseCloud,
              backend_name: str, depth_seconds: float, seconds: float) -> dict:
    """The stage's statistics (see `run_mvs`) from each view's depth-map figures, every view's
    neighbours (by name) and the cloud."""
    cams = plan.cameras
    per_view = [view_figures(s) for s in per_view]
    valid = sum(s["valid"] for s in per_view)
    removed = sum(s["removed_by_mask"] for s in per_view)
    return {
        "dense_points": len(cloud),
        "views": len(cams),
        "scale": plan.scale,
        "backend": backend_name,
        "neighbours": {name: neighbours[name] for name in cams.names},
        "valid_depth_estimates": valid,
        "removed_by_mask": removed,
        "removed_by_mask_pct": 100.0 * removed / max(valid, 1),
        "rejected_by_label": sum(s["rejected_by_label"] for s in per_view),
        "rejected_by_label_fusion": cloud.stats.get("rejected_by_label", 0),
        "rejected_by_agreement": sum(s["rejected_by_agreement"] for s in per_view),
        "lone_pair_pixels": sum(s["lone_pair_pixels"] for s in per_view),
        "depth_pixels": sum(s["depth_pixels"] for s in per_view),
        "per_view": dict(zip(cams.names, per_view)),
        "fusion": cloud.stats,
        "depth_seconds": depth_seconds,
        "fusion_seconds": cloud.stats["seconds"],
        "seconds": seconds,
    }


def run_mvs(cameras: CameraSet, images, masks, labels, sparse_xyz, point_index, camera_index,
            params: MVSParams = MVSParams(), progress: Progress | None = None) -> DenseCloud:
    """Depth maps for every camera, then fusion: the MVS stage without I/O and in memory (the
    stage itself runs `view_depth_maps` per block of views and fuses from their files).

    images: RGB uint8 per camera (same order as `cameras`); masks: bool (True = excluded) or
    None; labels: uint8 class ids or None; sparse points with their tracks as parallel arrays
    (point_index, camera_index). `progress(done, n + 1, message)` is called after each of the n
    depth maps, as fusion starts, and after it: fusion counts as the last item.

    stats (cloud.stats): dense_points; valid_depth_estimates (per-pair depth estimates at
    reference pixels, disparity computed on the whole image, summed over views and pairs);
    removed_by_mask (those whose reference pixel, or matched neighbour pixel, is masked);
    removed_by_mask_pct = 100 * removed_by_mask / valid_depth_estimates; rejected_by_label
    (depth estimates whose matched pixel has another class); rejected_by_label_fusion (view
    supports refused in fusion for the same reason); rejected_by_agreement; lone_pair_pixels
    (depths one pair alone gave, see `sgbm.compute_depth_map`); depth_pixels;
    neighbours (name -> neighbour names); per_view; fusion; depth_seconds, fusion_seconds,
    seconds. Raises ValueError when the arrays do not match the cameras or `params.depth` is not
    the backend's Settings.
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
    checked_backend(params)
    sparse = (sparse_xyz, point_index, camera_index)
    plan = plan_views(cameras, sparse, params)
    inputs = [scaled_view(plan.cameras, k, images[k], masks[k], labels[k]) for k in range(n)]

    def depth_progress(done: int, total: int, message: str) -> None:
        if progress is not None:
            progress(done, total + 1, message)

    results = view_depth_maps(plan, None, inputs, sparse, params, depth_progress)
    t_depth = time.perf_counter() - t0
    if progress is not None:
        progress(n, n + 1, "fusing depth maps")
    cloud = fuse_views(plan, [r.depth for r in results], [r.normals for r in results],
                       [v["image"] for v in inputs], [v["label"] for v in inputs],
                       [r.partner for r in results], sparse, params)
    cloud.stats = mvs_stats(plan, [r.stats for r in results], view_neighbours(plan), cloud, params.backend,
                            t_depth, time.perf_counter() - t0)
    if progress is not None:
        progress(n + 1, n + 1, f"{len(cloud)} dense points")
    return cloud
