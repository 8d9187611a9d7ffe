"""Mask: the pixels left out of dense matching, from each image's labels.

Sky has no depth and moving or thin things (people, cars, foliage) give unreliable stereo, so the
configured classes are masked, optionally dilated to swallow the mixed pixels on their borders.
`--semantic false` writes empty masks: the no-semantics baseline masks nothing.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import luigi
import numpy as np
import pyarrow as pa
from luigi.util import inherits

from data.classes import class_ids
from data.io import read_mask, write_png, write_table
from tasks.base import Stage
from tasks.params import at_least, known_classes, semantic_parameter, shared_parameter
from tasks.segment import Segment, SegmentedImages

MASKS_DIR, MASKS_TABLE = "masks", "masks.parquet"
MASKS_SCHEMA = pa.schema([("name", pa.string()), ("masked_fraction", pa.float32())])


def class_mask(labels: np.ndarray, masked_ids, dilation_px: int = 0) -> np.ndarray:
    """True where the label is one of masked_ids, grown by dilation_px pixels (a disc)."""
    mask = np.isin(labels, np.asarray(list(masked_ids), dtype=labels.dtype))
    if dilation_px > 0 and mask.any():
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilation_px + 1, 2 * dilation_px + 1))
        mask = cv2.dilate(mask.astype(np.uint8), disc) > 0
    return mask


def write_masks(names: list[str], labels_of, masked_ids, dilation_px: int, out_dir: Path) -> dict:
    """Write masks/<name>.png (255 = excluded) from each image's label map (`labels_of(name)`) and
    return the masks table's columns."""
    rows = {"name": [], "masked_fraction": []}
    for name in names:
        mask = class_mask(labels_of(name), masked_ids, dilation_px)
        write_png(out_dir / MASKS_DIR / f"{name}.png", mask.astype(np.uint8) * 255)
        rows["name"].append(name)
        rows["masked_fraction"].append(float(mask.mean()))
    return rows


class MaskSet:
    """Read access to a Mask folder: one bool mask per image (True = left out of dense matching)."""

    def __init__(self, mask_dir: Path):
        self.dir = Path(mask_dir)

    @property
    def masks_dir(self) -> Path:
        return self.dir / MASKS_DIR

    def mask(self, name: str) -> np.ndarray:
        return read_mask(self.masks_dir / f"{name}.png")


@inherits(Segment)
class Mask(Stage):
    stage = "mask"
    publishes = {"masks_dir": MASKS_DIR}
    mask_classes = shared_parameter(luigi.ListParameter, "mask_classes", check=known_classes,
                                    example="'[\"sky\"]'", description="classes left out of dense matching")
    mask_dilation = shared_parameter(luigi.IntParameter, "mask_dilation", check=at_least(0), example="2",
                                     description="pixels by which masks grow")
    semantic = semantic_parameter()

    def requires(self):
        return {"segment": self.clone(Segment)}

    def hashed_param_names(self) -> set[str]:
        """The baseline (--semantic false) masks nothing, whatever the mask classes say."""
        names = super().hashed_param_names()
        return names if self.semantic else names - {"mask_classes", "mask_dilation"}

    def build(self, out_dir: Path) -> dict:
        masked_ids = class_ids(self.mask_classes) if self.semantic else []
        segmentation = SegmentedImages(self.input_dir("segment"))
        rows = write_masks(segmentation.names, segmentation.labels, masked_ids, self.mask_dilation, out_dir)
        write_table(out_dir / MASKS_TABLE, rows, MASKS_SCHEMA)
        return {"classes": list(self.mask_classes) if self.semantic else [],
                "masked_fraction": float(np.mean(rows["masked_fraction"]))}

