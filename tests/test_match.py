"""ConstrainedMatch: exact answers of the ratio test, the label constraint, the database."""
import numpy as np
import pytest

from data.cameras import Intrinsics
from tasks.gemm import descriptor_metric
from tasks.match import keypoint_labels, match_all, match_descriptors, match_pair
from tasks.match.verification import verify_matches, verify_subset, write_database

RATIO = 0.65  # the paper's Lowe ratio, luigi.cfg's default


def _f(rows):
    """Hand-made L2 descriptors: 2-D rows padded to 4 columns."""
    rows = np.asarray(rows, np.float32)
    return np.hstack([rows, np.zeros((len(rows), 4 - rows.shape[1]), np.float32)])


def test_ratio_test_keeps_and_drops():
    desc2 = _f([[0, 0], [10, 0], [0, 10]])
    desc1 = _f([[1, 0],     # 1 vs 9: ratio 0.11, kept -> 0
                [5, 0],     # 5 vs 5: ambiguous, dropped
                [0, 6]])    # 4 vs 6: ratio 0.667, dropped at 0.65, kept at 0.7 -> 2
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO), [[0, 0]])
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, 0.7), [[0, 0], [2, 2]])
    out = match_descriptors(desc1, desc2, RATIO)
    assert out.dtype == np.int32 and out.shape == (1, 2)
    # the test is strict: exactly at the ratio is dropped
    np.testing.assert_array_equal(match_descriptors(_f([[0, 4]]), _f([[0, 0], [0, 10]]), 4 / 6 + 1e-6), [[0, 0]])
    assert len(match_descriptors(_f([[0, 4]]), _f([[0, 0], [0, 12]]), 0.5)) == 0


def test_cross_check_and_uniqueness():
    desc2 = _f([[0, 0], [4, 0]])
    desc1 = _f([[-3, 0],    # 3 vs 7: passes the ratio test, to 0
                [1.9, 0]])  # 1.9 vs 2.1: fails it, but is descriptor 0's nearest neighbour
    assert len(match_descriptors(desc1, desc2, RATIO, cross_check=True)) == 0
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO, cross_check=False), [[0, 0]])
    # without cross-check each descriptor of image 2 is used at most once (the closest wins)
    desc1 = _f([[-3, 0], [-1, 0], [5, 0]])
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO, cross_check=False), [[1, 0], [2, 1]])
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO, cross_check=True), [[1, 0], [2, 1]])


def test_lone_candidate_passes_and_empty_inputs():
    np.testing.assert_array_equal(match_descriptors(_f([[1, 0], [7, 7]]), _f([[0, 0]]), RATIO), [[0, 0]])
    assert match_descriptors(np.zeros((0, 4), np.float32), _f([[0, 0]]), RATIO).shape == (0, 2)
    assert match_descriptors(_f([[0, 0]]), np.zeros((0, 4), np.float32), RATIO).shape == (0, 2)


def test_constraint_never_crosses_labels():
    desc2 = _f([[0, 0], [1, 0], [10, 10]])
    labels2 = np.array([1, 2, 0])
    desc1 = _f([[0.1, 0], [0.9, 0], [10, 9]])
    labels1 = np.array([2, 1, 0])
    # unconstrained: plain nearest neighbours
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO), [[0, 0], [1, 1], [2, 2]])
    # ratio scope "label": each row has one candidate of its label; the matches swap to those
    constrained = match_descriptors(desc1, desc2, RATIO, labels1, labels2, ratio_scope="label")
    np.testing.assert_array_equal(constrained, [[0, 1], [1, 0], [2, 2]])
    # ratio scope "all" (default): the unconstrained matches whose labels agree
    np.testing.assert_array_equal(match_descriptors(desc1, desc2, RATIO, labels1, labels2), [[2, 2]])
    # label 0 (unlabeled) only matches label 0
    np.testing.assert_array_equal(
        match_descriptors(desc1, desc2, RATIO, np.array([2, 1, 1]), labels2, ratio_scope="label"), [[0, 1], [1, 0]])
    assert len(match_descriptors(desc1, desc2, RATIO, np.array([1, 2, 1]), labels2)) == 2
    # a label that the other image lacks matches nothing
    for scope in ("all", "label"):
        assert len(match_descriptors(desc1, desc2, RATIO, np.array([5, 5, 5]), labels2, ratio_scope=scope)) == 0
    # IGNORED_LABEL (an unmatched class: sky) matches nothing, not even itself
    for scope in ("all", "label"):
        ignored = match_descriptors(desc1, desc2, RATIO, np.array([2, 255, 0], np.uint8),
                                    np.array([1, 255, 0], np.uint8), ratio_scope=scope)
        np.testing.assert_array_equal(ignored, [[2, 2]])
    with pytest.raises(ValueError, match="both images"):
        match_descriptors(desc1, desc2, RATIO, labels1, None)
    with pytest.raises(ValueError, match="ratio scope"):
        match_descriptors(desc1, desc2, RATIO, labels1, labels2, ratio_scope="class")


