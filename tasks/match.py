"""ConstrainedMatch: tie points matched only between features under the same label (pure core).

- `keypoint_labels`: the class under each keypoint.
- `match_descriptors`: brute-force nearest neighbours with Lowe's ratio test (and, by default,
  COLMAP's mutual cross-check), optionally constrained: a keypoint is compared only with the
  keypoints of the other image that carry the same label, and the ratio test is taken among those.
  Label 0 (unlabeled) only matches label 0.
- `select_pairs`: which image pairs to match.
- `verify_matches`: writes a COLMAP database (cameras, rigs, frames, images, keypoints, matches)
  and runs COLMAP's geometric verification on the CPU, leaving two-view geometries ready for
  incremental mapping.
"""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Iterable, Mapping

import cv2
import luigi
import numpy as np
import pyarrow as pa
from luigi.util import inherits

from data.cameras import Intrinsics
from data.io import InputError, write_table
from tasks.base import Stage, log, shared_parameter
from tasks.features import Features, read_features
from tasks.ingest import Ingest, IngestedImages
from tasks.segment import Segment, SegmentedImages

# Elements of the score block computed at once (float32: 64 MB).
_BLOCK_ELEMENTS = 16 * 1024 * 1024
# COLMAP's default focal length guess when nothing is known: 1.2 x the longest side.
DEFAULT_FOCAL_FACTOR = 1.2


# ----------------------------------------------------------------------------- labels
def keypoint_labels(keypoints: np.ndarray, label_map: np.ndarray) -> np.ndarray:
    """Label under each keypoint (N,) uint8: the pixel that holds it (COLMAP: col = floor(x))."""
    keypoints = np.asarray(keypoints)
    label_map = np.asarray(label_map)
    if label_map.ndim != 2:
        raise ValueError(f"label map must be 2-D, got shape {label_map.shape}")
    if len(keypoints) == 0:
        return np.zeros(0, np.uint8)
    h, w = label_map.shape
    cols = np.clip(np.floor(keypoints[:, 0]).astype(np.int64), 0, w - 1)
    rows = np.clip(np.floor(keypoints[:, 1]).astype(np.int64), 0, h - 1)
    return label_map[rows, cols].astype(np.uint8)


# ----------------------------------------------------------------------------- matching
def descriptor_metric(desc: np.ndarray) -> str:
    """"hamming" for binary descriptors (uint8 rows that are not 128-wide SIFT), else "l2"."""
    desc = np.asarray(desc)
    if desc.dtype == np.uint8 and desc.ndim == 2 and desc.shape[1] != 128:
        return "hamming"
    return "l2"


