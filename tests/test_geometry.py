"""LabelGeometry's core on clouds built point by point, with exact answers: a wall with openings set
back behind it, a door and a ground-floor window, a pole in front, the ground; labels made wrong
as segmenters make them wrong, and what the geometry must give back."""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet
from data.classes import CLASS_ID, NUM_CLASSES
from tasks.geometry import (FREE_STANDING, KEPT, ON_GROUND, OPENING, REVEAL, GeometryParams, correct_labels,
                            facade_structure, opening_depths)

B, W, D, G, O, V = (CLASS_ID[c] for c in ("building", "window", "door", "ground", "obstacle", "vegetation"))
STEP = 0.02  # metres between the points


def cameras_in_front(n: int = 5) -> CameraSet:
    """Upright cameras on the line y = -10, looking +y at the wall (x right, z up)."""
    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])           # camera x = world x, camera y = -z
    centres = np.stack([np.linspace(1, 9, n), np.full(n, -10.0), np.full(n, 2.0)], axis=1)
    cam_from_world = np.stack([np.hstack([R, -(R @ c)[:, None]]) for c in centres])
    K = np.tile(np.array([[800.0, 0, 480], [0, 800, 360], [0, 0, 1]]), (n, 1, 1))
    return CameraSet([f"v{i}" for i in range(n)], K, np.zeros((n, 5)), cam_from_world, np.full(n, 960), np.full(n, 720))


def patch(u_range, v_range, origin, u_axis, v_axis, normal, part):
    """Points every STEP on a rectangle origin + u u_axis + v v_axis, with their normal and part."""
    u = np.arange(u_range[0] + STEP / 2, u_range[1], STEP)
    v = np.arange(v_range[0] + STEP / 2, v_range[1], STEP)
    uu, vv = np.meshgrid(u, v)
    xyz = np.asarray(origin) + uu.reshape(-1, 1) * u_axis + vv.reshape(-1, 1) * v_axis
    return xyz, np.tile(normal, (len(xyz), 1)), np.full(len(xyz), part, object)


class Facade:
    """A wall in the plane y = 0 (x 0..10 m, z 0..6 m; cameras at y < 0) with openings set back
    by `recess` (panes and leaves at y = recess, reveals between), ground in front; parts named
    per point: wall, rim (wall within 0.1 m of an opening), reveal, pane, door, ground, pole."""
    X, Y, Z = np.eye(3)

    def __init__(self, openings, recess=0.25, pole=False, ground=True):
        pieces = []
        for (x0, x1, z0, z1, kind) in openings:
            pieces.append(patch((x0, x1), (z0, z1), (0, recess, 0), self.X, self.Z, -self.Y, kind))
            pieces.append(patch((0, recess), (z0, z1), (x0, 0, 0), self.Y, self.Z, self.X, "reveal"))
            pieces.append(patch((0, recess), (z0, z1), (x1, 0, 0), self.Y, self.Z, -self.X, "reveal"))
            pieces.append(patch((x0, x1), (0, recess), (0, 0, z1), self.X, self.Y, -self.Z, "reveal"))
            if z0 > 0:
                pieces.append(patch((x0, x1), (0, recess), (0, 0, z0), self.X, self.Y, self.Z, "reveal"))
        wall = patch((0, 10), (0, 6), (0, 0, 0), self.X, self.Z, -self.Y, "wall")
        x, z = wall[0][:, 0], wall[0][:, 2]
        opening = np.zeros(len(x), bool)
        rim = np.zeros(len(x), bool)
        for (x0, x1, z0, z1, _) in openings:
            opening |= (x > x0) & (x < x1) & (z > z0) & (z < z1)
            rim |= (x > x0 - 0.1) & (x < x1 + 0.1) & (z > z0 - 0.1) & (z < z1 + 0.1)
        parts = np.where(rim, "rim", "wall").astype(object)
        pieces.append((wall[0][~opening], wall[1][~opening], parts[~opening]))
        if ground:
            pieces.append(patch((-1, 11), (-6, 0), (0, 0, 0), self.X, self.Y, self.Z, "ground"))
        if pole:   # a square pole 0.2 m wide, 3 m high, 3 m in front of the wall
            for origin, u, n in (((4.9, -3.1, 0), self.X, -self.Y), ((4.9, -2.9, 0), self.X, self.Y),
                                 ((4.9, -3.1, 0), self.Y, -self.X), ((5.1, -3.1, 0), self.Y, self.X)):
                pieces.append(patch((0, 0.2), (0, 3), origin, u, self.Z, n, "pole"))
        self.xyz = np.concatenate([p[0] for p in pieces])
        self.normals = np.concatenate([p[1] for p in pieces])
        self.part = np.concatenate([p[2] for p in pieces])
        # MVS noise: 3 mm across every surface, so that no depth is exact
        self.xyz = self.xyz + np.random.default_rng(0).normal(0, 0.003, self.xyz.shape) * np.abs(self.normals)

    def labels(self, **by_part) -> np.ndarray:
        """Labels per point: the part's class in `by_part` (default: the truth)."""
        truth = {"wall": B, "rim": B, "reveal": B, "window": W, "door": D, "ground": G, "pole": O}
        return np.array([by_part.get(p, truth[p]) for p in self.part], np.uint8)

    def correct(self, labels, probabilities=None, params=GeometryParams()):
        """The corrected labels, with fused probabilities one-hot on the labels (every point
        sure) unless given."""
        if probabilities is None:
            probabilities = np.eye(NUM_CLASSES, dtype=np.float32)[labels]
        ranked = np.sort(probabilities, axis=1)
        structure = facade_structure(self.xyz, self.normals, labels, cameras_in_front(), params)
        return correct_labels(labels, probabilities, ranked[:, -1] - ranked[:, -2], structure, self.xyz, params), structure