def test_constraint_on_random_descriptors():
    rng = np.random.default_rng(0)
    desc2 = rng.integers(0, 60, (400, 128)).astype(np.uint8)
    perm = rng.permutation(400)
    desc1 = np.clip(desc2[perm].astype(int) + rng.integers(-3, 4, (400, 128)), 0, 255).astype(np.uint8)
    labels2 = rng.integers(0, 4, 400).astype(np.uint8)
    labels1 = labels2[perm].copy()
    labels1[:50] = (labels1[:50] + 1) % 4  # 50 keypoints whose label disagrees with their twin
    plain = match_descriptors(desc1, desc2, RATIO)
    constrained = match_descriptors(desc1, desc2, RATIO, labels1=labels1, labels2=labels2, ratio_scope="label")
    assert len(plain) == 400 and np.array_equal(plain[:, 1], perm)
    # ratio scope "all": the 350 twins whose labels agree
    agreeing = match_descriptors(desc1, desc2, RATIO, labels1=labels1, labels2=labels2)
    np.testing.assert_array_equal(agreeing, plain[50:])
    assert np.all(labels1[constrained[:, 0]] == labels2[constrained[:, 1]])
    correct = constrained[:, 1] == perm[constrained[:, 0]]
    assert correct.sum() == 350 and not np.isin(np.arange(50), constrained[correct, 0]).any()
    # one label everywhere: the constraint changes nothing
    ones = np.ones(400, np.uint8)
    for scope in ("all", "label"):
        same = match_descriptors(desc1, desc2, RATIO, labels1=ones, labels2=ones, ratio_scope=scope)
        np.testing.assert_array_equal(same, plain)
    # match_all over pairs
    out = match_all({"a": desc1, "b": desc2}, [("a", "b")], RATIO, labels={"a": labels1, "b": labels2}, ratio_scope="label")
    np.testing.assert_array_equal(out["constrained"][("a", "b")], constrained)
    np.testing.assert_array_equal(out["unconstrained"][("a", "b")], plain)
    assert list(match_all({"a": desc1, "b": desc2}, [("a", "b")], RATIO)) == ["unconstrained"]


def _reference_matches(desc1, desc2, ratio, labels1=None, labels2=None, cross_check=True):
    """The definition, one keypoint at a time, in exact int64 arithmetic (squared L2)."""
    d = ((desc1[:, None, :].astype(np.int64) - desc2[None, :, :].astype(np.int64)) ** 2).sum(2)
    if labels1 is not None:
        d = np.where(labels1[:, None] == labels2[None, :], d, np.iinfo(np.int64).max)
    big = np.iinfo(np.int64).max
    candidates = []
    for i in range(len(desc1)):
        order = np.argsort(d[i], kind="stable")
        j = order[0]
        if d[i, j] == big:
            continue
        second = d[i, order[1]] if len(order) > 1 and d[i, order[1]] != big else None
        if second is not None and not np.sqrt(d[i, j]) < ratio * np.sqrt(second):
            continue
        if cross_check and d[i, j] > d[:, j].min():
            continue
        candidates.append((i, j, d[i, j]))
    best = {}
    for i, j, dist in candidates:  # each keypoint of image 2 once: the closest, the first on ties
        if j not in best or dist < best[j][1]:
            best[j] = (i, dist)
    return np.array(sorted((i, j) for j, (i, _) in best.items()), np.int64).reshape(-1, 2)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_match_pair_equals_the_definition(dtype):
    rng = np.random.default_rng(1)
    desc2 = rng.integers(0, 40, (300, 128))
    desc1 = np.vstack([np.clip(desc2[:200] + rng.integers(-12, 13, (200, 128)), 0, 255),
                       rng.integers(0, 40, (60, 128))])  # 60 keypoints with no twin
    desc1, desc2 = desc1.astype(dtype), desc2.astype(dtype)
    labels2 = rng.integers(0, 5, 300).astype(np.uint8)
    labels1 = np.concatenate([labels2[:200], rng.integers(0, 5, 60)]).astype(np.uint8)
    labels1[:30] = (labels1[:30] + 1) % 5
    both = match_pair(desc1, desc2, 0.8, labels1, labels2, ratio_scope="label")
    assert set(both) == {"constrained", "unconstrained"}
    np.testing.assert_array_equal(both["unconstrained"], _reference_matches(desc1, desc2, 0.8))
    np.testing.assert_array_equal(both["constrained"], _reference_matches(desc1, desc2, 0.8, labels1, labels2))
    unconstrained = both["unconstrained"]
    agreeing = unconstrained[labels1[unconstrained[:, 0]] == labels2[unconstrained[:, 1]]]
    np.testing.assert_array_equal(match_pair(desc1, desc2, 0.8, labels1, labels2)["constrained"], agreeing)
    loose = match_pair(desc1, desc2, 0.95, cross_check=False)
    np.testing.assert_array_equal(loose["unconstrained"], _reference_matches(desc1, desc2, 0.95, cross_check=False))
    assert 150 < len(both["unconstrained"]) <= 260 and len(both["constrained"]) < len(both["unconstrained"])


