"""The built-in synthetic scene: dataset layout, determinism, classes and ground-truth consistency."""
from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from data.cameras import CameraSet, parse_camera_line
from data.classes import CLASS_ID, CLASS_NAMES, SCORED_CLASSES
from data.dataset import Dataset
from data.io import read_label_map, read_rgb
from data.ply import ply_rgb, ply_xyz, read_ply
from scenes.synthetic import SceneConfig, generate_scene, main, raycasting_scene

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

SMALL = SceneConfig(seed=0, n_views=4, width=320, height=240)
TINY = SceneConfig(seed=0, n_views=2, width=160, height=120)
NAMES = [f"view_{i:03d}.png" for i in range(SMALL.n_views)]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    return root, generate_scene(root, SMALL)


def _labels(root):
    return [read_label_map(root / "labels" / name) for name in NAMES]


def test_files_exist_and_load(scene):
    root, info = scene
    for name in NAMES:
        image = read_rgb(root / "images" / name)
        assert image.shape == (SMALL.height, SMALL.width, 3) and image.dtype == np.uint8
        labels = read_label_map(root / "labels" / name, expected_shape=(SMALL.height, SMALL.width))
        assert labels.dtype == np.uint8
    for rel in ("camera.txt", "gt/sparse/cameras.txt", "gt/sparse/images.txt", "gt/sparse/points3D.txt",
                "gt/points.ply", "gt/scene.json"):
        assert (root / rel).is_file(), rel
    assert json.loads((root / "gt" / "scene.json").read_text()) == info
    dataset = Dataset(root)
    assert dataset.image_names == [n[:-4] for n in NAMES]
    assert dataset.has_labels and dataset.intrinsics is not None
    assert dataset.gt_cameras().names == dataset.image_names
    assert not list(root.rglob("*.tmp-*"))


def test_camera_txt_matches_gt_sparse(scene):
    root, info = scene
    intr = parse_camera_line((root / "camera.txt").read_text())
    assert (intr.model, intr.width, intr.height) == ("PINHOLE", SMALL.width, SMALL.height)
    fx = intr.params[0]
    assert 0.9 * SMALL.width <= fx <= 1.1 * SMALL.width
    cams = CameraSet.from_colmap_model(root / "gt" / "sparse")
    assert cams.names == NAMES
    np.testing.assert_allclose(cams.K, np.broadcast_to(intr.K, cams.K.shape), rtol=0, atol=1e-9)
    assert np.all(cams.dist == 0)
    assert np.all(cams.widths == SMALL.width) and np.all(cams.heights == SMALL.height)
    # Cameras stand in front of the facade (y < 0), 15-30 m from it, 1.5-4 m high, looking at it.
    centres = cams.centers
    assert np.all(centres[:, 1] < 0)
    assert np.all((centres[:, 2] >= 1.4) & (centres[:, 2] <= 4.1))
    dist = np.linalg.norm(centres[:, :2], axis=1)
    assert np.all((dist >= 14) & (dist <= 31))
    _, depth = cams.project(0, np.array([[0.0, 0.0, 5.0]]))
    assert depth[0] > 0
    assert info["focal_px"] == pytest.approx(fx)


def test_every_class_appears_and_sky_in_every_view(scene):
    root, _ = scene
    labels = _labels(root)
    present = set(np.unique(np.concatenate([lab.ravel() for lab in labels])).tolist())
    assert present == set(SCORED_CLASSES)                       # 1..7, never unlabeled
    for lab in labels:
        assert (lab == CLASS_ID["sky"]).mean() > 0.02            # some sky in every view
        assert (lab == CLASS_ID["building"]).mean() > 0.2        # plenty of facade
        assert (lab[0] == CLASS_ID["sky"]).any()                 # sky along the top edge


def test_scene_json(scene):
    _, info = scene
    assert (info["seed"], info["n_views"], info["width"], info["height"]) == (0, 4, 320, 240)
    bmin, bmax = np.array(info["bbox_min"]), np.array(info["bbox_max"])
    assert np.all(bmax - bmin > 10)
    assert 25 < np.linalg.norm(bmax - bmin) < 60
    assert set(info["classes"]) == set(CLASS_NAMES)
    assert sum(info["classes"].values()) == pytest.approx(1.0, abs=1e-4)
    assert info["classes"]["unlabeled"] == 0


