"""CompareSemantics: the near-sky-border count on a hand-made case with exact answers, and the
entry task on a tiny built-in scene (semantic run vs no-semantics baseline)."""
from __future__ import annotations

import luigi
import numpy as np
import pytest

from data.cameras import CameraSet
from data.classes import CLASS_ID
from data.io import read_json, read_table
from tasks.compare import sky_border_counts, sky_border_distance
from tasks.label_transfer import TransferParams

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

SKY, BUILDING = CLASS_ID["sky"], CLASS_ID["building"]


def one_camera(width=20, height=20, f=10.0) -> CameraSet:
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    pose = np.hstack([np.eye(3), np.zeros((3, 1))])
    return CameraSet(["cam"], K[None], np.zeros((1, 5)), pose[None], np.array([width]), np.array([height]))


def point_at_pixel(col, row, depth, f=10.0, c=10.0):
    """The world point seen at the centre of pixel (col, row) at that depth (identity camera)."""
    return np.array([(col + 0.5 - c) / f * depth, (row + 0.5 - c) / f * depth, depth])


def sky_top_half():
    labels = np.full((20, 20), BUILDING, np.uint8)
    labels[:10] = SKY            # border pixels: rows 9 (sky) and 10 (building)
    return labels


def test_border_distance_is_exact():
    distance = sky_border_distance(sky_top_half())
    np.testing.assert_allclose(distance[:, 7], [9 - r for r in range(10)] + [r - 10 for r in range(10, 20)])
    assert sky_border_distance(np.full((5, 5), BUILDING, np.uint8)) is None
    assert sky_border_distance(np.full((5, 5), SKY, np.uint8)) is None


def test_near_sky_border_count_by_hand():
    camera = one_camera()
    column = [point_at_pixel(7, r, 2.0) for r in range(20)]          # one point per row: 20 visible
    hidden = point_at_pixel(7, 12, 5.0)                              # behind row 12's point: hidden
    behind = -point_at_pixel(7, 10, 2.0)                             # behind the camera
    outside = point_at_pixel(25, 10, 2.0)                            # beyond the right edge
    points = np.array(column + [hidden, behind, outside])
    counts = sky_border_counts(points, camera, [sky_top_half()], k_px=3)
    # rows 6..13 lie within 3 px of the border (rows 9 and 10); rows 0..5 are deeper in the sky
    assert counts["near_border_count"] == 8
    assert np.flatnonzero(counts["near_border"]).tolist() == list(range(6, 14))
    assert counts["on_sky_count"] == 6 and counts["on_sky"][:6].all()
    assert counts["visible_count"] == 20 and not counts["visible"][20:].any()
    # without the z-buffer the hidden point counts too; k = 0 keeps the border rows only
    no_zbuffer = TransferParams(depth_tolerance=np.inf)
    assert sky_border_counts(points, camera, [sky_top_half()], k_px=3, params=no_zbuffer)["near_border_count"] == 9
    assert sky_border_counts(points, camera, [sky_top_half()], k_px=0)["near_border_count"] == 2


def test_near_sky_border_counts_a_point_once_over_views():
    camera = one_camera()
    two = CameraSet(["a", "b"], np.repeat(camera.K, 2, 0), np.zeros((2, 5)),
                    np.repeat(camera.cam_from_world, 2, 0), np.array([20, 20]), np.array([20, 20]))
    points = np.array([point_at_pixel(7, r, 2.0) for r in range(20)])
    no_sky = np.full((20, 20), BUILDING, np.uint8)
    counts = sky_border_counts(points, two, [sky_top_half(), no_sky], k_px=3)
    assert counts["near_border_count"] == 8 and counts["per_view"].tolist() == [8, 0]
    with pytest.raises(ValueError, match="label map"):
        sky_border_counts(points, camera, [np.zeros((10, 10), np.uint8)], k_px=3)


@pytest.fixture(scope="module")
def tiny_scene_config(builtin_scene_size):
    with builtin_scene_size(6, 320, 240):
        yield


def test_compare_semantics_writes_its_files_and_baseline_shows_sky_noise(tmp_path, tiny_scene_config):
    from workflow import CompareSemantics
    task = CompareSemantics(output=str(tmp_path), max_image_size=320, segmenter="gt", feature_types=["opencv-sift"])
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    assert task.complete()
    run_dir = task.stage_task().run_dir()
    index = read_json(run_dir / "comparison.json")
    for key in ("pairs_table", "runs_table", "markdown", "matches_opencv-sift_png", "dense_opencv-sift_png"):
        assert (run_dir / index["artefacts"][key]).is_file(), key
    runs = {r["semantic"]: r for r in index["runs"]}
    assert set(runs) == {False, True}
    # measured: 4,281 against 1,975 near a sky border, 906 against 200 of them off the true surface
    assert runs[False]["near_sky_border_points"] > 1.5 * runs[True]["near_sky_border_points"]
    assert runs[False]["near_sky_border_off_surface"] > 3 * runs[True]["near_sky_border_off_surface"]
    assert runs[False]["removed_by_mask"] == 0 < runs[True]["removed_by_mask"]
    assert runs[True]["registered"] == runs[True]["images"] == 6
    pairs = read_table(run_dir / index["artefacts"]["pairs_table"])
    assert pairs.num_rows == 15 and {"good_unconstrained", "good_constrained", "inlier_ratio_constrained",
                                     "inlier_ratio_unconstrained"} <= set(pairs.column_names)
    # the default ratio scope "all": the constraint only removes matches
    good = pairs.select(["good_constrained", "good_unconstrained"]).to_pydict()
    assert all(c <= u for c, u in zip(good["good_constrained"], good["good_unconstrained"]))
    markdown = (run_dir / index["artefacts"]["markdown"]).read_text()
    assert "near a sky border" in markdown and "opencv-sift baseline" in markdown
    # the two runs shared every stage that does not depend on the choice
    for stage in ("ingest", "segment", "features", "match"):
        assert len(list(run_dir.glob(f"{stage}-*"))) == 1, stage
    for stage in ("mask", "sfm", "mvs", "transfer", "diffusion", "geometry", "mesh", "evaluate"):
        assert len(list(run_dir.glob(f"{stage}-*"))) == 2, stage
    assert CompareSemantics(output=str(tmp_path), max_image_size=320, segmenter="gt",
                            feature_types=["opencv-sift"]).complete()
    # the run's report.html shows the comparison: its table and both of its pictures
    report = read_json(run_dir / "report.json")
    assert report["semantic"] is True and report["artefacts"]["report_html"] == "report.html"
    page = (run_dir / "report.html").read_text()
    assert "Semantics against the no-semantics baseline" in page and "opencv-sift baseline" in page
    assert page.count('alt="matches_opencv-sift_png"') == 1 and page.count('alt="dense_opencv-sift_png"') == 1
    # FullPipeline of the same run takes that page as its own (it holds FullPipeline's and more)
    from workflow import FullPipeline
    assert FullPipeline(output=str(tmp_path), max_image_size=320, segmenter="gt").complete()


def test_compare_semantics_refuses_a_report_run_outside_its_comparison(tmp_path):
    from tasks.params import ParameterError
    from workflow import CompareSemantics
    with pytest.raises(ParameterError, match="--feature-type opencv-sift is not one of --feature-types"):
        CompareSemantics(output=str(tmp_path), feature_types=["orb"])