def test_hamming_for_binary_descriptors():
    base = np.zeros((3, 32), np.uint8)
    base[1, :4] = 255    # 32 bits from row 0
    base[2, 4:12] = 255  # 64 bits from row 0, 96 from row 1
    query = base.copy()
    query[:, 31] ^= 1    # one bit off each
    assert descriptor_metric(query) == "hamming" and descriptor_metric(np.zeros((1, 128), np.uint8)) == "l2"
    np.testing.assert_array_equal(match_descriptors(query, base, RATIO), [[0, 0], [1, 1], [2, 2]])
    # a query halfway between two descriptors is ambiguous
    half = base[:1].copy()
    half[0, :2] = 255    # 16 bits from row 0 and from row 1
    assert len(match_descriptors(half, base, RATIO)) == 0


def test_keypoint_labels_nearest_pixel():
    labels = np.arange(12, dtype=np.uint8).reshape(3, 4)
    kp = np.array([[0.5, 0.5, 1, 0], [1.99, 0.01, 1, 0], [3.5, 2.5, 1, 0], [10, -3, 1, 0]], np.float32)
    np.testing.assert_array_equal(keypoint_labels(kp, labels), [0, 1, 11, 3])
    assert keypoint_labels(np.zeros((0, 4)), labels).shape == (0,)


def _synthetic_views(n_points=300, seed=0):
    """Two views of random 3D points with exact correspondences (COLMAP pixels)."""
    rng = np.random.default_rng(seed)
    K = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 7], (n_points, 3))
    views = []
    for cx in (0.0, 0.6):
        x = (X - [cx, 0, 0]) @ K.T
        views.append((x[:, :2] / x[:, 2:]).astype(np.float32))
    kps = {n: np.hstack([v, np.ones((n_points, 1), np.float32), np.zeros((n_points, 1), np.float32)])
           for n, v in zip("ab", views)}
    return K, kps


def test_verify_matches_writes_database(tmp_path):
    import pycolmap
    K, kps = _synthetic_views()
    matches = {("a", "b"): np.stack([np.arange(300), np.arange(300)], 1)}
    images = [{"name": "a", "width": 640, "height": 480}, {"name": "b", "width": 640, "height": 480}]
    intr = Intrinsics("PINHOLE", 1280, 960, (800.0, 800.0, 640.0, 480.0))
    table = verify_matches(tmp_path / "db.db", images, kps, matches, intr)
    assert table["image1"] == ["a"] and table["image2"] == ["b"] and table["matches"] == [300]
    assert table["inliers"][0] >= 295 and table["config"] == ["CALIBRATED"]
    with pycolmap.Database.open(str(tmp_path / "db.db")) as db:
        cameras = db.read_all_cameras()
        assert len(cameras) == 1 and cameras[0].has_prior_focal_length
        np.testing.assert_allclose(cameras[0].params, [400, 400, 320, 240])
        assert db.num_images() == 2 and db.num_frames() == 2 and db.num_rigs() == 1
        assert sorted(im.name for im in db.read_all_images()) == ["a.png", "b.png"]
        assert db.num_keypoints_for_image(1) == 300 and db.num_verified_image_pairs() == 1
    # without intrinsics: one guessed SIMPLE_RADIAL camera shared by same-size images;
    # matches given as (b, a) are stored the other way round
    desc = {n: np.zeros((300, 128), np.uint8) for n in "ab"}
    table = verify_matches(tmp_path / "db2.db", images, kps, {("b", "a"): matches[("a", "b")]}, None,
                           descriptors=desc)
    assert table["image1"] == ["b"] and table["inliers"][0] >= 295
    with pycolmap.Database.open(str(tmp_path / "db2.db")) as db:
        cameras = db.read_all_cameras()
        assert len(cameras) == 1 and cameras[0].model.name == "SIMPLE_RADIAL"
        assert not cameras[0].has_prior_focal_length and db.num_descriptors_for_image(2) == 300
        np.testing.assert_allclose(cameras[0].params, [768, 320, 240, 0])


