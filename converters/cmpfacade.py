"""CMP Facade (Tyleček & Šára, GCPR 2013), base set -> a dataset folder with our class ids.

`../shared/segmentation/cmp-facade-base`: `images/cmp_bNNNN.jpg` and `labels/cmp_bNNNN.png`, 8-bit
palette PNGs whose palette index is the class id (read with Pillow: OpenCV turns them into colours).
Every window and door is drawn, so these facades supervise and score building / window / door:

    facade, cornice, sill, deco, molding, pillar -> building; window -> window; door -> door;
    background (sky, street, neighbours and trees mixed), blind, balcony, shop -> unlabeled.

This follows the one definition of window and door (../shared/CONTRACT.md, wave 3): the opening
(glass, frame, glazing bars) is window, sills and mouldings are building. Occluders are not
annotated (a tree in front carries the wall's class); training masks them (training.train_segmenter).

    python -m converters.cmpfacade SRC OUT [--subset all|trainable|heldout|recipe_validation|validation]

Pinned splits: models/cmp-facade.splits.json (converters.facade_set).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from converters.facade_set import MODELS_DIR, FacadeSet, lookup_table
from data.classes import CLASS_ID, UNLABELED
from data.io import InputError

BUILDING, WINDOW, DOOR = CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]
# upstream id (label_names.txt) -> ours; 1 background, 7 balcony, 8 blind, 12 shop (and 0) -> unlabeled
ID_MAP = {2: BUILDING, 3: WINDOW, 4: DOOR, 5: BUILDING, 6: BUILDING, 9: BUILDING, 10: BUILDING, 11: BUILDING}
TABLE = lookup_table(ID_MAP, UNLABELED)


def read_labels(path: Path) -> np.ndarray:
    """Our class ids from one palette label PNG (the palette index is the upstream id)."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(path) as image:
            if image.mode != "P":
                raise InputError(f"{path}: a {image.mode} image, not a palette PNG of class ids; "
                                 f"replace it with the set's own label file")
            ids = np.asarray(image)
    except (OSError, UnidentifiedImageError) as error:
        raise InputError(f"cannot read label image {path} ({error}); replace or remove it") from None
    return TABLE[ids]


CMP_FACADE = FacadeSet("CMP Facade", MODELS_DIR / "cmp-facade.splits.json", read_labels,
                       annotated=("building", "window", "door"))


if __name__ == "__main__":
    sys.exit(CMP_FACADE.main())
