"""LabelDiffusion's core on small clouds with known answers: holes, ties and torn points filled
from their surface, sure labels kept, and no labels across a real border (a crease, a change of
colour)."""
from __future__ import annotations

import numpy as np
import pytest

from data.classes import CLASS_ID, NUM_CLASSES
from tasks.diffusion import DiffusionParams, diffuse_labels, diffusion_graph

BUILDING, WINDOW, GROUND = CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["ground"]


def one_hot(labels: np.ndarray) -> np.ndarray:
    """Fused probabilities of views that all agree: 1 for the label, all 0 where it is 0 (unseen)."""
    probabilities = np.zeros((len(labels), NUM_CLASSES), np.float32)
    seen = labels > 0
    probabilities[np.flatnonzero(seen), labels[seen]] = 1
    return probabilities


def grid(nx: int, ny: int, spacing: float = 0.05) -> np.ndarray:
    x, y = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    return np.stack([x.ravel(), y.ravel()], axis=1)


def diffused(xyz, normals, rgb, labels, **params):
    params = DiffusionParams(**params)
    graph = diffusion_graph(xyz, normals, rgb, params)
    return diffuse_labels(one_hot(labels), (labels > 0).astype(np.uint16), graph, params)


@pytest.fixture
def wall():
    """A flat wall (z = 0), plaster grey, with a dark window in its middle third (x in [1, 2))."""
    xy = grid(60, 30)
    xyz = np.column_stack([xy, np.zeros(len(xy))])
    window = (xyz[:, 0] >= 1.0) & (xyz[:, 0] < 2.0)
    rgb = np.where(window[:, None], 40, 200).astype(np.uint8).repeat(3, axis=1)
    truth = np.where(window, WINDOW, BUILDING).astype(np.uint8)
    normals = np.tile([0.0, 0.0, 1.0], (len(xyz), 1))
    return xyz, normals, rgb, truth


