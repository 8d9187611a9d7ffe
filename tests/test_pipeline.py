"""The whole pipeline on a small built-in scene: one end-to-end run, a cached rerun, a changed
parameter that reruns exactly the stages after it, and bad input that fails with a clear record."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import laspy
import cv2
import luigi
import numpy as np
import open3d as o3d
import pytest

from data.classes import CLASS_ID, PALETTE
from data.io import read_json, write_png
from data.las import LAS_CODE_OF_ID
from data.ply import read_mesh_ply, read_ply
from tasks.report import VIEWER_BUNDLE

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

STAGES = ("ingest", "segment", "features", "match", "mask", "sfm", "mvs", "transfer", "diffusion", "geometry", "mesh",
          "evaluate")


@pytest.fixture(scope="module")
def small_scene_config(builtin_scene_size):
    with builtin_scene_size(8, 480, 360):
        yield


def run(task) -> bool:
    return luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")


def stage_dirs(run_dir: Path) -> dict[str, list[str]]:
    return {stage: sorted(p.name for p in run_dir.glob(f"{stage}-*")) for stage in STAGES}


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, small_scene_config):
    from workflow import FullPipeline
    output = tmp_path_factory.mktemp("output")
    task = FullPipeline(output=str(output), max_image_size=480)  # the shipped model, as users run it
    assert task.segmenter == "facade-deeplab"
    assert run(task), "FullPipeline failed on the built-in scene"
    return output, task


def test_end_to_end_report(first_run):
    output, task = first_run
    run_dir = task.stage_task().run_dir()
    report = read_json(run_dir / "report.json")
    for key in ("dataset", "artefacts", "segmentation", "matching", "sfm", "mvs", "label_transfer", "timings_s"):
        assert key in report
    for key, path in report["artefacts"].items():
        assert (run_dir / path).exists(), f"artefact {key} missing: {path}"
    # Thresholds: the figures measured on this scene (8 views, 480x360, seed 0) less a stated margin.
    assert report["sfm"]["registered"] == report["sfm"]["images"] == 8
    assert report["sfm"]["rotation_error_deg_median"] < 0.6                       # measured 0.161 (sift: 0.374)
    assert report["sfm"]["position_error_median"] < 0.0015 * report["scene_size"]  # measured 0.00048 x
    assert 0.88 < report["segmentation"]["accuracy"] < 0.99                       # measured 0.934
    assert report["matching"]["good_matches_constrained"] > 6000                  # measured 8,224 (sift: 12,314)
    assert report["matching"]["inlier_ratio_constrained"] > 0.98                  # measured 0.997
    # 8 views: every pair matched, and every pair of views of the facade overlaps
    assert report["matching"]["pairing"] == "exhaustive" and report["matching"]["pairs"] == 28
    assert report["matching"]["pairs_share"] == 1.0 and report["matching"]["pairs_overlapping"] == 28
    assert report["matching"]["pairs_added_by_sfm"] == 0 and report["matching"]["pairs_matched_share"] == 1.0
    assert report["matching"]["overlapping_pairs_kept"] == report["matching"]["closest_partners_kept"] == 1.0
    assert report["mvs"]["dense_points"] > 190_000                                # measured 238,629
    # every pair's masked reference pixels (the sky, not matched) against its estimates: measured 28.9
    assert 20 < report["mvs"]["removed_by_mask_pct"] < 40
    assert report["mvs"]["fscore"] > 0.75                                         # measured 0.851 at 1 %
    assert set(report["mvs"]["per_class"]) >= {"building", "window", "ground"}
    at_tau = {score["basis"]: score["fscore"] for score in report["mvs"]["at_tau"]}
    assert at_tau["0.25 % of the object's size"] > 0.2                          # measured 0.516 (sift: 0.323)
    assert at_tau["0.25 % of the object's size"] < at_tau["1 % of the object's size"] - 0.2
    dense, fused = report["label_transfer"]["dense_before_geometry"], report["label_transfer"]["dense_fused"]
    assert dense["accuracy"] > 0.93 and dense["ambiguous_pct"] < 0.01            # measured 0.947, 0 (diffused)
    # diffusion labels what fusion left unlabelled or tied, loses nothing, and bleeds nothing at
    # class borders (measured: 100 against 97.4 % labelled; 0.9472 against 0.9482; at borders 0.764
    # against 0.767)
    assert dense["labeled_pct"] > fused["labeled_pct"] + 2 and dense["ambiguous_pct"] <= fused["ambiguous_pct"]
    assert dense["accuracy"] > fused["accuracy"] - 0.002
    assert dense["border_accuracy"] > fused["border_accuracy"] - 0.01
    # geometry: the facade's wall found, its windows set back behind it, and the labels it corrects
    # better than diffusion's (measured: 1 wall, the windows' median 12.9 spacings behind it; 0.9783
    # against 0.9535; 1,505 points taken off the facade, 5,469 reveals given back to the wall)
    final, geometry = report["label_transfer"]["dense"], report["geometry"]
    assert geometry["walls"] >= 1 and geometry["recess"]["window"]["offset_median"] > 5      # in point spacings
    assert final["accuracy"] > dense["accuracy"] + 0.015 and final["ambiguous_pct"] <= dense["ambiguous_pct"]
    assert geometry["changed"]["free_standing"] > 500 and geometry["changed"]["reveal"] > 2000
    cloud = read_ply(run_dir / report["artefacts"]["dense_labeled_ply"])
    assert {"x", "y", "z", "red", "green", "blue", "label", "votes"} <= set(cloud)
    assert cloud["label"].dtype == np.uint8 and cloud["votes"].dtype == np.uint16
    las = laspy.read(run_dir / report["artefacts"]["dense_labeled_las"])
    assert las.header.point_count == len(cloud["label"])
    np.testing.assert_array_equal(las.classification, LAS_CODE_OF_ID[cloud["label"]])
    np.testing.assert_array_equal(las["votes"], cloud["votes"])
    assert set(report["timings_s"]) >= set(STAGES)
    # the labelled mesh, and its labels rendered back into the views
    # fusion must not lose to voting by more than half a point (measured 0.9482 against 0.9477)
    assert report["label_transfer"]["dense_fused"]["accuracy"] > report["label_transfer"]["dense_votes"]["accuracy"] - 0.005
    assert report["mesh"]["face_accuracy"] > 0.94 and report["mesh"]["faces"] > 100_000              # measured 0.965, 222,397
    rendered = report["rendered_labels"]
    # With the fine-tuned model the CNN's own maps are the better ones on this small scene (8 views,
    # 480x360: measured 0.946 rendered back, 0.946 CNN); on the built-in 12 views at 960x720 the
    # rendered-back maps still win (0.947, 0.946). Rendering back must cost at most a point here.
    assert rendered["pixel_accuracy"] > rendered["segmenter_pixel_accuracy"] - 0.01
    assert 40 < rendered["covered_pct"] < 80                                                          # measured 65: sky is not covered
    mesh = o3d.io.read_triangle_mesh(str(run_dir / report["artefacts"]["labeled_mesh_ply"]))
    vertices, triangles, face_labels = read_mesh_ply(run_dir / report["artefacts"]["labeled_mesh_ply"])
    assert len(mesh.triangles) == len(triangles) == report["mesh"]["faces"] and len(mesh.vertices) == len(vertices["x"])
    assert set(np.unique(face_labels)) >= {1, 2, 5, 6, 7} and vertices["label"].dtype == np.uint8


def viewer_pixels(page) -> np.ndarray:
    """The viewer's canvas as it is drawn now, RGB."""
    png = page.locator(".viewer-canvas canvas").screenshot()
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def near(pixels: np.ndarray, colour, tolerance: int = 40) -> int:
    return int(np.sum(np.all(np.abs(pixels.astype(int) - colour) <= tolerance, axis=2)))


