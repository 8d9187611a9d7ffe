"""Evaluate: what each stage achieved, measured against ground truth wherever the dataset has it.

The report's numbers are computed here or read from the stages' own tables; a metric that cannot
be computed (no ground truth) is None, never invented.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from luigi.util import inherits

from data.cameras import CameraSet
from data.classes import CLASS_NAMES, NUM_CLASSES, UNLABELED, colourise
from data.dataset import Dataset
from data.io import InputError, read_json, write_json, write_png
from data.ply import ply_rgb, ply_xyz
from scoring.segmentation import confusion_matrix, segmentation_scores
from scoring.clouds import confusion_near_truth, inside_box, nearest_distances, scores_at_taus
from scoring.truth import GroundTruth
from tasks import registry
from tasks.base import Stage, log, stage_record
from tasks.evaluate_segmentation import CONFUSION_PNG, score_against_labels, segmentation_report, write_confusion
from tasks.features import read_features
from tasks.geometry import geometry_summary, offset_colours, recess_table
from tasks.georef import no_georef
from tasks.ingest import IngestedImages
from tasks.label_transfer import LabelledClouds, LabelTransfer, TransferParams, visible_points
from tasks.match import keypoint_labels, read_matches, read_pairs
from tasks.mesh import MeshResult
from tasks.mvs import DenseResult
from tasks.pictures import matches_picture
from tasks.segment import SegmentedImages
from scoring.poses import pose_errors
from tasks.sfm import SparseModel, read_added_pairs

REPORT = "report.json"


def label_overlay(image: np.ndarray, labels: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """The photo with its labels blended on top in the contract's colours."""
    colours = colourise(labels).astype(np.float32)
    blended = (1 - alpha) * image.astype(np.float32) + alpha * colours
    return np.clip(blended, 0, 255).astype(np.uint8)


def render_points(points: np.ndarray, colours: np.ndarray, cameras: CameraSet, i: int,
                  splat_radius: int = 1, background=(32, 32, 32)) -> np.ndarray:
    """Render a point cloud from camera i with a z-buffer: the nearest point colours each pixel
    (of equal depths the later point, the later square offset), each point splatted over a small
    square. One pass per offset of the square, each over the points sorted far to near (the last
    written is the nearest), so memory follows the points, not the points times the square."""
    width, height = int(cameras.widths[i]), int(cameras.heights[i])
    uv, depth = cameras.project(i, points)
    r = splat_radius
    with np.errstate(invalid="ignore"):  # NaN fails every test
        keep = ((depth > 0) & (uv[:, 0] >= -r) & (uv[:, 0] < width + r)
                & (uv[:, 1] >= -r) & (uv[:, 1] < height + r))
    far_first = np.argsort(-depth[keep], kind="stable")
    cols = np.floor(uv[keep, 0]).astype(np.int32)[far_first]
    rows = np.floor(uv[keep, 1]).astype(np.int32)[far_first]
    depth, colours = depth[keep][far_first], colours[keep][far_first]
    nearest = np.full(height * width, np.inf)
    canvas = np.empty((height * width, 3), dtype=np.uint8)
    canvas[:] = background
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            row, col = rows + dy, cols + dx
            inside = np.flatnonzero((row >= 0) & (row < height) & (col >= 0) & (col < width))
            pixels = row[inside] * width + col[inside]
            offset_depth = np.full(height * width, np.inf)
            offset_depth[pixels] = depth[inside]
            offset_colour = np.zeros_like(canvas)
            offset_colour[pixels] = colours[inside]
            wins = np.isfinite(offset_depth) & (offset_depth <= nearest)
            nearest[wins] = offset_depth[wins]
            canvas[wins] = offset_colour[wins]
    return canvas.reshape(height, width, 3)


# --- the Luigi task -------------------------------------------------------------------------

OVERLAY_IMAGES = 4


OVERLAP_MIN = 0.1     # a pair overlaps when this share of the smaller view's surface is seen by both
OVERLAP_PARTNERS = 10  # each image's most overlapping partners, whose share kept a report gives