def test_holes_and_torn_points_take_their_surfaces_label_and_sure_ones_keep_theirs(wall):
    xyz, normals, rgb, truth = wall
    rng = np.random.default_rng(0)
    labels = truth.copy()
    holes = rng.choice(len(labels), len(labels) // 10, replace=False)      # no view saw these
    labels[holes] = 0
    probabilities = one_hot(labels)
    rest = np.setdiff1d(np.arange(len(labels)), holes)
    torn, tied, sure = np.split(rng.choice(rest, 90, replace=False), 3)
    probabilities[torn] = 0
    probabilities[torn, GROUND], probabilities[torn, truth[torn]] = 0.55, 0.45   # views torn, wrong side up
    probabilities[tied] = 0
    probabilities[tied, GROUND], probabilities[tied, truth[tied]] = 0.5, 0.5
    probabilities[sure] = one_hot(np.full(len(sure), GROUND, np.uint8))        # every view sure, and wrong
    params = DiffusionParams()
    result = diffuse_labels(probabilities, (labels > 0).astype(np.uint16),
                            diffusion_graph(xyz, normals, rgb, params), params)
    expected = truth.copy()
    expected[sure] = GROUND                                                     # a sure label is kept
    assert np.array_equal(result.labels, expected)
    assert not result.ambiguous.any()
    assert np.allclose(result.probabilities.sum(axis=1), 1, atol=1e-5)
    np.testing.assert_array_equal(result.probabilities[sure], probabilities[sure])
    assert np.array_equal(result.views, (labels > 0).astype(np.uint16))   # carried through
    everyone = DiffusionParams(sure_margin=2)                                   # every point diffuses
    smoothed = diffuse_labels(probabilities, (labels > 0).astype(np.uint16),
                              diffusion_graph(xyz, normals, rgb, everyone), everyone)
    assert np.array_equal(smoothed.labels, truth)                               # isolated errors outvoted


def test_no_labels_bleed_across_a_change_of_colour(wall):
    xyz, normals, rgb, truth = wall
    labels = truth.copy()
    # the window's edge columns seen by no view: colour says which side they belong to
    edge = (np.abs(xyz[:, 0] - 1.0) < 0.12) | (np.abs(xyz[:, 0] - 2.0) < 0.12)
    labels[edge] = 0
    assert np.array_equal(diffused(xyz, normals, rgb, labels, iterations=50).labels, truth)
    # colour-blind, the unseen edge splits by distance alone and some columns go wrong
    blind = diffused(xyz, normals, rgb, labels, iterations=50, colour_sigma=0)
    assert not np.array_equal(blind.labels, truth)


def test_no_labels_bleed_across_a_crease():
    """A wall (x = 0 plane, normal +x) standing on the ground (z = 0, normal +z), one colour: the
    crease between them keeps ground on the ground even after many steps and a weak anchor."""
    yz = grid(30, 30)
    wall_xyz = np.column_stack([np.zeros(len(yz)), yz[:, 0], yz[:, 1] + 0.05])
    xy = grid(30, 30)
    ground_xyz = np.column_stack([xy[:, 1] + 0.05, xy[:, 0], np.zeros(len(xy))])
    xyz = np.vstack([wall_xyz, ground_xyz])
    normals = np.vstack([np.tile([1.0, 0, 0], (len(wall_xyz), 1)), np.tile([0, 0, 1.0], (len(ground_xyz), 1))])
    rgb = np.full((len(xyz), 3), 128, np.uint8)
    truth = np.repeat(np.array([BUILDING, GROUND], np.uint8), [len(wall_xyz), len(ground_xyz)])
    labels = truth.copy()
    near_crease = (xyz[:, 0] < 0.2) & (xyz[:, 2] < 0.2)
    labels[near_crease & (truth == GROUND)] = 0                        # the ground's edge unseen
    kept = diffused(xyz, normals, rgb, labels, iterations=60, anchor=0.02)
    assert np.array_equal(kept.labels, truth)
    bent = diffused(xyz, normals, rgb, labels, iterations=60, anchor=0.02, normal_sigma=0)
    assert np.sum(bent.labels != truth) > 0                              # without normals, the wall creeps in


def test_no_steps_give_the_fused_labels_and_ties_stay_unlabelled(wall):
    xyz, normals, rgb, truth = wall
    result = diffused(xyz, normals, rgb, truth, iterations=0)
    assert np.array_equal(result.labels, truth)
    probabilities = one_hot(truth)
    probabilities[0] = 0
    probabilities[0, [BUILDING, WINDOW]] = 0.5                          # its views tied
    params = DiffusionParams(iterations=0)
    tied = diffuse_labels(probabilities, np.ones(len(truth), np.uint16), diffusion_graph(xyz, normals, rgb, params),
                          params)
    assert tied.labels[0] == 0 and tied.ambiguous[0]


def test_duplicate_points_are_neighbours_not_self_loops(wall):
    xyz, normals, rgb, _ = wall
    doubled = np.vstack([xyz, xyz[:200]])
    graph = diffusion_graph(doubled, np.vstack([normals, normals[:200]]), np.vstack([rgb, rgb[:200]]))
    weights = graph.weights
    assert weights.diagonal().max() == 0
    assert np.all(np.diff(weights.indptr) == DiffusionParams().neighbours)
    # the distance weight still counts: the median spacing is that of distinct points, not 0
    assert weights.data.min() < 0.99


def test_the_graph_does_not_depend_on_the_chunk_it_is_built_in(wall):
    """Built 97 points at a time (chunk borders everywhere, duplicates among them) the graph is
    the one built in one piece."""
    xyz, normals, rgb, _ = wall
    doubled, normals, rgb = np.vstack([xyz, xyz[:200]]), np.vstack([normals, normals[:200]]), np.vstack([rgb, rgb[:200]])
    whole, chunked = diffusion_graph(doubled, normals, rgb), diffusion_graph(doubled, normals, rgb, chunk=97)
    np.testing.assert_array_equal(whole.order, chunked.order)
    assert (whole.weights != chunked.weights).nnz == 0
    np.testing.assert_array_equal(whole.weights.indices, chunked.weights.indices)


def test_a_cloud_too_small_for_a_graph_keeps_its_labels():
    xyz, labels = np.zeros((1, 3)), np.array([BUILDING], np.uint8)
    assert diffused(xyz, None, None, labels).labels.tolist() == [BUILDING]
    assert len(diffused(np.zeros((0, 3)), None, None, np.zeros(0, np.uint8))) == 0


@pytest.mark.parametrize("bad", [{"neighbours": 0}, {"iterations": -1}, {"anchor": -0.1}, {"colour_sigma": float("nan")}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        DiffusionParams(**bad)
