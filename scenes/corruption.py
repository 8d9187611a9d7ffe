"""Label maps made wrong on purpose, to test that labels hold up in 3D when the 2D ones do not.

`corrupt_labels`: about `blob_share` of the map's labelled pixels painted over with random blobs,
each blob one wrong class (not the class of most pixels under it), and windows grown by `window_growth_px`
pixels over whatever surrounds them: random errors that differ from view to view, and a systematic
one (segmenters draw windows too big) that every view repeats.

    python -m scenes.corruption DATASET OUT [--seed 0]   # a copy of DATASET with its labels/ corrupted
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

from data.classes import CLASS_ID, NUM_CLASSES, UNLABELED
from data.io import read_label_map, write_label_map

BLOB_SHARE = 0.3
WINDOW_GROWTH_PX = 6


def corrupt_labels(labels: np.ndarray, rng: np.random.Generator, blob_share: float = BLOB_SHARE,
                   window_growth_px: int = WINDOW_GROWTH_PX) -> np.ndarray:
    """A corrupted copy of a label map (see the module docstring); unlabeled pixels stay so."""
    height, width = labels.shape
    out = labels.copy()
    if window_growth_px > 0:
        size = 2 * window_growth_px + 1
        grown = cv2.dilate((labels == CLASS_ID["window"]).astype(np.uint8), np.ones((size, size), np.uint8)) > 0
        out[grown & (labels != UNLABELED)] = CLASS_ID["window"]
    painted = np.zeros((height, width), bool)
    labelled = labels != UNLABELED
    target = blob_share * labelled.sum()
    while painted.sum() < target and (labelled & ~painted).any():
        blob = np.zeros((height, width), np.uint8)
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        axes = (int(rng.integers(width // 40 + 2, width // 8 + 3)), int(rng.integers(height // 40 + 2, height // 8 + 3)))
        cv2.ellipse(blob, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        blob = (blob > 0) & ~painted & labelled
        if not blob.any():
            continue
        under = np.bincount(labels[blob], minlength=NUM_CLASSES).argmax()
        wrong = [c for c in range(1, NUM_CLASSES) if c != under]
        out[blob] = rng.choice(wrong)
        painted |= blob
    return out


def corrupt_dataset(dataset: Path, out: Path, seed: int = 0, window_growth_px: int = WINDOW_GROWTH_PX) -> Path:
    """A copy of a dataset folder whose labels/ are corrupted (one generator for all maps)."""
    if out.exists():
        raise FileExistsError(f"{out} exists: pass a new folder")
    shutil.copytree(dataset, out)
    rng = np.random.default_rng(seed)
    for path in sorted((out / "labels").glob("*.png")):
        write_label_map(path, corrupt_labels(read_label_map(path), rng, window_growth_px=window_growth_px))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    corrupt_dataset(args.dataset, args.out, args.seed)
    print(f"{args.out}: labels corrupted ({BLOB_SHARE:.0%} in wrong blobs, windows grown by {WINDOW_GROWTH_PX} px)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
