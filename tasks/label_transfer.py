"""LabelTransfer, pure core: give 3D points the class that the images' label maps vote for.

The dense points' labels come from `fuse_probabilities`: every view's class probabilities summed
per point (the z-buffer as below); voting alone (`transfer_labels`) is kept beside them.
Ways in for voting:
- `transfer_labels` (dense points, no visibility lists): every point is projected into every
  camera; a view counts when the point lies in front of the camera, inside the image, and is not
  occluded according to a per-camera z-buffer. The view votes with the label under the
  projection, weighted by that pixel's segmentation confidence.
- `transfer_from_tracks` (sparse SfM points): each track observation is a vote; the track already
  says the point is visible there, so no z-buffer.
`transfer_labels_loop` is the same method as `transfer_labels` written as a plain per-point,
per-camera Python loop: the reference for the tests and the benchmark's baseline.

Semantics shared by all three (the tests pin them):
- Pixels follow COLMAP's convention (`data.cameras`): the projection (u, v) falls in pixel
  (row, col) = (floor(v), floor(u)); a view needs depth > 0 and 0 <= u < width, 0 <= v < height.
  Projection is `data.cameras.project_chunk` (what `CameraSet.project` runs), chunk by chunk;
  the loop reference calls `CameraSet.project` point by point.
- Z-buffer: each in-image point covers the (2r+1) x (2r+1) square of pixels around its own pixel
  (r = `splat_radius`, clipped to the image); a pixel's z-buffer depth is the least depth of the
  points covering it. A point is visible in a view when depth <= zbuffer(own pixel) *
  (1 + `depth_tolerance`), depths and product in float32 (relative precision 6e-8, far below any
  useful tolerance). Points outside the image or behind the camera neither vote nor occlude.
- Label 0 (unlabeled) pixels do not vote, nor do pixels of confidence 0 or with an id outside
  the class table (e.g. 255 "void"; `data.classes.colourise` also shows them as unlabeled). `votes` counts the views
  that voted. Weights are the confidences when `use_confidence` and confidences are given, else 1.
- The label with the largest summed weight wins; when the top two sums are exactly equal the point
  stays 0 and `ambiguous` is set. `agreement` is the top label's share of the point's total vote
  weight (0 where nothing voted; for a tie, the share of either tied label).
- Weights are summed in float64 in camera order (observation order for tracks), so the vectorised
  and the loop versions give bit-identical sums and therefore the same ties.

How `transfer_labels` is fast (measured on this 2-core machine; bench/bench_label_transfer.py):
- camera by camera, points in chunks of `chunk_size` (cache-sized): `cv2.transform` for the 3x4
  product (numpy's matmul is several times slower, and its OpenBLAS threads stall on a loaded
  machine), then the in-image test and flat pixel indices;
- the nearest-depth image is `np.minimum.at` on flat indices (numpy >= 1.25 has a fast path for
  it: ~1-4 ms per million points, no faster alternative found: sorting costs 30-60 ms);
- the square splat of radius r is exactly a min-filter of that image: one `cv2.erode`, whatever r;
- visibility and votes are gathers (`take`, `flatnonzero` + `take`: several times faster than
  boolean masks here); a point falls on one pixel per camera, so adding its vote is a plain
  gather-add-scatter with no repeated index (no `np.add.at`); the vote table is class-major
  (C, N) so the final tally is contiguous passes.
"""
from __future__ import annotations

from dataclasses import dataclass

from pathlib import Path

import cv2
import luigi
import numpy as np
import pyarrow as pa
from luigi.util import inherits

from data.cameras import CameraSet, project_chunk
from data.classes import CLASS_NAMES, NUM_CLASSES, UNLABELED, known_ids
from data.io import read_table, write_table
from data.geotags import parse_crs
from data.las import LAZ_AVAILABLE, LasCloud, read_las, write_las
from data.ply import ply_rgb, ply_xyz, read_ply, write_ply
from tasks.base import Stage, log
from tasks.params import at_least, checked
from tasks.mvs import MVS, DenseResult
from tasks.segment import Segment, SegmentedImages
from tasks.sfm import SfM, SparseModel