def test_gt_points_agree_with_label_maps(scene):
    root, info = scene
    ply = read_ply(root / "gt" / "points.ply")
    xyz, labels, rgb = ply_xyz(ply), ply["label"], ply_rgb(ply)
    assert 50_000 < len(xyz) <= 400_000 and info["gt_points"] == len(xyz)
    assert rgb is not None and labels.dtype == np.uint8
    assert np.all(ply["views"] >= 2)
    assert set(np.unique(labels).tolist()) <= set(SCORED_CLASSES) - {CLASS_ID["sky"]}
    assert np.all(xyz >= np.array(info["bbox_min"]) - 1e-4) and np.all(xyz <= np.array(info["bbox_max"]) + 1e-4)
    cams = CameraSet.from_colmap_model(root / "gt" / "sparse")
    label_maps = _labels(root)
    raycaster, classes = raycasting_scene(SMALL.seed)
    W, H = SMALL.width, SMALL.height
    seen = np.zeros(len(xyz), np.int64)
    for i in range(len(cams)):
        uv, depth = cams.project(i, xyz)
        inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        idx = np.nonzero(inside)[0]
        # Exact visibility: nothing between the point and the camera centre.
        segments = np.hstack([xyz[idx], cams.centers[i] - xyz[idx]]).astype(np.float32)
        occluded = raycaster.test_occlusions(o3d.core.Tensor(segments), tnear=1e-4, tfar=1 - 1e-4).numpy()
        idx = idx[~occluded]
        seen[idx] += 1
        pix = uv[idx, 1].astype(int) * W + uv[idx, 0].astype(int)
        got = label_maps[i].ravel()[pix]
        # Points near a label edge (thin frames are ~1 px wide at this size) may fall in a pixel
        # whose centre ray sees the neighbour; away from edges the labels must agree.
        lab = label_maps[i]
        uniform = (cv2.erode(lab, np.ones((3, 3), np.uint8)) == cv2.dilate(lab, np.ones((3, 3), np.uint8)))
        interior = uniform.ravel()[pix]
        agree = np.mean(got == labels[idx])
        agree_interior = np.mean(got[interior] == labels[idx][interior])
        assert agree >= 0.93, f"view {i}: only {agree:.3f} of visible gt points match the label map"
        assert agree_interior >= 0.99, f"view {i}: {agree_interior:.4f} agree away from label edges"
        # Colours of the visible points match the rendered image (same shading, same texture).
        image = read_rgb(root / "images" / NAMES[i]).reshape(-1, 3).astype(float)
        diff = np.abs(image[pix] - rgb[idx]).mean(axis=1)
        assert np.median(diff) < 12
    assert np.array_equal(seen, ply["views"])            # `views` counts the views that see a point
    # Labels and depth of the renders agree with a recomputed z-buffer (centre rays of view 0).
    K, R = cams.K[0], cams.R[0]
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3) @ R
    rays = np.hstack([np.broadcast_to(cams.centers[0], dirs.shape), dirs]).astype(np.float32)
    hit = raycaster.cast_rays(o3d.core.Tensor(rays))
    t_hit, prim = hit["t_hit"].numpy(), hit["primitive_ids"].numpy()
    expected = np.where(np.isfinite(t_hit), classes[np.minimum(prim, len(classes) - 1)], CLASS_ID["sky"])
    assert np.mean(expected == label_maps[0].ravel()) > 0.999


def test_deterministic_per_seed_and_cli(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    generate_scene(a, TINY)
    main([str(b), "--seed", "0", "--views", "2", "--width", "160", "--height", "120"])
    generate_scene(c, SceneConfig(seed=1, n_views=2, width=160, height=120))
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 10
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    for name in ("view_000.png", "view_001.png"):
        assert (a / "images" / name).read_bytes() != (c / "images" / name).read_bytes()
    assert (a / "gt" / "sparse" / "images.txt").read_text() != (c / "gt" / "sparse" / "images.txt").read_text()


def test_rejects_bad_config(tmp_path):
    with pytest.raises(ValueError):
        generate_scene(tmp_path / "x", SceneConfig(n_views=1))


def _building_points(seed: int, n: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Points spread by area over the building's own surfaces (building, window, door) of a
    seed, with their surface normals."""
    from scenes.layout import build_geometry, building_plan
    g = build_geometry(np.random.default_rng([seed, 2]), building_plan(seed))
    on_building = np.isin(g["cls"], [CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]])
    tris, areas, normals = g["tris"][on_building], g["areas"][on_building], g["normals"][on_building]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tris), n, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    v = g["verts"][tris[pick]]
    points = (1 - r1)[:, None] * v[:, 0] + (r1 * (1 - r2))[:, None] * v[:, 1] + (r1 * r2)[:, None] * v[:, 2]
    return points, normals[pick]


def test_evaluation_seed_shares_no_building_surface_with_training_seeds():
    """The built-in scene (an evaluation seed) against training seeds 1-30 and against the one
    building every seed had before the generator drew it (facade y = 0, x in [-10, 10], walls to
    y = 10, up to z = 14): the share of its building surface lying on theirs (within 1 cm). Its
    walls are turned 4-10 degrees against every training seed's, so walls only cross: a point
    counts as shared where it lies within 1 cm of their building and faces the same way (1 degree)."""
    import open3d as o3d
    from scenes.layout import building_plan, is_training_seed
    seed = SceneConfig().seed
    assert not is_training_seed(seed) and all(is_training_seed(s) for s in (1, 2, 3, 999))
    assert abs(building_plan(seed).yaw_deg) >= 4 and all(building_plan(s).yaw_deg == 0 for s in range(1, 31))
    points, normals = _building_points(seed)
    query = o3d.core.Tensor(points.astype(np.float32))
    worst = 0.0
    for training_seed in range(1, 31):
        raycaster, classes = raycasting_scene(training_seed)
        closest = raycaster.compute_closest_points(query)
        distance = np.linalg.norm(closest["points"].numpy() - points, axis=1)
        parallel = np.abs(np.sum(closest["primitive_normals"].numpy() * normals, axis=1)) > np.cos(np.radians(1))
        on_theirs = np.isin(classes[closest["primitive_ids"].numpy()],
                            [CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]])
        worst = max(worst, np.mean(on_theirs & parallel & (distance < 0.01)))
    assert worst < 0.003, worst  # measured: at most 0.075 % (seed 25: plinth and step tops)
    x, y, z = points.T
    facing_y, facing_x = np.abs(normals[:, 1]) > np.cos(np.radians(1)), np.abs(normals[:, 0]) > np.cos(np.radians(1))
    old_building = ((((np.abs(y) < 0.01) | (np.abs(y - 10) < 0.01)) & (np.abs(x) <= 10) & facing_y)
                    | ((np.abs(np.abs(x) - 10) < 0.01) & (y >= 0) & (y <= 10) & facing_x)) & (z <= 14)
    assert old_building.mean() < 0.003, old_building.mean()  # measured: 0


def _view_labels(seed: int, width: int = 128, height: int = 96, views: int = 12,
                 layout: str = "facade") -> list[np.ndarray]:
    """Class ids seen through each view of a seed's camera path, one ray per pixel (no shading)."""
    import open3d as o3d
    from scenes.layout import scene_cameras
    raycaster, classes = raycasting_scene(seed, layout)
    cams = scene_cameras(SceneConfig(seed, views, width, height, layout))
    K = cams["K"]
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    out = []
    for R, C in zip(cams["R"], cams["C"]):
        d = rays_cam @ R  # camera to world: R^T d
        hit = raycaster.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(C, d.shape), d]).astype(np.float32)))
        t, prim = hit["t_hit"].numpy(), hit["primitive_ids"].numpy()
        labels = np.full(len(t), CLASS_ID["sky"], np.uint8)
        labels[np.isfinite(t)] = classes[prim[np.isfinite(t)]]
        out.append(labels.reshape(height, width))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 5, 7, 11, 17, 290, 1000, 1001, 1004, 1045, 1088])
