"""report.html's parts on inputs with known answers: the viewer's packed cloud, the cameras drawn,
the matches picture, and the page's text (nulls shown as such, names escaped)."""
from __future__ import annotations

import base64
import json
import re

import numpy as np

from data.cameras import CameraSet
from data.classes import CLASS_ID, PALETTE
from tasks.pictures import matches_picture
from tasks.report.page import MISSING, report_page, summary_page
from tasks.report.viewer_data import camera_frusta, mesh_payload, viewer_payload


def one_camera(width=640, height=480, focal=500.0) -> CameraSet:
    K = np.array([[[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]])
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cam_from_world = np.concatenate([R, np.array([[0.5], [-0.2], [3.0]])], axis=1)[None]
    return CameraSet(["a"], K, np.zeros((1, 4)), cam_from_world, np.array([width]), np.array([height]))


def decode(meta: dict, block: str):
    data = base64.b64decode(block)
    n = meta["count"]
    quantised = np.frombuffer(data[:6 * n], "<u2").reshape(n, 3)
    lo, hi = np.array(meta["box_min"]), np.array(meta["box_max"])
    xyz = lo + quantised / 65535 * (hi - lo)
    rgb = np.frombuffer(data[6 * n:9 * n], np.uint8).reshape(n, 3)
    labels = np.zeros(n, np.uint8)
    for info in meta["classes"]:  # each class one contiguous range
        labels[info["start"]:info["start"] + info["count"]] = info["id"]
    assert len(data) == 9 * n
    return xyz, rgb, labels


def test_viewer_payload_keeps_a_subset_by_class_within_a_quantisation_step_and_drops_far_outliers():
    rng = np.random.default_rng(1)
    xyz = rng.uniform([-5, 0, 2], [5, 3, 12], (20_000, 3)).astype(np.float32)
    xyz[:5] = [1e4, -1e4, 5e3]                                # far MVS outliers
    labels = rng.choice([1, 2, 5, 6], 20_000).astype(np.uint8)
    rgb = PALETTE[labels] // 2
    meta, block = viewer_payload(xyz, rgb, labels, one_camera(), max_points=5_000)
    assert meta["count"] == 5_000 and meta["total_points"] == 20_000 and meta["outside_box"] == 5
    assert np.all(np.array(meta["box_max"]) - meta["box_min"] < 13), "outliers do not stretch the box"
    got_xyz, got_rgb, got_labels = decode(meta, block)
    assert {info["id"] for info in meta["classes"]} == {1, 2, 5, 6}
    assert all(info["colour"] == PALETTE[info["id"]].tolist() for info in meta["classes"])
    assert sum(c["count"] for c in meta["classes"]) == 5_000
    # every drawn point is one of the cloud's, within a quantisation step, with its own colour
    step = (np.array(meta["box_max"]) - np.array(meta["box_min"])) / 65535
    for point, colour, label in zip(got_xyz[::97], got_rgb[::97], got_labels[::97]):
        distances = np.abs(xyz - point).max(axis=1)
        k = int(np.argmin(distances))
        assert np.all(np.abs(xyz[k] - point) <= step * 0.51 + 1e-6) and labels[k] == label
        assert np.array_equal(rgb[k], colour)
    again = viewer_payload(xyz, rgb, labels, one_camera(), max_points=5_000)
    assert again[1] == block, "the same page on every run"


def test_camera_frusta_reach_the_image_corners():
    cameras = one_camera()
    (frustum,) = camera_frusta(cameras, depth=2.0)
    assert np.allclose(frustum["center"], cameras.centers[0], atol=1e-3)
    uv, z = cameras.project(0, np.array(frustum["corners"]))
    assert np.allclose(uv, [[0, 0], [640, 0], [640, 480], [0, 480]], atol=0.05)
    assert np.allclose(z, 2.0, atol=1e-3)


def test_matches_picture_draws_removed_matches_in_red_and_kept_ones_in_class_colours():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    keypoints = np.concatenate([rng.uniform(0, 300, (50, 2)), np.ones((50, 2))], axis=1).astype(np.float32)
    unconstrained = np.stack([np.arange(50), np.arange(50)], axis=1)
    constrained = unconstrained[:40]                          # the last ten break the constraint
    labels = np.full(50, CLASS_ID["window"], np.uint8)
    picture = matches_picture(image, image, keypoints, keypoints, unconstrained, constrained, labels, ("a", "b"))
    half = picture.shape[0] // 2
    r, g, b = (picture[..., c].astype(int) for c in range(3))   # the photos are dimmed below 160
    red, window_green = (r > 200) & (g < 90) & (b < 90), (g > 200) & (r < 90) & (b < 90)
    assert red[:half].sum() > 50 and window_green[half:].sum() > 200
    assert not red[half:].any(), "no removed match below"


def test_report_page_shows_missing_figures_as_such_and_escapes_names():
    report = {"dataset": "<b>site</b>", "segmentation": {"accuracy": None, "per_class": None},
              "matching": {"pairs": 3, "good_matches_constrained": 10, "good_matches_unconstrained": 12},
              "sfm": {"images": 4, "registered": 4, "points3d": 100, "rotation_error_deg_median": None},
              "mvs": {"dense_points": 1000, "fscore": None, "at_tau": None},
              "label_transfer": {"dense": {"points": 1000, "labeled_pct": 99.0, "ambiguous_pct": 0.5, "accuracy": None},
                                 "dense_views": None},
              "timings_s": {"sfm": 2.0}, "warnings": ["gt/scene.json <odd>"], "artefacts": {"dense_ply": "mvs/dense.ply"}}
    page = report_page(report, {}, None, None)
    assert "<b>site</b>" not in page and "&lt;b&gt;site&lt;/b&gt;" in page
    assert "&lt;odd&gt;" in page and "not scored" in page
    assert re.search(rf"dense F-score<b>{MISSING}</b>", page), "a null figure is n/a, not zero"
    assert "make setup" in page, "a page without the viewer says how to get it"
    meta = {"count": 1, "total_points": 1, "cameras": [], "classes": [],
            "mesh": {"faces": 0, "total_faces": 0, "vertices": 0, "classes": []}}
    page = report_page(report, {}, (meta, "", ""), "console.log('</script>')")
    assert json.dumps(meta) in page and page.count("</script>") == 4, "the inlined script cannot end early"


def test_report_page_says_what_the_label_maps_allow():
    views = {"points": 900, "no_view_right_pct": 6.12, "most_views_wrong_pct": 9.5, "accuracy_ceiling": 0.9388,
             "per_class": {"building": {"no_view_right_pct": 8.25}, "window": {"no_view_right_pct": 0.1}}}
    page = report_page({"label_transfer": {"dense": {"points": 1000, "accuracy": 0.9}, "dense_views": views}}, {},
                       None, None)
    assert "no view labels 6.1 % right" in page and "right on at most 93.9 %" in page and "8.2 %" in page
    assert page.count("<td>dense_views</td>") == 0, "the ceiling is not a labelling of its own"


def test_report_page_shows_the_walls_and_what_geometry_changed():
    geometry = {"walls": 1, "unit": "spacing", "walls_found": [{"inliers": 197428, "building_share": 0.992,
                                                                "width": 1330.0, "height": 626.6, "sigma": 0.86}],
                "opening_depths": {"wall 0 window": [26.0, 35.0]},
                "changed": {"free_standing": 24564, "reveal": 25760, "opening": 0},
                "recess": {"window": {"points": 129814, "offset_p10": 28.1, "offset_median": 31.8, "offset_p90": 33.5}}}
    page = report_page({"geometry": geometry, "label_transfer": {
        "dense": {"points": 10, "accuracy": 0.985}, "dense_before_geometry": {"points": 10, "accuracy": 0.954}}},
        {}, None, None)
    assert "point spacings" in page and "197,428" in page and "wall 0 window" in page
    assert "reveal" in page and "25,760" in page and "31.80" in page
    assert "<td>dense_before_geometry</td>" in page and "0.954" in page
    assert "No wall was found" in report_page({"geometry": {"walls": 0}}, {}, None, None)


def test_summary_page_links_reports_and_names_errors():
    rows = [{"name": "a", "status": "ok", "error": None, "report": "a/report.json", "report_html": "a/report.html"},
            {"name": "b", "status": "failed", "error": "inputs: b.jpg is cut short", "report": None}]
    page = summary_page(rows, {"a": {"sfm": {"registered": 5, "images": 6}, "mvs": {"dense_points": 1234}}})
    assert '<a href="./a/report.html">a</a>' in page and "5 / 6" in page and "1,234" in page
    assert "b.jpg is cut short" in page and "1 failed" in page


def test_mesh_payload_keeps_each_class_apart_and_decimates_to_the_budget():
    # a 60 x 60 grid of two triangles per cell, left half building, right half window
    n = 60
    u, v = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
    vertices = np.stack([u.ravel() / n, v.ravel() / n, np.zeros(u.size)], axis=1)
    a = (v[:-1, :-1] * (n + 1) + u[:-1, :-1]).ravel()
    triangles = np.concatenate([np.stack([a, a + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + n + 1], 1)])
    face_labels = np.where(vertices[triangles].mean(axis=1)[:, 0] < 0.5, 1, 2).astype(np.uint8)
    rgb = np.full((len(vertices), 3), 90, np.uint8)
    meta, block = mesh_payload(vertices, rgb, triangles, face_labels, ([0, 0, -1], [1, 1, 1]), max_faces=2000)
    assert meta["total_faces"] == 2 * n * n and 1000 <= meta["faces"] <= 2000
    assert [c["id"] for c in meta["classes"]] == [1, 2]
    data = base64.b64decode(block)
    assert len(data) == 12 * meta["faces"] + 9 * meta["vertices"]
    indices = np.frombuffer(data[:12 * meta["faces"]], "<u4")
    positions = np.frombuffer(data[12 * meta["faces"]:12 * meta["faces"] + 6 * meta["vertices"]], "<u2").reshape(-1, 3)
    for info in meta["classes"]:  # every class's faces index its own vertices, on its own side
        own = indices[info["index_start"]:info["index_start"] + info["index_count"]]
        assert own.max() < info["vertex_count"]
        x = positions[info["vertex_start"]:info["vertex_start"] + info["vertex_count"]][own, 0] / 65535
        assert (x.mean() < 0.5) == (info["id"] == 1)