@dataclass(frozen=True)
class TransferParams:
    """How views are accepted and weighted.

    depth_tolerance: relative; visible when depth <= zbuffer * (1 + depth_tolerance).
    splat_radius: pixels; each point occludes the (2r+1)^2 square around its pixel (0 = one pixel).
    use_confidence: weight votes by the per-pixel segmentation confidence (when given).
    chunk_size: points projected at once (bounds the projection's temporaries).
    """
    depth_tolerance: float = 0.01
    splat_radius: int = 1
    use_confidence: bool = True
    chunk_size: int = 65_536

    def __post_init__(self):
        for name in ("splat_radius", "chunk_size"):  # accept 1.0 for 1
            value = getattr(self, name)
            if isinstance(value, float) and value.is_integer():
                object.__setattr__(self, name, int(value))
        if not self.depth_tolerance >= 0:
            raise ValueError(f"depth_tolerance must be >= 0, got {self.depth_tolerance}")
        if int(self.splat_radius) != self.splat_radius or self.splat_radius < 0:
            raise ValueError(f"splat_radius must be a non-negative integer, got {self.splat_radius}")
        if int(self.chunk_size) != self.chunk_size or self.chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {self.chunk_size}")


@dataclass
class TransferResult:
    """Per point: labels uint8, votes uint16 (views that voted), agreement float32 (winner's share
    of the vote weight), ambiguous bool (exact tie between the top two -> label 0)."""
    labels: np.ndarray
    votes: np.ndarray
    agreement: np.ndarray
    ambiguous: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)


# --------------------------------------------------------------------------- input checks

def _check_points(points) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {points.shape}")
    if points.dtype != np.float64 and points.dtype != np.float32:
        points = points.astype(np.float64)
    return points


def _check_maps(cameras: CameraSet, label_maps, confidences, params: TransferParams):
    """Validate label maps / confidences against the cameras; return (label maps, weight maps or
    None, number of label bins)."""
    if len(label_maps) != len(cameras):
        raise ValueError(f"{len(label_maps)} label maps for {len(cameras)} cameras: give one per camera, "
                         "in the CameraSet's order")
    use_conf = params.use_confidence and confidences is not None
    if use_conf and len(confidences) != len(cameras):
        raise ValueError(f"{len(confidences)} confidence maps for {len(cameras)} cameras: give one per "
                         "camera or None")
    maps, weights = [], [] if use_conf else None
    for i in range(len(cameras)):
        shape = (int(cameras.heights[i]), int(cameras.widths[i]))
        labels = np.asarray(label_maps[i])
        if labels.shape != shape:
            raise ValueError(f"label map {i} ({cameras.names[i]}) has shape {labels.shape}, but its camera "
                             f"is {shape[1]}x{shape[0]}: label maps must be (height, width) at the "
                             "cameras' resolution")
        if labels.dtype != np.uint8:
            if labels.size and (labels.min() < 0 or labels.max() > 255):
                raise ValueError(f"label map {i} ({cameras.names[i]}) holds values outside 0..255")
            labels = labels.astype(np.uint8)
        if labels.size and labels.max() >= NUM_CLASSES:
            labels = known_ids(labels)  # e.g. 255 = "void"
        maps.append(np.ascontiguousarray(labels))
        if use_conf:
            conf = np.ascontiguousarray(confidences[i], dtype=np.float32)
            if conf.shape != shape:
                raise ValueError(f"confidence map {i} ({cameras.names[i]}) has shape {conf.shape}, "
                                 f"expected {shape}")
            if conf.size and not (conf.min() >= 0 and conf.max() < np.inf):  # NaN fails too
                raise ValueError(f"confidence map {i} ({cameras.names[i]}) holds negative, NaN or "
                                 "infinite values; confidences must lie in [0, 1]")
            weights.append(conf)
    return maps, weights, NUM_CLASSES


# --------------------------------------------------------------------------- vote tally

def _tally(weight_sums: np.ndarray, votes: np.ndarray) -> TransferResult:
    """Winner, tie flag and agreement from class-major (C, N) float64 weight sums and per-point
    vote counts. Row 0 (unlabeled) is ignored: the vectorised path parks label-0 votes there.
    (Class-major: every step below is a contiguous pass; numpy's reductions along a short last
    axis of an (N, C) table are several times slower.)
    """
    n_bins, n = weight_sums.shape
    per_class = weight_sums[1:]
    top = per_class.max(axis=0) if n_bins > 1 else np.zeros(n)
    winner = np.zeros(n, np.uint8)
    at_top = np.zeros(n, np.uint8)
    for k in range(n_bins - 1, 0, -1):
        hit = weight_sums[k] == top
        np.copyto(winner, k, where=hit)
        at_top += hit
    total = per_class.sum(axis=0) if n_bins > 1 else np.zeros(n)
    voted = top > 0
    ambiguous = voted & (at_top >= 2)
    labels = np.where(voted & ~ambiguous, winner, UNLABELED).astype(np.uint8)
    agreement = np.zeros(n, np.float32)
    np.divide(top, total, out=agreement, where=voted, casting="unsafe")
    return TransferResult(labels, _votes_u16(votes), agreement, ambiguous)


