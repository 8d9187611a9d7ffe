"""Pairing: exhaustive, sequential, retrieval by VLAD, and the ground truth that scores it."""
import itertools
from pathlib import Path

import numpy as np
import pytest

from data.classes import CLASS_ID, IGNORED_LABEL
from data.io import read_label_map
from tasks.evaluate import PairOverlap, pair_overlap
from tasks.match import ignoring, keypoint_labels
from tasks.pairing import (PairingParams, global_descriptors, resolved_mode, retrieval_pairs, select_pairs, spatial_pairs,
                           vlad, vocabulary)


def test_exhaustive_and_sequential_pairs():
    names = [f"{i:04d}" for i in range(6)]
    ex = select_pairs(names)
    assert len(ex) == 15 and ex[0] == ("0000", "0001") and len(set(ex)) == 15
    assert select_pairs(names, "sequential", window=2) == [
        ("0000", "0001"), ("0000", "0002"), ("0001", "0002"), ("0001", "0003"), ("0002", "0003"),
        ("0002", "0004"), ("0003", "0004"), ("0003", "0005"), ("0004", "0005")]
    assert select_pairs(["a"]) == []
    with pytest.raises(ValueError, match="unknown pairing mode"):
        select_pairs(names, "vocabtree")
    with pytest.raises(ValueError, match="unique"):
        select_pairs(["a", "a"])


def _places(n_places=4, per_place=5, words=400, per_image=200, seed=0):
    """Images of `n_places` places: each place has its own pool of SIFT-like descriptors, and each
    of its images shows a random part of that pool (with noise), so the true pairs are the ones
    within a place. Names are shuffled, as in an unordered survey."""
    rng = np.random.default_rng(seed)
    images, place_of = {}, {}
    order = rng.permutation(n_places * per_place)
    for place in range(n_places):
        pool = rng.gamma(0.5, 1.0, (words, 128))
        for k in range(per_place):
            pick = rng.choice(words, per_image, replace=False)
            desc = pool[pick] * rng.uniform(0.8, 1.2, (per_image, 128))
            desc = desc / desc.sum(axis=1, keepdims=True)
            name = f"img{order[place * per_place + k]:02d}"
            images[name] = np.clip(np.sqrt(desc) * 512, 0, 255).astype(np.uint8)  # root-SIFT as COLMAP stores it
            place_of[name] = place
    names = sorted(images)
    return names, {n: images[n] for n in names}, place_of


def test_retrieval_pairs_images_of_the_same_place_only():
    names, descriptors, place_of = _places()
    params = PairingParams(neighbours=4, words=32)
    pairs = select_pairs(names, "retrieval", descriptors=descriptors, params=params)
    within = {(a, b) for a in names for b in names if a < b and place_of[a] == place_of[b]}
    assert set(pairs) == within  # each image's 4 others of its place, nothing across places
    assert all(a < b for a, b in pairs)  # (earlier, later) in the order of the names


def _look_alike_street(n_places=4, per_place=5, seed=0):
    """`_places`, but every place shows the same facades (one pool, 300 keypoints an image) and the
    same sky (200, labelled IGNORED_LABEL); only the trees before them (60, their own pool per
    place) tell the places apart."""
    rng = np.random.default_rng(seed)

    def draw(pool, n):
        desc = pool[rng.choice(len(pool), n, replace=False)] * rng.uniform(0.8, 1.2, (n, 128))
        return np.clip(np.sqrt(desc / desc.sum(axis=1, keepdims=True)) * 512, 0, 255).astype(np.uint8)

    facades, sky = rng.gamma(0.5, 1.0, (400, 128)), rng.gamma(0.5, 1.0, (400, 128))
    descriptors, labels, place_of = {}, {}, {}
    order = rng.permutation(n_places * per_place)
    for place in range(n_places):
        trees = rng.gamma(0.5, 1.0, (200, 128))
        for k in range(per_place):
            name = f"img{order[place * per_place + k]:02d}"
            parts = [(draw(facades, 300), 1), (draw(trees, 60), 5), (draw(sky, 200), IGNORED_LABEL)]
            descriptors[name] = np.concatenate([desc for desc, _ in parts])
            labels[name] = np.concatenate([np.full(len(desc), label, np.uint8) for desc, label in parts])
            place_of[name] = place
    names = sorted(descriptors)
    return names, {n: descriptors[n] for n in names}, {n: labels[n] for n in names}, place_of


