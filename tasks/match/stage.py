"""ConstrainedMatch, the Luigi task, and the readers of its folder: the good matches of both
kinds (`read_matches`), the per-pair table (`read_pairs`), the verified databases
(`database_path`) and the report's matching block (`matching_summary`)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import luigi
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from luigi.util import inherits

from data.classes import class_ids
from data.io import InputError, read_columns, read_table, write_table
from tasks.base import Stage, log
from tasks.params import ParameterError, at_least, checked, fraction, known_classes, shared_parameter
from tasks.features import SIFT_METHODS, Features, read_features
from tasks.georef import read_inputs
from tasks.ingest import Ingest, IngestedImages
from tasks.match.matching import (MATCH_KINDS, MATCHER_CHOICES, RATIO_SCOPES, ignoring, keypoint_labels, match_all,
                                  resolved_matcher)
from tasks.match.verification import match_keys, verify_matches, verify_subset
from tasks.pairing import (PAIRING_MODES, SEQUENTIAL_WINDOW, PairingParams, located, resolved_mode, select_pairs,
                           spatial_problem)
from tasks.segment import Segment, SegmentedImages

MATCHES_SCHEMA = pa.schema([("image1", pa.string()), ("image2", pa.string()),
                            ("idx1", pa.int32()), ("idx2", pa.int32())])


def matches_table(matches: Mapping[tuple[str, str], np.ndarray]) -> dict:
    """All matches of one kind as rows (image1, image2, idx1, idx2)."""
    pairs = list(matches)
    counts = [len(matches[p]) for p in pairs]
    stacked = np.concatenate([matches[p] for p in pairs]) if pairs else np.zeros((0, 2), np.int32)
    return {"image1": np.repeat([a for a, _ in pairs], counts).tolist(),
            "image2": np.repeat([b for _, b in pairs], counts).tolist(),
            "idx1": stacked[:, 0], "idx2": stacked[:, 1]}


def within(subset: Mapping[tuple[str, str], np.ndarray], superset: Mapping[tuple[str, str], np.ndarray]) -> bool:
    """Whether every match of `subset` is a match of the same pair in `superset`."""
    for pair, matches in subset.items():
        if len(matches) and not np.isin(match_keys(matches), match_keys(superset.get(pair, np.zeros((0, 2))))).all():
            return False
    return True


def matches_path(match_dir: Path, kind: str) -> Path:
    return Path(match_dir) / f"matches_{kind}.parquet"


def read_matches(match_dir: Path, kind: str, pair: tuple[str, str]) -> np.ndarray:
    """The good matches (ratio test) of one kind and one pair, as (M, 2) keypoint indices."""
    table = read_table(matches_path(match_dir, kind))
    rows = table.filter(pc.and_(pc.equal(table["image1"], pair[0]), pc.equal(table["image2"], pair[1])))
    return np.stack([rows.column("idx1").to_numpy(), rows.column("idx2").to_numpy()], axis=1).astype(np.int64)


def pair_table(verified: Mapping[str, dict]) -> dict:
    """Per pair: good matches (ratio test) and verified inliers, constrained and unconstrained."""
    base = verified["unconstrained"]
    table = {"image1": base["image1"], "image2": base["image2"]}
    for kind in MATCH_KINDS:
        table[f"good_{kind}"] = np.asarray(verified[kind]["matches"], np.int64)
        table[f"inliers_{kind}"] = np.asarray(verified[kind]["inliers"], np.int64)
        table[f"config_{kind}"] = verified[kind]["config"]
    return table


def matching_summary(pairs: dict, n_images: int) -> dict:
    """The report's "matching" block: the pairs matched and their share of all pairs, totals over
    pairs, inlier ratio = inliers / good matches, and the inlier ratios over the pairs whose two
    sets got the same two-view model."""
    every_pair = n_images * (n_images - 1) // 2
    summary = {"pairs": len(pairs["image1"]), "pairs_share": len(pairs["image1"]) / every_pair if every_pair else None}
    for kind in MATCH_KINDS:
        good, inliers = int(pairs[f"good_{kind}"].sum()), int(pairs[f"inliers_{kind}"].sum())
        summary[f"good_matches_{kind}"] = good
        summary[f"inlier_ratio_{kind}"] = inliers / good if good else None
        summary[f"inliers_{kind}"] = inliers
    unconstrained = summary["good_matches_unconstrained"]
    summary["good_matches_change_pct"] = (
        100 * (summary["good_matches_constrained"] - unconstrained) / unconstrained if unconstrained else None)
    # COLMAP keeps the inliers of the two-view model it selects (essential, fundamental or, for a
    # scene it judges planar, homography); where the two sets of a pair get different models,
    # their inlier ratios compare models, not matches
    same = np.asarray(pairs["config_constrained"]) == np.asarray(pairs["config_unconstrained"])
    summary["pairs_model_changed"] = int((~same).sum())
    for kind in MATCH_KINDS:
        good = int(np.asarray(pairs[f"good_{kind}"])[same].sum())
        inliers = int(np.asarray(pairs[f"inliers_{kind}"])[same].sum())
        summary[f"inlier_ratio_same_model_{kind}"] = inliers / good if good else None
    return summary


PAIRS_TABLE = "pairs.parquet"


def database_path(match_dir: Path, kind: str) -> Path:
    """The verified COLMAP database of one match set, ready for mapping."""
    return Path(match_dir) / f"database_{kind}.db"


def matching_inputs(features_dir: Path, segment_dir: Path, names: list[str]):
    """What matching reads of Features and Segment: {name: keypoints}, {name: descriptors} and
    {name: the label under each keypoint}."""
    segmentation = SegmentedImages(segment_dir)
    keypoints, descriptors = {}, {}
    for name in names:
        keypoints[name], descriptors[name] = read_features(features_dir, name)
    labels = {n: keypoint_labels(keypoints[n], segmentation.labels(n)) for n in names}
    return keypoints, descriptors, labels


def read_pairs(match_dir: Path) -> dict[str, np.ndarray]:
    """A ConstrainedMatch folder's per-pair table as numpy columns (`pair_table`'s)."""
    return read_columns(Path(match_dir) / PAIRS_TABLE)


@inherits(Features, Segment)
class ConstrainedMatch(Stage):
    """Tie points between features under the same label, and unconstrained ones for comparison;
    both geometrically verified into COLMAP databases."""
    stage = "match"
    publishes = {"pairs_table": PAIRS_TABLE}
    reads_upstream_params = ("feature_type",)  # COLMAP's matcher takes SIFT only
    ratio_threshold = shared_parameter(luigi.FloatParameter, "ratio_threshold", check=fraction,
                                       example="0.65", description="Lowe ratio test threshold")
    pairing = shared_parameter(luigi.ChoiceParameter, "pairing", choices=PAIRING_MODES, example="auto",
                               description="image pairs: all, a sliding window, the most similar images, the "
                                           "window and the most similar (photos in walking order), the nearest "
                                           "by GPS and the most similar, or all up to a set size and beyond it "
                                           "the nearest and most similar (the most similar alone without GPS)")
    pairing_window = checked(luigi.IntParameter, "pairing_window", SEQUENTIAL_WINDOW, at_least(1), "10",
                             description="neighbours per image for sequential pairing")
    pairing_neighbours = checked(luigi.IntParameter, "pairing_neighbours", PairingParams.neighbours, at_least(1),
                                 "5", description="most similar images paired with each image in retrieval pairing")
    pairing_spatial_neighbours = checked(luigi.IntParameter, "pairing_spatial_neighbours",
                                         PairingParams.spatial_neighbours, at_least(1), "10",
                                         description="nearest images by position paired with each image in "
                                                     "spatial pairing")
    matcher = checked(luigi.ChoiceParameter, "matcher", "auto", choices=MATCHER_CHOICES, example="exact",
                      description="auto: colmap for SIFT with --ratio-scope all, else exact; exact: brute-force "
                                  "nearest neighbours; colmap: COLMAP's own CPU SIFT matcher (its index search, as "
                                  "plain COLMAP matches; SIFT and --ratio-scope all only)")
    ratio_scope = checked(luigi.ChoiceParameter, "ratio_scope", "all", choices=RATIO_SCOPES, example="all",
                                        description="constrained matching's ratio test among all keypoints (the "
                                                    "label only removes matches) or among same-label ones")
    unmatched_classes = checked(luigi.ListParameter, "unmatched_classes", ("sky",), known_classes, '["sky"]',
                                description="classes whose keypoints constrained matching and retrieval leave "
                                            "out (the sky is at infinity: its features match every photo facing "
                                            "the same way)")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.matcher == "colmap" and (self.ratio_scope != "all" or self.feature_type not in SIFT_METHODS):
            raise ParameterError(f"--matcher colmap with --feature-type {self.feature_type} --ratio-scope "
                                 f"{self.ratio_scope}: COLMAP's matcher takes SIFT features and the ratio test among "
                                 f"all keypoints (e.g. --matcher colmap --feature-type {SIFT_METHODS[0]} --ratio-scope "
                                 f"all; CompareSemantics: --feature-types '[\"{SIFT_METHODS[0]}\"]')")

    def requires(self):
        return {"ingest": self.clone(Ingest), "features": self.clone(Features), "segment": self.clone(Segment)}

    def match(self, descriptors, pairs, labels=None, progress=None,
              scratch_dir: Path | None = None) -> dict[str, dict[tuple[str, str], np.ndarray]]:
        """`match_all` with this task's matching parameters (SfM's add-back matches with them too)."""
        if labels is not None:
            labels = ignoring(labels, class_ids(self.unmatched_classes))
        return match_all(descriptors, pairs, self.ratio_threshold, labels, ratio_scope=self.ratio_scope,
                         matcher=self.resolved_matcher(), progress=progress, scratch_dir=scratch_dir)

    def resolved_matcher(self) -> str:
        return resolved_matcher(self.matcher, self.feature_type, self.ratio_scope)

    def settings(self) -> PairingParams | None:
        """How "auto", retrieval and spatial pairing choose pairs (nothing that exhaustive or
        sequential pairing reads)."""
        if "retrieval" in self.pairing or self.pairing in ("spatial", "auto"):
            return PairingParams(neighbours=self.pairing_neighbours,
                                 spatial_neighbours=self.pairing_spatial_neighbours)
        return None

    def reads_positions(self) -> bool:
        """Whether the pairing may pair by the photos' positions: spatial, or auto above the
        exhaustive set size."""
        return self.pairing == "spatial" or (
            self.pairing == "auto" and len(self.dataset_reader().photo_inputs()) > PairingParams.exhaustive_max)

    def dataset_inputs(self) -> list[Path]:
        """geo.txt where the pairing may read positions (EXIF GPS comes with the photos, in Ingest's id)."""
        return [self.dataset_reader().geo_path] if self.reads_positions() else []

    def positions(self, names: list[str]) -> dict[str, np.ndarray]:
        """The photos' positions in metres (EXIF GPS or geo.txt, `tasks.georef.read_inputs`) where
        the pairing may read them; InputError for --pairing spatial where no two photos have one."""
        if not self.reads_positions():
            return {}
        known = set(names)
        positions = located({n: xyz for n, xyz in read_inputs(self.dataset_reader()).gps.items() if n in known})
        problem = spatial_problem(len(positions), f"of the {len(names)}") if self.pairing == "spatial" else None
        if problem:
            raise InputError(problem)
        return positions

    def build(self, out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        names = images.names
        keypoints, descriptors, labels = matching_inputs(self.input_dir("features"), self.input_dir("segment"), names)
        positions = self.positions(names)
        mode = resolved_mode(self.pairing, len(names), self.settings(), len(positions))
        if mode == "spatial":
            log.info("match: pairing %d images by position (%d of them located, %d nearest each) and by retrieval",
                     len(names), len(positions), self.pairing_spatial_neighbours)
        if "retrieval" in mode or mode == "spatial":
            log.info("match: pairing %d images by retrieval (%d most similar each, class by class)", len(names),
                     self.pairing_neighbours)
        pairs = select_pairs(names, mode, self.pairing_window, descriptors, self.settings(),
                             ignoring(labels, class_ids(self.unmatched_classes)), positions)
        image_rows = [{"name": n, "width": images.size(n)[0], "height": images.size(n)[1],
                       "file": images.path(n).name} for n in names]
        log.info("match: constrained and unconstrained matching of %d pairs (%s matcher)", len(pairs),
                 self.resolved_matcher())
        with self.step("pairs matched") as progress:
            matches = self.match(descriptors, pairs, labels, progress, scratch_dir=out_dir)
        for kind in MATCH_KINDS:
            write_table(matches_path(out_dir, kind), matches_table(matches[kind]), MATCHES_SCHEMA)
        verified, verified_apart = {}, None
        with self.step("pairs verified, unconstrained matches") as progress:
            verified["unconstrained"] = verify_matches(database_path(out_dir, "unconstrained"), image_rows, keypoints,
                                                       matches["unconstrained"], images.intrinsics, progress=progress)
        with self.step("pairs verified, constrained matches") as progress:
            if self.ratio_scope == "all" and within(matches["constrained"], matches["unconstrained"]):
                verified["constrained"], verified_apart = verify_subset(
                    database_path(out_dir, "constrained"), image_rows, keypoints, matches["constrained"],
                    database_path(out_dir, "unconstrained"), images.intrinsics, progress=progress)
                log.info("match: %d pairs' constrained matches verified on their own, the others' kept the "
                         "unconstrained set's model", verified_apart)
            else:
                verified["constrained"] = verify_matches(database_path(out_dir, "constrained"), image_rows, keypoints,
                                                         matches["constrained"], images.intrinsics, progress=progress)
        rows = pair_table(verified)
        write_table(out_dir / PAIRS_TABLE, rows)
        return {"pairing": mode, "located_images": len(positions), "matcher": self.resolved_matcher(),
                "constrained_pairs_verified_apart": verified_apart, **matching_summary(rows, len(names))}