def _votes_u16(votes: np.ndarray) -> np.ndarray:
    return np.minimum(votes, np.iinfo(np.uint16).max).astype(np.uint16)


# --------------------------------------------------------------------------- dense: z-buffer

def transfer_labels(points, cameras: CameraSet, label_maps, confidences=None,
                    params: TransferParams = TransferParams(), progress=None) -> TransferResult:
    """Label every point by a z-buffered vote of all cameras (no visibility lists needed);
    `progress(done, total, message)` after each camera that sees a point.

    points (N, 3) world coordinates; label_maps[i] uint8 (height_i, width_i) for camera i;
    confidences[i] float32 in [0, 1] of the same shape, or None. Memory: a (C, N) float64 vote
    table (C = 8 classes: 64 MB per million points), an int32 id + int32 pixel + float32 depth
    record of the camera at hand's in-image points (12 MB per million), float64 points (a copy
    only if they are not already float64), one float32 z-buffer and its eroded copy, and
    temporaries for `chunk_size` points; label and confidence maps are read in place.
    """
    points = _check_points(points)
    maps, weights, n_bins = _check_maps(cameras, label_maps, confidences, params)
    n = len(points)
    sums = np.zeros((n_bins, n), np.float64)  # class-major: sums[label, point]
    votes = np.zeros(n, np.int32)
    if n == 0 or len(cameras) == 0:
        return _tally(sums, votes)
    flat_sums = sums.reshape(-1)
    index_type = np.int32 if n * n_bins < 2**31 else np.int64
    for i, point_id, pixel in visible_points(points, cameras, params, index_type):
        label = maps[i].reshape(-1).take(pixel)
        # Every visible point adds its weight to its label's row of the table; label 0 goes to
        # row 0, which the tally ignores, and weight 0 adds nothing: cheaper than filtering.
        # Each point falls on one pixel per camera, so no index repeats: gather, add, scatter is
        # exact (no np.add.at needed).
        flat = label.astype(point_id.dtype)
        flat *= n
        flat += point_id
        if weights is None:
            weight = 1.0
            votes[point_id] += label != UNLABELED
        else:
            weight = weights[i].reshape(-1).take(pixel)
            votes[point_id] += (label != UNLABELED) & (weight > 0)
        gathered = flat_sums.take(flat)
        gathered += weight
        flat_sums.put(flat, gathered)
        if progress:
            progress(i + 1, len(cameras), cameras.names[i])
    return _tally(sums, votes)


def visible_points(points, cameras: CameraSet, params: TransferParams = TransferParams(), index_type=np.int64):
    """For each camera i in turn, (i, point ids, flat pixel indices row * width + col) of the
    points it sees: in front, inside the image, and no farther than the z-buffer (nearest depth
    splatted over the (2r+1)^2 square) times (1 + depth_tolerance)."""
    n = len(points)
    points3 = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)  # cv2's layout
    # The in-image points of the camera at hand: id, flat pixel index, depth.
    ids = np.empty(n, index_type)
    pixels = np.empty(n, np.int64 if int(np.max(cameras.widths * cameras.heights, initial=0)) >= 2**31
                      else np.int32)
    depths = np.empty(n, np.float32)
    kernel = np.ones((2 * params.splat_radius + 1,) * 2, np.uint8) if params.splat_radius else None
    scale = np.float32(1.0 + params.depth_tolerance)
    for i in range(len(cameras)):
        h, w = int(cameras.heights[i]), int(cameras.widths[i])
        count, zbuf = _project_and_zbuffer(points3, cameras, i, params.chunk_size, ids, pixels, depths)
        if count == 0:
            continue
        if kernel is not None:  # the square splat is a min-filter of the nearest-depth image
            zbuf = cv2.erode(zbuf.reshape(h, w), kernel, borderType=cv2.BORDER_CONSTANT,
                             borderValue=np.inf).reshape(-1)
        zbuf *= scale  # float32, the same product the loop forms: zbuffer * (1 + tolerance)
        # (take and flatnonzero + take: several times faster than [] and boolean masks here)
        visible = np.flatnonzero(depths[:count] <= zbuf.take(pixels[:count]))
        yield i, ids.take(visible), pixels.take(visible)


