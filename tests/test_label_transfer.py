"""LabelTransfer's pure core: z-buffered voting, track voting, and the loop reference."""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet
from tasks.label_transfer import (TransferParams, transfer_from_tracks, transfer_labels,
                                  transfer_labels_loop)

W, H = 8, 6
K_TINY = np.array([[4.0, 0, 4], [0, 4, 3], [0, 0, 1]])  # (x, y, z) -> (4x/z + 4, 4y/z + 3)


def cameras_at(poses, K=K_TINY, width=W, height=H, dist=None) -> CameraSet:
    n = len(poses)
    return CameraSet([f"{i:04d}" for i in range(n)], np.tile(K, (n, 1, 1)),
                     np.zeros((n, 5)) if dist is None else np.asarray(dist, float),
                     np.array(poses, float), np.full(n, width), np.full(n, height))


IDENTITY = np.hstack([np.eye(3), np.zeros((3, 1))])


def both(points, cameras, label_maps, confidences=None, **params):
    """Run the vectorised method and the loop; they must agree exactly; return the former."""
    p = TransferParams(**params)
    fast = transfer_labels(points, cameras, label_maps, confidences, p)
    slow = transfer_labels_loop(points, cameras, label_maps, confidences, p)
    for field in ("labels", "votes", "agreement", "ambiguous"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field), err_msg=field)
    assert fast.labels.dtype == np.uint8 and fast.votes.dtype == np.uint16
    assert fast.agreement.dtype == np.float32 and fast.ambiguous.dtype == bool
    return fast


def const_map(label, width=W, height=H):
    return np.full((height, width), label, np.uint8)


def test_a_point_behind_another_is_occluded_in_that_view():
    # A and B fall on pixel (3, 4); B is twice as far. A second camera, shifted sideways and
    # looking along x, sees them side by side.
    points = np.array([[0.0, 0, 1], [0, 0, 2]])
    side = np.hstack([[[0, 0, -1], [0, 1, 0], [1, 0, 0]], [[1.5], [0], [2]]])  # looks along +x
    # side camera: A -> (x, y, z)cam = (-1+1.5, 0, 0+2) = (0.5, 0, 2); B -> (-2+1.5, 0, 2)
    cams = cameras_at([IDENTITY, side])
    labels = [const_map(1), const_map(2)]
    result = both(points, cams, labels)
    np.testing.assert_array_equal(result.labels, [0, 2])  # A: tie 1 vs 2 -> 0
    np.testing.assert_array_equal(result.votes, [2, 1])   # B's front view is occluded
    assert result.ambiguous.tolist() == [True, False]
    # Only the front camera: B gets nothing at all.
    front = both(points, cameras_at([IDENTITY]), [const_map(1)])
    np.testing.assert_array_equal(front.labels, [1, 0])
    np.testing.assert_array_equal(front.votes, [1, 0])
    np.testing.assert_array_equal(front.agreement, [1.0, 0.0])


def test_splat_radius_and_depth_tolerance():
    # B lands one pixel right of A (u = 4 * 0.5 / 2 + 4 = 5), twice as far.
    points = np.array([[0.0, 0, 1], [0.5, 0, 2]])
    cams = cameras_at([IDENTITY])
    maps = [const_map(3)]
    assert both(points, cams, maps, splat_radius=1).votes.tolist() == [1, 0]  # A's splat covers B
    assert both(points, cams, maps, splat_radius=0).votes.tolist() == [1, 1]
    # Same pixel, relative depth difference 0.5 %: inside a 1 % tolerance, outside 0.1 %.
    close = np.array([[0.0, 0, 1], [0, 0, 1.005]])
    assert both(close, cams, maps, depth_tolerance=0.01).votes.tolist() == [1, 1]
    assert both(close, cams, maps, depth_tolerance=0.001).votes.tolist() == [1, 0]
    # Splats are clipped to the image: a point on the border pixel still works.
    edge = np.array([[-1.0, -0.75, 1], [-2.0, -1.5, 2]])  # both at (u, v) = (0, 0)
    assert both(edge, cams, maps, splat_radius=2).votes.tolist() == [1, 0]


