"""Scoring a Segment stage against a dataset's labels/: for Evaluate's report and EvaluateSegmentation.

The metrics themselves are `scoring.segmentation`'s; this module reads the folders and writes the
confusion matrix beside the report.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from data.classes import CLASS_NAMES, NUM_CLASSES
from data.dataset import Dataset
from data.io import InputError, write_json, write_table
from scoring.segmentation import confusion_matrix, save_confusion_png, segmentation_scores
from tasks.ingest import IngestedImages
from tasks.segment import SegmentedImages

log = logging.getLogger("semantic_photogrammetry")


# --- scoring a Segment stage ------------------------------------------------------------------

def score_against_labels(dataset: Dataset, images: IngestedImages, segmentation: SegmentedImages,
                         warnings: list[str] | None = None) -> np.ndarray | None:
    """Confusion matrix of a Segment stage's label maps against the dataset's labels/ (at the
    working resolution), over the images whose label map is there and sound; None when none is.
    Each map left out is named in `warnings`: ground truth used only for scoring never stops a run."""
    if not dataset.has_labels:
        return None
    warnings = [] if warnings is None else warnings
    confusion, scored = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64), 0
    missing = [n for n in images.names if not dataset.label_path(n).is_file()]
    if missing:
        warnings.append(f"{len(missing)} of {len(images.names)} images have no label map in {dataset.labels_dir} "
                        f"(e.g. {missing[0]}); segmentation is scored on the others")
    for name in images.names:
        if name in missing:
            continue
        try:
            truth = dataset.read_labels(name, images.original_size(name), images.size(name))
        except InputError as err:
            warnings.append(f"{err}; left out of the segmentation scores")
            continue
        confusion += confusion_matrix(segmentation.labels(name), truth)
        scored += 1
    return confusion if scored else None


def segmentation_report(confusion: np.ndarray | None) -> dict:
    """The report's "segmentation" block: scores, or None for each where there is no truth."""
    if confusion is None:
        return {"accuracy": None, "precision": None, "recall": None, "f1": None, "per_class": None}
    return {**segmentation_scores(confusion), "confusion": confusion.tolist()}


CONFUSION_TABLE, CONFUSION_PNG = "confusion.parquet", "confusion.png"


def write_confusion(confusion: np.ndarray, out_dir: Path, title: str = "") -> None:
    """The confusion matrix as Parquet (one row per true class) and as a picture."""
    columns = {"truth": list(CLASS_NAMES)}
    columns.update({f"pred_{name}": confusion[:, i] for i, name in enumerate(CLASS_NAMES)})
    write_table(out_dir / CONFUSION_TABLE, columns)
    save_confusion_png(confusion, out_dir / CONFUSION_PNG, title=title)


def publish_segmentation_report(dataset: Dataset, images: IngestedImages, segment_dir: Path, segmenter: str,
                                index_id: str, destination: Path) -> None:
    """Score a Segment folder against the dataset's labels/ and write segmentation_report.json at
    destination, with the confusion matrix beside it (one scores folder per Segment folder)."""
    warnings: list[str] = []
    segmentation = SegmentedImages(segment_dir)
    confusion = score_against_labels(dataset, images, segmentation, warnings)
    if confusion is None:
        raise InputError(f"dataset {dataset.root} has no usable label map in {dataset.labels_dir} to score a "
                         f"segmenter{': ' + warnings[-1] if warnings else ''}")
    for warning in warnings:
        log.warning("EvaluateSegmentation: %s", warning)
    scores_dir = f"scores-{segment_dir.name}"
    write_confusion(confusion, destination.parent / scores_dir, title=f"{segmenter} on {dataset.name}")
    write_json(destination, {"dataset": dataset.name, "dataset_path": str(dataset.root), "segmenter": segmenter,
                             "config_id": index_id, "segment": segment_dir.name,
                             "images": len(images.names), "segmentation": segmentation_report(confusion),
                             "warnings": warnings,
                             "artefacts": {"confusion_png": f"{scores_dir}/{CONFUSION_PNG}",
                                           "confusion_table": f"{scores_dir}/{CONFUSION_TABLE}",
                                           "labels_dir": os.path.relpath(segmentation.labels_dir, destination.parent)}})
