"""Evaluate's metrics on inputs with exact answers."""
import numpy as np
import pytest

from data.cameras import CameraSet
from scoring.clouds import class_borders, cloud_scores, inside_box, label_confusion
from tasks.evaluate import label_overlay, render_points, views_block
from tasks.label_transfer import TransferParams


def test_cloud_scores_exact():
    truth = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    points = np.array([[0.0, 0.05, 0], [1, 0.05, 0], [10, 0, 0]])
    scores = cloud_scores(points, truth, tau=0.1)
    assert scores["accuracy"] == pytest.approx(2 / 3)
    assert scores["completeness"] == pytest.approx(2 / 4)
    assert scores["fscore"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert cloud_scores(np.zeros((0, 3)), truth, 0.1)["fscore"] == 0.0
    cropped = cloud_scores(points, truth, tau=0.1, scored=np.array([True, True, False]))
    assert cropped["accuracy"] == 1.0 and cropped["completeness"] == pytest.approx(0.5)


def test_label_scores_ignore_unlabelled_and_far_points():
    truth = np.array([[0.0, 0, 0], [1, 0, 0]])
    truth_labels = np.array([1, 2], np.uint8)
    points = np.array([[0.0, 0, 0.01], [1, 0, 0.01], [1, 0, 0.02], [5, 5, 5]])
    labels = np.array([1, 1, 0, 3], np.uint8)
    confusion = label_confusion(points, labels, truth, truth_labels, tau=0.1)
    assert confusion.sum() == 2 and np.trace(confusion) / confusion.sum() == pytest.approx(0.5)
    assert label_confusion(points, np.zeros(4, np.uint8), truth, truth_labels, tau=0.1) is None


def test_class_borders_and_scores_there():
    """Ground truth on a line, class 1 for x < 1 and 2 beyond, 0.1 apart: the border points are
    those within the radius of the other class; scores there count only points nearest to them."""
    truth = np.column_stack([np.arange(20) * 0.1, np.zeros(20), np.zeros(20)])
    truth_labels = np.where(truth[:, 0] < 0.95, 1, 2).astype(np.uint8)
    borders = class_borders(truth, truth_labels, radius=0.25)
    assert np.flatnonzero(borders).tolist() == [8, 9, 10, 11]                 # within 0.25 of the other class
    fine = np.column_stack([np.arange(200) * 0.01, np.zeros(200), np.zeros(200)])  # many points in the band
    assert class_borders(fine, np.where(fine[:, 0] < 0.995, 1, 2), radius=0.25).sum() == 50
    points = truth + [0, 0.01, 0]
    labels = truth_labels.copy()
    labels[[2, 9]] = 2                                                  # one error inside, one at the border
    at_border = label_confusion(points, labels, truth, truth_labels, tau=0.05, truth_subset=borders)
    assert at_border.sum() == 4 and np.trace(at_border) == 3
    assert np.trace(label_confusion(points, labels, truth, truth_labels, tau=0.05)) == 18


def test_inside_box():
    points = np.array([[0.0, 0, 0], [0.5, 0.5, 0.5], [2, 0, 0], [0, 0, 100]])
    assert inside_box(points, [0, 0, 0], [1, 1, 1]).tolist() == [True, True, False, False]
    assert inside_box(points, [0, 0, 0], [1, 1, 1], margin=1.0).tolist() == [True, True, True, False]


def test_render_points_nearest_point_wins():
    K = np.array([[[10.0, 0, 5], [0, 10, 5], [0, 0, 1]]])
    pose = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)[None]
    cams = CameraSet(["a"], K, np.zeros((1, 5)), pose, np.array([10]), np.array([10]))
    points = np.array([[0.0, 0, 2], [0.0, 0, 1]])  # both project to the centre pixel (5, 5)
    colours = np.array([[255, 0, 0], [0, 255, 0]], np.uint8)
    image = render_points(points, colours, cams, 0, splat_radius=1)
    assert image[5, 5].tolist() == [0, 255, 0]
    assert image[0, 0].tolist() == [32, 32, 32]
    overlay = label_overlay(np.zeros((1, 1, 3), np.uint8), np.array([[4]], np.uint8), alpha=1.0)
    assert overlay[0, 0].tolist() == [255, 255, 0]


def test_render_points_is_the_nearest_of_every_splat_in_order():
    """Against splats drawn one by one (offset by offset, point by point, a pixel taking any
    splat at most as deep as what it holds): random points, repeated depths, points beside and
    behind the camera."""
    K = np.array([[[20.0, 0, 8], [0, 20, 6], [0, 0, 1]]])
    pose = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)[None]
    cams = CameraSet(["a"], K, np.zeros((1, 5)), pose, np.array([16]), np.array([12]))
    rng = np.random.default_rng(5)
    depth = rng.choice([-1.0, 1.0, 1.5, 2.0, 2.5], 400)                # few depths: many ties
    uv = rng.uniform(-3, 19, (400, 2))
    points = np.column_stack([(uv - K[0, :2, 2]) / 20.0 * depth[:, None], depth])
    colours = rng.integers(0, 256, (400, 3)).astype(np.uint8)
    expected = np.full((12, 16, 3), 32, np.uint8)
    nearest = np.full((12, 16), np.inf)
    cols, rows = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            for j in range(400):
                r, c = rows[j] + dy, cols[j] + dx
                if depth[j] > 0 and 0 <= r < 12 and 0 <= c < 16 and depth[j] <= nearest[r, c]:
                    nearest[r, c], expected[r, c] = depth[j], colours[j]
    np.testing.assert_array_equal(render_points(points, colours, cams, 0, splat_radius=1), expected)