def test_a_subset_keeps_the_verified_model_where_it_accepts_most_of_it_else_is_verified_on_its_own(tmp_path):
    """`verify_subset`: the constrained matches of a verified unconstrained set keep each pair's
    model where it accepts most of them, with its inliers among them: the inliers a verification
    of their own finds (the true correspondences), given in either pair order. A pair the
    unconstrained set's model misses (one carried by matches the labels removed, as the sky's
    rotation can be) is verified on its own, and one with fewer than 15 matches fails as COLMAP's
    verification fails it."""
    import pycolmap
    _, kps = _synthetic_views()
    kps["c"] = kps["b"]
    rng = np.random.default_rng(1)
    true = np.stack([np.arange(300), np.arange(300)], 1)
    wrong = np.stack([np.repeat(np.arange(300), 3), rng.integers(0, 300, 900)], 1)
    wrong = wrong[np.abs(kps["a"][wrong[:, 0], 1] - kps["b"][wrong[:, 1], 1]) > 20]  # off the (horizontal) epipolar lines
    images = [{"name": n, "width": 640, "height": 480} for n in "abc"]
    intr = Intrinsics("PINHOLE", 640, 480, (400.0, 400.0, 320.0, 240.0))
    full = verify_matches(tmp_path / "all.db", images, kps, {("a", "b"): np.vstack([true, wrong[:60]]),
                                                             ("a", "c"): true}, intr)
    assert full["config"] == ["CALIBRATED"] * 2 and full["inliers"][0] >= 295
    with pycolmap.Database.open(str(tmp_path / "all.db")) as db:  # (a, c): a model of matches the labels remove
        other = db.read_two_view_geometry(1, 3)
        other.inlier_matches = np.ascontiguousarray(true[100:], np.uint32)
        db.update_two_view_geometry(1, 3, other)
    subset = {("b", "a"): np.vstack([true[::2], wrong[:60:2]])[:, ::-1], ("a", "c"): true[:30]}
    table, apart = verify_subset(tmp_path / "sub.db", images, kps, subset, tmp_path / "all.db", intr)
    assert apart == 1 and table["matches"] == [180, 30] and table["config"] == ["CALIBRATED", "CALIBRATED"]
    verify_matches(tmp_path / "alone.db", images, kps, {("a", "b"): subset[("b", "a")][:, ::-1]}, intr)  # writes alone.db

    def inliers(path, pair):
        with pycolmap.Database.open(str(tmp_path / path)) as db:
            return set(map(tuple, np.asarray(db.read_two_view_geometry(*pair).inlier_matches).tolist()))
    kept = inliers("sub.db", (1, 2))
    assert kept == inliers("all.db", (1, 2)) & set(map(tuple, subset[("b", "a")][:, ::-1].tolist()))
    assert kept == inliers("alone.db", (1, 2)) == set(map(tuple, true[::2].tolist())) and table["inliers"][0] == 150
    assert inliers("sub.db", (1, 3)) == set(map(tuple, true[:30].tolist())) and table["inliers"][1] == 30
    with pycolmap.Database.open(str(tmp_path / "sub.db")) as db:
        assert len(db.read_matches(1, 2)) == 180  # the subset's own tentative matches
    few, apart = verify_subset(tmp_path / "few.db", images, kps, {("a", "b"): true[:14]}, tmp_path / "all.db", intr)
    assert apart == 1 and few["inliers"] == [0] and few["config"] == ["UNDEFINED"]  # as verify_matches reads a failed pair
    with pytest.raises(ValueError, match="other images"):
        verify_subset(tmp_path / "other.db", images[::-1], kps, {("a", "b"): true}, tmp_path / "all.db", intr)
    assert not (tmp_path / "other.db").exists()


