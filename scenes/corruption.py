"""Label maps made wrong on purpose, to test that labels hold up in 3D when the 2D ones do not.

`corrupt_labels`: about `blob_share` of the map's labelled pixels painted over with random blobs,
each blob one wrong class (not the class of most pixels under it), and windows grown by `window_growth_px`
pixels over whatever surrounds them (shrunk, where negative: their rim becomes building). Two kinds
(`corrupt_dataset`):
- systematic: every view's windows grown by the same 6 px (segmenters draw windows too big): an
  error every view repeats, which no vote can mend, only geometry;
- per-view: each view's growth drawn in -6..+6 px: errors that differ from view to view, as the
  blobs do, which fusion must outvote.

    python -m scenes.corruption DATASET OUT [--seed 0] [--kind systematic|per-view]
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
KINDS = ("systematic", "per-view")


def corrupt_labels(labels: np.ndarray, rng: np.random.Generator, blob_share: float = BLOB_SHARE,
                   window_growth_px: int = WINDOW_GROWTH_PX) -> np.ndarray:
    """A corrupted copy of a label map (see the module docstring); unlabeled pixels stay so."""
    height, width = labels.shape
    out = labels.copy()
    window = (labels == CLASS_ID["window"]).astype(np.uint8)
    kernel = np.ones((2 * abs(window_growth_px) + 1,) * 2, np.uint8)
    if window_growth_px > 0:
        out[(cv2.dilate(window, kernel) > 0) & (labels != UNLABELED)] = CLASS_ID["window"]
    elif window_growth_px < 0:
        out[(window > 0) & (cv2.erode(window, kernel, borderValue=1) == 0)] = CLASS_ID["building"]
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


def corrupt_dataset(dataset: Path, out: Path, seed: int = 0, window_growth_px: int = WINDOW_GROWTH_PX,
                    kind: str = "systematic", blob_share: float = BLOB_SHARE) -> Path:
    """A copy of a dataset folder whose labels/ are corrupted (one generator for all maps): every
    map's windows grown by window_growth_px (`kind` systematic), or each map's by its own draw in
    -window_growth_px..+window_growth_px (per-view)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if out.exists():
        raise FileExistsError(f"{out} exists: pass a new folder")
    shutil.copytree(dataset, out)
    rng = np.random.default_rng(seed)
    for path in sorted((out / "labels").glob("*.png")):
        growth = window_growth_px if kind == "systematic" else int(rng.integers(-window_growth_px, window_growth_px + 1))
        write_label_map(path, corrupt_labels(read_label_map(path), rng, blob_share, growth))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kind", choices=KINDS, default="systematic")
    args = parser.parse_args(argv)
    corrupt_dataset(args.dataset, args.out, args.seed, kind=args.kind)
    growth = f"by {WINDOW_GROWTH_PX} px" if args.kind == "systematic" else f"by -{WINDOW_GROWTH_PX}..+{WINDOW_GROWTH_PX} px per view"
    print(f"{args.out}: labels corrupted ({BLOB_SHARE:.0%} in wrong blobs, windows grown {growth})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