def test_report_html_draws_the_labelled_cloud_in_a_browser(first_run, open_page):
    output, task = first_run
    run_dir = task.stage_task().run_dir()
    report = read_json(run_dir / "report.json")
    page_path = run_dir / report["artefacts"]["report_html"]
    assert page_path == run_dir / "report.html" and page_path.stat().st_size < 15e6
    assert VIEWER_BUNDLE.is_file(), f"{VIEWER_BUNDLE} is missing: `make setup` builds it (it needs npm)"
    page, problems = open_page(page_path)
    page.wait_for_selector(".viewer[data-ready=true]", timeout=60_000)
    drawn = viewer_pixels(page)
    background = near(drawn, (32, 32, 32), 3)
    building = near(drawn, PALETTE[CLASS_ID["building"]])
    assert background < 0.9 * drawn[..., 0].size and building > 0.02 * drawn[..., 0].size, "the cloud is drawn"
    frusta = near(drawn, (255, 153, 0), 30)
    page.uncheck("#show-cameras")
    assert frusta > 100 and near(viewer_pixels(page), (255, 153, 0), 30) < 0.1 * frusta, "the cameras are drawn"
    page.uncheck("#class-building")
    hidden = viewer_pixels(page)
    assert near(hidden, PALETTE[CLASS_ID["building"]]) < 0.05 * building, "the building class is hidden"
    assert near(hidden, PALETTE[CLASS_ID["window"]]) > 0.5 * near(drawn, PALETTE[CLASS_ID["window"]]), "windows stay"
    page.check("#class-building")
    page.select_option("#colour-by", "rgb")
    photo = viewer_pixels(page)
    assert near(photo, PALETTE[CLASS_ID["building"]]) < 0.05 * building, "photo colours replace the labels"
    assert near(photo, (32, 32, 32), 3) < 0.9 * drawn[..., 0].size
    page.fill("#point-size", "6")
    page.dispatch_event("#point-size", "input")
    assert near(viewer_pixels(page), (32, 32, 32), 3) < near(photo, (32, 32, 32), 3), "bigger points cover more"
    assert page.locator("figure img").count() >= len([p for p in report["artefacts"].values() if p.endswith(".png")])
    # the labelled mesh: lit faces in their class colours, and the classes toggle there too
    page.select_option("#colour-by", "label")
    page.select_option("#show", "mesh")
    shaded = viewer_pixels(page).astype(int)
    bluish = lambda p: int(np.sum((p[..., 2] > 80) & (p[..., 0] < 40) & (p[..., 1] < 40)))
    assert bluish(shaded) > 0.02 * shaded[..., 0].size, "the building's faces are drawn"
    page.uncheck("#class-building")
    assert bluish(viewer_pixels(page).astype(int)) < 0.05 * bluish(shaded)
    assert not problems, problems


