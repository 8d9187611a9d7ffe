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

import time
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
    settings (`depth`, that backend's Settings), fusion.

    Defaults chosen on training seeds 7 and 3 of the synthetic scene (12 views, 960x720,
    `--segmenter gt`, sky masked, SfM cameras; F-score at tau = 1 % of the object's size, "off"
    = farther than 10 tau from the truth, not counting real ground beyond the scene's box):
    - former (2 neighbours, both agreeing, full SGBM): seed 7 F 0.771, completeness 0.628
      (ground 0.293), 22 s; seed 3 F 0.859, completeness 0.754, 0.006 % off;
    - 4 neighbours, 2 agreeing, rows stretched 2x, SGBM 3-way: seed 7 F 0.904, completeness
      0.824, 43 s (alone, 4 neighbours gave F 0.861, the stretch 0.828; full SGBM 0.899 in
      twice the time);
    - and a depth that one neighbour alone matches kept for fusion to confirm with one view
      more (`sgbm.compute_depth_map`, `fusion.fuse_depth_maps`): seed 7 F 0.923, completeness
      0.857, 0.02 % off; seed 3 F 0.917, 0.848, 0.09 % off (accepting such depths without the
      extra view: seed 3 0.929 complete but 1.6 % off, below the ground);
    - and uniqueness ratio 5, fusion depth tolerance 1.5 %: seed 7 F 0.925, completeness 0.862,
      0.03 % off; seed 3 F 0.928, 0.867, 0.18 % off;
    - and a lone depth that its partner's image confirms (NCC >= 0.8 over 7x7) standing like
      one two pairs agree on, so that surfaces only two views see fill in (the defaults): seed 7
      F 0.944, completeness 0.896, 0.04 % off; seed 3 F 0.949, 0.906, 0.27 % off (NCC >= 0.9:
      seed 3 0.884, 0.19 % off).
    Tried and not kept: 6 neighbours and stretch 3 (within 0.005, slower), block 7 (0.02 less
    complete on seed 3); filling holes from the plane of the same-label depths around them (no
    gain: what was missed was ground 20-30 m away that only 2-3 views see past the building, not
    small holes).
    """
    max_image_size: int = 1024           # stereo runs on images downscaled to this longest side (0: as given)
    views: ViewSelection = field(default_factory=ViewSelection)
    backend: str = DEFAULT_BACKEND
    depth: object = field(default_factory=SGBMSettings)
    fusion: FusionSettings = field(default_factory=FusionSettings)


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
    depth_backend = backend(params.backend)
    if not isinstance(params.depth, depth_backend.Settings):
        raise ValueError(f"run_mvs: backend {params.backend!r} takes {depth_backend.Settings.__name__}, "
                         f"not {type(params.depth).__name__}")
    depth_backend.check()
    cams, imgs, msks, labs, scale = _downscale(cameras, images, masks, labels, params.max_image_size)
    sparse = (sparse_xyz, point_index, camera_index)
    neighbours = select_neighbours(cams, *sparse, params.views)

    def depth_progress(done: int, total: int, message: str) -> None:
        if progress is not None:
            progress(done, total + 1, message)

    results = depth_backend.depth_maps(cams, imgs, msks, labs, sparse, neighbours, params.depth, depth_progress)
    depths, normals, per_view = ([r.depth for r in results], [r.normals for r in results],
                                 [r.stats for r in results])
    t_depth = time.perf_counter() - t0
    if progress is not None:
        progress(n, n + 1, "fusing depth maps")
    if params.fusion.method == "colmap":  # it cannot ask a lone pair's depths for one view more: left out
        confirmed = [d if r.partner is None else np.where(r.partner < 0, d, 0).astype(d.dtype)
                     for d, r in zip(depths, results)]
        cloud = fuse_depth_maps_colmap(cams, confirmed, normals, imgs, sparse, params.fusion)
    else:
        overlaps = overlapping_views(n, point_index, camera_index, params.fusion.max_views)
        cloud = fuse_depth_maps(cams, depths, normals, imgs, labs if params.fusion.label_check else None,
                                params.fusion, candidates=overlaps, partners=[r.partner for r in results])
    valid = sum(s["valid"] for s in per_view)
    removed = sum(s["removed_by_mask"] for s in per_view)
    cloud.stats = {
        "dense_points": len(cloud),
        "views": n,
        "scale": scale,
        "backend": params.backend,
        "neighbours": {cams.names[i]: [cams.names[j] for j in nb] for i, nb in enumerate(neighbours)},
        "valid_depth_estimates": valid,
        "removed_by_mask": removed,
        "removed_by_mask_pct": 100.0 * removed / max(valid, 1),
        "rejected_by_label": sum(s["rejected_by_label"] for s in per_view),
        "rejected_by_label_fusion": cloud.stats.get("rejected_by_label", 0),
        "rejected_by_agreement": sum(s.get("rejected_by_agreement", 0) for s in per_view),
        "lone_pair_pixels": sum(s.get("lone_pair_pixels", 0) for s in per_view),
        "depth_pixels": sum(s["depth_pixels"] for s in per_view),
        "per_view": {cams.names[i]: {k: s.get(k) for k in ("pairs", "valid", "removed_by_mask", "rejected_by_label",
                                                           "lone_pair_pixels", "depth_pixels", "seconds")}
                     for i, s in enumerate(per_view)},
        "fusion": cloud.stats,
        "depth_seconds": t_depth,
        "fusion_seconds": cloud.stats["seconds"],
        "seconds": time.perf_counter() - t0,
    }
    if progress is not None:
        progress(n + 1, n + 1, f"{len(cloud)} dense points")
    return cloud