def test_semantic_retrieval_tells_look_alike_places_apart_by_what_differs():
    """With each keypoint's label, one VLAD per class side by side: the few trees that differ
    weigh as much as the many facades that repeat, and the sky counts for nothing; one VLAD over
    every keypoint pairs places that only look alike."""
    names, descriptors, labels, place_of = _look_alike_street()
    params = PairingParams(neighbours=4, words=16)
    within = {(a, b) for a in names for b in names if a < b and place_of[a] == place_of[b]}
    assert set(select_pairs(names, "retrieval", descriptors=descriptors, params=params, labels=labels)) == within
    assert set(select_pairs(names, "retrieval", descriptors=descriptors, params=params)) != within
    described = global_descriptors(descriptors, params, labels)
    assert described.shape == (len(names), 2 * 16 * 128)  # building and vegetation; the sky left out
    assert np.allclose(np.linalg.norm(described, axis=1), 1.0)
    with pytest.raises(ValueError, match="every keypoint's class is left out"):
        global_descriptors(descriptors, params, {n: np.full(len(labels[n]), IGNORED_LABEL, np.uint8) for n in names})
    # a class that an image lacks leaves zeros in its block
    treeless = {**labels, names[0]: np.where(labels[names[0]] == 5, 1, labels[names[0]]).astype(np.uint8)}
    described = global_descriptors(descriptors, params, treeless)
    assert not np.any(described[0, 16 * 128:]) and np.linalg.norm(described[0]) == pytest.approx(1.0, abs=1e-5)
    # binary descriptors (ORB) are described class by class the same way, by their bits
    rng = np.random.default_rng(2)
    bits = {n: rng.integers(0, 256, (len(labels[n]), 32), dtype=np.uint8) for n in names}
    assert global_descriptors(bits, params, labels).shape == (len(names), 2 * 16 * 256)


def test_retrieval_pairs_binary_descriptors():
    rng = np.random.default_rng(1)
    pools = [rng.integers(0, 256, (100, 32), dtype=np.uint8) for _ in range(2)]
    descriptors = {f"{p}{k}": pools[p][rng.choice(100, 60, replace=False)] for p in range(2) for k in range(3)}
    names = sorted(descriptors)
    pairs = select_pairs(names, "retrieval", descriptors=descriptors, params=PairingParams(neighbours=2, words=16))
    assert set(pairs) == {("00", "01"), ("00", "02"), ("01", "02"), ("10", "11"), ("10", "12"), ("11", "12")}


def test_auto_is_exhaustive_up_to_its_size_then_retrieval():
    names, descriptors, _ = _places(n_places=2, per_place=4)
    params = PairingParams(neighbours=2, words=16, exhaustive_max=len(names))
    assert resolved_mode("auto", len(names), params) == "exhaustive"
    assert select_pairs(names, "auto", descriptors=descriptors, params=params) == select_pairs(names)
    smaller = PairingParams(neighbours=2, words=16, exhaustive_max=len(names) - 1)
    assert resolved_mode("auto", len(names), smaller) == "retrieval"
    assert len(select_pairs(names, "auto", descriptors=descriptors, params=smaller)) < len(select_pairs(names))
    with pytest.raises(ValueError, match="descriptors"):
        select_pairs(names, "auto", params=smaller)


def test_vocabulary_repeats_and_vlad_is_unit_length():
    _, descriptors, _ = _places(n_places=2, per_place=2)
    local = list(descriptors.values())
    params = PairingParams(words=16, sample_per_image=100)
    words = vocabulary(local, params)
    assert words.shape == (16, 128) and np.all(np.isfinite(words))
    np.testing.assert_array_equal(words, vocabulary(local, params))
    assert not np.array_equal(words, vocabulary(local, PairingParams(words=16, sample_per_image=100, seed=1)))
    assert vocabulary([local[0][:5]], params).shape == (5, 128)  # no more words than descriptors
    v = vlad(local[0], words)
    assert v.shape == (16 * 128,) and np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5)
    assert not np.any(vlad(np.zeros((0, 128), np.uint8), words))  # an image without features: no similarity
    with pytest.raises(ValueError, match="no local descriptors"):
        vocabulary([np.zeros((0, 128), np.uint8)])
    with pytest.raises(ValueError, match="neighbours"):
        PairingParams(neighbours=0)


