"""CompareSemantics: what the labels buy, measured against the no-semantics baseline of the same run.

The semantic run and the baseline (`semantic=False`: no label constraint in matching, no masks in
MVS) share every stage that does not depend on that choice (Ingest, Segment, Features,
ConstrainedMatch, which already matches and verifies both ways, on the same pairs: above 30 images
retrieval chooses them class by class for both); `Comparison` reads both Evaluate
runs, per feature type, and writes:

- `pairs.parquet`: per feature type and image pair, good matches (ratio test) unconstrained vs
  constrained, their change, verified inliers and inlier ratios of both;
- `runs.parquet` and `comparison.md`: per run (feature type x semantic), registered images,
  reprojection error, mean track length, pose errors against gt/sparse (median, max), dense points,
  points removed by masks, dense points near a sky border, label-transfer ambiguity;
- `pictures/`: good matches per pair before/after the constraint, and the baseline's dense cloud
  beside the semantic one rendered from the same view with near-sky-border points highlighted.

Near a sky border (`sky_border_counts`, pure core): a dense point counts when, in some view where it
is visible (in front, inside the image, not hidden behind other points of the cloud by a z-buffer),
it projects within k pixels of the boundary between sky and non-sky labels: the halo of stereo
noise around the silhouette against the sky, "the noise the paper removes".

`CompareSemantics` (entry task) publishes the stage's index as OUTPUT/<dataset>/comparison.json,
beside report.json, with paths relative to that folder.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import luigi
import numpy as np
from luigi.util import inherits

from data.cameras import CameraSet
from data.classes import CLASS_ID
from data.io import read_json, write_json, write_png, write_table
from data.ply import ply_rgb, ply_xyz, read_ply
from tasks.base import Stage, stage_record
from scoring.clouds import nearest_distances
from scoring.truth import GroundTruth
from tasks.evaluate import REPORT, Evaluate, read_report, render_points, similarity
from tasks.features import METHODS
from tasks.label_transfer import TransferParams, visible_points
from tasks.match import read_pairs
from tasks.mvs import DenseResult
from tasks.params import at_least, checked
from tasks.pictures import put_text, side_by_side
from tasks.segment import SegmentedImages
from scoring.poses import pose_errors
from tasks.sfm import SparseModel

SKY = CLASS_ID["sky"]
HIGHLIGHT = (255, 0, 255)     # near-sky-border points in the pictures (RGB)


# ----------------------------------------------------------------------------- pure core
def sky_border_distance(labels: np.ndarray, sky_id: int = SKY) -> np.ndarray | None:
    """Distance (px, float32 HxW) from every pixel centre to the nearest sky-border pixel.

    Border pixels are those of either side (sky or not) with a 4-neighbour on the other side.
    None when the label map has no border (no sky, or all sky)."""
    sky = np.asarray(labels) == sky_id
    border = np.zeros_like(sky)
    vertical = sky[1:, :] != sky[:-1, :]
    horizontal = sky[:, 1:] != sky[:, :-1]
    border[1:, :] |= vertical
    border[:-1, :] |= vertical
    border[:, 1:] |= horizontal
    border[:, :-1] |= horizontal
    if not border.any():
        return None
    return cv2.distanceTransform((~border).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def sky_border_counts(points: np.ndarray, cameras: CameraSet, label_maps, k_px: float,
                      sky_id: int = SKY, params: TransferParams = TransferParams()) -> dict:
    """Which points lie within k_px of a sky border, and which on sky, in some view that sees them
    (LabelTransfer's z-buffered visibility, `params`).

    `label_maps`: one HxW label map per camera (the camera's image size). Returns `near_border`
    and `on_sky` (bool (N,)), `visible` (bool (N,): seen by at least one view), their counts, and
    `per_view` (int (views,)): the points near a border in each view.
    `on_sky` points project onto sky farther than k_px from its border in some view."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    near = np.zeros(n, bool)
    on_sky = np.zeros(n, bool)
    seen = np.zeros(n, bool)
    per_view = np.zeros(len(label_maps), np.int64)
    for i, labels in enumerate(label_maps):
        if np.shape(labels) != (int(cameras.heights[i]), int(cameras.widths[i])):
            raise ValueError(f"label map {i} is {np.shape(labels)[1]}x{np.shape(labels)[0]}, camera "
                             f"{cameras.names[i]} is {cameras.widths[i]}x{cameras.heights[i]}")
    for i, idx, pixel in visible_points(points, cameras, params):
        labels = np.asarray(label_maps[i])
        seen[idx] = True
        distance = sky_border_distance(labels, sky_id)
        if distance is None:
            if np.all(labels == sky_id):
                on_sky[idx] = True
            continue
        d = distance.ravel()[pixel]
        near[idx[d <= k_px]] = True
        per_view[i] = int(np.count_nonzero(d <= k_px))
        on_sky[idx[(d > k_px) & (labels.ravel()[pixel] == sky_id)]] = True
    return {"near_border": near, "on_sky": on_sky, "visible": seen,
            "near_border_count": int(near.sum()), "on_sky_count": int(on_sky.sum()),
            "visible_count": int(seen.sum()), "points": n, "per_view": per_view}


def match_bar_chart(before: np.ndarray, after: np.ndarray, title: str, labels=("unconstrained", "constrained"),
                    height: int = 420, max_width: int = 1600) -> np.ndarray:
    """RGB bar chart: per pair, good matches before (grey) and after (blue) the label constraint."""
    before, after = np.asarray(before, float), np.asarray(after, float)
    n = len(before)
    left, right, top, bottom = 70, 20, 50, 40
    bar = max(1, min(12, (max_width - left - right) // max(2 * n + n // 2, 1)))
    width = left + right + max(n * (2 * bar + max(1, bar // 2)), 200)
    canvas = np.full((height, width, 3), 255, np.uint8)
    peak = max(float(before.max()) if n else 0.0, float(after.max()) if n else 0.0, 1.0)
    plot_h = height - top - bottom
    grey, blue = (150, 150, 150), (40, 90, 220)
    for tick in np.linspace(0, peak, 5):
        y = int(height - bottom - plot_h * tick / peak)
        cv2.line(canvas, (left, y), (width - right, y), (225, 225, 225), 1)
        put_text(canvas, f"{tick:.0f}", (5, y + 4), 0.4, (60, 60, 60))
    for k in range(n):
        x = left + k * (2 * bar + max(1, bar // 2))
        for j, (value, colour) in enumerate(((before[k], grey), (after[k], blue))):
            y = int(height - bottom - plot_h * value / peak)
            cv2.rectangle(canvas, (x + j * bar, y), (x + (j + 1) * bar - 1, height - bottom), colour, -1)
    cv2.line(canvas, (left, height - bottom), (width - right, height - bottom), (0, 0, 0), 1)
    put_text(canvas, title, (left, 20), 0.55, (0, 0, 0))
    cv2.rectangle(canvas, (left, 30), (left + 12, 40), grey, -1)
    put_text(canvas, labels[0], (left + 16, 40), 0.45, (0, 0, 0))
    cv2.rectangle(canvas, (left + 150, 30), (left + 162, 40), blue, -1)
    put_text(canvas, labels[1], (left + 166, 40), 0.45, (0, 0, 0))
    put_text(canvas, f"image pairs ({n}), in pairs.parquet order", (left, height - 12), 0.45, (0, 0, 0))
    return canvas


# ----------------------------------------------------------------------------- one run's figures
def _pct(part, whole):
    return 100.0 * part / whole if whole else None


def off_surface(points: np.ndarray, cameras: CameraSet, truth: GroundTruth) -> np.ndarray | None:
    """Which points lie farther than tau from the true surface after the cameras' similarity
    alignment onto gt/sparse; None without ground-truth cameras and points."""
    if truth.cameras is None or truth.xyz is None or not truth.tau or len(cameras) < 3:
        return None
    transform = pose_errors(cameras, truth.cameras).get("transform")
    if transform is None:
        return None
    distance, _ = nearest_distances(similarity(transform)(points), truth.xyz)
    return distance > truth.tau


def run_figures(dirs: dict[str, Path], feature_type: str, semantic: bool, k_px: float,
                truth: GroundTruth | None = None) -> tuple[dict, dict]:
    """The comparison's figures for one run, from its stage folders (`dirs`: stage name ->
    folder, "evaluate" included), and what the pictures need of it."""
    report = read_report(dirs["evaluate"])
    sparse = SparseModel(dirs["sfm"])
    segmentation = SegmentedImages(dirs["segment"])
    dense = read_ply(DenseResult(dirs["mvs"]).ply_path)
    xyz = ply_xyz(dense)
    cameras = sparse.cameras
    counts = sky_border_counts(xyz, cameras, [segmentation.labels(n) for n in cameras.names], k_px)
    near = counts["near_border"]
    suspect = near | counts["on_sky"]
    far = off_surface(xyz[suspect], cameras, truth) if truth is not None and suspect.any() else None
    far_near = far_sky = None
    if far is not None:
        far_near, far_sky = int(far[near[suspect]].sum()), int(far[counts["on_sky"][suspect]].sum())
    mvs = DenseResult(dirs["mvs"]).stats()
    track_length = sparse.track_lengths
    sfm, transfer = report["sfm"], report["label_transfer"]
    figures = {
        "feature_type": feature_type, "semantic": bool(semantic),
        "images": sfm["images"], "registered": sfm["registered"], "points3d": sfm["points3d"],
        "mean_reprojection_error": sfm["mean_reprojection_error"],
        "mean_track_length": float(track_length.mean()) if len(track_length) else None,
        "rotation_error_deg_median": sfm.get("rotation_error_deg_median"),
        "rotation_error_deg_max": sfm.get("rotation_error_deg_max"),
        "position_error_median": sfm.get("position_error_median"),
        "position_error_max": sfm.get("position_error_max"),
        "dense_points": len(xyz),
        "removed_by_mask": int(mvs.get("removed_by_mask", 0)),
        "removed_by_mask_pct": mvs.get("removed_by_mask_pct"),
        "near_sky_border_points": counts["near_border_count"],
        "near_sky_border_pct": _pct(counts["near_border_count"], len(xyz)),
        "near_sky_border_off_surface": far_near,
        "on_sky_points": counts["on_sky_count"],
        "on_sky_off_surface": far_sky,
        "mvs_fscore": report["mvs"].get("fscore"), "mvs_accuracy": report["mvs"].get("accuracy"),
        "sky_points_pct": report["mvs"].get("sky_points_pct"),
        "dense_ambiguous_pct": transfer["dense"].get("ambiguous_pct"),
        "sparse_ambiguous_pct": transfer["sparse"].get("ambiguous_pct"),
        "dense_label_accuracy": transfer["dense"].get("accuracy"),
        "report": str(Path(dirs["evaluate"]) / REPORT),
    }
    return figures, {"cameras": cameras, "xyz": xyz, "rgb": ply_rgb(dense), "near": counts["near_border"],
                     "near_per_view": dict(zip(cameras.names, counts["per_view"].tolist())),
                     "match_dir": dirs["match"]}


def render_highlighted(data: dict, name: str) -> np.ndarray:
    """The run's dense cloud from its own camera of image `name`, near-sky-border points magenta."""
    cameras = data["cameras"]
    colours = data["rgb"] if data["rgb"] is not None else np.full((len(data["xyz"]), 3), 200, np.uint8)
    colours = colours.copy()
    colours[data["near"]] = HIGHLIGHT
    picture = render_points(data["xyz"], colours, cameras, cameras.index(name))
    # draw the highlighted points again on top, so that they are never hidden by the z-buffer
    uv, depth = cameras.project(cameras.index(name), data["xyz"][data["near"]])
    h, w = picture.shape[:2]
    ok = (depth > 0) & np.all(np.isfinite(uv), axis=1)
    c, r = np.floor(uv[ok, 0]).astype(int), np.floor(uv[ok, 1]).astype(int)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    picture[r[inside], c[inside]] = HIGHLIGHT
    return picture


# ----------------------------------------------------------------------------- markdown
ROWS = (  # (label, key, format)
    ("registered images", "registered_of", "{}"),
    ("mean reprojection error (px)", "mean_reprojection_error", "{:.3f}"),
    ("mean track length", "mean_track_length", "{:.2f}"),
    ("rotation error median (deg)", "rotation_error_deg_median", "{:.4f}"),
    ("rotation error max (deg)", "rotation_error_deg_max", "{:.4f}"),
    ("position error median", "position_error_median", "{:.5f}"),
    ("position error max", "position_error_max", "{:.5f}"),
    ("dense points", "dense_points", "{:,}"),
    ("depth estimates removed by masks", "removed_by_mask", "{:,}"),
    ("removed by masks (% of valid depths)", "removed_by_mask_pct", "{:.2f}"),
    ("dense points near a sky border", "near_sky_border_points", "{:,}"),
    ("near a sky border (% of dense)", "near_sky_border_pct", "{:.2f}"),
    ("... of those off the true surface (> tau)", "near_sky_border_off_surface", "{:,}"),
    ("dense points on sky (beyond the border)", "on_sky_points", "{:,}"),
    ("... of those off the true surface (> tau)", "on_sky_off_surface", "{:,}"),
    ("MVS F-score", "mvs_fscore", "{:.3f}"),
    ("dense label ambiguity (%)", "dense_ambiguous_pct", "{:.2f}"),
    ("sparse label ambiguity (%)", "sparse_ambiguous_pct", "{:.2f}"),
    ("dense label accuracy", "dense_label_accuracy", "{:.3f}"),
)


def _cell(value, fmt):
    if value is None:
        return "n/a"
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def markdown(dataset: str, runs: list[dict], matching: dict, k_px: float) -> str:
    lines = [f"# Semantics vs the no-semantics baseline: {dataset}", ""]
    lines += ["## Matching (shared features; baseline = unconstrained, semantic = label-constrained)", "",
              "| features | pairs | good unconstrained | good constrained | change % | inlier ratio unconstrained "
              "| inlier ratio constrained | pairs with another two-view model | inlier ratio on the others, "
              "unconstrained -> constrained |",
              "|---|---|---|---|---|---|---|---|---|"]
    for ft, m in matching.items():
        same_model = (f"{_cell(m.get('inlier_ratio_same_model_unconstrained'), '{:.3f}')} -> "
                      f"{_cell(m.get('inlier_ratio_same_model_constrained'), '{:.3f}')}")
        lines.append(f"| {ft} | {m['pairs']} | {m['good_matches_unconstrained']:,} | "
                     f"{m['good_matches_constrained']:,} | {_cell(m['good_matches_change_pct'], '{:+.1f}')} | "
                     f"{_cell(m['inlier_ratio_unconstrained'], '{:.3f}')} | "
                     f"{_cell(m['inlier_ratio_constrained'], '{:.3f}')} | "
                     f"{_cell(m.get('pairs_model_changed'), '{}')} | {same_model} |")
    lines += ["", (f"## Reconstruction (near a sky border: within {k_px:g} px of the sky label boundary "
                  "in a view that sees the point)"), ""]
    header = [f"{r['feature_type']} {'semantic' if r['semantic'] else 'baseline'}" for r in runs]
    lines += ["| metric | " + " | ".join(header) + " |", "|---|" + "---|" * len(runs)]
    for label, key, fmt in ROWS:
        cells = []
        for r in runs:
            value = f"{r['registered']}/{r['images']}" if key == "registered_of" else r.get(key)
            cells.append(_cell(value, fmt) if key != "registered_of" else value)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", ("Pose errors are against gt/sparse after a robust similarity alignment (n/a without it); "
              "positions in gt units (metres for the shared photo sets)."), ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the Luigi tasks
COMPARISON_INDEX = "comparison.json"


def feature_type_list(names) -> str | None:
    if not names or not all(n in METHODS for n in names):
        return f"must be a non-empty JSON list of feature types ({', '.join(METHODS)})"
    return None


@inherits(Evaluate)
class Comparison(Stage):
    """Semantic run vs baseline, per feature type: tables, markdown and pictures in one folder."""
    stage = "comparison"
    feature_types = checked(luigi.ListParameter, "feature_types", ["opencv-sift", "orb"], feature_type_list,
                            """'["opencv-sift"]'""", description='feature types to compare, e.g. ["opencv-sift"]')
    sky_border_px = checked(luigi.FloatParameter, "sky_border_px", 3.0, at_least(0), "3",
                            description="near a sky border: within this many pixels")

    def evaluate_task(self, feature_type: str, semantic: bool) -> Evaluate:
        return self.clone(Evaluate, feature_type=feature_type, semantic=semantic)

    def requires(self):
        return {f"{ft}_{'semantic' if sem else 'baseline'}": self.evaluate_task(ft, sem)
                for ft in self.feature_types for sem in (False, True)}

    def dataset_inputs(self) -> list[Path]:
        return [self.dataset_reader().gt_dir]

    def build(self, out_dir: Path) -> dict:
        runs = {(ft, sem): run_dirs(self.evaluate_task(ft, sem)) for ft in self.feature_types for sem in (False, True)}
        index = compare_runs(self.dataset_root().name, runs, GroundTruth(self.dataset_reader()),
                             self.sky_border_px, out_dir)
        write_json(out_dir / COMPARISON_INDEX, {**index, "config_id": self.config_id()})
        return {"runs": len(index["runs"]),
                "near_sky_border_points": {f"{r['feature_type']}_{r['semantic']}": r["near_sky_border_points"]
                                           for r in index["runs"]}}


def run_dirs(evaluate: Evaluate) -> dict[str, Path]:
    """An Evaluate task's folder and those of the stages it reports on, by stage name."""
    dirs = {key: Path(task.output().path) for key, task in evaluate.requires().items()}
    return {**dirs, "evaluate": Path(evaluate.output().path)}


def pair_rows(feature_type: str, cols: dict[str, np.ndarray]) -> dict[str, list]:
    """The comparison's per-pair rows from a ConstrainedMatch pairs table: good matches and
    inliers of both sets, the change in good matches and both inlier ratios."""
    good_u, good_c = cols["good_unconstrained"].astype(float), cols["good_constrained"].astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        change = np.where(good_u > 0, 100 * (good_c - good_u) / good_u, np.nan)
        ratio_u = np.where(good_u > 0, cols["inliers_unconstrained"] / good_u, np.nan)
        ratio_c = np.where(good_c > 0, cols["inliers_constrained"] / good_c, np.nan)
    rows = {"feature_type": [feature_type] * len(good_u), "image1": cols["image1"].tolist(),
            "image2": cols["image2"].tolist(),
            "good_unconstrained": cols["good_unconstrained"], "good_constrained": cols["good_constrained"],
            "good_change_pct": change,
            "inliers_unconstrained": cols["inliers_unconstrained"], "inliers_constrained": cols["inliers_constrained"],
            "inlier_ratio_unconstrained": ratio_u, "inlier_ratio_constrained": ratio_c,
            "config_unconstrained": cols["config_unconstrained"].tolist(),
            "config_constrained": cols["config_constrained"].tolist()}
    return {key: list(value) for key, value in rows.items()}


def compare_runs(dataset: str, runs: dict[tuple[str, bool], dict[str, Path]], truth: GroundTruth,
                 k_px: float, out_dir: Path) -> dict:
    """Compare semantic runs with their baselines (`runs`: (feature type, semantic) -> the run's
    stage folders): tables, markdown and pictures into out_dir; returns the comparison's index."""
    figures_of, pairs_rows, matching, artefacts = [], {}, {}, {}
    for ft in dict.fromkeys(ft for ft, _ in runs):
        data = {}
        for sem in (False, True):
            figures, data[sem] = run_figures(runs[ft, sem], ft, sem, k_px, truth)
            figures["report"] = os.path.relpath(figures["report"], out_dir)
            figures_of.append(figures)
        # matching is shared by both runs (one ConstrainedMatch computes both kinds)
        cols = read_pairs(data[True]["match_dir"])
        matching[ft] = stage_record(data[True]["match_dir"])["summary"]
        for key, value in pair_rows(ft, cols).items():
            pairs_rows.setdefault(key, []).extend(value)
        chart = match_bar_chart(cols["good_unconstrained"], cols["good_constrained"],
                                f"{dataset}, {ft}: good matches per pair (change "
                                f"{_cell(matching[ft]['good_matches_change_pct'], '{:+.1f}')} %)")
        write_png(out_dir / "pictures" / f"matches_{ft}.png", chart)
        artefacts[f"matches_{ft}_png"] = f"pictures/matches_{ft}.png"
        common = [n for n in data[True]["cameras"].names if n in set(data[False]["cameras"].names)]
        if common:
            # the view where the baseline shows the most points near a sky border
            view = max(common, key=lambda n: (data[False]["near_per_view"].get(n, 0), -abs(
                common.index(n) - len(common) // 2)))
            panels = [(render_highlighted(data[sem], view),
                       (f"{'semantic' if sem else 'baseline'} {ft}: {int(data[sem]['near'].sum()):,} of "
                       f"{len(data[sem]['xyz']):,} near sky border")) for sem in (False, True)]
            write_png(out_dir / "pictures" / f"dense_{ft}.png", side_by_side(panels))
            artefacts[f"dense_{ft}_png"] = f"pictures/dense_{ft}.png"
    write_table(out_dir / "pairs.parquet", {k: (v if v and isinstance(v[0], str) else np.asarray(v))
                                            for k, v in pairs_rows.items()})
    write_table(out_dir / "runs.parquet", {k: [r[k] for r in figures_of] for k in figures_of[0]})
    (out_dir / "comparison.md").write_text(markdown(dataset, figures_of, matching, k_px))
    artefacts.update({"pairs_table": "pairs.parquet", "runs_table": "runs.parquet", "markdown": "comparison.md"})
    return {"dataset": dataset, "feature_types": list(matching), "sky_border_px": k_px,
            "matching": matching, "runs": figures_of, "artefacts": artefacts}


def read_comparison(comparison_dir: Path) -> dict:
    """A Comparison folder's index (paths relative to that folder)."""
    return read_json(Path(comparison_dir) / COMPARISON_INDEX)


def publish_comparison(comparison_dir: Path, destination: Path) -> None:
    """Copy a Comparison folder's comparison.json to destination, paths relative to there."""
    index = read_comparison(comparison_dir)
    rel = lambda p: os.path.relpath(Path(comparison_dir) / p, destination.parent)
    index["artefacts"] = {key: rel(path) for key, path in index["artefacts"].items()}
    for run in index["runs"]:
        run["report"] = rel(run["report"])
    write_json(destination, index)