WINDOWS = [(1 + 2 * k, 2.2 + 2 * k, z, z + 1.4, "window") for k in range(4) for z in (1.0, 3.8)]
DOOR = [(8.8, 9.8, 0.0, 2.2, "door")]


def test_the_wall_its_offset_and_the_ground_are_measured():
    facade = Facade(WINDOWS + DOOR)
    _, structure = facade.correct(facade.labels())
    assert len(structure.walls) == 1
    wall = structure.walls[0]
    assert abs(abs(wall.normal[1]) - 1) < 1e-4 and wall.normal[1] > 0          # into the building, away from the cameras
    spacing = structure.spacing
    assert 0.9 * STEP < spacing < 1.1 * STEP
    # offsets in spacings (the scene is not georeferenced): the panes 0.25 m behind, the wall at 0
    columns = structure.columns()
    for part, expected in (("window", 0.25), ("door", 0.25), ("wall", 0.0)):
        offsets = columns["offset"][facade.part == part] * spacing
        assert abs(np.median(offsets) - expected) < 0.005
    heights = columns["height"][facade.part == "ground"] * spacing
    assert np.abs(heights).max() < 0.02
    # the ground in front, where the wall's rectangle holds it, is in front by its distance
    on_wall = (facade.part == "ground") & (columns["wall"] == 0)
    assert on_wall.any() and np.allclose(columns["offset"][on_wall] * spacing, facade.xyz[on_wall, 1], atol=0.01)
    assert np.all(np.isnan(columns["offset"][columns["wall"] == -1]))


def test_windows_drawn_too_large_give_their_rims_and_reveals_back_to_the_wall():
    """The systematic error: every view's window covers its reveals and the wall around it."""
    facade = Facade(WINDOWS + DOOR)
    corrected, _ = facade.correct(facade.labels(rim=W, reveal=W))
    assert np.array_equal(corrected.labels, facade.labels())                     # exactly the truth
    assert np.all(corrected.rule[np.isin(facade.part, ("rim", "reveal"))] == REVEAL)
    assert np.all(corrected.rule[np.isin(facade.part, ("wall", "window", "door", "ground"))] == KEPT)


def test_shallow_windows_whose_depths_spread_towards_the_wall_still_give_their_rims_back():
    """Windows 9 spacings deep, their depths as noisy as MVS makes them (the tail reaches 5
    spacings, inside twice the wall band): their depth is still told from the wall's."""
    facade = Facade(WINDOWS, recess=0.18)
    pane = facade.part == "window"
    facade.xyz[pane, 1] += np.random.default_rng(1).normal(0, 0.03, pane.sum())
    corrected, structure = facade.correct(facade.labels(rim=W, reveal=W))
    low, _ = opening_depths(structure, facade.labels(rim=W, reveal=W), np.ones(len(pane)), GeometryParams())[(0, W)]
    band = GeometryParams().wall_band * structure.spacing
    assert band < low <= 2 * band                    # the range starts inside twice the band
    # the wall around each window and its reveals as far back as the windows' range begins
    rims = (facade.part == "rim") | ((facade.part == "reveal") & (structure.offset < low))
    assert np.all(corrected.labels[rims] == B) and np.all(corrected.rule[rims] == REVEAL)
    assert np.mean(corrected.labels[pane] == W) > 0.99


