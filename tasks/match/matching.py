"""Matching's pure core: brute-force nearest neighbours with Lowe's ratio test, unconstrained and
label-constrained from one exact distance matrix (`match_pair`, `match_all`), or from COLMAP's own
matcher (`colmap_match_all`); see `tasks.match` for what the constraint means."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from data.classes import IGNORED_LABEL
from tasks.features import SIFT_METHODS
from tasks.gemm import RowDistances, descriptor_metric
from tasks.match.verification import write_database

# Elements of the distance block computed at once: onnxruntime's integer GEMM was tuned with
# 4 MB blocks that stay in cache; numpy's float32 GEMM takes 16 MB ones (on 105-row blocks of a
# 10k x 10k SIFT pair it took 2.6x the time of 420-row ones).
_BLOCK_ELEMENTS = {"onnxruntime-int8": 1024 * 1024}
_NUMPY_BLOCK_ELEMENTS = 4 * 1024 * 1024
MATCH_KINDS = ("constrained", "unconstrained")
RATIO_SCOPES = ("all", "label")
MATCHERS = ("exact", "colmap")
MATCHER_CHOICES = ("auto",) + MATCHERS  # the task's: "auto" is COLMAP's where it takes the features, else exact


def same_label(labels1: np.ndarray, labels2: np.ndarray) -> np.ndarray:
    """Where keypoint labels allow a constrained match: the same label, and not IGNORED_LABEL."""
    return (labels1 == labels2) & (labels1 != IGNORED_LABEL)


def ignoring(labels: Mapping[str, np.ndarray], classes: Iterable[int]) -> dict[str, np.ndarray]:
    """Keypoint labels with those of `classes` (ids) set to IGNORED_LABEL, which matches nothing."""
    return {n: np.where(np.isin(lab, list(classes)), IGNORED_LABEL, lab).astype(np.uint8) for n, lab in labels.items()}


def resolved_matcher(matcher: str, feature_type: str, ratio_scope: str) -> str:
    """The matcher that "auto" stands for: COLMAP's own (as plain COLMAP matches, about twice as
    fast as exact on 1600-px photos) for SIFT (either kind) with ratio scope "all", the exact one
    otherwise."""
    if matcher != "auto":
        return matcher
    return "colmap" if feature_type in SIFT_METHODS and ratio_scope == "all" else "exact"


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
def _exact(a: np.ndarray, b: np.ndarray, metric: str) -> bool:
    """Whether `_distance_blocks` computes exact (integer) distances: bits, or uint8 descriptors."""
    return metric == "hamming" or (np.asarray(a).dtype == np.uint8 and np.asarray(b).dtype == np.uint8)


def _distance_blocks(a: np.ndarray, b: np.ndarray, metric: str):
    """Row blocks (first row, Y, offset) of the squared distances between the rows of a and of b:
    distance = Y + offset[:, None] (`tasks.gemm.RowDistances`), so a row's neighbours are its
    minima in Y.

    Exact for uint8 descriptors, float32 otherwise; for "hamming" the bits are unpacked, so that
    the squared L2 distance of the bit vectors is the Hamming distance. The caller may write into
    Y (it is fresh per block).
    """
    if metric == "hamming":
        a, b = np.unpackbits(np.asarray(a, np.uint8), axis=1), np.unpackbits(np.asarray(b, np.uint8), axis=1)
    elif not _exact(a, b, metric):
        b = np.asarray(b, np.float32)  # both sides in float32, whatever a's dtype
    distances = RowDistances(b)
    step = max(1, _BLOCK_ELEMENTS.get(distances.backend, _NUMPY_BLOCK_ELEMENTS) // max(len(b), 1))
    for s in range(0, len(a), step):
        yield (s, *distances(a[s:s + step]))


class _NearestTwo:
    """Running nearest and second-nearest neighbour of every row over sub-blocks of the distance
    matrix, and (from the reverse pass) each column's nearest distance."""

    def __init__(self, n_rows: int, n_cols: int):
        self.j1 = np.full(n_rows, -1, np.int64)
        self.d1 = np.full(n_rows, np.inf)
        self.d2 = np.full(n_rows, np.inf)
        self.col_best = np.full(n_cols, np.inf)

    def update(self, y: np.ndarray, offset: np.ndarray, row0: int, col0: int):
        """Rows row0.. of the distances y + offset[:, None] to columns col0..; y is restored."""
        n, w = y.shape
        if n == 0 or w == 0:
            return
        rows = np.arange(n)
        j = y.argmin(axis=1)
        best = y[rows, j]
        self.j1[row0:row0 + n] = j + col0
        self.d1[row0:row0 + n] = best + offset
        if w > 1:
            y[rows, j] = np.inf
            self.d2[row0:row0 + n] = y.min(axis=1) + offset
            y[rows, j] = best

    def update_columns(self, y: np.ndarray, offset: np.ndarray, cols: np.ndarray):
        """Columns `cols` (rows of the reverse pass): their nearest distance."""
        if y.size:
            self.col_best[cols] = y.min(axis=1) + offset

    def update_column_minima(self, distances: np.ndarray, col0: int):
        """Columns col0.. from a block of rows of the forward pass (inexact float distances: the
        reverse pass could round differently)."""
        if distances.size:
            cols = self.col_best[col0:col0 + distances.shape[1]]
            np.minimum(cols, distances.min(axis=0), out=cols)

    def ratio_passing(self, ratio_threshold: float, squared: bool) -> np.ndarray:
        """Rows that pass the ratio test (on distances: `squared` D compares with the ratio squared)."""
        ratio = ratio_threshold ** 2 if squared else ratio_threshold
        return np.flatnonzero((self.j1 >= 0) & (self.d1 < ratio * self.d2))

    def passing(self, ratio_threshold: float, cross_check: bool, squared: bool):
        """Rows that pass the ratio test and the cross-check: (rows, their columns, distances)."""
        rows = self.ratio_passing(ratio_threshold, squared)
        if cross_check:
            rows = rows[self.d1[rows] <= self.col_best[self.j1[rows]]]
        return rows, self.j1[rows], self.d1[rows]