@dataclass
class PairOverlap:
    """How much of the surface each pair of cameras sees in common: `shared` (N, N) counts the
    ground-truth points both see (the diagonal: each camera's own), `names` the cameras."""
    names: list[str]
    shared: np.ndarray

    @property
    def share(self) -> np.ndarray:
        """(N, N) shared surface over what the camera that sees less sees (0 where one sees none)."""
        own = np.diag(self.shared)
        smaller = np.minimum(own[:, None], own[None, :])
        return np.where(smaller > 0, self.shared / np.maximum(smaller, 1), 0.0)

    def pairs(self, min_overlap: float = OVERLAP_MIN) -> set[tuple[str, str]]:
        """Pairs (sorted names) that truly overlap: a share of at least `min_overlap`."""
        i, j = np.nonzero(np.triu(self.share >= min_overlap, k=1))
        return {tuple(sorted((self.names[a], self.names[b]))) for a, b in zip(i, j)}

    def closest_kept(self, matched: set[tuple[str, str]], partners: int = OVERLAP_PARTNERS) -> float | None:
        """Share of each camera's `partners` most overlapping others (among those overlapping at
        all) that `matched` (sorted name pairs) holds, over all cameras."""
        share = self.share.copy()
        np.fill_diagonal(share, 0.0)
        found = total = 0
        for i, name in enumerate(self.names):
            order = np.argsort(-share[i], kind="stable")[:partners]
            for j in order[share[i, order] > 0]:
                total += 1
                found += tuple(sorted((name, self.names[j]))) in matched
        return found / total if total else None


