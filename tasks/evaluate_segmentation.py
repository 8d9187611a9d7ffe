"""Scoring label maps against ground truth: confusion matrix, pixel scores, a picture of the matrix.

Used by the pipeline's Evaluate (the report's "segmentation" block) and by EvaluateSegmentation.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import logging

import cv2
import numpy as np

from data.classes import CLASS_NAMES, NUM_CLASSES, SCORED_CLASSES, UNLABELED
from data.dataset import Dataset
from data.io import InputError, write_json, write_png, write_table
from tasks.ingest import IngestedImages
from tasks.segment import SegmentedImages

log = logging.getLogger("semantic_photogrammetry")


def confusion_matrix(pred: np.ndarray, truth: np.ndarray, num_classes: int = NUM_CLASSES,
                     ignore: Iterable[int] = (UNLABELED,)) -> np.ndarray:
    """(C, C) int64 pixel counts, rows = truth class, columns = predicted class.

    Pixels whose truth is in `ignore` are skipped (by default "unlabeled": no ground truth there).
    A prediction of an ignored class on a labelled pixel is counted (in its column): it is a miss.
    """
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.shape != truth.shape:
        raise ValueError(f"prediction {pred.shape} and truth {truth.shape} differ in shape")
    pred = pred.reshape(-1).astype(np.int64)
    truth = truth.reshape(-1).astype(np.int64)
    ignore = np.asarray(list(ignore), dtype=np.int64)
    if ignore.size:
        keep = ~np.isin(truth, ignore)
        pred, truth = pred[keep], truth[keep]
    for what, values in (("truth", truth), ("prediction", pred)):
        bad = (values < 0) | (values >= num_classes)
        if bad.any():
            raise ValueError(f"{what} holds class ids {sorted(set(np.unique(values[bad]).tolist()))[:10]} "
                             f"outside 0..{num_classes - 1}")
    counts = np.bincount(truth * num_classes + pred, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes).astype(np.int64)


def _ratio(num: float, den: float) -> float | None:
    return float(num) / float(den) if den > 0 else None


def segmentation_scores(confusion: np.ndarray, classes: Sequence[int] = SCORED_CLASSES) -> dict:
    """Pixel scores from a confusion matrix (rows = truth, columns = prediction).

    - "accuracy": correctly labelled pixels / pixels whose truth is one of `classes`.
    - "per_class": for each class in `classes`, by name: "precision" (tp / pixels predicted as it),
      "recall" (tp / its truth pixels), "f1" (2 tp / (truth + predicted pixels)), "iou"
      (tp / union) and "support" (its truth pixels). Undefined ratios (0 / 0) are None.
      A class that is in the truth but never predicted has recall 0, precision None and f1 0; one
      predicted but absent from the truth has precision 0, recall None and f1 0.
    - "precision", "recall", "f1": macro averages over the classes of `classes` that are present
      in the truth or in the prediction (listed as "macro_classes"); within the average an
      undefined precision or recall of such a class counts as 0 (like scikit-learn's
      zero_division=0). Classes absent from both are left out. None when no class is present.
    Every value is a float, an int or None, never NaN.
    """
    m = np.asarray(confusion, dtype=np.int64)
    classes = [int(c) for c in classes]
    truth_total = m.sum(axis=1)
    predicted_total = m.sum(axis=0)  # ignored truth was never counted into the matrix
    per_class: dict[str, dict] = {}
    macro_p, macro_r, macro_f, present = [], [], [], []
    for c in classes:
        tp, support, predicted = int(m[c, c]), int(truth_total[c]), int(predicted_total[c])
        precision = _ratio(tp, predicted)
        recall = _ratio(tp, support)
        per_class[CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c)] = {
            "precision": precision,
            "recall": recall,
            "f1": _ratio(2 * tp, support + predicted),
            "iou": _ratio(tp, support + predicted - tp),
            "support": support,
        }
        if support + predicted > 0:
            present.append(CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c))
            macro_p.append(precision or 0.0)
            macro_r.append(recall or 0.0)
            macro_f.append(2 * tp / (support + predicted))
    total = int(truth_total[classes].sum())
    correct = int(sum(m[c, c] for c in classes))
    mean = (lambda values: float(np.mean(values)) if values else None)
    return {
        "accuracy": _ratio(correct, total),
        "precision": mean(macro_p),
        "recall": mean(macro_r),
        "f1": mean(macro_f),
        "pixels": total,
        "macro_classes": present,
        "per_class": per_class,
    }


def save_confusion_png(confusion: np.ndarray, path, classes: Sequence[int] = SCORED_CLASSES,
                       title: str = "") -> None:
    """A heat map of the row-normalised confusion matrix (rows = truth, columns = prediction).

    Rows are `classes`; columns are `classes` plus any other class that was predicted on them
    (e.g. "unlabeled"). Each cell shows the fraction of the row's truth pixels; each row name
    carries its pixel count.
    """
    m = np.asarray(confusion, dtype=np.int64)
    rows = [int(c) for c in classes]
    extra = [c for c in range(m.shape[1]) if c not in rows and m[rows, c].sum() > 0]
    cols = extra + rows
    sub = m[np.ix_(rows, cols)].astype(np.float64)
    support = sub.sum(axis=1, keepdims=True)
    frac = np.divide(sub, support, out=np.zeros_like(sub), where=support > 0)
    name = (lambda c: CLASS_NAMES[c] if c < len(CLASS_NAMES) else str(c))

    cell, font, scale = 64, cv2.FONT_HERSHEY_SIMPLEX, 0.45
    row_labels = [f"{name(c)} ({_short_count(int(support[i, 0]))})" for i, c in enumerate(rows)]
    left = 12 + max(cv2.getTextSize(t, font, scale, 1)[0][0] for t in row_labels)
    top = 16 + max(cv2.getTextSize(name(c), font, scale, 1)[0][0] for c in cols) + 30
    width, height = left + cell * len(cols) + 10, top + cell * len(rows) + 34
    image = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(image, title or "truth (rows) vs prediction (columns), fraction of each row", (8, 20),
                font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    # Column names, written sideways: draw on a strip, rotate it, paste it.
    strip = np.full((cell * len(cols), top - 30, 3), 255, np.uint8)
    for j, c in enumerate(cols):
        (tw, th), _ = cv2.getTextSize(name(c), font, scale, 1)
        cv2.putText(strip, name(c), (strip.shape[1] - tw - 6, j * cell + (cell + th) // 2), font, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    strip = np.ascontiguousarray(np.rot90(strip, 1))  # text reads bottom to top
    image[30:top, left:left + strip.shape[1]] = strip
    for i, label in enumerate(row_labels):
        (tw, th), _ = cv2.getTextSize(label, font, scale, 1)
        cv2.putText(image, label, (left - tw - 6, top + i * cell + (cell + th) // 2), font, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for i in range(len(rows)):
        for j in range(len(cols)):
            value = frac[i, j]
            shade = int(round(255 * (1 - value)))
            colour = (shade, shade, 255) if rows[i] == cols[j] else (255, shade, shade)  # RGB
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(image, (x0, y0), (x0 + cell - 1, y0 + cell - 1), colour, -1)
            cv2.rectangle(image, (x0, y0), (x0 + cell - 1, y0 + cell - 1), (200, 200, 200), 1)
            text = "-" if support[i, 0] == 0 else f"{value:.2f}"
            (tw, th), _ = cv2.getTextSize(text, font, scale, 1)
            ink = (255, 255, 255) if value > 0.6 else (0, 0, 0)
            cv2.putText(image, text, (x0 + (cell - tw) // 2, y0 + (cell + th) // 2), font, scale, ink, 1,
                        cv2.LINE_AA)
    accuracy = segmentation_scores(m, rows)["accuracy"]
    footer = f"pixel accuracy {accuracy:.3f}" if accuracy is not None else "no labelled pixels"
    cv2.putText(image, footer, (8, height - 12), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    write_png(path, image)


def _short_count(n: int) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.1f}{unit}"
    return str(n)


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


def write_confusion(confusion: np.ndarray, out_dir: Path, title: str = "") -> None:
    """The confusion matrix as Parquet (one row per true class) and as a picture."""
    columns = {"truth": list(CLASS_NAMES)}
    columns.update({f"pred_{name}": confusion[:, i] for i, name in enumerate(CLASS_NAMES)})
    write_table(out_dir / "confusion.parquet", columns)
    save_confusion_png(confusion, out_dir / "confusion.png", title=title)


def publish_segmentation_report(dataset: Dataset, images: IngestedImages, segment_dir: Path, segmenter: str,
                                index_id: str, destination: Path) -> None:
    """Score a Segment folder against the dataset's labels/ and write segmentation_report.json at
    destination, with the confusion matrix beside it (one scores folder per Segment folder)."""
    warnings: list[str] = []
    confusion = score_against_labels(dataset, images, SegmentedImages(segment_dir), warnings)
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
                             "artefacts": {"confusion_png": f"{scores_dir}/confusion.png",
                                           "confusion_table": f"{scores_dir}/confusion.parquet",
                                           "labels_dir": f"{segment_dir.name}/labels"}})