def test_a_ground_floor_window_called_door_is_a_window_and_the_door_stays():
    facade = Facade(WINDOWS + DOOR)
    labels = facade.labels()
    ground_floor = (facade.part == "window") & (facade.xyz[:, 2] < 2.5) & (facade.xyz[:, 0] < 2.5)
    labels[ground_floor] = D
    corrected, _ = facade.correct(labels)
    assert np.array_equal(corrected.labels, facade.labels())
    assert np.all(corrected.rule[ground_floor] == OPENING)


def test_building_at_an_openings_depth_stays_building():
    """A portal's archivolts step back to its door's depth, a wall may be set back: building
    points at the openings' depth, even beside a window, keep their label."""
    facade = Facade(WINDOWS + DOOR)
    labels = facade.labels()
    pane = facade.part == "window"
    x = facade.xyz[:, 0]
    centre = np.round((x - 1.6) / 2) * 2 + 1.6
    mullion = pane & (np.abs(x - centre) < 0.04)
    labels[mullion] = B
    corrected, _ = facade.correct(labels)
    assert mullion.sum() > 100
    assert np.array_equal(corrected.labels, labels) and np.all(corrected.rule == KEPT)


def test_a_pole_called_building_in_front_of_the_wall_is_an_obstacle():
    facade = Facade(WINDOWS + DOOR, pole=True)
    labels = facade.labels(pole=B)
    probabilities = np.eye(NUM_CLASSES, dtype=np.float32)[labels]
    pole = facade.part == "pole"
    probabilities[pole] = 0
    probabilities[pole, B], probabilities[pole, V], probabilities[pole, O] = 0.7, 0.2, 0.1   # views unsure of what else
    corrected, _ = facade.correct(labels, probabilities)
    assert np.array_equal(corrected.labels[pole], np.full(pole.sum(), O))          # vegetation is not 3 x obstacle
    assert np.all(corrected.rule[pole] == FREE_STANDING)
    assert np.array_equal(corrected.labels[~pole], labels[~pole])
    # views that say vegetation three times over obstacle: vegetation
    probabilities[pole, V], probabilities[pole, O] = 0.25, 0.05
    corrected, _ = facade.correct(labels, probabilities)
    assert np.all(corrected.labels[pole] == V)


def test_the_pavement_at_the_walls_foot_called_wall_is_ground():
    """A segmenter sure that the strip in front of the wall is wall: the strip lies on the ground
    and faces up, in front of the wall; within the wall's band (where the wall's own foot would
    be) it is left as it is, and so is everything else."""
    facade = Facade(WINDOWS + DOOR)
    labels = facade.labels()
    x, y = facade.xyz[:, 0], facade.xyz[:, 1]
    strip = (facade.part == "ground") & (y > -0.6) & (x > 0.5) & (x < 9.5)
    labels[strip] = B
    corrected, structure = facade.correct(labels)
    in_front = strip & (y < -GeometryParams().wall_band * structure.spacing)
    assert in_front.sum() > 0.85 * strip.sum()
    expected = facade.labels()
    expected[strip & ~in_front] = B
    assert np.array_equal(corrected.labels, expected)
    assert np.all(corrected.rule[in_front] == ON_GROUND) and np.all(corrected.rule[~in_front] == KEPT)


def test_openings_flush_with_the_wall_leave_the_labels_alone():
    facade = Facade(WINDOWS + DOOR, recess=0.0)
    labels = facade.labels(rim=W)
    corrected, structure = facade.correct(labels)
    assert len(structure.walls) == 1
    assert np.array_equal(corrected.labels, labels) and np.all(corrected.rule == KEPT)