def pair_overlap(points: np.ndarray, cameras: CameraSet, splat_radius: int = 2) -> PairOverlap:
    """The ground-truth surface points each pair of cameras sees; seen: LabelTransfer's z-buffer
    test (`visible_points`) at the cameras' own resolution, with a (2r+1)^2 splat wide enough to
    close the gaps between ground-truth points (6 cm apart: ~3 px at the built-in scene's 20 m),
    so that no surface behind shows through them. Each camera's view is kept as one bit a point
    (a survey's cameras times its points, in bits), each pair's count a popcount of their AND."""
    n = len(cameras)
    seen = np.zeros((n, (len(points) + 7) // 8), np.uint8)
    for i, ids, _ in visible_points(points, cameras, TransferParams(splat_radius=splat_radius), np.int32):
        mask = np.zeros(len(points), bool)
        mask[ids] = True
        seen[i] = np.packbits(mask)
    shared = np.zeros((n, n), np.int64)
    for i in range(n):
        shared[i, i:] = np.bitwise_count(seen[i] & seen[i:]).sum(axis=1, dtype=np.int64)
        shared[i:, i] = shared[i, i:]
    return PairOverlap(list(cameras.names), shared)


def similarity(transform):
    """x_truth = s R x + t as a function of (N, 3) points."""
    s, R, t = transform
    return lambda points: s * points @ np.asarray(R).T + np.asarray(t)


def sfm_block(images: IngestedImages, sparse: SparseModel, truth: GroundTruth) -> tuple[dict, object]:
    """SfM statistics, and pose errors after a robust similarity alignment onto gt/sparse; also
    returns that alignment (None without ground-truth cameras)."""
    block = {"images": len(images.names), "registered": len(sparse.cameras),
             "points3d": int(len(sparse.points_xyz)),
             "mean_reprojection_error": sparse.mean_reprojection_error,
             "rotation_error_deg_median": None, "position_error_median": None}
    if truth.cameras is None:
        return block, None
    errors = pose_errors(sparse.cameras, truth.cameras)
    transform = errors.pop("transform", None)
    block.update(errors)
    return block, similarity(transform) if transform is not None else None


def pairing_block(matching: dict, pairs: dict, added: dict, names: list[str], truth: GroundTruth) -> dict:
    """ConstrainedMatch's figures; the pairs SfM matched beyond them (`added`, its
    `read_added_pairs`) and the share of all pairs of `names` matched in the end; with
    ground-truth cameras and points, the pairs that truly overlap (`PairOverlap.pairs`) and the
    share of them matched, by either and by the pairing alone; also the share of each image's
    `OVERLAP_PARTNERS` most overlapping partners matched by either (what should be found first,
    even where nearly every pair overlaps)."""
    all_pairs = len(names) * (len(names) - 1) // 2
    block = {**matching, "pairs_added_by_sfm": len(added["image1"]),
             "pairs_matched": len(pairs["image1"]) + len(added["image1"]),
             "pairs_matched_share": (len(pairs["image1"]) + len(added["image1"])) / all_pairs if all_pairs else None,
             "pairs_overlapping": None, "overlapping_pairs_kept": None, "overlapping_pairs_kept_by_pairing": None,
             "closest_partners_count": OVERLAP_PARTNERS, "closest_partners_kept": None}
    if truth.cameras is None or truth.xyz is None:
        return block
    paired = {tuple(sorted(pair)) for pair in zip(pairs["image1"], pairs["image2"])}
    matched = paired | {tuple(sorted(pair)) for pair in zip(added["image1"], added["image2"])}
    known = [truth.cameras.names.index(n) for n in names if n in truth.cameras.names]
    if len(known) < 2:
        return block
    overlap = pair_overlap(truth.xyz, truth.cameras.subset(known))
    overlapping = overlap.pairs()
    block["pairs_overlapping"] = len(overlapping)
    block["overlapping_pairs_kept"] = len(overlapping & matched) / len(overlapping) if overlapping else None
    block["overlapping_pairs_kept_by_pairing"] = len(overlapping & paired) / len(overlapping) if overlapping else None
    block["closest_partners_kept"] = overlap.closest_kept(matched, OVERLAP_PARTNERS)
    return block


def mvs_block(dense_xyz: np.ndarray, mvs_stats: dict, truth: GroundTruth, to_truth) -> dict:
    """Dense cloud statistics and, with ground truth, accuracy / completeness / F-score: at the
    contract's tau (1 % of the object's size) and at every tau of `GroundTruth.taus` (`at_tau`).

    Accuracy is scored on the points inside the scene's box grown by tau (the ground truth's
    extent, as benchmarks crop to their evaluation volume); `outside_scene_box_pct` says how many
    were left out, and `sky_points_pct` counts those above the ground (ground beyond the box is
    real surface; anything else out there is sky or noise). `per_class` (labelled truth only):
    accuracy and completeness per ground-truth class at the contract's tau, so it shows which
    surfaces the cloud covers and where its wrong points sit."""
    block = {"dense_points": int(len(dense_xyz)),
             "removed_by_mask_pct": mvs_stats.get("removed_by_mask_pct"),
             "rejected_by_label": mvs_stats.get("rejected_by_label"),
             "accuracy": None, "completeness": None, "fscore": None, "tau": truth.tau,
             "object_size": truth.size, "at_tau": None, "per_class": None,
             "outside_scene_box_pct": None, "sky_points_pct": None}
    if to_truth is None or truth.xyz is None or not truth.tau:
        return block
    aligned = to_truth(dense_xyz)
    box = None
    if "bbox_min" in truth.scene:
        box = (truth.scene["bbox_min"], truth.scene["bbox_max"])
        inside = inside_box(aligned, *box, truth.tau)
        above_ground = aligned[:, 2] > truth.scene.get("ground_z", 0.0) + truth.tau
        block["outside_scene_box_pct"] = 100 * float(np.mean(~inside)) if len(aligned) else 0.0
        block["sky_points_pct"] = 100 * float(np.mean(~inside & above_ground)) if len(aligned) else 0.0
    taus = truth.taus()
    scores = scores_at_taus(aligned, truth.xyz, [tau for tau, _ in taus], box, truth.labels, truth.tau)
    at_contract_tau = next(score for score, (tau, _) in zip(scores, taus) if tau == truth.tau)
    block["per_class"] = at_contract_tau.pop("per_class", None)
    block["at_tau"] = [{**score, "basis": basis} for score, (_, basis) in zip(scores, taus)]
    block.update(at_contract_tau)
    return block


def nearest_truth(points: np.ndarray, truth: GroundTruth, to_truth) -> tuple[np.ndarray, np.ndarray] | None:
    """Each point's distance to its nearest labelled ground-truth point and that point's index,
    once per cloud for all its labellings (`scored_labels`); None where labels cannot be scored."""
    if to_truth is None or truth.labels is None or not truth.tau or not len(points) or not len(truth.xyz):
        return None
    return nearest_distances(to_truth(points), truth.xyz)


def scored_labels(nearest: tuple[np.ndarray, np.ndarray] | None, labels: np.ndarray, truth: GroundTruth) -> dict:
    """Labels of 3D points against the labelled ground truth (`nearest`: `nearest_truth` of those
    points; within tau): accuracy, and precision / recall / F1 per class with Segment's scorer;
    `border_accuracy` on the points whose nearest ground truth lies within tau of another class
    (`GroundTruth.borders`: where smoothing would carry labels across a border); None without truth."""
    scores = {"accuracy": None, "border_accuracy": None, "per_class": None}
    if nearest is not None:
        confusion = confusion_near_truth(labels, *nearest, truth.labels, truth.tau)
        if confusion is not None:
            at_borders = confusion_near_truth(labels, *nearest, truth.labels, truth.tau, truth.borders)
            scores = {"accuracy": float(np.trace(confusion) / confusion.sum()),
                      "border_accuracy": float(np.trace(at_borders) / at_borders.sum()) if at_borders is not None else None,
                      "per_class": segmentation_scores(confusion)["per_class"]}
    return scores


def transfer_block(nearest: tuple[np.ndarray, np.ndarray] | None, clouds: LabelledClouds, kind: str,
                   truth: GroundTruth, column: str = "label", summary_key: str | None = None) -> dict:
    """The counts that the stage which wrote `clouds` (LabelTransfer, LabelDiffusion) gave one
    cloud (`summary_key`, the kind by default), and its labels (`column` of the kind's table)
    scored (`scored_labels`, `nearest`: `nearest_truth` of the cloud)."""
    return {**stage_record(clouds.dir)["summary"][summary_key or kind],
            **scored_labels(nearest, clouds.column(kind, column), truth)}


def nearest_labels(nearest: tuple[np.ndarray, np.ndarray] | None, truth: GroundTruth) -> np.ndarray | None:
    """Each point's ground-truth label: its nearest labelled ground-truth point's, within tau
    (`nearest`: `nearest_truth`); 0 (not scored) farther away; None without labelled truth."""
    if nearest is None:
        return None
    distance, index = nearest
    return np.where(distance <= truth.tau, truth.labels[index], UNLABELED).astype(np.uint8)


def views_block(true_labels: np.ndarray | None, points: np.ndarray, cameras: CameraSet,
                label_map: Callable[[str], np.ndarray], params: TransferParams, progress=None) -> dict | None:
    """What the label maps alone allow on a cloud, seen through LabelTransfer's z-buffer: of the
    scored points (`true_labels` not 0) that some view sees with a label (`label_map(name)`), the
    share that no view labels right and the share that most views label wrong, overall and per
    true class; `progress(done, total, name)` after each camera that sees a point.

    A labelling that gives each of these points one of its views' labels (votes, any weighting of
    them) is right on at most `accuracy_ceiling` of them. Fused probabilities can be right where
    no view's label is only where the true class's summed probability beats every view's own top
    class, and diffusion only by a neighbour's label: of the 44,877 such points of the built-in
    scene with the shipped model, fusion labelled 2 right and diffusion 98. So an error that every
    view repeats shows here, apart from the errors that fusion makes."""
    if true_labels is None:
        return None
    seen = np.zeros(len(points), np.int32)
    right = np.zeros(len(points), np.int32)
    for i, ids, pixel in visible_points(points, cameras, params):
        label = label_map(cameras.names[i]).reshape(-1).take(pixel)
        labelled = (label != UNLABELED) & (label < NUM_CLASSES)   # as LabelTransfer reads a map
        seen[ids] += labelled      # a camera sees a point at one pixel: no id repeats
        right[ids] += labelled & (label == true_labels[ids])
        if progress:
            progress(i + 1, len(cameras), cameras.names[i])
    scored = (true_labels != UNLABELED) & (seen > 0)
    if not scored.any():
        return None
    none_right = (right == 0)[scored]
    truth = true_labels[scored]
    per_class = {CLASS_NAMES[c]: {"no_view_right_pct": 100 * float(none_right[truth == c].mean())}
                 for c in np.unique(truth)}
    return {"points": int(scored.sum()), "no_view_right_pct": 100 * float(none_right.mean()),
            "most_views_wrong_pct": 100 * float(np.mean(2 * right[scored] < seen[scored])),
            "accuracy_ceiling": 1 - float(none_right.mean()), "per_class": per_class}


def mesh_block(mesh: MeshResult, truth: GroundTruth, to_truth) -> dict:
    """LabeledMesh's counts, and its face labels scored, each face's centroid as a point."""
    vertices, triangles, face_labels = mesh.mesh()
    centroids = ply_xyz(vertices)[triangles].mean(axis=1) if len(triangles) else np.zeros((0, 3))
    scores = scored_labels(nearest_truth(centroids, truth, to_truth), face_labels, truth)
    return {**stage_record(mesh.dir)["summary"], "face_accuracy": scores["accuracy"],
            "face_border_accuracy": scores["border_accuracy"], "per_class": scores["per_class"]}


def rendered_block(dataset: Dataset, images: IngestedImages, segmentation: SegmentedImages,
                   mesh: MeshResult) -> dict | None:
    """The labelled mesh rendered back into every registered view against labels/: pixel accuracy
    where the mesh covers the image, beside the segmenter's own on the same pixels (None without
    labels/; maps that cannot be read are already named by the segmentation scores)."""
    if not dataset.has_labels:
        return None
    rendered = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    segmenter = np.zeros_like(rendered)
    covered = labelled = 0
    for name in images.names:
        try:
            truth = dataset.read_labels(name, images.original_size(name), images.size(name))
        except (InputError, OSError):
            continue
        seen = mesh.rendered_labels(name)
        if seen is None:  # not registered
            continue
        hit = (seen != UNLABELED) & (truth != UNLABELED)
        rendered += confusion_matrix(seen[hit], truth[hit])
        segmenter += confusion_matrix(segmentation.labels(name)[hit], truth[hit])
        covered, labelled = covered + int(hit.sum()), labelled + int((truth != UNLABELED).sum())
    if not covered:
        return None
    scores = segmentation_scores(rendered)
    return {"pixel_accuracy": scores["accuracy"], "segmenter_pixel_accuracy": segmentation_scores(segmenter)["accuracy"],
            "covered_pct": 100 * covered / labelled, "f1": scores["f1"], "per_class": scores["per_class"]}


def write_pictures(images: IngestedImages, segmentation: SegmentedImages, cameras: CameraSet,
                   dense: dict, mesh: MeshResult, out_dir: Path) -> dict:
    """Label overlays for a few images, the labelled dense cloud rendered from a camera, and the
    labelled mesh seen from it (its labels rendered back, over the photo)."""
    pictures = {}
    step = max(1, len(images.names) // OVERLAY_IMAGES)
    for name in images.names[::step][:OVERLAY_IMAGES]:
        path = out_dir / "pictures" / f"overlay_{name}.png"
        write_png(path, label_overlay(images.read(name), segmentation.labels(name)))
        pictures[f"overlay_{name}"] = path
    xyz = ply_xyz(dense)
    if len(cameras) and len(xyz):
        view = len(cameras) // 2
        for key, colours in (("dense_labels", colourise(dense["label"])), ("dense_rgb", ply_rgb(dense))):
            path = out_dir / "pictures" / f"render_{key}.png"
            write_png(path, render_points(xyz, colours, cameras, view))
            pictures[f"render_{key}"] = path
        name = cameras.names[view]
        path = out_dir / "pictures" / "render_mesh_labels.png"
        write_png(path, label_overlay(images.read(name), mesh.rendered_labels(name), alpha=0.7))  # registered
        pictures["render_mesh_labels"] = path
    return pictures


def write_geometry_pictures(final: LabelledClouds, cameras: CameraSet, xyz: np.ndarray, out_dir: Path) -> dict:
    """The dense cloud from the middle camera (as `render_dense_labels`) coloured by its labels
    before geometry, by its offset behind the walls and by its wall (`tasks.geometry.offset_colours`);
    none without cameras, points or walls."""
    if not len(cameras) or not len(xyz) or not geometry_summary(final).get("walls"):
        return {}
    pictures = {}
    colours = (colourise(final.column("dense", "label_diffused")), *offset_colours(final))
    for key, colours in zip(("render_dense_labels_before_geometry", "render_wall_offsets", "render_walls"), colours):
        path = out_dir / "pictures" / f"{key}.png"
        write_png(path, render_points(xyz, colours, cameras, len(cameras) // 2))
        pictures[key] = path
    return pictures


def write_matches_picture(images: IngestedImages, segmentation: SegmentedImages, match_dir: Path,
                          features_dir: Path, out_dir: Path) -> dict:
    """The matches picture (`tasks.pictures.matches_picture`) of the pair where the label
    constraint removes the most good matches (the most matches where it removes none); none when
    no pair has a match."""
    pairs = read_pairs(match_dir)
    if len(pairs["image1"]) == 0 or pairs["good_unconstrained"].max() == 0:
        return {}
    removed = pairs["good_unconstrained"] - pairs["good_constrained"]
    best = int(np.argmax(removed if removed.max() > 0 else pairs["good_unconstrained"]))
    pair = (str(pairs["image1"][best]), str(pairs["image2"][best]))
    keypoints = [read_features(features_dir, name)[0] for name in pair]
    picture = matches_picture(images.read(pair[0]), images.read(pair[1]), *keypoints,
                              read_matches(match_dir, "unconstrained", pair), read_matches(match_dir, "constrained", pair),
                              keypoint_labels(keypoints[0], segmentation.labels(pair[0])), pair)
    path = out_dir / "pictures" / "matches.png"
    write_png(path, picture)
    return {"matches_png": path}


@inherits(*registry.PIPELINE_STAGES)
class Evaluate(Stage):
    """report.json: every stage's figures, against ground truth wherever the dataset has it."""
    stage = "evaluate"
    reads_upstream_params = ("segmenter", "semantic")  # named in the report

    def requires(self):
        return {cls.stage: self.clone(cls) for cls in registry.PIPELINE_STAGES}

    def dataset_inputs(self) -> list[Path]:
        dataset = self.dataset_reader()
        return [dataset.labels_dir, dataset.gt_dir]

    def build(self, out_dir: Path) -> dict:
        started = time.perf_counter()
        dataset = self.dataset_reader()
        dirs = {key: self.input_dir(key) for key in self.requires()}
        images = IngestedImages(dirs["ingest"])
        segmentation = SegmentedImages(dirs["segment"])
        sparse = SparseModel(dirs["sfm"])
        transferred = LabelledClouds(dirs["transfer"])
        diffused = LabelledClouds(dirs["diffusion"])
        final = LabelledClouds(dirs["geometry"])
        mesh = MeshResult(dirs["mesh"])
        dense = final.cloud("dense")
        dense_xyz = ply_xyz(dense)
        warnings: list[str] = []
        truth = GroundTruth(dataset, warnings)

        confusion = score_against_labels(dataset, images, segmentation, warnings)
        for warning in warnings:
            log.warning("evaluate: %s", warning)
        if confusion is not None:
            write_confusion(confusion, out_dir / "pictures", title=f"{self.segmenter} on {dataset.name}")
        sfm, to_truth = sfm_block(images, sparse, truth)
        sfm.update({key: stage_record(dirs["sfm"])["summary"].get(key)
                    for key in ("pairs_added", "registered_before_adding", "init_min_tri_angle_deg", "mapper",
                                "left_out")})
        dense_nearest = nearest_truth(dense_xyz, truth, to_truth)  # one search for its three labellings
        with self.step("views' labels checked against the truth of the dense points") as progress:
            dense_views = views_block(nearest_labels(dense_nearest, truth), dense_xyz, sparse.cameras,
                                      segmentation.labels, self.clone(LabelTransfer).settings(), progress)
        report = {
            "dataset": dataset.name,
            "config_id": self.config_id(),
            "segmenter": self.segmenter,
            "semantic": self.semantic,
            "scene_size": truth.size,
            "segmentation": segmentation_report(confusion),
            "matching": pairing_block(stage_record(dirs["match"])["summary"], read_pairs(dirs["match"]),
                                      read_added_pairs(dirs["sfm"]), images.names, truth),
            "sfm": sfm,
            "georef": stage_record(dirs["sfm"])["summary"].get("georef") or no_georef(),
            "mvs": mvs_block(dense_xyz, DenseResult(dirs["mvs"]).stats(), truth, to_truth),
            "label_transfer": {
                "sparse": transfer_block(nearest_truth(sparse.points_xyz, truth, to_truth), transferred, "sparse",
                                         truth),
                "dense": transfer_block(dense_nearest, final, "dense", truth),
                "dense_before_geometry": transfer_block(dense_nearest, diffused, "dense", truth),
                "dense_fused": transfer_block(dense_nearest, transferred, "dense", truth),
                "dense_votes": transfer_block(dense_nearest, transferred, "dense", truth, "label_votes", "dense_votes"),
                "dense_views": dense_views},
            "geometry": {**geometry_summary(final), "recess": recess_table(final)},
            "mesh": mesh_block(mesh, truth, to_truth),
            "rendered_labels": rendered_block(dataset, images, segmentation, mesh),
            "timings_s": {key: stage_record(path)["seconds"] for key, path in dirs.items()},
            "warnings": warnings,
        }
        artefacts = {key: dirs[cls.stage] / inner for cls in registry.PIPELINE_STAGES
                     for key, inner in cls.publishes.items()}
        artefacts.update(write_pictures(images, segmentation, sparse.cameras, dense, mesh, out_dir))
        artefacts.update(write_geometry_pictures(final, sparse.cameras, dense_xyz, out_dir))
        artefacts.update(write_matches_picture(images, segmentation, dirs["match"], dirs["features"], out_dir))
        if confusion is not None:
            artefacts["confusion_png"] = out_dir / "pictures" / CONFUSION_PNG
        report["artefacts"] = {key: os.path.relpath(path, out_dir) for key, path in artefacts.items()}
        report["timings_s"]["evaluate"] = time.perf_counter() - started
        write_json(out_dir / REPORT, report)
        return {"report": REPORT}


def read_report(evaluate_dir: Path) -> dict:
    """An Evaluate folder's report (artefact paths relative to that folder)."""
    return read_json(Path(evaluate_dir) / REPORT)


def publish_report(evaluate_dir: Path, destination: Path, dataset_root: Path, config_id: str,
                   more_artefacts: dict[str, Path], page_id: str) -> None:
    """Copy an Evaluate folder's report.json to destination, its paths made relative to there,
    with the dataset's absolute path (the folder's contents, not its place, identify the run), the
    id of the run's last stage and of the page beside it, and the artefacts of stages after
    Evaluate (absolute paths)."""
    report = read_report(evaluate_dir)
    report["dataset_path"] = str(dataset_root)
    report["config_id"], report["page_id"] = config_id, page_id
    artefacts = {key: Path(evaluate_dir) / path for key, path in report["artefacts"].items()}
    report["artefacts"] = {key: os.path.relpath(path, destination.parent)
                           for key, path in {**artefacts, **more_artefacts}.items()}
    write_json(destination, report)