def test_points_outside_the_image_or_behind_the_camera_neither_vote_nor_occlude():
    cams = cameras_at([IDENTITY])
    points = np.array([
        [0.0, 0, -1],     # behind: its (u, v) = (4, 3) is inside the image, but depth < 0
        [0.0, 0, 0],      # on the camera centre: depth 0
        [10.0, 0, 1],     # u = 44: right of the image
        [1.0, 0, 1],      # u = 8 = width: just outside (pixels hold [col, col + 1))
        [-1.0, 0, 1],     # u = 0: column 0, inside
        [0.0, 0.75, 1],   # v = 6 = height: outside
        [0.0, 0, 3],      # pixel (3, 4), where the behind-camera point would occlude it
        [1.125, 0, 1],    # u = 8.5: outside, one pixel right of the next point
        [2.625, 0, 3],    # u = 7.5: last column; the point above must not splat onto it
    ])
    result = both(points, cams, [const_map(5)], splat_radius=1)
    np.testing.assert_array_equal(result.votes, [0, 0, 0, 0, 1, 0, 1, 0, 1])
    np.testing.assert_array_equal(result.labels, [0, 0, 0, 0, 5, 0, 5, 0, 5])


def test_confidence_weighting_changes_the_winner():
    point = np.array([[0.0, 0, 1]])
    cams = cameras_at([IDENTITY] * 3)
    maps = [const_map(2), const_map(2), const_map(1)]
    conf = [np.full((H, W), c, np.float32) for c in (0.25, 0.25, 0.75)]
    weighted = both(point, cams, maps, conf)
    assert weighted.labels.tolist() == [1] and weighted.votes.tolist() == [3]
    assert weighted.agreement[0] == pytest.approx(0.75 / 1.25)
    unweighted = both(point, cams, maps, conf, use_confidence=False)
    assert unweighted.labels.tolist() == [2]
    assert unweighted.agreement[0] == pytest.approx(2 / 3)
    assert both(point, cams, maps, None).labels.tolist() == [2]  # no confidences: weight 1


def test_exact_tie_leaves_the_point_unlabeled_and_ambiguous():
    point = np.array([[0.0, 0, 1]])
    cams = cameras_at([IDENTITY] * 3)
    # Weights 0.5 + 0.25 for class 1 against 0.75 for class 4: exactly equal in binary.
    maps = [const_map(1), const_map(4), const_map(1)]
    conf = [np.full((H, W), c, np.float32) for c in (0.5, 0.75, 0.25)]
    tie = both(point, cams, maps, conf)
    assert tie.labels.tolist() == [0] and tie.ambiguous.tolist() == [True]
    assert tie.votes.tolist() == [3] and tie.agreement[0] == pytest.approx(0.5)
    # A tie below the top is no tie: 1, 1, 2, 3 -> class 1 wins.
    cams4 = cameras_at([IDENTITY] * 4)
    not_tie = both(point, cams4, [const_map(1), const_map(2), const_map(1), const_map(3)])
    assert not_tie.labels.tolist() == [1] and not_tie.ambiguous.tolist() == [False]
    assert not_tie.agreement[0] == pytest.approx(0.5)


def test_unlabeled_and_zero_confidence_pixels_do_not_vote_and_votes_are_counted():
    points = np.array([[0.0, 0, 1], [-0.5, 0, 1]])  # pixel (3, 4) and pixel (3, 2)
    cams = cameras_at([IDENTITY] * 4)
    maps = [const_map(0), const_map(6), const_map(6), const_map(3)]
    conf = [np.ones((H, W), np.float32) for _ in range(4)]
    conf[3][3, 4] = 0.0  # camera 3 has no confidence at the first point's pixel
    result = both(points, cams, maps, conf)
    np.testing.assert_array_equal(result.labels, [6, 6])
    np.testing.assert_array_equal(result.votes, [2, 3])  # camera 0 (label 0) never votes
    np.testing.assert_array_equal(result.agreement, np.float32([1.0, 2 / 3]))
    assert not result.ambiguous.any()
    # Without confidences the zero-confidence view votes again.
    assert both(points, cams, maps, None).votes.tolist() == [3, 3]
    # Ids outside the class table (255 = "void" in many datasets) do not vote either.
    maps[3] = const_map(255)
    void = both(points, cams, maps, None)
    assert void.votes.tolist() == [2, 2] and void.labels.tolist() == [6, 6]