def _nn_l2(a: np.ndarray, b: np.ndarray, cross_check: bool):
    """Nearest / second-nearest L2 distances of rows of a among rows of b, blockwise with BLAS.

    One GEMM per block gives -|a_i - b_j|^2 / 2 directly: a is extended by (-|a|^2/2, 1) and b by
    (1, -|b|^2/2). Returns (j1 (Na,) best index in b, d1, d2 (Na,) distances, mutual (Na,) bool:
    a_i is also the nearest row of a to b_j1; ties may pass twice and are resolved by the caller).
    """
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    na, nb = len(a), len(b)
    ext_a = np.empty((na, a.shape[1] + 2), np.float32)
    ext_a[:, :-2] = a
    ext_a[:, -2] = -0.5 * np.einsum("ij,ij->i", a, a)
    ext_a[:, -1] = 1.0
    ext_bt = np.empty((b.shape[1] + 2, nb), np.float32)
    ext_bt[:-2] = b.T
    ext_bt[-2] = 1.0
    ext_bt[-1] = -0.5 * np.einsum("ij,ij->i", b, b)
    j1 = np.empty(na, np.int64)
    s1 = np.empty(na, np.float32)
    s2 = np.full(na, -np.inf, np.float32)
    col_best = np.full(nb, -np.inf, np.float32)
    step = max(1, _BLOCK_ELEMENTS // max(nb, 1))
    for s in range(0, na, step):
        e = min(na, s + step)
        score = ext_a[s:e] @ ext_bt            # -d^2 / 2
        rows = np.arange(e - s)
        j = score.argmax(axis=1)
        j1[s:e] = j
        s1[s:e] = score[rows, j]
        if cross_check:
            np.maximum(col_best, score.max(axis=0), out=col_best)
        if nb > 1:
            score[rows, j] = -np.inf
            s2[s:e] = score.max(axis=1)
    mutual = s1 >= col_best[j1] if cross_check else np.ones(na, bool)
    d1 = np.sqrt(np.maximum(-2.0 * s1, 0.0))
    d2 = np.full(na, np.inf, np.float32)
    finite = np.isfinite(s2)
    d2[finite] = np.sqrt(np.maximum(-2.0 * s2[finite], 0.0))
    return j1, d1, d2, mutual


def _nn_hamming(a: np.ndarray, b: np.ndarray, cross_check: bool):
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    na, nb = len(a), len(b)
    j1 = np.empty(na, np.int64)
    d1 = np.empty(na, np.float32)
    d2 = np.full(na, np.inf, np.float32)
    for row, knn in enumerate(matcher.knnMatch(a, b, k=2)):
        j1[row] = knn[0].trainIdx
        d1[row] = knn[0].distance
        if len(knn) > 1:
            d2[row] = knn[1].distance
    mutual = np.ones(na, bool)
    if cross_check:
        col_i = np.full(nb, -1, np.int64)
        for m in matcher.match(b, a):
            col_i[m.queryIdx] = m.trainIdx
        mutual = col_i[j1] == np.arange(na)
    return j1, d1, d2, mutual


def _match_group(a, b, ratio_threshold, metric, cross_check):
    """Matches (M, 2) between two descriptor sets and their distances (M,)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    nn = _nn_hamming if metric == "hamming" else _nn_l2
    j1, d1, d2, mutual = nn(a, b, cross_check)
    # ratio test; a lone candidate (no second neighbour) passes it
    keep = (d1 < ratio_threshold * d2) & mutual
    idx1 = np.flatnonzero(keep)
    idx2, dist = j1[idx1], d1[idx1]
    if len(idx2):
        # one match per keypoint of the second image: keep the closest (the first on ties)
        order = np.lexsort((dist, idx2))
        first = np.ones(len(order), bool)
        first[1:] = idx2[order][1:] != idx2[order][:-1]
        sel = np.sort(order[first])
        idx1, idx2, dist = idx1[sel], idx2[sel], dist[sel]
    return np.stack([idx1, idx2], axis=1), dist


def match_descriptors(desc1: np.ndarray, desc2: np.ndarray, ratio_threshold: float = 0.65,
                      labels1: np.ndarray | None = None, labels2: np.ndarray | None = None,
                      metric: str | None = None, cross_check: bool = True) -> np.ndarray:
    """Brute-force matches (M, 2) int32 [index in desc1, index in desc2], sorted by the first column.

    Lowe's ratio test: keep the nearest neighbour when its distance is strictly below
    `ratio_threshold` x the second nearest's. `metric`: "l2" (SIFT, computed in float32) or
    "hamming" (ORB); by default chosen from the descriptors (`descriptor_metric`). `cross_check`
    (COLMAP's default) also requires the match to be the nearest neighbour in the other direction;
    without it, each keypoint of image 2 keeps only its closest match.
    With `labels1` and `labels2` the search is constrained: a keypoint is compared only with the
    keypoints of the same label in the other image, the ratio test and cross-check are taken among
    those, and label 0 (unlabeled) only matches label 0.
    """
    desc1, desc2 = np.asarray(desc1), np.asarray(desc2)
    if desc1.ndim != 2 or desc2.ndim != 2 or (len(desc1) and len(desc2) and desc1.shape[1] != desc2.shape[1]):
        raise ValueError(f"descriptor arrays must be (N, D) with the same D; got {desc1.shape} and {desc2.shape}")
    metric = metric or descriptor_metric(desc1 if len(desc1) else desc2)
    if metric not in ("l2", "hamming"):
        raise ValueError(f"unknown metric {metric!r}; use 'l2' or 'hamming'")
    if (labels1 is None) != (labels2 is None):
        raise ValueError("give labels for both images or for neither")
    if labels1 is None:
        matches, _ = _match_group(desc1, desc2, ratio_threshold, metric, cross_check)
        return matches.astype(np.int32)
    labels1, labels2 = np.asarray(labels1).ravel(), np.asarray(labels2).ravel()
    if len(labels1) != len(desc1) or len(labels2) != len(desc2):
        raise ValueError(f"{len(labels1)} and {len(labels2)} labels for {len(desc1)} and {len(desc2)} descriptors")
    parts = []
    for label in np.intersect1d(labels1, labels2):
        idx1 = np.flatnonzero(labels1 == label)
        idx2 = np.flatnonzero(labels2 == label)
        local, _ = _match_group(desc1[idx1], desc2[idx2], ratio_threshold, metric, cross_check)
        if len(local):
            parts.append(np.stack([idx1[local[:, 0]], idx2[local[:, 1]]], axis=1))
    if not parts:
        return np.zeros((0, 2), np.int32)
    matches = np.concatenate(parts)
    return matches[np.argsort(matches[:, 0], kind="stable")].astype(np.int32)


def match_all(descriptors: Mapping[str, np.ndarray], pairs: Iterable[tuple[str, str]],
              ratio_threshold: float = 0.65, labels: Mapping[str, np.ndarray] | None = None,
              metric: str | None = None, cross_check: bool = True, progress=None) -> dict[tuple[str, str], np.ndarray]:
    """`match_descriptors` over `pairs`, constrained when `labels` ({name: (N,) labels}) is given.

    Pairs run one after another: the L2 path is BLAS-bound and already uses every core.
    `progress(done, total, message)` is called every tenth of the pairs.
    """
    out = {}
    pairs = list(pairs)
    every = max(1, len(pairs) // 10)
    for k, (a, b) in enumerate(pairs):
        la = lb = None
        if labels is not None:
            la, lb = labels[a], labels[b]
        out[(a, b)] = match_descriptors(descriptors[a], descriptors[b], ratio_threshold, la, lb,
                                        metric=metric, cross_check=cross_check)
        if progress and ((k + 1) % every == 0 or k + 1 == len(pairs)):
            progress(k + 1, len(pairs), f"{a}-{b}: {len(out[(a, b)])} matches")
    return out


# ----------------------------------------------------------------------------- pairs
def select_pairs(names: list[str], mode: str = "exhaustive", window: int = 10,
                 exhaustive_max: int = 50) -> list[tuple[str, str]]:
    """Image pairs to match, in the order of `names`.

    "exhaustive": every pair (i < j). "sequential": each image with the next `window` images
    (for ordered captures). "auto": exhaustive up to `exhaustive_max` images, else sequential.
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    if mode == "auto":
        mode = "exhaustive" if len(names) <= exhaustive_max else "sequential"
    if mode == "exhaustive":
        return list(itertools.combinations(names, 2))
    if mode == "sequential":
        if window < 1:
            raise ValueError(f"sequential pairing needs window >= 1, got {window}")
        return [(names[i], names[j]) for i in range(len(names))
                for j in range(i + 1, min(len(names), i + 1 + window))]
    raise ValueError(f"unknown pairing mode {mode!r}; use 'exhaustive', 'sequential' or 'auto'")


# ----------------------------------------------------------------------------- verification
def _camera_for(intrinsics: Intrinsics | None, width: int, height: int, name: str):
    import pycolmap
    if intrinsics is not None:
        if abs(width / height - intrinsics.width / intrinsics.height) > 0.01 * intrinsics.width / intrinsics.height:
            raise InputError(
                f"image {name} is {width}x{height} but camera.txt describes a "
                f"{intrinsics.width}x{intrinsics.height} camera (another aspect ratio): all images must "
                "come from that camera at its orientation; remove camera.txt or the odd images")
        scaled = intrinsics.scaled(width, height)
        camera = pycolmap.Camera.create_from_model_name(1, scaled.model, 1.0, width, height)
        camera.params = np.asarray(scaled.params, dtype=np.float64)
        camera.has_prior_focal_length = True
    else:
        focal = DEFAULT_FOCAL_FACTOR * max(width, height)
        camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", focal, width, height)
        camera.has_prior_focal_length = False
    return camera


def two_view_geometry_options(seed: int | None = 0, **overrides):
    """COLMAP's TwoViewGeometryOptions (defaults), seeded for repeatable runs.

    `overrides` set attributes by name; names starting with `ransac_` set `options.ransac.<rest>`.
    """
    import pycolmap
    options = pycolmap.TwoViewGeometryOptions()
    if seed is not None:
        options.ransac.random_seed = int(seed)
    for key, value in overrides.items():
        if key.startswith("ransac_"):
            setattr(options.ransac, key[len("ransac_"):], value)
        else:
            setattr(options, key, value)
    return options


def write_database(database_path, images: list[dict], keypoints: Mapping[str, np.ndarray],
                   matches: Mapping[tuple[str, str], np.ndarray], intrinsics: Intrinsics | None = None,
                   descriptors: Mapping[str, np.ndarray] | None = None) -> dict[str, int]:
    """Write a fresh COLMAP database; returns {name: image_id}.

    `images`: dicts with `name` (stem), `width`, `height` and optional `file` (the file name under the
    image folder that mapping reads colours from; default `<name>.png`). One camera per distinct
    image size, shared by those images: `intrinsics` scaled to the size (prior focal flag set), or a
    SIMPLE_RADIAL guess (f = 1.2 x longest side, centred principal point). One trivial rig per
    camera and one frame per image, as COLMAP 3.12+ expects.
    """
    import pycolmap
    database_path = Path(database_path)
    database_path.parent.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm", "-journal"):
        p = Path(str(database_path) + suffix)
        if p.exists():
            p.unlink()
    names = [im["name"] for im in images]
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    ids: dict[str, int] = {}
    with pycolmap.Database.open(str(database_path)) as db:
        cameras: dict[tuple[int, int], int] = {}
        for im in images:
            size = (int(im["width"]), int(im["height"]))
            if size not in cameras:
                camera = _camera_for(intrinsics, *size, im["name"])
                camera_id = db.write_camera(camera)
                camera = db.read_camera(camera_id)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(camera.sensor_id)
                rig_id = db.write_rig(rig)
                cameras[size] = (camera_id, rig_id)
            camera_id, rig_id = cameras[size]
            image = pycolmap.Image(name=im.get("file", f"{im['name']}.png"), camera_id=camera_id)
            image_id = db.write_image(image)
            image = db.read_image(image_id)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            db.write_frame(frame)
            ids[im["name"]] = image_id
            kp = np.ascontiguousarray(keypoints[im["name"]], dtype=np.float32).reshape(-1, 4)
            db.write_keypoints(image_id, kp)
            if descriptors is not None:
                desc = np.ascontiguousarray(descriptors[im["name"]], np.uint8)
                kind = (pycolmap.FeatureExtractorType.SIFT if desc.shape[1] == 128
                        else pycolmap.FeatureExtractorType.UNDEFINED)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(kind, desc))
        seen = set()
        for (a, b), m in matches.items():
            m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
            ia, ib = ids[a], ids[b]
            if ia == ib:
                raise ValueError(f"pair ({a}, {b}) matches an image with itself")
            key = (min(ia, ib), max(ia, ib))
            if key in seen:
                raise ValueError(f"pair ({a}, {b}) is given twice")
            seen.add(key)
            if len(m) and (m.min() < 0 or m[:, 0].max() >= len(keypoints[a])
                           or m[:, 1].max() >= len(keypoints[b])):
                raise ValueError(f"pair ({a}, {b}): match indices out of range of the keypoints")
            if ia > ib:
                ia, ib, m = ib, ia, m[:, ::-1]
            db.write_matches(ia, ib, np.ascontiguousarray(m, dtype=np.uint32))
    return ids


def _config_name(config) -> str:
    import pycolmap
    if hasattr(config, "name"):
        return config.name
    return pycolmap.TwoViewGeometryConfiguration(int(config)).name


def verify_matches(database_path, images: list[dict], keypoints: Mapping[str, np.ndarray],
                   matches: Mapping[tuple[str, str], np.ndarray], intrinsics: Intrinsics | None = None,
                   num_threads: int = -1, seed: int | None = 0, two_view_options=None,
                   descriptors: Mapping[str, np.ndarray] | None = None) -> dict[str, list]:
    """Write the database (see `write_database`) and run COLMAP's geometric verification on it.

    Returns a per-pair table as columns: image1, image2 (names, in the order of `matches`),
    matches (tentative), inliers (verified), config (COLMAP's two-view configuration name, e.g.
    CALIBRATED, UNCALIBRATED, PLANAR; UNDEFINED/DEGENERATE when verification failed).
    """
    import pycolmap
    ids = write_database(database_path, images, keypoints, matches, intrinsics, descriptors)
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = int(num_threads)
    options = two_view_options or two_view_geometry_options(seed)
    pycolmap.geometric_verification(str(database_path), verifier_options=verifier,
                                    two_view_geometry_options=options)
    with pycolmap.Database.open(str(database_path)) as db:
        pair_ids, geometries = db.read_two_view_geometries()
    by_pair = {}
    for pair_id, geometry in zip(pair_ids, geometries):
        by_pair[tuple(pycolmap.pair_id_to_image_pair(pair_id))] = geometry
    table = {"image1": [], "image2": [], "matches": [], "inliers": [], "config": []}
    for (a, b), m in matches.items():
        key = (min(ids[a], ids[b]), max(ids[a], ids[b]))
        geometry = by_pair.get(key)
        table["image1"].append(a)
        table["image2"].append(b)
        table["matches"].append(int(len(m)))
        if geometry is None:
            table["inliers"].append(0)
            table["config"].append("UNDEFINED")
        else:
            table["inliers"].append(int(len(geometry.inlier_matches)))
            table["config"].append(_config_name(geometry.config))
    return table


# ----------------------------------------------------------------------------- the Luigi task
MATCH_KINDS = ("constrained", "unconstrained")
MATCHES_SCHEMA = pa.schema([("image1", pa.string()), ("image2", pa.string()),
                            ("idx1", pa.int32()), ("idx2", pa.int32())])


def matches_table(matches: Mapping[tuple[str, str], np.ndarray]) -> dict:
    """All matches of one kind as rows (image1, image2, idx1, idx2)."""
    pairs = list(matches)
    counts = [len(matches[p]) for p in pairs]
    stacked = np.concatenate([matches[p] for p in pairs]) if pairs else np.zeros((0, 2), np.int32)
    return {"image1": np.repeat([a for a, _ in pairs], counts).tolist(),
            "image2": np.repeat([b for _, b in pairs], counts).tolist(),
            "idx1": stacked[:, 0], "idx2": stacked[:, 1]}


def pair_table(verified: Mapping[str, dict]) -> dict:
    """Per pair: good matches (ratio test) and verified inliers, constrained and unconstrained."""
    base = verified["unconstrained"]
    table = {"image1": base["image1"], "image2": base["image2"]}
    for kind in MATCH_KINDS:
        table[f"good_{kind}"] = np.asarray(verified[kind]["matches"], np.int64)
        table[f"inliers_{kind}"] = np.asarray(verified[kind]["inliers"], np.int64)
        table[f"config_{kind}"] = verified[kind]["config"]
    return table


def matching_summary(pairs: dict) -> dict:
    """The report's "matching" block: totals over pairs, inlier ratio = inliers / good matches."""
    summary = {"pairs": len(pairs["image1"])}
    for kind in MATCH_KINDS:
        good, inliers = int(pairs[f"good_{kind}"].sum()), int(pairs[f"inliers_{kind}"].sum())
        summary[f"good_matches_{kind}"] = good
        summary[f"inlier_ratio_{kind}"] = inliers / good if good else None
        summary[f"inliers_{kind}"] = inliers
    unconstrained = summary["good_matches_unconstrained"]
    summary["good_matches_change_pct"] = (
        100 * (summary["good_matches_constrained"] - unconstrained) / unconstrained if unconstrained else None)
    return summary


def database_path(match_dir: Path, kind: str) -> Path:
    """The verified COLMAP database of one match set, ready for mapping."""
    return Path(match_dir) / f"database_{kind}.db"


@inherits(Features, Segment)
class ConstrainedMatch(Stage):
    """Tie points between features under the same label, and unconstrained ones for comparison;
    both geometrically verified into COLMAP databases."""
    stage = "match"
    ratio_threshold = shared_parameter(luigi.FloatParameter, "ratio_threshold", 0.65,
                                       description="Lowe ratio test threshold")
    pairing = shared_parameter(luigi.ChoiceParameter, "pairing", "auto", choices=["exhaustive", "sequential", "auto"],
                               description="image pairs: all, a sliding window, or all up to 50 images")
    pairing_window = luigi.IntParameter(default=10, description="neighbours per image for sequential pairing")

    def requires(self):
        return {"ingest": self.clone(Ingest), "features": self.clone(Features), "segment": self.clone(Segment)}

    def build(self, out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        segmentation = SegmentedImages(self.input_dir("segment"))
        names = images.names
        keypoints, descriptors = {}, {}
        for name in names:
            keypoints[name], descriptors[name] = read_features(self.input_dir("features"), name)
        labels = {n: keypoint_labels(keypoints[n], segmentation.labels(n)) for n in names}
        pairs = select_pairs(names, self.pairing, self.pairing_window)
        image_rows = [{"name": n, "width": images.size(n)[0], "height": images.size(n)[1],
                       "file": images.path(n).name} for n in names]
        verified = {}
        for kind in MATCH_KINDS:
            log.info("match: %s matching of %d pairs", kind, len(pairs))
            matches = match_all(descriptors, pairs, self.ratio_threshold,
                                labels if kind == "constrained" else None, progress=self.progress)
            write_table(out_dir / f"matches_{kind}.parquet", matches_table(matches), MATCHES_SCHEMA)
            verified[kind] = verify_matches(database_path(out_dir, kind), image_rows, keypoints, matches,
                                            images.intrinsics)
        rows = pair_table(verified)
        write_table(out_dir / "pairs.parquet", rows)
        return matching_summary(rows)