def _project_and_zbuffer(points3, cameras: CameraSet, i: int, chunk: int, ids, pixels, depths):
    """Project all points into camera i chunk by chunk; record the in-image points' ids, flat
    pixel indices and depths in ids/pixels/depths; return their count and the per-pixel nearest
    depth, float32 (inf where nothing lands)."""
    h, w = int(cameras.heights[i]), int(cameras.widths[i])
    projection = cameras.projection(i)
    zbuf = np.full(h * w, np.inf, np.float32)  # float32: half the cache traffic, ~12 % faster
    count = 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for start in range(0, len(points3), chunk):
            u, v, depth = project_chunk(points3[start:start + chunk], projection)
            inside = depth > 0  # NaN and inf fail every test below
            inside &= u >= 0
            inside &= u < w
            inside &= v >= 0
            inside &= v < h
            sel = np.flatnonzero(inside)
            k = len(sel)
            if k == 0:
                continue
            end = count + k
            pixel = pixels[count:end]
            np.multiply(v.take(sel).astype(pixel.dtype), w, out=pixel)  # u, v >= 0: trunc = floor
            pixel += u.take(sel).astype(pixel.dtype)
            depths[count:end] = depth.take(sel)  # rounded to float32
            np.add(sel, start, out=ids[count:end], casting="unsafe")
            np.minimum.at(zbuf, pixel, depths[count:end])
            count = end
    return count, zbuf


# --------------------------------------------------------------------------- dense: probabilities

@dataclass
class FusedLabels:
    """Per point: the fused class probabilities (N, C) float32 (rows sum to 1; 0 where no view
    saw it), the most probable class (0 where none saw it or the top two tie: `ambiguous`), its
    margin over the second (p1 - p2) and the distribution's entropy (nats), views that saw it."""
    probabilities: np.ndarray
    labels: np.ndarray
    margin: np.ndarray
    entropy: np.ndarray
    views: np.ndarray
    ambiguous: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)


def fuse_probabilities(points, cameras: CameraSet, probability_maps, params: TransferParams = TransferParams(),
                       progress=None) -> FusedLabels:
    """Fuse every view's class probabilities per point, with the z-buffer of `transfer_labels`:
    each view that sees a point adds its pixel's probabilities of the classes (probability_maps[i]:
    (H, W, C) uint8, value/255; class 0, unlabeled, says nothing). Where a vote counts a view's
    argmax (weighted by its confidence), fusion also counts what the view thought second: two
    views torn 51/49 between building and window, and one sure of window, give window.

    The views are not weighted by how finely they see the surface (focal x cos(angle) / distance):
    measured on training seed 7, that gave the same labels with the shipped model (0.9153 against
    0.9153) and worse ones with label maps 30 % wrong (0.9185 against 0.9249), where a near view's
    error then outweighs two far views that are right.
    """
    points = _check_points(points)
    n, n_classes = len(points), NUM_CLASSES
    sums = np.zeros((n_classes, n), np.float64)
    views = np.zeros(n, np.int32)
    for i, point_id, pixel in visible_points(points, cameras, params):
        probabilities = np.asarray(probability_maps[i]).reshape(-1, n_classes).take(pixel, axis=0)
        probabilities[:, UNLABELED] = 0  # an unlabeled pixel (a ground-truth map's void) says nothing
        sums[:, point_id] += probabilities.T
        views[point_id] += probabilities.any(axis=1)
        if progress:
            progress(i + 1, len(cameras), cameras.names[i])
    sums *= 1 / 255.0
    return fused_labels(sums, views)