def test_retrieval_on_rendered_views_pairs_neighbours_on_the_camera_path(small_scene):
    """The built-in scene's views stand along an arc: with SIFT features, each view's most similar
    view is at most two steps away on the arc, and the ground truth agrees that neighbours share more."""
    from data.dataset import Dataset
    from data.ply import ply_xyz, read_ply
    from tasks.features import extract_folder
    dataset = Dataset(small_scene)
    files = [p.name for p in dataset.image_paths]
    features = extract_folder(dataset.images_dir, files)
    names = list(features)
    global_desc = global_descriptors({n: features[n][1] for n in names}, PairingParams(words=32))
    pairs = retrieval_pairs(names, global_desc, 1)
    assert all(abs(names.index(a) - names.index(b)) <= 2 for a, b in pairs)
    cameras = dataset.gt_cameras()
    overlap = pair_overlap(ply_xyz(read_ply(dataset.gt_points_path)), cameras.subset([cameras.index(n) for n in names]))
    share = overlap.share
    assert np.all(np.diag(share) == 1.0)
    assert share[0, 1] > share[0, 5] > 0  # neighbours share more than the ends of the arc
    assert overlap.closest_kept(set(pairs), partners=1) >= 0.5


def test_retrieval_on_a_street_finds_the_pairs_that_overlap(street_scene):
    """On the street (views in no order, most pairs sharing nothing), each view's 3 most similar
    views hold most of the pairs that truly overlap, at about a quarter of all pairs: retrieval
    finds overlap, not list order (chance would keep the same share of them as of all pairs).
    Described class by class (ground-truth labels, the sky left out), it finds more of them."""
    from data.dataset import Dataset
    from data.ply import ply_xyz, read_ply
    from tasks.features import extract_folder
    dataset = Dataset(street_scene)
    features = extract_folder(dataset.images_dir, [p.name for p in dataset.image_paths])
    names = list(features)
    labels = ignoring({n: keypoint_labels(features[n][0], read_label_map(dataset.label_path(Path(n).stem)))
                       for n in names}, [CLASS_ID["sky"]])
    cameras = dataset.gt_cameras()
    overlap = pair_overlap(ply_xyz(read_ply(dataset.gt_points_path)), cameras.subset([cameras.index(n) for n in names]))
    overlapping = overlap.pairs()
    kept = {}
    for described in ("plain", "by class"):
        global_desc = global_descriptors({n: features[n][1] for n in names}, PairingParams(words=32),
                                         labels if described == "by class" else None)
        pairs = set(retrieval_pairs(names, global_desc, 3))
        share = len(pairs) / (len(names) * (len(names) - 1) / 2)
        kept[described] = len(overlapping & pairs) / len(overlapping)
        assert share < 0.35 and kept[described] > 0.5 and kept[described] > 2 * share, (described, share, kept)
    assert kept["by class"] > kept["plain"], kept  # measured: 0.71 plain, 0.86 by class


def test_pair_overlap_counts_surface_seen_by_both():
    """Three cameras over a plane of points: two side by side, 2 m apart, each seeing 5 m of it at
    5 m (a: 4.5 m, clipped by the plane's end), share 3 m; a third looks away."""
    from data.cameras import CameraSet
    xs, ys = np.meshgrid(np.linspace(-4, 4, 161), np.linspace(-1, 1, 41))
    plane = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 5.0)], axis=1)
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    looks_away = np.array([[-1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0]])
    poses = [np.hstack([np.eye(3), [[2.0], [0], [0]]]), np.hstack([np.eye(3), [[0.0], [0], [0]]]), looks_away]
    cameras = CameraSet(["a", "b", "c"], np.stack([K] * 3), np.zeros((3, 4)), np.stack(poses),
                        np.full(3, 100), np.full(3, 100))
    overlap = pair_overlap(plane, cameras)
    assert overlap.shared[2, 2] == 0 and overlap.shared[0, 2] == 0
    assert overlap.share[0, 1] == pytest.approx(3 / 4.5, abs=0.02)
    assert overlap.pairs() == {("a", "b")}
    assert overlap.closest_kept({("a", "b")}) == 1.0 and overlap.closest_kept(set()) == 0.0
    assert PairOverlap(["x"], np.zeros((1, 1), np.int64)).closest_kept(set()) is None