def test_within_finds_a_match_set_inside_another():
    from tasks.match import within
    superset = {("a", "b"): np.array([[0, 1], [2, 3], [4, 5]]), ("a", "c"): np.array([[1, 1]])}
    assert within({("a", "b"): np.array([[2, 3]]), ("a", "c"): np.zeros((0, 2), int)}, superset)
    assert not within({("a", "b"): np.array([[2, 5]])}, superset)  # a match that is not one of the pair's
    assert not within({("b", "c"): np.array([[0, 1]])}, superset)  # a pair the superset lacks


def test_write_database_rejects_bad_input(tmp_path):
    from data.io import InputError
    _, kps = _synthetic_views()
    images = [{"name": "a", "width": 640, "height": 480}, {"name": "b", "width": 480, "height": 640}]
    with pytest.raises(InputError, match="aspect ratio"):
        write_database(tmp_path / "db.db", images, kps, {}, Intrinsics("PINHOLE", 640, 480, (400, 400, 320, 240)))
    images[1] = {"name": "b", "width": 640, "height": 480}
    with pytest.raises(ValueError, match="out of range"):
        write_database(tmp_path / "db.db", images, kps, {("a", "b"): np.array([[0, 300]])})


def test_matching_summary_compares_inliers_under_the_same_two_view_model():
    from tasks.match import matching_summary
    pairs = {"image1": ["a", "a", "b"], "image2": ["b", "c", "c"],
             "good_unconstrained": np.array([100, 200, 50]), "inliers_unconstrained": np.array([90, 198, 50]),
             "config_unconstrained": ["UNCALIBRATED", "UNCALIBRATED", "UNCALIBRATED"],
             "good_constrained": np.array([90, 190, 40]), "inliers_constrained": np.array([85, 120, 40]),
             "config_constrained": ["UNCALIBRATED", "PLANAR_OR_PANORAMIC", "UNCALIBRATED"]}
    summary = matching_summary(pairs, 4)
    assert summary["pairs"] == 3 and summary["pairs_share"] == 0.5 and summary["good_matches_change_pct"] == pytest.approx(-100 * 30 / 350)
    assert summary["inlier_ratio_constrained"] == pytest.approx(245 / 320)
    assert summary["pairs_model_changed"] == 1
    assert summary["inlier_ratio_same_model_unconstrained"] == pytest.approx(140 / 150)
    assert summary["inlier_ratio_same_model_constrained"] == pytest.approx(125 / 130)


def _sift_like(n, rng):
    """Descriptors shaped as COLMAP stores SIFT: square roots of an L1-normalised histogram, x 512."""
    return (np.sqrt(rng.dirichlet(np.full(128, 0.3), n)) * 512).clip(0, 255).astype(np.uint8)