def _unique_second(idx1: np.ndarray, idx2: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Matches (M, 2) sorted by idx1, each keypoint of image 2 used once: the closest wins (the
    smallest idx1 on ties)."""
    order = np.argsort(idx1, kind="stable")
    idx1, idx2, dist = idx1[order], idx2[order], dist[order]
    if len(idx2):
        order = np.lexsort((dist, idx2))
        first = np.ones(len(order), bool)
        first[1:] = idx2[order][1:] != idx2[order][:-1]
        sel = np.sort(order[first])
        idx1, idx2 = idx1[sel], idx2[sel]
    return np.stack([idx1, idx2], axis=1).astype(np.int32)


def match_pair(desc1: np.ndarray, desc2: np.ndarray, ratio_threshold: float,
               labels1: np.ndarray | None = None, labels2: np.ndarray | None = None,
               metric: str | None = None, cross_check: bool = True,
               ratio_scope: str = "all") -> dict[str, np.ndarray]:
    """Brute-force matches of one image pair: {"unconstrained": (M, 2) int32} and, with labels,
    {"constrained": ...}; rows [index in desc1, index in desc2], sorted by the first column.

    Lowe's ratio test: keep the nearest neighbour when its distance is strictly below
    `ratio_threshold` x the second nearest's. `metric`: "l2" (SIFT, exact) or "hamming" (ORB); by
    default chosen from the descriptors (`descriptor_metric`). `cross_check` (COLMAP's default)
    also requires the match to be the nearest neighbour in the other direction; in any case each
    keypoint of image 2 keeps only its closest match.
    Constrained: a keypoint matches only a keypoint of the same label in the other image; label 0
    (unlabeled) only matches label 0, IGNORED_LABEL nothing (`same_label`). `ratio_scope` says
    where its ratio test and cross-check look: "all" (default): among every keypoint, as
    unconstrained, so the constraint only removes matches across labels and never admits one that
    the ratio test calls ambiguous; "label": among the same-label keypoints only, which finds more
    matches (ambiguities across labels are ignored) but less reliable ones. Both sets come from one
    pass over the distance matrix (and, for the cross-check, one over the columns that some row
    would match): with the keypoints sorted by label, the same-label candidates of a row are one
    contiguous slice of its distances.
    """
    desc1, desc2 = np.asarray(desc1), np.asarray(desc2)
    if desc1.ndim != 2 or desc2.ndim != 2 or (len(desc1) and len(desc2) and desc1.shape[1] != desc2.shape[1]):
        raise ValueError(f"descriptor arrays must be (N, D) with the same D; got {desc1.shape} and {desc2.shape}")
    metric = metric or descriptor_metric(desc1 if len(desc1) else desc2)
    if metric not in ("l2", "hamming"):
        raise ValueError(f"unknown metric {metric!r}; use 'l2' or 'hamming'")
    if (labels1 is None) != (labels2 is None):
        raise ValueError("give labels for both images or for neither")
    if ratio_scope not in RATIO_SCOPES:
        raise ValueError(f"unknown ratio scope {ratio_scope!r}; use one of {', '.join(RATIO_SCOPES)}")
    kinds = ["unconstrained"]
    n1, n2 = len(desc1), len(desc2)
    perm1, perm2 = np.arange(n1), np.arange(n2)
    groups = []
    if labels1 is not None:
        kinds.append("constrained")
        labels1, labels2 = np.asarray(labels1).ravel(), np.asarray(labels2).ravel()
        if len(labels1) != n1 or len(labels2) != n2:
            raise ValueError(f"{len(labels1)} and {len(labels2)} labels for {n1} and {n2} descriptors")
    if labels1 is not None and ratio_scope == "label":
        perm1, perm2 = np.argsort(labels1, kind="stable"), np.argsort(labels2, kind="stable")
        sorted1, sorted2 = labels1[perm1], labels2[perm2]
        for label in np.setdiff1d(np.intersect1d(sorted1, sorted2), [IGNORED_LABEL]):
            groups.append((*np.searchsorted(sorted1, [label, label + 1]),
                           *np.searchsorted(sorted2, [label, label + 1])))
        desc1, desc2 = desc1[perm1], desc2[perm2]
    empty = np.zeros((0, 2), np.int32)
    if n1 == 0 or n2 == 0:
        return {kind: empty for kind in kinds}
    searched = kinds if ratio_scope == "label" else ["unconstrained"]
    nearest = {kind: _NearestTwo(n1, n2) for kind in searched}
    exact = _exact(desc1, desc2, metric)
    squared = metric == "l2"
    for s, y, offset in _distance_blocks(desc1, desc2, metric):
        e = s + len(y)
        distances = y + offset[:, None] if cross_check and not exact else None
        for r0, r1, c0, c1 in groups:
            lo, hi = max(r0, s), min(r1, e)
            if lo < hi:
                nearest["constrained"].update(y[lo - s:hi - s, c0:c1], offset[lo - s:hi - s], lo, c0)
                if distances is not None:
                    nearest["constrained"].update_column_minima(distances[lo - s:hi - s, c0:c1], c0)
        nearest["unconstrained"].update(y, offset, s, 0)
        if distances is not None:
            nearest["unconstrained"].update_column_minima(distances, 0)
    if cross_check and exact:
        # the reverse pass, for the columns that a row would match only: their nearest distance
        cols = np.unique(np.concatenate([n.j1[n.ratio_passing(ratio_threshold, squared)] for n in nearest.values()]))
        for s, y, offset in _distance_blocks(desc2[cols], desc1, metric) if len(cols) else ():
            block_cols = cols[s:s + len(y)]
            for r0, r1, c0, c1 in groups:
                lo, hi = np.searchsorted(block_cols, [c0, c1])
                if lo < hi:
                    nearest["constrained"].update_columns(y[lo:hi, r0:r1], offset[lo:hi], block_cols[lo:hi])
            nearest["unconstrained"].update_columns(y, offset, block_cols)
    passing = {kind: n.passing(ratio_threshold, cross_check, squared) for kind, n in nearest.items()}
    if "constrained" in kinds and "constrained" not in passing:  # ratio scope "all": the same-label ones
        rows, cols, dist = passing["unconstrained"]
        same = same_label(labels1[rows], labels2[cols])
        passing["constrained"] = rows[same], cols[same], dist[same]
    return {kind: _unique_second(perm1[rows], perm2[cols], dist) for kind, (rows, cols, dist) in passing.items()}


def match_descriptors(desc1: np.ndarray, desc2: np.ndarray, ratio_threshold: float,
                      labels1: np.ndarray | None = None, labels2: np.ndarray | None = None,
                      metric: str | None = None, cross_check: bool = True,
                      ratio_scope: str = "all") -> np.ndarray:
    """One match set of `match_pair`: constrained when labels are given, else unconstrained."""
    out = match_pair(desc1, desc2, ratio_threshold, labels1, labels2, metric, cross_check, ratio_scope)
    return out["constrained" if labels1 is not None else "unconstrained"]


def colmap_match_all(descriptors: Mapping[str, np.ndarray], pairs: list[tuple[str, str]], ratio_threshold: float,
                     labels: Mapping[str, np.ndarray] | None = None,
                     scratch_dir: Path | None = None) -> dict[str, dict[tuple[str, str], np.ndarray]]:
    """`match_all`'s sets (ratio scope "all") from COLMAP's own CPU SIFT matcher, as plain COLMAP
    matches: the descriptors go into a scratch database and `pycolmap.match_image_pairs` matches
    the listed pairs there (its descriptor index built once per image, every core; Lowe's ratio
    test, the cross-check, `max_distance` 0.7 of the unit descriptor): on Herz-Jesu's 1600-px
    images (bench/bench_sparse.py) matching and verification took 4.7 s against the exact
    matcher's 7.7 s. Its per-pair call (`FeatureMatcher.match`) rebuilds both indices every time:
    29 s a pair there. The constrained set is the unconstrained one less the matches that
    `same_label` refuses. The scratch database lives in `scratch_dir` (the stage's own folder;
    None: the system's temporary folder)."""
    import tempfile
    import pycolmap
    for name, desc in descriptors.items():
        if desc.ndim != 2 or desc.shape[1] != 128:
            raise ValueError(f"COLMAP's matcher takes SIFT descriptors (N, 128) uint8; {name} has {desc.shape}")
    names = sorted({n for pair in pairs for n in pair})
    files = {n: f"{k}.png" for k, n in enumerate(names)}  # the pair list splits at spaces: no user names in it
    empty = np.zeros((0, 2), np.int32)
    unconstrained = {}
    with tempfile.TemporaryDirectory(prefix=".colmap-match-", dir=scratch_dir) as scratch:
        database = Path(scratch) / "match.db"
        rows = [{"name": n, "width": 1, "height": 1, "file": files[n]} for n in names]
        ids = write_database(database, rows, {n: np.zeros((len(descriptors[n]), 4), np.float32) for n in names}, {},
                             descriptors={n: descriptors[n] for n in names})
        pair_list = Path(scratch) / "pairs.txt"
        pair_list.write_text("".join(f"{files[a]} {files[b]}\n" for a, b in pairs))
        options = pycolmap.FeatureMatchingOptions()
        options.use_gpu = False
        options.sift.max_ratio = float(ratio_threshold)
        options.skip_geometric_verification = True  # verified below like every match set
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_list)
        if pairs:
            pycolmap.match_image_pairs(str(database), options, pairing, device=pycolmap.Device.cpu)
        with pycolmap.Database.open(str(database)) as db:
            for a, b in pairs:
                found = (np.asarray(db.read_matches(ids[a], ids[b]), np.int64).reshape(-1, 2)
                         if db.exists_matches(ids[a], ids[b]) else empty)
                unconstrained[(a, b)] = found[np.argsort(found[:, 0], kind="stable")].astype(np.int32)
    out = {"unconstrained": unconstrained}
    if labels is not None:
        out["constrained"] = {(a, b): m[same_label(labels[a][m[:, 0]], labels[b][m[:, 1]])] if len(m) else empty
                              for (a, b), m in unconstrained.items()}
    return out


def match_all(descriptors: Mapping[str, np.ndarray], pairs: Iterable[tuple[str, str]],
              ratio_threshold: float, labels: Mapping[str, np.ndarray] | None = None,
              metric: str | None = None, cross_check: bool = True, ratio_scope: str = "all",
              matcher: str = "exact", progress=None,
              scratch_dir: Path | None = None) -> dict[str, dict[tuple[str, str], np.ndarray]]:
    """`match_pair` (`matcher` "exact") or `colmap_match_all` ("colmap": SIFT, ratio scope "all",
    the cross-check) over `pairs`: {kind: {(a, b): matches}}, "constrained" only with `labels`
    ({name: (N,) labels}); `scratch_dir`: where COLMAP's matcher keeps its scratch database.

    The exact matcher takes the pairs one after another (its GEMM already uses every core), COLMAP's
    its own way, on every core. `progress(done, total, message)` is called after each pair
    (COLMAP's: once, at the end).
    """
    if matcher not in MATCHERS:
        raise ValueError(f"unknown matcher {matcher!r}; use one of {', '.join(MATCHERS)}")
    if matcher == "colmap" and (ratio_scope != "all" or not cross_check):
        raise ValueError("COLMAP's matcher takes the ratio test among all keypoints, with the cross-check")
    pairs = list(pairs)
    if matcher == "colmap":
        out = colmap_match_all(descriptors, pairs, ratio_threshold, labels, scratch_dir)
        if progress:
            progress(len(pairs), len(pairs), "COLMAP's matcher")
        return out
    kinds = MATCH_KINDS if labels is not None else ("unconstrained",)
    out = {kind: {} for kind in kinds}
    for k, (a, b) in enumerate(pairs):
        la = lb = None
        if labels is not None:
            la, lb = labels[a], labels[b]
        found = match_pair(descriptors[a], descriptors[b], ratio_threshold, la, lb, metric=metric,
                           cross_check=cross_check, ratio_scope=ratio_scope)
        for kind, matches in found.items():
            out[kind][(a, b)] = matches
        if progress:
            progress(k + 1, len(pairs), f"{a}-{b}: " + ", ".join(f"{len(out[kind][(a, b)])} {kind}" for kind in kinds))
    return out