def winning_class(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row of (R, C) non-negative class weights: the class with the most weight (uint8; class
    0, unlabeled, never wins), 0 where a row has none or its top two tie; and the top two weights."""
    ranked = np.sort(weights[:, 1:], axis=1)
    top, second = ranked[:, -1], ranked[:, -2]
    labels = np.where((top > 0) & (top > second), 1 + weights[:, 1:].argmax(axis=1), UNLABELED)
    return labels.astype(np.uint8), top, second


def fused_labels(sums: np.ndarray, views: np.ndarray, chunk: int = 1 << 20) -> FusedLabels:
    """FusedLabels from class-major (C, N) sums of probabilities (class 0's row is empty) and the
    views that saw each point, `chunk` points at a time (in float64 there), so that a survey's
    cloud needs no temporaries of its size."""
    n = sums.shape[1]
    probabilities = np.zeros(sums.shape[::-1], np.float32)
    labels = np.zeros(n, np.uint8)
    margin, entropy = np.zeros(n, np.float32), np.zeros(n, np.float32)
    ambiguous = np.zeros(n, bool)
    for start in range(0, n, chunk):
        rows = slice(start, start + chunk)
        part = np.asarray(sums[:, rows], np.float64)
        total = part.sum(axis=0)
        seen = total > 0
        fused = probabilities[rows]
        fused[seen] = (part[:, seen] / total[seen]).T
        labels[rows], top, second = winning_class(fused)
        ambiguous[rows] = seen & (top == second)
        margin[rows] = top - second
        with np.errstate(divide="ignore", invalid="ignore"):
            entropy[rows] = -np.sum(np.where(fused > 0, fused * np.log(fused), 0.0), axis=1)
    return FusedLabels(probabilities, labels, margin, entropy, _votes_u16(views), ambiguous)


# --------------------------------------------------------------------------- sparse: tracks

def transfer_from_tracks(n_points: int, point_index, camera_index, xy, label_maps, confidences=None,
                         params: TransferParams = TransferParams(), cameras: CameraSet | None = None
                         ) -> TransferResult:
    """Label sparse points from their track observations: observation m says point
    point_index[m] is seen by camera camera_index[m] at xy[m] = (u, v) in COLMAP pixels.

    Each observation inside its image votes with the label at (floor(v), floor(u)) (label 0 and
    confidence 0 do not vote). No z-buffer: the track already says the point is visible. Image
    sizes come from the label maps (or from `cameras`, when given, to check them). Only
    `params.use_confidence` matters here. A point observed twice in one image votes twice.
    """
    point_index = np.asarray(point_index, dtype=np.int64).reshape(-1)
    camera_index = np.asarray(camera_index, dtype=np.int64).reshape(-1)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if not len(point_index) == len(camera_index) == len(xy):
        raise ValueError(f"point_index ({len(point_index)}), camera_index ({len(camera_index)}) and xy "
                         f"({len(xy)}) must have one row per observation")
    n_cams = len(label_maps)
    if len(point_index) and (point_index.min() < 0 or point_index.max() >= n_points):
        raise ValueError(f"point_index must lie in 0..{n_points - 1}")
    if len(camera_index) and (camera_index.min() < 0 or camera_index.max() >= n_cams):
        raise ValueError(f"camera_index must lie in 0..{n_cams - 1} (one label map per camera)")
    if cameras is None:
        cameras = _sizes_only(label_maps)
    maps, weights, n_bins = _check_maps(cameras, label_maps, confidences, params)

    widths = np.asarray(cameras.widths, np.int64)[camera_index]
    heights = np.asarray(cameras.heights, np.int64)[camera_index]
    u, v = xy[:, 0], xy[:, 1]
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u < widths) & (v >= 0) & (v < heights)  # NaN fails
    sel = np.flatnonzero(inside)
    pixel = v[sel].astype(np.int64) * widths[sel] + u[sel].astype(np.int64)  # u, v >= 0: floor
    # Look labels and weights up camera by camera, in place, so observation order is kept.
    label = np.zeros(len(sel), np.uint8)
    weight = np.ones(len(sel))
    cams_of_sel = camera_index[sel]
    order = np.argsort(cams_of_sel, kind="stable")
    bounds = np.searchsorted(cams_of_sel[order], np.arange(n_cams + 1))
    for c in range(n_cams):
        group = order[bounds[c]:bounds[c + 1]]
        if len(group) == 0:
            continue
        label[group] = maps[c].reshape(-1).take(pixel[group])
        if weights is not None:
            weight[group] = weights[c].reshape(-1).take(pixel[group])
    keep = np.flatnonzero((label != UNLABELED) & (weight > 0))
    pid = point_index[sel].take(keep)
    # bincount adds in observation order: float64 sums, repeated (point, label) pairs allowed.
    sums = np.bincount(label.take(keep).astype(np.int64) * n_points + pid, weights=weight.take(keep),
                       minlength=n_points * n_bins).reshape(n_bins, n_points)
    votes = np.bincount(pid, minlength=n_points)
    return _tally(sums, votes)


def _sizes_only(label_maps) -> CameraSet:
    """A stand-in CameraSet that carries only image sizes (for `_check_maps`)."""
    shapes = [np.shape(m) for m in label_maps]
    if any(len(s) != 2 for s in shapes):
        raise ValueError("label maps must be single-channel (height, width) arrays")
    n = len(shapes)
    return CameraSet([str(i) for i in range(n)], np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 5)),
                     np.zeros((n, 3, 4)), np.array([s[1] for s in shapes], np.int64),
                     np.array([s[0] for s in shapes], np.int64))


# --------------------------------------------------------------------------- reference loop

def transfer_labels_loop(points, cameras: CameraSet, label_maps, confidences=None,
                         params: TransferParams = TransferParams()) -> TransferResult:
    """`transfer_labels` as a plain per-point, per-camera Python loop (the reference; slow).

    Pass 1, per camera: project each point, splat its depth into the z-buffer square by square.
    Pass 2, per point: for each camera in order, test visibility and add the label's weight.
    """
    points = _check_points(points)
    maps, weights, n_bins = _check_maps(cameras, label_maps, confidences, params)
    n, r = len(points), params.splat_radius
    scale = np.float32(1.0 + params.depth_tolerance)
    hits = []      # per camera: point -> (row, col, depth) or None
    zbuffers = []  # per camera: {row * width + col: nearest depth}; absent = inf
    for i in range(len(cameras)):
        h, w = int(cameras.heights[i]), int(cameras.widths[i])
        zbuf = {}
        hit = [None] * n
        for j in range(n):
            uv, depth = cameras.project(i, points[j:j + 1])
            u, v, d = float(uv[0, 0]), float(uv[0, 1]), float(depth[0])
            if not (d > 0 and 0 <= u < w and 0 <= v < h):
                continue
            row, col = int(np.floor(v)), int(np.floor(u))
            d = float(np.float32(d))  # depths are compared in float32
            hit[j] = (row, col, d)
            for rr in range(max(0, row - r), min(h, row + r + 1)):
                for cc in range(max(0, col - r), min(w, col + r + 1)):
                    key = rr * w + cc
                    if d < zbuf.get(key, float("inf")):
                        zbuf[key] = d
        hits.append(hit)
        zbuffers.append((zbuf, w))
    sums = np.zeros((n_bins, n), np.float64)
    votes = np.zeros(n, np.int64)
    for j in range(n):
        acc = [0.0] * n_bins
        count = 0
        for i in range(len(cameras)):
            hit = hits[i][j]
            if hit is None:
                continue
            row, col, d = hit
            zbuf, w = zbuffers[i]
            if not d <= float(np.float32(zbuf[row * w + col]) * scale):
                continue  # occluded
            label = int(maps[i][row, col])
            weight = 1.0 if weights is None else float(weights[i][row, col])
            if label == UNLABELED or not weight > 0:
                continue
            acc[label] += weight
            count += 1
        sums[:, j] = acc
        votes[j] = count
    return _tally(sums, votes)


# --- the Luigi task -------------------------------------------------------------------------

def _labeled_ply(kind: str) -> str:
    return f"{kind}_labeled.ply"


def _labels_table(kind: str) -> str:
    return f"{kind}_labels.parquet"


def _probabilities_table(kind: str) -> str:
    return f"{kind}_probabilities.parquet"


def _labeled_las(kind: str) -> str:
    return f"{kind}_labeled.las"


def _labeled_laz(kind: str) -> str:
    return f"{kind}_labeled.laz"


class LabelledClouds:
    """Read access to a folder of labelled clouds (`write_result`: LabelTransfer's, LabelDiffusion's):
    per kind ("sparse", "dense"), the labelled cloud, its per-point table (label, votes, agreement,
    ambiguous, ...), its fused class probabilities where written, and its LAS where written."""

    def __init__(self, folder: Path):
        self.dir = Path(folder)

    def ply_path(self, kind: str) -> Path:
        return self.dir / _labeled_ply(kind)

    def cloud(self, kind: str) -> dict[str, np.ndarray]:
        return read_ply(self.ply_path(kind))

    def labels(self, kind: str) -> np.ndarray:
        return self.column(kind, "label")

    def column(self, kind: str, name: str) -> np.ndarray:
        """One column of a kind's per-point table (`LABEL_COLUMNS`)."""
        return read_table(self.dir / _labels_table(kind)).column(name).to_numpy()

    def columns(self, kind: str, names) -> dict[str, np.ndarray]:
        """Several columns of a kind's per-point table, read once."""
        table = read_table(self.dir / _labels_table(kind))
        return {name: table.column(name).to_numpy() for name in names}

    def probabilities(self, kind: str) -> np.ndarray:
        """(N, NUM_CLASSES) float32: the fused class probabilities (`write_probabilities`)."""
        table = read_table(self.dir / _probabilities_table(kind))
        return np.stack([table.column(name).to_numpy() for name in CLASS_NAMES], axis=1)

    def las_path(self, kind: str) -> Path:
        """The LAS (a `.laz` of the same lies beside it where a LAZ backend was installed)."""
        return self.dir / _labeled_las(kind)

    def las(self, kind: str) -> LasCloud:
        return read_las(self.las_path(kind))


# The per-point tables' columns and their types (a table holds those its stage computes).
LABEL_COLUMNS = {"label": pa.uint8(), "votes": pa.uint16(), "agreement": pa.float32(), "ambiguous": pa.bool_(),
                 "margin": pa.float32(), "entropy": pa.float32(), "label_fused": pa.uint8(),
                 "ambiguous_fused": pa.bool_(), "label_votes": pa.uint8(), "ambiguous_votes": pa.bool_(),
                 "label_diffused": pa.uint8(), "geometry_rule": pa.uint8(), "wall": pa.int16(), "offset": pa.float32(),
                 "height": pa.float32(), "facing": pa.float32(), "verticality": pa.float32()}
# The table's columns as LAS extra bytes: their descriptions (at most 32 characters).
POINT_LABEL_DESCRIPTIONS = {"votes": "views that saw the point", "agreement": "winner's share (probability)",
                            "ambiguous": "1: top two tied, left unlabeled", "margin": "top minus second probability",
                            "entropy": "entropy of the classes", "label_fused": "class id before diffusion",
                            "ambiguous_fused": "1: tied before diffusion", "label_votes": "class id from voting alone",
                            "ambiguous_votes": "1: voting alone tied", "label_diffused": "class id before geometry",
                            "geometry_rule": "1 free 2 reveal 3 open 4 ground", "wall": "wall index (-1: none)",
                            "offset": "behind the wall (m or spacings)", "height": "above the ground",
                            "facing": "|cos| normal to wall normal", "verticality": "|cos| normal to up"}


def vote_columns(result: TransferResult) -> dict:
    return {"label": result.labels, "votes": result.votes, "agreement": result.agreement,
            "ambiguous": result.ambiguous}


def fused_columns(fused: FusedLabels, **earlier) -> dict:
    """A table of fused (or diffused) labels: agreement = the winner's probability; `earlier`: the
    columns of the labels they refine (label_votes=..., ambiguous_votes=...)."""
    return {"label": fused.labels, "votes": fused.views,
            "agreement": fused.probabilities.max(axis=1) if len(fused) else np.zeros(0, np.float32),
            "ambiguous": fused.ambiguous, "margin": fused.margin, "entropy": fused.entropy, **earlier}


def write_result(out_dir: Path, kind: str, xyz, rgb, columns: dict, las: bool = False,
                 georef: dict | None = None) -> None:
    """The labelled PLY of the contract (`columns["label"]`, `["votes"]`) and the per-point table
    beside it; with `las` also the PLY's points (float32, as it stores them) as LAS, and as LAZ
    where a LAZ backend is installed, with the table's other columns as extra bytes, in the CRS
    of `georef` (the SfM folder's, `tasks.sfm.read_georef`) where the survey is georeferenced."""
    write_ply(out_dir / _labeled_ply(kind), xyz, rgb, labels=columns["label"], votes=columns["votes"])
    write_table(out_dir / _labels_table(kind), columns, pa.schema([(name, LABEL_COLUMNS[name]) for name in columns]))
    if las:
        extra = {name: values for name, values in columns.items() if name != "label"}
        for name in [_labeled_las(kind)] + ([_labeled_laz(kind)] if LAZ_AVAILABLE else []):
            write_las(out_dir / name, np.asarray(xyz, np.float32), rgb, columns["label"], extra,
                      POINT_LABEL_DESCRIPTIONS, *((parse_crs(georef["crs"], "the SfM stage's georef"), georef["offset"])
                                                  if georef else ()))


def write_probabilities(out_dir: Path, kind: str, probabilities: np.ndarray) -> None:
    """(N, NUM_CLASSES) class probabilities per point, one float32 column per class name."""
    write_table(out_dir / _probabilities_table(kind), {name: probabilities[:, k] for k, name in enumerate(CLASS_NAMES)},
                pa.schema([(name, pa.float32()) for name in CLASS_NAMES]))


def labeled_cloud_publishes(kind: str, las: bool = False) -> dict[str, str]:
    """report.json artefact keys of a kind's labelled cloud written by `write_result`."""
    return {f"{kind}_labeled_ply": _labeled_ply(kind), **({f"{kind}_labeled_las": _labeled_las(kind)} if las else {})}


def summary(labels: np.ndarray, ambiguous: np.ndarray) -> dict:
    n = len(labels)
    return {"points": n,
            "labeled_pct": 100 * float(np.mean(labels != UNLABELED)) if n else None,
            "ambiguous_pct": 100 * float(np.mean(ambiguous)) if n else None}


@inherits(MVS)
class LabelTransfer(Stage):
    """Labels for every sparse point (from its track) and dense point (z-buffered views' class
    probabilities fused, and kept for LabelDiffusion; voting alone kept beside them for comparison).

    Publishes the sparse labelled PLY; the dense labels' final form is LabelDiffusion's."""
    stage = "transfer"
    publishes = labeled_cloud_publishes("sparse")
    depth_tolerance = checked(luigi.FloatParameter, "depth_tolerance", TransferParams.depth_tolerance, at_least(0),
                              "0.01", description="relative z-buffer depth tolerance")
    splat_radius = checked(luigi.IntParameter, "splat_radius", TransferParams.splat_radius, at_least(0), "1",
                           description="z-buffer splat radius in pixels")

    def requires(self):
        return {"segment": self.clone(Segment), "sfm": self.clone(SfM), "mvs": self.clone(MVS)}

    def settings(self) -> TransferParams:
        return TransferParams(depth_tolerance=self.depth_tolerance, splat_radius=self.splat_radius)

    def build(self, out_dir: Path) -> dict:
        segmentation = SegmentedImages(self.input_dir("segment"))
        sparse = SparseModel(self.input_dir("sfm"))
        cameras = sparse.cameras
        label_maps = [segmentation.labels(name) for name in cameras.names]
        confidences = [segmentation.confidence(name) for name in cameras.names]
        params = self.settings()

        sparse_result = transfer_from_tracks(len(sparse.points_xyz), sparse.track_point_index,
                                             sparse.track_camera_index, sparse.track_xy, label_maps,
                                             confidences, params, cameras=cameras)
        write_result(out_dir, "sparse", sparse.points_xyz, sparse.points_rgb, vote_columns(sparse_result))
        log.info("%s: sparse: %d points labelled", self.stage, len(sparse_result))

        dense = read_ply(DenseResult(self.input_dir("mvs")).ply_path)
        xyz = ply_xyz(dense)
        with self.step("views voted on the dense points") as progress:
            voted = transfer_labels(xyz, cameras, label_maps, confidences, params, progress)
        with self.step("views' probabilities fused on the dense points") as progress:
            fused = fuse_probabilities(xyz, cameras, segmentation.probability_maps(cameras.names), params, progress)
        write_result(out_dir, "dense", xyz, ply_rgb(dense),
                     fused_columns(fused, label_votes=voted.labels, ambiguous_votes=voted.ambiguous))
        write_probabilities(out_dir, "dense", fused.probabilities)
        log.info("%s: dense: %d points labelled", self.stage, len(fused))
        return {"sparse": summary(sparse_result.labels, sparse_result.ambiguous),
                "dense": summary(fused.labels, fused.ambiguous),
                "dense_votes": summary(voted.labels, voted.ambiguous)}