def test_rerun_is_cached_and_changed_mask_reruns_only_downstream(first_run):
    from workflow import FullPipeline
    output, task = first_run
    run_dir = task.stage_task().run_dir()
    before = stage_dirs(run_dir)
    assert all(len(v) == 1 for v in before.values())
    assert FullPipeline(output=str(output), max_image_size=480).complete()

    assert run(FullPipeline(output=str(output), max_image_size=480, mask_classes=["sky", "obstacle"]))
    after = stage_dirs(run_dir)
    for stage in STAGES:
        expected = 2 if stage in ("mask", "mvs", "transfer", "diffusion", "geometry", "mesh", "evaluate") else 1
        assert len(after[stage]) == expected, f"{stage}: {after[stage]}"
    report = read_json(run_dir / "report.json")
    assert report["config_id"] != read_json(next(run_dir.glob(f"{before['evaluate'][0]}/report.json")))["config_id"]


def test_bad_dataset_fails_with_its_file_named(tmp_path):
    from workflow import FullPipeline
    dataset = tmp_path / "broken"
    (dataset / "images").mkdir(parents=True)
    write_png(dataset / "images" / "a.png", np.zeros((40, 40, 3), np.uint8))
    (dataset / "images" / "b.jpg").write_bytes(b"not a jpeg")
    output = tmp_path / "out"
    assert not run(FullPipeline(dataset=str(dataset), output=str(output)))
    failure = read_json(output / "broken" / "failure.json")
    assert "b.jpg" in failure["error"] and failure["stage"] == "inputs"
    assert not list((output / "broken").glob("*-*")), "no stage ran"


def test_batch_reports_failed_dataset_and_runs_the_others(tmp_path, first_run):
    from workflow import BatchPipeline
    output, task = first_run
    survey = tmp_path / "survey"
    shutil.copytree(task.stage_task().dataset_root(), survey / "synthetic")
    (survey / "empty" / "images").mkdir(parents=True)
    batch_output = tmp_path / "batch"
    assert not run(BatchPipeline(survey_root=str(survey), output=str(batch_output)))
    summary = read_json(batch_output / "summary.json")
    rows = {row["name"]: row for row in summary["datasets"]}
    assert rows["synthetic"]["status"] == "ok" and rows["synthetic"]["report"] == "synthetic/report.json"
    assert rows["empty"]["status"] == "failed" and "holds no images" in rows["empty"]["error"]
    assert (batch_output / "summary.parquet").is_file()
    page = (batch_output / "summary.html").read_text()
    assert '<a href="./synthetic/report.html">synthetic</a>' in page and (batch_output / "synthetic/report.html").is_file()
    assert "holds no images" in page and "1 failed" in page
    json.dumps(summary)


def test_evaluate_segmentation_entry_scores_a_segmenter(first_run):
    from workflow import EvaluateSegmentation
    output, pipeline = first_run
    dataset = pipeline.stage_task().dataset_root()
    task = EvaluateSegmentation(dataset=str(dataset), output=str(output), max_image_size=480)
    assert run(task) and task.complete()
    report = read_json(output / dataset.name / "segmentation_report.json")
    full_run = read_json(pipeline.stage_task().run_dir() / "report.json")
    assert report["segmentation"]["accuracy"] == pytest.approx(full_run["segmentation"]["accuracy"])
    assert set(report["segmentation"]["per_class"]) >= {"building", "window", "door", "sky"}
    for artefact in report["artefacts"].values():
        assert (output / dataset.name / artefact).exists()