def test_match_stage_pairs_by_retrieval(small_scene, tmp_path):
    """ConstrainedMatch with --pairing retrieval: the pairs chosen, every image in one, in its table
    and its summary."""
    import luigi

    from tasks.base import stage_record
    from tasks.match import ConstrainedMatch, read_pairs
    task = ConstrainedMatch(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320,
                            pairing="retrieval", pairing_neighbours=2)
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    summary = stage_record(task.output().path)["summary"]
    pairs = read_pairs(task.output().path)
    assert summary["pairing"] == "retrieval" and summary["pairs"] == len(pairs["image1"])
    assert 6 <= summary["pairs"] < 15 and summary["pairs_share"] == summary["pairs"] / 15
    assert set(pairs["image1"]) | set(pairs["image2"]) == {f"view_{i:03d}" for i in range(6)}
    assert np.all(pairs["inliers_constrained"] > 0)


def test_sequential_and_retrieval_pairs_together():
    """A capture in walking order that passes its start again: the window pairs the photos just
    before and after, retrieval the same places seen at the two ends."""
    names, descriptors, place_of = _places()
    params = PairingParams(neighbours=4, words=32)
    both = select_pairs(names, "sequential+retrieval", window=2, descriptors=descriptors, params=params)
    sequential = select_pairs(names, "sequential", window=2)
    retrieval = select_pairs(names, "retrieval", descriptors=descriptors, params=params)
    assert set(both) == set(sequential) | set(retrieval) and len(both) == len(set(both))
    assert set(sequential) - set(retrieval) and set(retrieval) - set(sequential)   # each adds pairs
    assert both == sorted(both, key=lambda p: (names.index(p[0]), names.index(p[1])))


def test_spatial_pairs_are_the_nearest_by_horizontal_position():
    """Photos along a line 1 m apart, altitudes off by metres (a phone's): each photo's nearest are
    its neighbours on the line; a photo without a position gets none."""
    names = [f"p{i}" for i in range(6)]
    altitude = [0.0, 9.0, -7.0, 4.0, -3.0, 8.0]
    positions = {n: np.array([float(i), 0.0, altitude[i]]) for i, n in enumerate(names[:5])}
    assert spatial_pairs(names, positions, 1) == [("p0", "p1"), ("p1", "p2"), ("p2", "p3"), ("p3", "p4")]
    # each photo's two nearest: the ends reach two along the line, the others one either side
    assert spatial_pairs(names, positions, 2) == [("p0", "p1"), ("p0", "p2"), ("p1", "p2"), ("p2", "p3"),
                                                  ("p2", "p4"), ("p3", "p4")]
    assert spatial_pairs(names, positions, 10) == [(a, b) for a, b in itertools.combinations(names[:5], 2)]
    assert spatial_pairs(names, {"p0": positions["p0"]}, 3) == []
    # a position that is not finite (a geographic geo.txt line out of range) counts as none
    assert spatial_pairs(names, {**positions, "p2": np.array([np.inf, 0.0, 0.0])}, 1) == [("p0", "p1"), ("p3", "p4")]
    with pytest.raises(ValueError, match="neighbours >= 1"):
        spatial_pairs(names, positions, 0)


def test_spatial_pairing_joins_retrieval_and_auto_takes_it_where_photos_carry_positions():
    """Two places, their photos listed in turn: the positions pair each photo with the photos beside
    it, retrieval those that look alike; auto above its set size pairs by position where two photos
    or more carry one, by retrieval alone where none does."""
    names, descriptors, place_of = _places(n_places=2, per_place=4)
    positions = {n: np.array([100.0 * place_of[n] + k, 0.0, 0.0]) for k, n in enumerate(names)}
    params = PairingParams(neighbours=2, spatial_neighbours=1, words=16, exhaustive_max=len(names) - 1)
    spatial = select_pairs(names, "spatial", descriptors=descriptors, params=params, positions=positions)
    retrieval = select_pairs(names, "retrieval", descriptors=descriptors, params=params)
    assert set(spatial) == set(retrieval) | set(spatial_pairs(names, positions, 1))
    assert resolved_mode("auto", len(names), params, positioned=len(names)) == "spatial"
    assert resolved_mode("auto", len(names), params, positioned=0) == "retrieval"
    assert select_pairs(names, "auto", descriptors=descriptors, params=params, positions=positions) == spatial
    assert select_pairs(names, "auto", descriptors=descriptors, params=params) == retrieval
    with pytest.raises(ValueError, match="positions of two images"):
        select_pairs(names, "spatial", descriptors=descriptors, params=params, positions={names[0]: positions[names[0]]})