def test_every_view_of_a_seed_shows_its_building(seed):
    """The camera path frames the building: a good share of every view, its top inside the
    image, no tree or bush in the way (seeds the review found blocked or cut included)."""
    on_building = [CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]]
    for i, labels in enumerate(_view_labels(seed)):
        assert np.isin(labels, on_building).mean() > 0.2, (seed, i)
        assert (labels == CLASS_ID["vegetation"]).mean() < 0.3, (seed, i)
        assert np.isin(labels[0], on_building).mean() < 0.5, (seed, i, "the top is cut off")


@pytest.mark.parametrize("seed", [0, 7, 1001])
def test_every_view_of_a_street_shows_a_building(seed):
    """The street layout frames a facade in every view too, its top inside the image."""
    on_building = [CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]]
    for i, labels in enumerate(_view_labels(seed, views=24, layout="street")):
        assert np.isin(labels, on_building).mean() > 0.2, (seed, i)
        assert (labels == CLASS_ID["vegetation"]).mean() < 0.3, (seed, i)
        assert np.isin(labels[0], on_building).mean() < 0.5, (seed, i, "the top is cut off")


def test_the_street_is_an_unordered_survey_whose_views_overlap_sparsely(street_scene):
    """The street layout: its buildings side by side with room between them, turned together for
    an evaluation seed; the views spread along the whole street in no order; and, unlike the
    facade's arc (where every pair overlaps), most pairs of views share no surface."""
    from scenes.layout import STREET_BUILDINGS, street
    from tasks.builtin_scene import BuiltinScene
    from tasks.evaluate import pair_overlap
    scene = json.loads((street_scene / "gt" / "scene.json").read_text())
    facades = scene["street"]["facades"]
    assert scene["layout"] == "street" and len(facades) == STREET_BUILDINGS and "facade" not in scene
    assert all(a["x_range"][1] + 7.5 <= b["x_range"][0] for a, b in zip(facades, facades[1:]))
    assert 4 <= abs(scene["street"]["yaw_deg"]) <= 10 and street(7).yaw_deg == 0
    cameras = Dataset(street_scene).gt_cameras()
    along = street(scene["seed"]).to_street(cameras.centers)[:, 0]
    assert np.any(np.diff(along) < 0) and np.any(np.diff(along) > 0)  # in no order along the street
    assert np.ptp(along) > 0.9 * (facades[-1]["x_range"][1] - facades[0]["x_range"][0])
    overlap = pair_overlap(ply_xyz(read_ply(street_scene / "gt" / "points.ply")), cameras)
    overlapping = overlap.pairs()
    assert len(overlapping) < 0.3 * 16 * 15 / 2
    assert {name for pair in overlapping for name in pair} == set(cameras.names)  # none alone
    assert BuiltinScene(output_root="out", layout="street").scene_name() == "synthetic-street-seed0-12views-960x720"
    assert BuiltinScene(output_root="out").scene_name() == "synthetic-seed0-12views-960x720"