def test_colmap_matcher_finds_the_correspondences_and_filters_labels(tmp_path):
    """COLMAP's own matcher: image b holds image a's descriptors shuffled, slightly perturbed, and
    distractors; it recovers the shuffle in either pair order, and the constrained set is the
    unconstrained one less its matches across labels."""
    from tasks.match import match_all
    rng = np.random.default_rng(3)
    desc1 = _sift_like(400, rng)
    order = rng.permutation(400)
    noisy = np.clip(desc1[order].astype(np.int16) + rng.integers(-2, 3, (400, 128)), 0, 255).astype(np.uint8)
    desc2 = np.vstack([noisy, _sift_like(200, rng)])
    labels1 = rng.integers(1, 4, 400).astype(np.uint8)
    labels2 = np.concatenate([labels1[order], rng.integers(1, 4, 200)]).astype(np.uint8)
    labels2[:40] = (labels2[:40] % 3) + 1  # 40 true matches now cross a label border
    descriptors = {"a b": desc1, "b": desc2, "none": desc1[:0]}  # a space in a name, an image without features
    labels = {"a b": labels1, "b": labels2, "none": labels1[:0]}
    out = match_all(descriptors, [("a b", "b"), ("none", "b")], RATIO, labels, matcher="colmap", scratch_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []  # its scratch database is gone
    truth = {(int(order[j]), j) for j in range(400)}
    found = set(map(tuple, out["unconstrained"][("a b", "b")].tolist()))
    assert len(found & truth) >= 390 and len(found - truth) == 0
    assert np.all(np.diff(out["unconstrained"][("a b", "b")][:, 0]) > 0)
    constrained = set(map(tuple, out["constrained"][("a b", "b")].tolist()))
    assert constrained == {(i, j) for i, j in found if labels1[i] == labels2[j]} and len(found - constrained) >= 38
    assert len(out["unconstrained"][("none", "b")]) == 0 == len(out["constrained"][("none", "b")])
    from data.classes import IGNORED_LABEL
    from tasks.match import ignoring
    sky = ignoring(labels, [1])
    assert np.all((sky["b"] == IGNORED_LABEL) == (labels2 == 1)) and np.all(sky["b"][labels2 != 1] == labels2[labels2 != 1])
    without_sky = match_all(descriptors, [("a b", "b")], RATIO, sky, matcher="colmap")["constrained"][("a b", "b")]
    assert set(map(tuple, without_sky.tolist())) == {(i, j) for i, j in constrained if labels1[i] != 1}
    reverse = match_all(descriptors, [("b", "a b")], RATIO, matcher="colmap")
    assert list(reverse) == ["unconstrained"]
    assert set(map(tuple, reverse["unconstrained"][("b", "a b")][:, ::-1].tolist())) == found
    with pytest.raises(ValueError, match="ratio test among all"):
        match_all(descriptors, [("a b", "b")], RATIO, matcher="colmap", ratio_scope="label")
    with pytest.raises(ValueError, match="SIFT"):
        match_all({"a": desc1[:, :32], "b": desc2[:, :32]}, [("a", "b")], RATIO, matcher="colmap")


def test_the_sky_is_left_unmatched_by_default():
    """Constrained matching leaves `--unmatched-classes` (sky by default) out: its keypoints lie at
    infinity, where two photos facing the same way match whether they share a surface or not."""
    from data.classes import CLASS_ID
    from tasks.match import ConstrainedMatch
    from tasks.params import ParameterError
    rng = np.random.default_rng(5)
    desc = _sift_like(60, rng)
    labels = np.repeat(np.array([CLASS_ID["sky"], CLASS_ID["building"], CLASS_ID["window"]], np.uint8), 20)
    for task in (ConstrainedMatch(matcher="exact"), ConstrainedMatch(matcher="exact", ratio_scope="label")):
        assert task.unmatched_classes == ("sky",)
        out = task.match({"a": desc, "b": desc}, [("a", "b")], {"a": labels, "b": labels})
        np.testing.assert_array_equal(out["unconstrained"][("a", "b")][:, 0], np.arange(60))
        np.testing.assert_array_equal(out["constrained"][("a", "b")][:, 0], np.arange(20, 60))
    everything = ConstrainedMatch(matcher="exact", unmatched_classes=[]).match(
        {"a": desc, "b": desc}, [("a", "b")], {"a": labels, "b": labels})
    assert len(everything["constrained"][("a", "b")]) == 60
    with pytest.raises(ParameterError, match="unknown class 'clouds'"):
        ConstrainedMatch(unmatched_classes=["clouds"])


def test_colmap_matcher_is_refused_with_orb_or_label_scope():
    from tasks.match import ConstrainedMatch
    from tasks.params import ParameterError
    with pytest.raises(ParameterError, match="--matcher colmap"):
        ConstrainedMatch(matcher="colmap", ratio_scope="label")
    with pytest.raises(ParameterError, match="--matcher colmap"):
        ConstrainedMatch(matcher="colmap", feature_type="orb")


def test_the_default_matcher_is_colmaps_where_it_takes_the_features():
    """`--matcher auto` (the default): COLMAP's matcher for SIFT with ratio scope all, as plain
    COLMAP matches; the exact one for ORB or the ratio test among same-label keypoints."""
    from tasks.match import ConstrainedMatch
    assert ConstrainedMatch().matcher == "auto"
    assert ConstrainedMatch().resolved_matcher() == "colmap"
    assert ConstrainedMatch(feature_type="orb").resolved_matcher() == "exact"
    assert ConstrainedMatch(ratio_scope="label").resolved_matcher() == "exact"
    assert ConstrainedMatch(matcher="exact").resolved_matcher() == "exact"
