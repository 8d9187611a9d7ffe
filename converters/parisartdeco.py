"""Paris Art-Deco facades (Gadde, Marlet, Paragios, IJCV 2016) -> a dataset folder with our class ids.

`../shared/segmentation/paris-artdeco`: `images/facade_N.png` and single-channel `labels/facade_N.png`
holding the upstream id + 1:

    0 void, 2 shop, 3 balcony -> unlabeled; 1 door -> door; 4 window -> window;
    5 wall, 7 roof -> building; 6 sky -> sky.

Balconies are railings drawn over the lower part of windows: as building they would teach that glass
behind a railing is wall, so they are left out. Occluders are not annotated (training masks them).

    python -m converters.parisartdeco SRC OUT [--subset all|trainable|heldout|recipe_validation|validation]

Pinned splits: models/paris-artdeco.splits.json (converters.facade_set).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from converters.facade_set import MODELS_DIR, FacadeSet, lookup_table
from data.classes import CLASS_ID, UNLABELED
from data.io import InputError

ID_MAP = {1: CLASS_ID["door"], 4: CLASS_ID["window"], 5: CLASS_ID["building"], 6: CLASS_ID["sky"],
          7: CLASS_ID["building"]}
TABLE = lookup_table(ID_MAP, UNLABELED)


def read_labels(path: Path) -> np.ndarray:
    """Our class ids from one single-channel label PNG (upstream id + 1)."""
    ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if ids is None:
        raise InputError(f"cannot read label image {path}; replace or remove it")
    if ids.ndim != 2 or ids.dtype != np.uint8:
        raise InputError(f"{path}: expected a single-channel 8-bit label PNG, got shape {ids.shape} {ids.dtype}")
    return TABLE[ids]


PARIS_ARTDECO = FacadeSet("Paris Art-Deco", MODELS_DIR / "paris-artdeco.splits.json", read_labels,
                          annotated=("building", "window", "door", "sky"))


if __name__ == "__main__":
    sys.exit(PARIS_ARTDECO.main())
