"""Scoring label maps against ground truth: confusion matrix, pixel scores, a picture of the matrix.

Pure functions of arrays, shared by the pipeline's Evaluate and EvaluateSegmentation
(`tasks.evaluate_segmentation`) and by training (`training.train_segmenter`).
"""
from __future__ import annotations

from typing import Iterable, Sequence

import cv2
import numpy as np

from data.classes import CLASS_NAMES, NUM_CLASSES, SCORED_CLASSES, UNLABELED
from data.io import write_png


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