def test_strict_tau_sees_noise_and_flattened_recesses(small_scene):
    """On the built-in scene's ground truth: noise of 0.1 m and window and door recesses pushed
    flat into the facade pass at 1 % of the object's size, and lose F at the strict tau."""
    from data.classes import CLASS_ID
    from data.io import read_json
    from data.ply import ply_xyz, read_ply
    from scoring.clouds import TAU_FRACTIONS, object_size, scores_at_taus
    gt = read_ply(small_scene / "gt" / "points.ply")
    truth, labels = ply_xyz(gt).astype(np.float64), gt["label"]
    size = object_size(truth, labels)
    facade = read_json(small_scene / "gt" / "scene.json")["facade"]
    assert 20 < size < 30, "the building's diagonal, not the ground's"
    taus = [f * size for f in TAU_FRACTIONS]
    f_exact = [s["fscore"] for s in scores_at_taus(truth, truth, taus)]
    assert f_exact == pytest.approx([1.0] * 3)
    noisy = truth + np.random.default_rng(0).normal(0, 0.10, truth.shape)
    f_noisy = [s["fscore"] for s in scores_at_taus(noisy, truth, taus)]
    assert f_noisy[-1] > 0.9 and f_noisy[0] < 0.5, f_noisy  # measured: 0.371, 0.806, 0.981
    # into the facade's own frame (the building is turned by yaw_deg about the pivot), flatten, back
    yaw, (px, py) = np.radians(facade["yaw_deg"]), facade["pivot"]
    turn = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = truth.copy()
    local[:, :2] = (truth[:, :2] - [px, py]) @ turn + [px, py]
    recessed = np.isin(labels, [CLASS_ID["window"], CLASS_ID["door"]]) & (local[:, 1] > facade["plane_y"])
    assert recessed.sum() > 100
    local[recessed, 1] = facade["plane_y"]
    flat = local.copy()
    flat[:, :2] = (local[:, :2] - [px, py]) @ turn.T + [px, py]
    f_flat = [s["fscore"] for s in scores_at_taus(flat, truth, taus)]
    assert f_flat[0] < 0.965 and f_flat[-1] - f_flat[0] > 0.015, f_flat  # measured: 0.951 and 0.976


def test_per_class_scores_exact():
    """Completeness over each class's truth points, accuracy over the points nearest to each class."""
    from scoring.clouds import scores_at_taus
    truth = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]])
    truth_labels = np.array([1, 1, 6, 6, 2], np.uint8)       # building, building, ground, ground, window
    points = np.array([[0.0, 0.05, 0], [2, 0.05, 0], [2.2, 0.5, 0]])  # building 1/2, ground 1/2; one bad near ground
    (score,) = scores_at_taus(points, truth, [0.1], truth_labels=truth_labels, per_class_tau=0.1)
    per = score["per_class"]
    assert set(per) == {"building", "ground", "window"}
    assert per["window"]["completeness"] == 0.0 and per["window"]["accuracy"] is None  # no point near it
    assert per["building"]["completeness"] == pytest.approx(0.5) and per["building"]["accuracy"] == 1.0
    assert per["ground"]["completeness"] == pytest.approx(0.5) and per["ground"]["accuracy"] == pytest.approx(0.5)
    assert per["ground"]["points"] == 2 and per["ground"]["truth_points"] == 2
    assert score["completeness"] == pytest.approx(0.4)


def test_views_block_counts_the_views_that_label_each_point_right():
    """Two cameras on the same pose, four points at four pixels and one hidden behind the first:
    per point the views that see it with a label, and those whose label is its true one."""
    K = np.tile([[10.0, 0, 2], [0, 10, 0.5], [0, 0, 1]], (2, 1, 1))
    pose = np.tile(np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1), (2, 1, 1))
    cams = CameraSet(["a", "b"], K, np.zeros((2, 5)), pose, np.array([4, 4]), np.array([1, 1]))
    points = np.array([[-0.15, 0, 1], [-0.05, 0, 1], [0.05, 0, 1], [0.15, 0, 1], [-0.3, 0, 2], [0.1, 0, 2]])
    maps = {"a": np.array([[1, 1, 2, 2]], np.uint8), "b": np.array([[1, 2, 2, 0]], np.uint8)}
    truth = np.array([1, 2, 1, 3, 2, 0], np.uint8)   # the hidden 5th point would be wrong; the 6th is not scored
    block = views_block(truth, points, cams, maps.__getitem__, TransferParams(splat_radius=0))
    # right / seen: 2/2, 1/2, 0/2, 0/1 (b's pixel is unlabelled)
    assert block["points"] == 4
    assert block["no_view_right_pct"] == pytest.approx(50.0) and block["accuracy_ceiling"] == pytest.approx(0.5)
    assert block["most_views_wrong_pct"] == pytest.approx(50.0)
    assert {name: per["no_view_right_pct"] for name, per in block["per_class"].items()} == pytest.approx(
        {"building": 50.0, "window": 0.0, "door": 100.0})
    assert views_block(None, points, cams, maps.__getitem__, TransferParams()) is None
    assert views_block(np.zeros(6, np.uint8), points, cams, maps.__getitem__, TransferParams()) is None
