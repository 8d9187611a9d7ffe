"""Which image pairs ConstrainedMatch matches (pure core).

- "exhaustive": every pair; right for small sets, and the default below `exhaustive_max` images.
- "sequential": each image with the next `window` (an ordered capture, a video).
- "retrieval": each image with its `neighbours` most similar images by a global descriptor, for
  large unordered surveys, where overlapping photos sit anywhere in the list. The descriptor is a
  VLAD (Jegou et al. 2010) over the image's own local descriptors, with a vocabulary clustered
  from the dataset itself (nothing is downloaded or trained beforehand): residuals to the nearest
  word summed per word, each word's block normalised (intra-normalisation, Arandjelovic &
  Zisserman 2013), signed square root, L2. Similarity is the dot product.
  With keypoint labels it is semantic: one VLAD per class, over that class's own vocabulary, the
  classes' VLADs side by side with equal weight (IGNORED_LABEL, the sky by default, describes
  nothing). Buildings of one street repeat their materials and windows; the trees, cars and road
  before each tell the places apart, and weigh as much as the many facade keypoints. On a
  training street (48 views) each image's 5 most similar held 0.663 of the overlapping pairs,
  against 0.584 for one VLAD over every keypoint (10 most similar: 0.853 against 0.747).
- "sequential+retrieval": both, for a capture taken in walking or flying order (a street walked
  with a phone): the window holds the photos just before and after, and retrieval the places
  that the route passes twice (a loop, a street walked both ways).
- "spatial": each photo with its `spatial_neighbours` nearest by position (EXIF GPS or geo.txt,
  horizontally, as COLMAP's spatial matcher by default: a phone's altitude is metres off), joined
  with retrieval's pairs (a photo without a position is paired by retrieval alone; two photos
  side by side may face apart, and retrieval finds the far photos of the same facade).
- "auto": exhaustive up to `exhaustive_max` images, else spatial where photos carry positions,
  else retrieval.

Evaluate scores a pairing against ground truth (`tasks.evaluate.pair_overlap`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import scipy.sparse
import scipy.spatial

from data.classes import IGNORED_LABEL
from tasks.gemm import RowDistances, descriptor_metric

PAIRING_MODES = ("exhaustive", "sequential", "retrieval", "sequential+retrieval", "spatial", "auto")
SEQUENTIAL_WINDOW = 10  # neighbours per image for sequential pairing


@dataclass(frozen=True)
class PairingParams:
    """How "auto" chooses and how retrieval pairs.

    exhaustive_max: "auto" matches every pair up to this many images, and retrieves beyond.
    neighbours: most similar images paired with each image (pairs are the union over images, so an
      image may end with more).
    spatial_neighbours: nearest images by position paired with each positioned image ("spatial").
    words: VLAD vocabulary size (each class's, where retrieval describes class by class).
    sample_per_image, sample_total: local descriptors per image that a vocabulary is clustered
      from, fewer where the images together would give more than `sample_total` (the clustering's
      time and memory stay bounded for a survey of any size; one vocabulary per class).
    iterations: k-means (Lloyd) iterations.
    seed: the sample's and the initial words' random seed (on one machine, results repeat exactly;
      another CPU's GEMM may break a near tie between two words the other way).
    """
    exhaustive_max: int = 30
    neighbours: int = 5
    spatial_neighbours: int = 10
    words: int = 64
    sample_per_image: int = 1000
    sample_total: int = 100_000
    iterations: int = 10
    seed: int = 0

    def __post_init__(self):
        for name in ("neighbours", "spatial_neighbours", "exhaustive_max", "words", "sample_per_image", "sample_total"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if int(self.iterations) < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")


def _as_float(descriptors: np.ndarray) -> np.ndarray:
    """Descriptors as float32 rows of unit length (binary descriptors: their bits)."""
    descriptors = np.asarray(descriptors)
    if descriptor_metric(descriptors) == "hamming":
        descriptors = np.unpackbits(descriptors, axis=1)
    out = descriptors.astype(np.float32)
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.maximum(norms, 1e-12)


def _nearest_word(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Index of each row's nearest word (squared L2, one GEMM)."""
    y, _ = RowDistances(words)(descriptors)
    return y.argmin(axis=1)


def _sums_per_word(rows: np.ndarray, assignment: np.ndarray, k: int) -> np.ndarray:
    """(k, D) sum of the rows assigned to each word (one sparse product, not a scattered add)."""
    one_hot = scipy.sparse.csr_matrix((np.ones(len(rows), np.float32), (assignment, np.arange(len(rows)))),
                                      shape=(k, len(rows)))
    return np.asarray(one_hot @ rows, np.float32)


def vocabulary(descriptors: list[np.ndarray], params: PairingParams = PairingParams()) -> np.ndarray:
    """(K, D) float32 words: k-means (k-means++ start, Lloyd steps) over a seeded sample of every
    image's descriptors (at most `sample_per_image` each); K <= the sample's size."""
    rng = np.random.default_rng(params.seed)
    per_image = max(1, min(params.sample_per_image, params.sample_total // max(len(descriptors), 1)))
    sample = []
    for desc in descriptors:
        desc = _as_float(desc)
        if len(desc) > per_image:
            desc = desc[np.sort(rng.choice(len(desc), per_image, replace=False))]
        sample.append(desc)
    sample = np.concatenate(sample) if sample else np.zeros((0, 128), np.float32)
    if len(sample) == 0:
        raise ValueError("no local descriptors to build a vocabulary from")
    k = min(params.words, len(sample))
    # k-means++: each next word drawn with probability proportional to the squared distance
    # (|x|^2 - 2 x.c + |c|^2: one matrix-vector product per word)
    squared = np.einsum("ij,ij->i", sample, sample)
    first = sample[rng.integers(len(sample))]
    words = [first]
    nearest = np.maximum(squared - 2 * sample @ first + first @ first, 0)
    for _ in range(1, k):
        total = float(nearest.sum())
        pick = sample[rng.integers(len(sample)) if total <= 0 else rng.choice(len(sample), p=nearest / total)]
        words.append(pick)
        np.minimum(nearest, np.maximum(squared - 2 * sample @ pick + pick @ pick, 0), out=nearest)
    words = np.stack(words).astype(np.float32)
    for _ in range(params.iterations):
        assignment = _nearest_word(sample, words)
        counts = np.bincount(assignment, minlength=k)
        sums = _sums_per_word(sample, assignment, k)
        filled = counts > 0  # an empty word keeps its place
        words[filled] = sums[filled] / counts[filled, None]
    return words


def vlad(descriptors: np.ndarray, words: np.ndarray) -> np.ndarray:
    """One image's VLAD (K * D,) float32, unit length (zeros for an image without descriptors)."""
    k, d = words.shape
    out = np.zeros((k, d), np.float32)
    desc = _as_float(descriptors).reshape(-1, d)
    if len(desc):
        assignment = _nearest_word(desc, words)
        out += _sums_per_word(desc, assignment, k) - np.bincount(assignment, minlength=k)[:, None] * words
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)  # intra-normalisation
    out = np.sign(out) * np.sqrt(np.abs(out))
    out = out.ravel()
    return out / max(float(np.linalg.norm(out)), 1e-12)


def global_descriptors(descriptors: Mapping[str, np.ndarray], params: PairingParams = PairingParams(),
                       labels: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
    """(N, C * K * D) unit descriptors of the images of `descriptors` in its order: without
    `labels` one VLAD over one vocabulary built from them all (C = 1); with each keypoint's label,
    one VLAD per class present (but IGNORED_LABEL), each over its own class's vocabulary, side by
    side (an image without keypoints of a class has zeros there)."""
    names = list(descriptors)
    if labels is None:
        words = vocabulary(list(descriptors.values()), params)
        return np.stack([vlad(descriptors[n], words) for n in names])
    classes = sorted(set(np.concatenate([np.unique(labels[n]) for n in names]).tolist()) - {IGNORED_LABEL})
    if not classes:
        raise ValueError("no local descriptors to build a vocabulary from: every keypoint's class is left out")
    blocks = []
    for label in classes:
        of_class = {n: descriptors[n][labels[n] == label] for n in names}
        words = vocabulary([d for d in of_class.values() if len(d)], params)
        blocks.append(np.stack([vlad(d, words) if len(d) else np.zeros(words.size, np.float32)
                                for d in of_class.values()]))
    out = np.concatenate(blocks, axis=1)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def retrieval_pairs(names: list[str], global_desc: np.ndarray, neighbours: int) -> list[tuple[str, str]]:
    """Each image with its `neighbours` most similar others (dot product; ties to the earlier
    image): the union as pairs (earlier, later) in the order of `names`."""
    n = len(names)
    similarity = global_desc @ global_desc.T
    np.fill_diagonal(similarity, -np.inf)
    k = min(neighbours, n - 1)
    chosen = set()
    for i in range(n):
        for j in np.argsort(-similarity[i], kind="stable")[:k]:
            chosen.add((min(i, int(j)), max(i, int(j))))
    return [(names[i], names[j]) for i, j in sorted(chosen)]


def located(positions: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The positions whose horizontal coordinates are finite (a geographic geo.txt line out of
    range transforms to infinity): the photos pairing by position can place."""
    return {name: xyz for name, xyz in positions.items() if np.all(np.isfinite(np.asarray(xyz, float)[:2]))}


def spatial_problem(located_count: int, source: str) -> str | None:
    """Why --pairing spatial cannot pair photos of which `located_count` carry a position
    (`source`: where positions come from), or None where it can."""
    if located_count >= 2:
        return None
    return (f"--pairing spatial: {located_count} photo(s) {source} carry a position (EXIF GPS or geo.txt); spatial "
            "pairing needs two or more: use --pairing retrieval, or give the photos positions")


def spatial_pairs(names: list[str], positions: Mapping[str, np.ndarray], neighbours: int) -> list[tuple[str, str]]:
    """Each image of `names` with a position with its `neighbours` nearest positioned others by
    horizontal distance (x, y of a metric CRS; one that is not finite counts as none, `located`):
    the union as pairs (earlier, later) in the order of `names`. Among photos at one spot any are
    nearest (retrieval's pairs, joined, pair them by what they see)."""
    if neighbours < 1:
        raise ValueError(f"spatial pairing needs neighbours >= 1, got {neighbours}")
    positions = located(positions)
    placed = [k for k, name in enumerate(names) if name in positions]
    if len(placed) < 2:
        return []
    xy = np.array([np.asarray(positions[names[k]], float)[:2] for k in placed])
    k = min(neighbours, len(placed) - 1)
    _, nearest = scipy.spatial.cKDTree(xy).query(xy, k=k + 1)
    chosen = set()
    for row, others in enumerate(np.atleast_2d(nearest)):
        i = placed[row]
        chosen.update((min(i, placed[j]), max(i, placed[j])) for j in others if j != row)
    return [(names[i], names[j]) for i, j in sorted(chosen)]


def resolved_mode(mode: str, n_images: int, params: PairingParams = PairingParams(), positioned: int = 0) -> str:
    """The mode that pairs `n_images`, `positioned` of them with a position ("auto" becomes
    exhaustive, spatial or retrieval)."""
    if mode not in PAIRING_MODES:
        raise ValueError(f"unknown pairing mode {mode!r}; use one of {', '.join(PAIRING_MODES)}")
    if mode == "auto":
        if n_images <= params.exhaustive_max:
            return "exhaustive"
        return "spatial" if positioned >= 2 else "retrieval"
    return mode


def select_pairs(names: list[str], mode: str = "exhaustive", window: int = SEQUENTIAL_WINDOW,
                 descriptors: Mapping[str, np.ndarray] | None = None,
                 params: PairingParams = PairingParams(),
                 labels: Mapping[str, np.ndarray] | None = None,
                 positions: Mapping[str, np.ndarray] | None = None) -> list[tuple[str, str]]:
    """Image pairs to match, (earlier, later) in the order of `names`. Retrieval (and "spatial",
    and "auto" above `params.exhaustive_max` images) needs every image's local `descriptors`, and
    describes the images class by class where each keypoint's label is given
    (`global_descriptors`); "spatial" needs `positions` (image name -> x, y, z in metres) of two
    images or more."""
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    positions = {} if positions is None else located({n: positions[n] for n in names if n in positions})
    mode = resolved_mode(mode, len(names), params, len(positions))
    if mode == "exhaustive":
        return list(itertools.combinations(names, 2))
    pairs = set()
    if mode in ("sequential", "sequential+retrieval"):
        if window < 1:
            raise ValueError(f"sequential pairing needs window >= 1, got {window}")
        pairs.update((names[i], names[j]) for i in range(len(names))
                     for j in range(i + 1, min(len(names), i + 1 + window)))
    if mode == "spatial":
        if len(positions) < 2:
            raise ValueError(f"spatial pairing needs the positions of two images or more, got {len(positions)}")
        pairs.update(spatial_pairs(names, positions, params.spatial_neighbours))
    if mode in ("retrieval", "sequential+retrieval", "spatial") and len(names) >= 2:
        if descriptors is None:
            raise ValueError("retrieval pairing needs the images' descriptors")
        described = global_descriptors({n: descriptors[n] for n in names}, params,
                                       None if labels is None else {n: labels[n] for n in names})
        pairs.update(retrieval_pairs(names, described, params.neighbours))
    order = {name: k for k, name in enumerate(names)}
    return sorted(pairs, key=lambda pair: (order[pair[0]], order[pair[1]]))