def random_scene(rng, n_points=400, n_cameras=6, width=40, height=30, distorted=True):
    """Points in a box, cameras around and inside it (so some points are behind some cameras),
    blocky label maps with unlabeled areas, confidences on a coarse grid so that exact ties occur."""
    points = rng.uniform(-1, 1, size=(n_points, 3))
    poses = []
    for i in range(n_cameras):
        centre = rng.uniform(-0.3, 0.3, 3) if i == 0 else rng.normal(size=3) * 3
        target = rng.uniform(-0.3, 0.3, 3)
        z = target - centre
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append(np.hstack([R, (-R @ centre)[:, None]]))
    f = 0.8 * width
    K = np.array([[f, 0, width / 2 + 0.3], [0, f * 1.05, height / 2 - 0.2], [0, 0, 1]])
    dist = np.zeros((n_cameras, 5))
    if distorted:
        dist[1::2] = [-0.08, 0.01, 0.001, -0.0005, 0.002]  # OPENCV-style, with k3
        dist[2::4] = [-0.1, 0, 0, 0, 0]                    # SIMPLE_RADIAL-style
    cameras = cameras_at(poses, K, width, height, dist)
    maps, confs = [], []
    for _ in range(n_cameras):
        cells = rng.integers(0, 4, size=(height // 5, width // 5)).astype(np.uint8)
        maps.append(np.kron(cells, np.ones((5, 5), np.uint8)))
        confs.append(rng.choice(np.float32([0.0, 0.25, 0.5, 1.0]), size=(height, width)))
    return points, cameras, maps, confs


@pytest.mark.parametrize("splat_radius", [0, 1, 2])
def test_vectorised_equals_the_loop_on_random_scenes(splat_radius):
    rng = np.random.default_rng(splat_radius)
    points, cameras, maps, confs = random_scene(rng)
    for conf in (confs, None):
        result = both(points, cameras, maps, conf, splat_radius=splat_radius, chunk_size=37)
        assert 0 < (result.labels > 0).sum() < len(points)
        assert result.votes.max() >= 2 and (result.votes == 0).any()
    assert result.ambiguous.any()  # unit weights with 4 classes: ties happen
    # Chunking does not change the answer.
    params = TransferParams(splat_radius=splat_radius)
    whole = transfer_labels(points, cameras, maps, confs, params)
    tiny = transfer_labels(points, cameras, maps, confs, TransferParams(splat_radius=splat_radius,
                                                                        chunk_size=1))
    for field in ("labels", "votes", "agreement", "ambiguous"):
        np.testing.assert_array_equal(getattr(whole, field), getattr(tiny, field))


def test_cameras_of_different_sizes_and_float32_points():
    rng = np.random.default_rng(11)
    points, cameras, maps, confs = random_scene(rng, n_points=150, n_cameras=3)
    K = cameras.K.copy()
    K[1] *= [[1.5], [1.5], [1]]  # camera 1 is 60 x 45
    cameras = CameraSet(cameras.names, K, cameras.dist, cameras.cam_from_world,
                        np.array([40, 60, 40]), np.array([30, 45, 30]))
    maps[1] = rng.integers(0, 5, size=(45, 60)).astype(np.uint8)
    confs[1] = rng.random((45, 60), dtype=np.float32)
    result = both(points.astype(np.float32), cameras, maps, confs)
    assert result.votes.max() >= 2


def test_transfer_from_tracks_on_hand_made_tracks():
    maps = [const_map(1), const_map(2), np.zeros((H, W), np.uint8)]
    maps[2][:, 4:] = 3  # camera 2: columns 4.. are class 3, the rest unlabeled
    conf = [np.full((H, W), c, np.float32) for c in (0.5, 0.5, 1.0)]
    # point 0: cam 0 and cam 2 (right half) -> 1 (0.5) vs 3 (1.0): 3 wins
    # point 1: cam 0 and cam 1 -> tie 0.5 vs 0.5 -> ambiguous
    # point 2: cam 2 left half (unlabeled) and an observation outside cam 1 -> no vote
    # point 3: never observed; point 4: cam 1 twice (a duplicate observation votes twice)
    obs = [(0, 0, (1.5, 2.5)), (0, 2, (4.0, 0.0)),
           (1, 0, (7.99, 5.99)), (1, 1, (0.0, 0.0)),
           (2, 2, (3.99, 1.0)), (2, 1, (8.0, 1.0)), (2, 1, (1.0, -0.01)),
           (4, 1, (2.0, 2.0)), (4, 1, (2.5, 2.5))]
    point_index = [o[0] for o in obs]
    camera_index = [o[1] for o in obs]
    xy = np.array([o[2] for o in obs])
    result = transfer_from_tracks(5, point_index, camera_index, xy, maps, conf)
    np.testing.assert_array_equal(result.labels, [3, 0, 0, 0, 2])
    np.testing.assert_array_equal(result.votes, [2, 2, 0, 0, 2])
    np.testing.assert_array_equal(result.ambiguous, [False, True, False, False, False])
    np.testing.assert_allclose(result.agreement, [1.0 / 1.5, 0.5, 0, 0, 1.0])
    unweighted = transfer_from_tracks(5, point_index, camera_index, xy, maps, conf,
                                      TransferParams(use_confidence=False))
    np.testing.assert_array_equal(unweighted.labels, [0, 0, 0, 0, 2])  # 1 vs 3, one vote each
    assert unweighted.ambiguous[0]
    # Tracks agree with the z-buffer method where every observation is a clean visible view.
    points = np.array([[0.0, 0, 1], [-0.5, 0.25, 2], [0.3, -0.2, 1.5]])
    cams = cameras_at([IDENTITY] * 3)
    dense = transfer_labels(points, cams, maps, conf, TransferParams(splat_radius=0))
    pi, ci, uvs = [], [], []
    for c in range(3):
        uv, _ = cams.project(c, points)
        pi += [0, 1, 2]
        ci += [c] * 3
        uvs += list(map(tuple, uv))
    sparse = transfer_from_tracks(3, pi, ci, np.array(uvs), maps, conf)
    for field in ("labels", "votes", "agreement", "ambiguous"):
        np.testing.assert_array_equal(getattr(dense, field), getattr(sparse, field))


def test_empty_inputs_and_bad_inputs():
    cams = cameras_at([IDENTITY])
    empty = transfer_labels(np.zeros((0, 3)), cams, [const_map(1)])
    assert len(empty) == 0 and empty.labels.dtype == np.uint8
    assert len(transfer_from_tracks(0, [], [], np.zeros((0, 2)), [const_map(1)])) == 0
    none_seen = transfer_from_tracks(2, [], [], np.zeros((0, 2)), [const_map(1)])
    assert none_seen.labels.tolist() == [0, 0] and none_seen.votes.tolist() == [0, 0]
    with pytest.raises(ValueError, match="label maps for 1 cameras"):
        transfer_labels(np.zeros((1, 3)), cams, [const_map(1), const_map(1)])
    with pytest.raises(ValueError, match="label map 0"):
        transfer_labels(np.zeros((1, 3)), cams, [const_map(1, width=W + 1)])
    with pytest.raises(ValueError, match="confidence map 0"):
        transfer_labels(np.zeros((1, 3)), cams, [const_map(1)], [np.full((H, W), np.nan, np.float32)])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        transfer_labels(np.zeros((4, 2)), cams, [const_map(1)])
    with pytest.raises(ValueError, match="camera_index"):
        transfer_from_tracks(1, [0], [1], np.zeros((1, 2)), [const_map(1)])
    with pytest.raises(ValueError):
        TransferParams(splat_radius=-1)


def prob_map(probabilities: dict, width=W, height=H) -> np.ndarray:
    """A constant (H, W, C) uint8 probability map, value/255, from {class id: probability}."""
    out = np.zeros((height, width, 8), np.uint8)
    for class_id, p in probabilities.items():
        out[..., class_id] = round(255 * p)
    return out


def test_fusion_counts_what_each_view_thought_second():
    from tasks.label_transfer import fuse_probabilities
    point = np.array([[0.0, 0, 2]])
    cams = cameras_at([IDENTITY] * 3)
    maps = [prob_map({1: 0.51, 2: 0.49}), prob_map({1: 0.51, 2: 0.49}), prob_map({2: 0.9, 1: 0.1})]
    votes = transfer_labels(point, cams, [m.argmax(2).astype(np.uint8) for m in maps],
                            [m.max(2) / 255.0 for m in maps])
    assert votes.labels.tolist() == [1], "two votes of 0.51 beat one of 0.9"
    fused = fuse_probabilities(point, cams, maps)
    assert fused.labels.tolist() == [2] and fused.views.tolist() == [3] and not fused.ambiguous[0]
    np.testing.assert_allclose(fused.probabilities[0, 1:3], [1.12 / 3, 1.88 / 3], atol=2e-3)
    np.testing.assert_allclose(fused.margin, 0.76 / 3, atol=3e-3)
    # one-hot maps (ground-truth labels) fuse as votes do
    hot = [prob_map({1: 1.0}), prob_map({1: 1.0}), prob_map({2: 1.0})]
    assert fuse_probabilities(point, cams, hot).labels.tolist() == [1]


def test_fusion_ignores_unlabelled_pixels_and_leaves_unseen_points_empty():
    from tasks.label_transfer import fuse_probabilities
    points = np.array([[0.0, 0, 2], [0, 0, -2]])                        # the second is behind the camera
    fused = fuse_probabilities(points, cameras_at([IDENTITY, IDENTITY]), [prob_map({0: 1.0}), prob_map({5: 1.0})])
    assert fused.labels.tolist() == [5, 0] and fused.views.tolist() == [1, 0]
    assert fused.probabilities[0, 5] == pytest.approx(1.0) and fused.entropy[0] == pytest.approx(0, abs=1e-6)
    assert not fused.probabilities[1].any() and not fused.ambiguous[1]