def test_a_scene_without_planes_keeps_its_labels():
    """A bush and the ground: no wall, so geometry says nothing of the labels."""
    rng = np.random.default_rng(1)
    direction = rng.normal(size=(20000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    xyz = np.array([5.0, 0, 2]) + 1.5 * direction * rng.uniform(0.9, 1.0, (len(direction), 1))
    labels = np.where(direction[:, 0] > 0.5, B, V).astype(np.uint8)              # partly called building
    probabilities = np.eye(NUM_CLASSES, dtype=np.float32)[labels]
    params = GeometryParams()
    structure = facade_structure(xyz, direction, labels, cameras_in_front(), params)
    corrected = correct_labels(labels, probabilities, np.ones(len(xyz), np.float32), structure, xyz, params)
    assert structure.walls == []
    assert np.array_equal(corrected.labels, labels) and np.all(corrected.rule == KEPT)


def test_geometry_off_keeps_every_label():
    facade = Facade(WINDOWS + DOOR)
    labels = facade.labels(rim=W, reveal=W)
    corrected, _ = facade.correct(labels, params=GeometryParams(enabled=False))
    assert np.array_equal(corrected.labels, labels)


def test_offsets_are_in_metres_where_the_survey_is():
    facade = Facade(WINDOWS + DOOR)
    structure = facade_structure(facade.xyz, facade.normals, facade.labels(), cameras_in_front(),
                                 up=np.array([0.0, 0, 1]), metric=True)
    offsets = structure.columns()["offset"][facade.part == "window"]
    assert abs(np.median(offsets) - 0.25) < 0.005


@pytest.mark.parametrize("angle_deg", [0.0, 35.0])
def test_the_corrections_do_not_depend_on_how_the_facade_is_turned(angle_deg):
    facade = Facade(WINDOWS + DOOR)
    a = np.radians(angle_deg)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    cameras = cameras_in_front()
    turned_cameras = CameraSet(cameras.names, cameras.K, cameras.dist,
                               np.concatenate([cameras.R @ turn.T, cameras.t[:, :, None]], axis=2),
                               cameras.widths, cameras.heights)
    labels = facade.labels(rim=W, reveal=W)
    params = GeometryParams()
    xyz, normals = facade.xyz @ turn.T, facade.normals @ turn.T
    structure = facade_structure(xyz, normals, labels, turned_cameras, params)
    corrected = correct_labels(labels, np.eye(NUM_CLASSES, dtype=np.float32)[labels], np.ones(len(xyz), np.float32),
                               structure, xyz, params)
    assert np.array_equal(corrected.labels, facade.labels())


def test_two_walls_at_a_corner_each_measure_their_own_openings():
    """A corner: the facade and a side wall at right angles, both with windows drawn too large;
    each point is measured from its own wall, so both give their rims and reveals back."""
    front, side = Facade(WINDOWS[:4] + DOOR), Facade(WINDOWS[:4], ground=False)
    swap = [1, 0, 2]                                   # (x, y, z) -> (y, x, z): the side wall in the plane x = 0
    xyz = np.concatenate([front.xyz, side.xyz[:, swap]])
    normals = np.concatenate([front.normals, side.normals[:, swap]])
    labels = np.concatenate([front.labels(rim=W, reveal=W), side.labels(rim=W, reveal=W)])
    truth = np.concatenate([front.labels(), side.labels()])
    d = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)           # cameras looking into the corner, upright
    R = np.stack([np.cross([0.0, 0, -1], d), [0.0, 0, -1], d])
    centres = np.stack([np.linspace(-9, -5, 5), np.linspace(-5, -9, 5), np.full(5, 2.0)], axis=1)
    cameras = CameraSet([f"v{i}" for i in range(5)], np.tile(np.array([[800.0, 0, 480], [0, 800, 360], [0, 0, 1]]), (5, 1, 1)),
                        np.zeros((5, 5)), np.stack([np.hstack([R, -(R @ c)[:, None]]) for c in centres]),
                        np.full(5, 960), np.full(5, 720))
    params = GeometryParams()
    structure = facade_structure(xyz, normals, labels, cameras, params)
    corrected = correct_labels(labels, np.eye(NUM_CLASSES, dtype=np.float32)[labels], np.ones(len(xyz), np.float32),
                               structure, xyz, params)
    assert len(structure.walls) == 2
    assert np.array_equal(corrected.labels, truth)


def test_with_geometry_off_the_folder_reports_no_walls_and_no_recess(tmp_path):
    """--label-geometry false: the labels pass as they are, no cues are written, and what reads
    the folder (Evaluate's recess table and pictures) says there is nothing to show."""
    from data.io import write_json
    from tasks.base import STAGE_RECORD
    from tasks.geometry import Corrected, geometry_summary, recess_table, refine_with_geometry
    from tasks.label_transfer import LabelledClouds, write_result
    facade = Facade(WINDOWS[:2])
    labels = facade.labels(rim=W)
    write_result(tmp_path, "dense", facade.xyz, np.zeros((len(labels), 3), np.uint8),
                 {"label": labels, "votes": np.ones(len(labels), np.uint16), "margin": np.ones(len(labels), np.float32)})
    clouds = LabelledClouds(tmp_path)
    corrected, structure = refine_with_geometry(facade.xyz, facade.normals, clouds.labels("dense"),
                                                clouds.column("dense", "margin"), np.eye(NUM_CLASSES)[labels],
                                                cameras_in_front(), None, GeometryParams(enabled=False))
    assert isinstance(corrected, Corrected) and structure is None and np.array_equal(corrected.labels, labels)
    write_json(tmp_path / STAGE_RECORD, {"summary": {"geometry": corrected.stats}})
    assert geometry_summary(clouds) == {"walls": 0} and recess_table(clouds) == {}
