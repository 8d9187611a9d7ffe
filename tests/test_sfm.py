"""SfM: a small real subset registers with small pose errors; clear errors; exact pose_errors."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from data.cameras import CameraSet
from data.io import InputError, read_table, write_png, write_table
from data.ply import read_ply
from tasks.features import extract_folder, extract_many
from tasks.match import match_all
from tasks.match.verification import verify_matches
from tasks.pairing import select_pairs
from scoring.poses import pose_errors, umeyama
from tasks.sfm import SparseModel, read_added_pairs, reconstruct, reconstruction_tables, write_sparse_ply

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

SUBSET = ["0000", "0001", "0002", "0003", "0004"]
SIZE = 800


@pytest.fixture(scope="module")
def herzjesu(shared_dir, tmp_path_factory):
    """herzjesu-p8, five images at 800 px: features and matches computed once (skips without ../shared)."""
    from data.dataset import Dataset
    ds = Dataset(shared_dir / "datasets" / "herzjesu-p8")
    root = tmp_path_factory.mktemp("herzjesu")
    image_dir = root / "images"
    images = {}
    for name in SUBSET:
        rgb, _ = ds.read_image(name, SIZE)
        write_png(image_dir / f"{name}.png", rgb)
        images[name] = rgb
    h, w = images[SUBSET[0]].shape[:2]
    feats = extract_folder(image_dir, [f"{n}.png" for n in SUBSET], max_features=4096)
    matches = match_all({n: f[1] for n, f in feats.items()}, select_pairs(SUBSET), 0.65)["unconstrained"]
    return {"dataset": ds, "root": root, "image_dir": image_dir, "size": (w, h),
            "keypoints": {n: f[0] for n, f in feats.items()}, "matches": matches,
            "images": [{"name": n, "width": w, "height": h} for n in SUBSET]}


def test_subset_registers_with_fixed_calibration(herzjesu, tmp_path):
    w, h = herzjesu["size"]
    intr = herzjesu["dataset"].intrinsics.scaled(w, h)
    table = verify_matches(tmp_path / "database.db", herzjesu["images"], herzjesu["keypoints"],
                           herzjesu["matches"], intr)
    assert len(table["image1"]) == 10 and min(table["inliers"]) > 0
    assert sum(table["inliers"]) > 0.9 * sum(table["matches"])
    rec = reconstruct(tmp_path / "database.db", herzjesu["image_dir"], tmp_path / "sparse")
    assert rec.num_reg_images() == len(SUBSET)
    assert (tmp_path / "sparse" / "images.bin").is_file()
    # camera.txt held fixed
    camera = next(iter(rec.cameras.values()))
    np.testing.assert_allclose(camera.params, intr.params, rtol=1e-9)
    err = pose_errors(CameraSet.from_reconstruction(rec), herzjesu["dataset"].gt_cameras())
    assert err["registered"] == len(SUBSET) and err["num_truth"] == 8
    assert err["rotation_error_deg_median"] < 0.3, err
    assert err["position_error_median"] < 0.02, err

    tables = reconstruction_tables(rec, all_names=SUBSET + ["9999"])
    images = tables["images"]
    assert images["name"] == SUBSET + ["9999"]
    assert images["registered"].tolist() == [True] * 5 + [False]
    assert images["cam_from_world"].shape == (6, 12) and np.isnan(images["cam_from_world"][5]).all()
    points = tables["points"]
    assert len(points["point3D_id"]) == rec.num_points3D() > 500
    assert points["track_length"].min() >= 2 and points["rgb"].dtype == np.uint8
    assert len(tables["tracks"]["point3D_id"]) == points["track_length"].sum()
    # track rows point at the keypoints that were written
    kp = herzjesu["keypoints"][tables["tracks"]["image"][0]]
    np.testing.assert_allclose([tables["tracks"]["x"][0], tables["tracks"]["y"][0]],
                               kp[tables["tracks"]["point2D_idx"][0], :2], atol=1e-3)
    for name, columns in tables.items():
        write_table(tmp_path / f"{name}.parquet", columns)
    assert read_table(tmp_path / "points.parquet").num_rows == rec.num_points3D()
    n = write_sparse_ply(rec, tmp_path / "sparse.ply")
    ply = read_ply(tmp_path / "sparse.ply")
    assert n == len(ply["x"]) == rec.num_points3D() and "red" in ply


def test_subset_registers_without_calibration(herzjesu, tmp_path):
    verify_matches(tmp_path / "database.db", herzjesu["images"], herzjesu["keypoints"],
                   herzjesu["matches"], None)
    rec = reconstruct(tmp_path / "database.db", herzjesu["image_dir"], tmp_path / "sparse")
    assert rec.num_reg_images() == len(SUBSET)
    camera = next(iter(rec.cameras.values()))
    assert camera.model.name == "SIMPLE_RADIAL"
    err = pose_errors(CameraSet.from_reconstruction(rec), herzjesu["dataset"].gt_cameras())
    assert err["rotation_error_deg_median"] < 1.5 and err["position_error_median"] < 0.05, err


def test_noise_images_raise_a_clear_error(tmp_path):
    rng = np.random.default_rng(0)
    images = []
    loaded = {}
    for name in ("noise_a", "noise_b", "noise_c"):
        rgb = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        write_png(tmp_path / "images" / f"{name}.png", rgb)
        loaded[name] = rgb
        images.append({"name": name, "width": 320, "height": 240})
    feats = extract_many(loaded.__getitem__, list(loaded), max_features=1000)
    matches = match_all({n: f[1] for n, f in feats.items()}, select_pairs(list(loaded)), 0.65)["unconstrained"]
    verify_matches(tmp_path / "database.db", images, {n: f[0] for n, f in feats.items()}, matches)
    with pytest.raises(InputError) as info:
        reconstruct(tmp_path / "database.db", tmp_path / "images", tmp_path / "sparse")
    message = str(info.value)
    assert "registered 0 of 3" in message
    assert all(n in message for n in loaded) and "overlap" in message


def _random_cameras(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        C = rng.uniform(-5, 5, 3)
        poses.append(np.hstack([R, (-R @ C)[:, None]]))
    poses = np.array(poses)
    K = np.tile(np.eye(3), (n, 1, 1))
    return CameraSet([f"{i:04d}" for i in range(n)], K, np.zeros((n, 5)), poses,
                     np.full(n, 640), np.full(n, 480))


def _transformed(truth: CameraSet, s, R, t) -> CameraSet:
    """Cameras in a world frame w_e with x_truth = s R x_e + t: same images, other coordinates."""
    Re = truth.R @ R                                   # R_e = R_t R
    Ce = ((truth.centers - t) @ R) / s                 # C_e = R^T (C_t - t) / s
    te = -np.einsum("nij,nj->ni", Re, Ce)
    return CameraSet([f"{n}.png" for n in truth.names], truth.K, truth.dist,
                     np.concatenate([Re, te[:, :, None]], axis=2), truth.widths, truth.heights)


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_pose_errors_exact_on_similarity():
    truth = _random_cameras(8)
    R = _rot([1, 2, 3], 0.7)
    est = _transformed(truth, 0.37, R, np.array([3.0, -2.0, 10.0]))
    err = pose_errors(est, truth)
    assert err["registered"] == 8 and err["aligned_inliers"] == 8 and err["missing"] == []
    assert err["rotation_error_deg_max"] < 1e-6 and err["position_error_max"] < 1e-9
    assert abs(err["scale"] - 0.37) < 1e-9  # x_truth = s R x_est + t
    # umeyama recovers the similarity itself
    s, R2, t2 = umeyama(est.centers, truth.centers)
    np.testing.assert_allclose(s * est.centers @ R2.T + t2, truth.centers, atol=1e-9)


def test_pose_errors_robust_to_an_outlier_and_missing_images():
    truth = _random_cameras(8, seed=1)
    est = _transformed(truth, 2.0, _rot([0, 0, 1], 1.0), np.zeros(3))
    poses = est.cam_from_world.copy()
    poses[3, :, 3] += [30.0, 0, 0]                    # one camera far off
    poses[5, :, :3] = _rot([1, 0, 0], np.radians(10)) @ poses[5, :, :3]   # rotated by 10 deg (so moved)
    est = CameraSet(est.names, est.K, est.dist, poses, est.widths, est.heights).subset([0, 1, 2, 3, 4, 5, 6])
    err = pose_errors(est, truth)
    assert err["registered"] == 7 and err["missing"] == ["0007"] and err["aligned_inliers"] == 5
    per = err["per_image"]
    assert per["0003"]["position_error"] > 5
    assert abs(per["0005"]["rotation_error_deg"] - 10) < 1e-6 and per["0005"]["position_error"] > 0.1
    others = [per[n] for n in ("0000", "0001", "0002", "0004", "0006")]
    assert max(p["rotation_error_deg"] for p in others) < 1e-6
    assert max(p["position_error"] for p in others) < 1e-9
    assert err["rotation_error_deg_median"] < 1e-6 and abs(err["rotation_error_deg_max"] - 10) < 1e-6


def test_pose_errors_few_cameras():
    truth = _random_cameras(3, seed=2)
    est = _transformed(truth, 1.5, _rot([0, 1, 0], 0.3), np.ones(3)).subset([0, 1])
    err = pose_errors(est, truth)
    assert err["registered"] == 2 and err["rotation_error_deg_max"] < 1e-6
    assert err["position_error_max"] < 1e-9
    empty = pose_errors(est.subset(np.array([], int)), truth)
    assert empty["registered"] == 0 and empty["rotation_error_deg_median"] is None


def test_pairs_to_add_pair_each_missing_image_with_the_images_it_was_not_matched_with():
    from tasks.sfm import pairs_to_add
    names = ["a", "b", "c", "d"]
    matched = [("a", "b"), ("b", "c"), ("d", "a")]
    assert pairs_to_add(names, matched, {"a", "b", "c"}, limit=3) == ([("d", "b"), ("d", "c")], [])
    assert pairs_to_add(names, matched, {"a", "b"}, limit=3) == ([("c", "a"), ("c", "d"), ("d", "b")], [])
    assert pairs_to_add(names, matched, set(names), limit=3) == ([], [])
    every = [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("b", "d"), ("c", "d")]
    assert pairs_to_add(names, every, {"a"}, limit=3) == ([], [])
    # whole images only, while the pairs stay within the limit
    assert pairs_to_add(names, matched, {"a", "b"}, limit=2) == ([("c", "a"), ("c", "d")], ["d"])
    assert pairs_to_add(names, [], set(), limit=3) == ([("a", "b"), ("a", "c"), ("a", "d")], ["b", "c", "d"])
    # then, with the room left, the unmatched pairs the model shows overlapping, most overlapping first
    overlapping = {("a", "b"): 0.9, ("b", "d"): 0.2, ("a", "c"): 0.5, ("c", "d"): 0.3}
    assert pairs_to_add(names, matched, set(names), limit=2, overlapping=overlapping) == ([("a", "c"), ("c", "d")], [])
    assert pairs_to_add(names, matched, {"a", "b", "c"}, limit=3, overlapping=overlapping) == (
        [("d", "b"), ("d", "c"), ("a", "c")], [])


def test_sfm_matches_an_image_that_did_not_register_with_the_rest(small_scene, tmp_path, monkeypatch):
    """Retrieval that left one image without partners: the first mapping cannot place it, SfM
    matches it with every other image, verifies those pairs into its database and maps again."""
    import luigi

    import tasks.match.stage
    from tasks.base import stage_record
    from tasks.sfm import SfM
    chosen = tasks.match.stage.select_pairs
    lonely = "view_005"
    monkeypatch.setattr(tasks.match.stage, "select_pairs",
                        lambda *args, **kwargs: [p for p in chosen(*args, **kwargs) if lonely not in p])
    task = SfM(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320,
               pairing="retrieval", pairing_neighbours=2)
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    summary = stage_record(task.output().path)["summary"]
    assert summary["registered_before_adding"] == 5 and summary["pairs_added"] >= 5
    assert summary["pairs_added_verified"] >= 2 and summary["registered"] == 6
    added = read_added_pairs(task.output().path)
    assert sum(lonely in pair for pair in zip(added["image1"], added["image2"])) == 5  # with every other image
    assert sorted(p.name for p in Path(task.output().path).iterdir() if p.is_dir()) == ["model"]
    assert lonely in SparseModel(task.output().path).cameras.names


def _write_text_model(folder: Path, poses: dict, points: np.ndarray, observers: list[list[str]]) -> None:
    """A COLMAP text model: one pinhole camera (f 100, 100x100 px), images named by `poses`
    ({name: (qvec wxyz, tvec)}), and each point observed by its `observers` where it projects."""
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 100 100 100 100 50 50\n")
    ids = {name: k + 1 for k, name in enumerate(poses)}
    seen = {name: [] for name in poses}
    tracks = []
    for point_id, (xyz, names) in enumerate(zip(points, observers), start=1):
        track = []
        for name in names:
            q, t = poses[name]
            w, x, y, z = q
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                          [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                          [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
            local = R @ xyz + t
            track.append(f"{ids[name]} {len(seen[name])}")
            seen[name].append(f"{50 + 100 * local[0] / local[2]} {50 + 100 * local[1] / local[2]} {point_id}")
        tracks.append(f"{point_id} {xyz[0]} {xyz[1]} {xyz[2]} 0 0 0 0 " + " ".join(track))
    (folder / "images.txt").write_text("".join(
        f"{ids[name]} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 {name}.png\n{' '.join(seen[name])}\n"
        for name, (q, t) in poses.items()))
    (folder / "points3D.txt").write_text("\n".join(tracks) + "\n")


@pytest.mark.parametrize("mapper", ["global", "hierarchical"])
def test_other_mappers_register_the_subset_as_accurately_and_repeat(herzjesu, tmp_path, mapper):
    """Global and hierarchical mapping on the same verified matches: every image, poses within
    the incremental test's bounds, and the same model on a second run (a cached result must
    equal a fresh one)."""
    w, h = herzjesu["size"]
    intr = herzjesu["dataset"].intrinsics.scaled(w, h)
    verify_matches(tmp_path / "database.db", herzjesu["images"], herzjesu["keypoints"], herzjesu["matches"], intr)
    runs = [reconstruct(tmp_path / "database.db", herzjesu["image_dir"], tmp_path / f"sparse{k}", mapper=mapper)
            for k in range(2)]
    err = pose_errors(CameraSet.from_reconstruction(runs[0]), herzjesu["dataset"].gt_cameras())
    assert err["registered"] == len(SUBSET), err
    assert err["rotation_error_deg_median"] < 0.3, err
    assert err["position_error_median"] < 0.02, err
    poses = [CameraSet.from_reconstruction(run) for run in runs]
    assert poses[0].names == poses[1].names
    np.testing.assert_array_equal(poses[0].cam_from_world, poses[1].cam_from_world)


def test_sfm_starts_from_a_closer_initial_pair_where_the_pairing_s_pairs_hold_none(small_scene, tmp_path,
                                                                                   monkeypatch):
    """Retrieval on a dense capture pairs only views close together, and COLMAP finds no initial
    pair at its angles: SfM maps again from a pair seen at most RELAXED_INIT_ANGLE_DEG apart (here
    the first mapping is made to fail as on such a capture), and the second mapping starts the
    same way. With every pair matched there is nothing to relax for: the error stands."""
    import luigi

    import tasks.sfm
    from tasks.base import stage_record
    from tasks.sfm import RELAXED_INIT_ANGLE_DEG, SfM
    mapped = tasks.sfm.reconstruct
    angles = []

    def reconstruct(*args, init_min_tri_angle=None, mapper="incremental", **kwargs):
        angles.append(init_min_tri_angle if mapper == "incremental" else mapper)
        if init_min_tri_angle is None:
            raise InputError("SfM registered 0 of 6 images")
        return mapped(*args, init_min_tri_angle=init_min_tri_angle, mapper=mapper, **kwargs)

    monkeypatch.setattr(tasks.sfm, "reconstruct", reconstruct)
    task = SfM(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320,
               pairing="retrieval", pairing_neighbours=2)
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    summary = stage_record(task.output().path)["summary"]
    assert summary["init_min_tri_angle_deg"] == RELAXED_INIT_ANGLE_DEG and summary["registered"] == 6
    assert angles == [None, RELAXED_INIT_ANGLE_DEG, RELAXED_INIT_ANGLE_DEG]  # first, again, after adding pairs
    angles.clear()
    exhaustive = SfM(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320,
                     mapper="incremental")
    assert not luigi.build([exhaustive], local_scheduler=True, workers=1, log_level="CRITICAL")
    assert angles == [None]
    angles.clear()
    auto = SfM(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320)
    assert not luigi.build([auto], local_scheduler=True, workers=1, log_level="CRITICAL")
    assert angles == [None, "global"], "--mapper auto maps globally where incremental mapping cannot start"


def test_auto_maps_a_large_set_globally_and_incrementally_where_that_fails(small_scene, tmp_path, monkeypatch):
    """From AUTO_GLOBAL_FROM photos up `--mapper auto` maps globally (here the bound is made the
    scene's 6 photos); where the global mapper registers none, incremental mapping maps them too
    and its model is kept."""
    import luigi

    import tasks.sfm
    from tasks.base import stage_record
    from tasks.sfm import SfM
    mapped = tasks.sfm.reconstruct
    calls, failing = [], set()

    def reconstruct(*args, mapper="incremental", **kwargs):
        calls.append(mapper)
        if mapper in failing:
            raise InputError("SfM registered 0 of 6 images")
        return mapped(*args, mapper=mapper, **kwargs)

    monkeypatch.setattr(tasks.sfm, "reconstruct", reconstruct)
    monkeypatch.setattr(tasks.sfm, "AUTO_GLOBAL_FROM", 6)
    for fails, expected_calls, kept in ((set(), ["global"], "global"),
                                        ({"global"}, ["global", "incremental"], "incremental")):
        calls.clear()
        failing.clear()
        failing.update(fails)
        task = SfM(dataset=str(small_scene), output_root=str(tmp_path / kept), segmenter="gt", max_image_size=320)
        assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
        summary = stage_record(task.output().path)["summary"]
        assert calls == expected_calls and summary["mapper"] == kept and summary["registered"] == 6


def test_overlapping_views_from_a_model_s_points_and_poses(tmp_path):
    """A wall at 5 m seen by a and b, 2.1 m apart (each sees 5 m of it: half of a's points lie in
    b's frame); c, 5 m further, sees only the wall's last 0.5 m; d stands behind the wall looking
    back at it, at its own small wall: the main wall fills d's frame but from behind, and d's
    wall lies in a's and b's frames but faces away from them. Only a and b overlap."""
    import pycolmap
    from tasks.sfm import overlapping_views
    xs, ys = np.meshgrid(np.arange(-3.5, 4.01, 0.5), np.arange(-1, 1.01, 0.5))
    wall = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 5.0)], axis=1)
    back_wall = np.stack([xs.ravel() / 4, ys.ravel(), np.full(xs.size, 7.0)], axis=1)
    front = (1, 0, 0, 0)
    poses = {"a": (front, (1.05, 0, 0)), "b": (front, (-1.05, 0, 0)), "c": (front, (-6.1, 0, 0)),
             "d": ((0, 0, 1, 0), (0, 0, 10.0))}  # d: turned 180 degrees about y, centre at z = 10
    observers = [[name for name, centre in (("a", -1.05), ("b", 1.05), ("c", 6.1)) if abs(x - centre) < 2.5]
                 for x in wall[:, 0]]
    _write_text_model(tmp_path / "model", poses, np.concatenate([wall, back_wall]),
                      observers + [["d"]] * len(back_wall))
    model = pycolmap.Reconstruction(str(tmp_path / "model"))
    shown = overlapping_views(model)
    assert set(shown) == {("a", "b")} and shown[("a", "b")] == pytest.approx(0.5)
    assert overlapping_views(model, min_share=0.6) == {}
    assert set(overlapping_views(model, max_angle_deg=180)) >= {("a", "d"), ("b", "d")}  # only the angle rules them out
    _write_text_model(tmp_path / "alone", {"a": poses["a"]}, wall[:3], [["a"]] * 3)
    assert overlapping_views(pycolmap.Reconstruction(str(tmp_path / "alone"))) == {}


def test_sfm_matches_the_pairs_its_first_model_shows_overlapping(small_scene, tmp_path):
    """Retrieval with two neighbours each: the first model places every view from a few pairs;
    SfM then matches the pairs it shows overlapping (`overlapping_views`; on this arc every pair
    does), at most as many again as the pairing matched, maps again on them and keeps that model."""
    import luigi

    from data.dataset import Dataset
    from data.ply import ply_xyz
    from tasks.base import stage_record
    from tasks.evaluate import pair_overlap
    from tasks.match import ConstrainedMatch, read_pairs
    from tasks.sfm import SfM
    task = SfM(dataset=str(small_scene), output_root=str(tmp_path), segmenter="gt", max_image_size=320,
               pairing="retrieval", pairing_neighbours=2)
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    dataset = Dataset(small_scene)
    truth = pair_overlap(ply_xyz(read_ply(dataset.gt_points_path)), dataset.gt_cameras()).pairs()
    tables = read_pairs(task.clone(ConstrainedMatch).output().path), read_added_pairs(task.output().path)
    paired, added = ({tuple(sorted(p)) for p in zip(t["image1"], t["image2"])} for t in tables)
    summary = stage_record(task.output().path)["summary"]
    assert summary["registered_before_adding"] == summary["registered"] == 6
    assert 0 < len(added) <= len(paired) and not added & paired and added <= truth
    # an added pair may fail verification (on this 320-px arc one of seven did with opencv-sift)
    assert 0 < summary["pairs_added_verified"] <= len(added)
    assert summary["points3d"] != summary["points3d_before_adding"]  # the second model
    assert sorted(p.name for p in Path(task.output().path).iterdir() if p.is_dir()) == ["model"]


def _with_noise_photos(small_scene: Path, root: Path, total: int) -> Path:
    """small_scene with noise photos added up to `total` (with label maps, for --segmenter gt)."""
    import cv2
    shutil.copytree(small_scene, root)
    images = sorted((root / "images").iterdir())
    rng = np.random.default_rng(3)
    height, width = cv2.imread(str(images[0])).shape[:2]
    for name in [f"noise_{k}" for k in range(total - len(images))]:
        write_png(root / "images" / f"{name}.png", rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
        write_png(root / "labels" / f"{name}.png", np.full((height, width), 1, np.uint8))
    return root


def _map_two_views_only(monkeypatch) -> None:
    """SfM's mapping keeps view_000 and view_002 of what it registers (two views alone hold no
    initial pair at the test's size)."""
    import tasks.sfm
    mapped = tasks.sfm.reconstruct

    def two_views(database, image_dir, out_dir, **kwargs):
        reconstruction = mapped(database, image_dir, out_dir, **kwargs)
        for image_id in list(reconstruction.reg_image_ids()):
            image = reconstruction.images[image_id]
            if Path(image.name).stem not in ("view_000", "view_002"):
                reconstruction.deregister_frame(image.frame_id)
        reconstruction.write(str(out_dir))
        return reconstruction

    monkeypatch.setattr(tasks.sfm, "reconstruct", two_views)


def test_every_stage_after_sfm_runs_on_a_model_of_two_views_of_eight(small_scene, tmp_path, monkeypatch):
    """A model of two views out of eight (the six real views mapped, four of them then taken out
    of the model: two views alone hold no initial pair at this size, and two are noise): the later
    stages run on the two without a traceback (the Lund street's first model, 2 of 29, failed in
    MVS), and the report lists the six left out, and why."""
    import luigi

    from workflow import FullPipeline
    _map_two_views_only(monkeypatch)
    dataset = _with_noise_photos(small_scene, tmp_path / "few", total=8)
    task = FullPipeline(dataset=str(dataset), output=str(tmp_path / "out"), segmenter="gt", max_image_size=320,
                        mapper="incremental")
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    report = json.loads(task.index_path().read_text())
    assert report["sfm"]["registered"] == 2 and report["sfm"]["images"] == 8
    assert report["sfm"]["left_out"] == {"noise_0": "no verified match with another photo",
                                         "noise_1": "no verified match with another photo",
                                         **{f"view_00{k}": "matched, but not placed" for k in (1, 3, 4, 5)}}
    assert report["mvs"]["dense_points"] > 0 and report["label_transfer"]["dense"]["points"] > 0
    assert "photos left out of the model" in task.index_path().with_name("report.html").read_text()


def test_a_model_of_too_few_photos_stops_after_sfm_in_one_line(small_scene, tmp_path, monkeypatch):
    """Two views of nine (under MIN_REGISTERED_SHARE): the run stops after SfM, naming the count,
    the photos left out and what to try."""
    import luigi

    from workflow import FullPipeline
    _map_two_views_only(monkeypatch)
    dataset = _with_noise_photos(small_scene, tmp_path / "fewer", total=9)
    task = FullPipeline(dataset=str(dataset), output=str(tmp_path / "out"), segmenter="gt", max_image_size=320,
                        mapper="incremental")
    assert not luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    failure = json.loads((tmp_path / "out" / "fewer" / "failure.json").read_text())
    assert failure["stage"] == "sfm" and "registered 2 of 9 photos" in failure["error"]
    assert "--mapper" in failure["error"] and "noise_0 (no verified match" in failure["error"]
    assert not list((tmp_path / "out" / "fewer").glob("mvs-*"))
