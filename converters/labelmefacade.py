"""LabelMeFacade (Fröhlich & Rodner, ICPR 2010) -> a dataset folder with our class ids.

The upstream set has `images/<stem>.jpg` and colour-coded `labels/<stem>.png`, plus `train.txt`
and `test.txt` listing `images/<stem>.jpg` lines. This module maps its colours to our classes
(`data.classes`) and writes a dataset folder as `../shared/CONTRACT.md` fixes it:

    OUT/images/<stem>.jpg   the photo, copied byte for byte
    OUT/labels/<stem>.png   single-channel class ids (void -> 0 "unlabeled")

    python -m converters.labelmefacade SRC OUT [--split test.txt] [--subset all|trainable|heldout|recipe_validation|validation]

Colour map (R,G,B): various 0,0,0 -> unlabeled (void, ignored when scoring); building 128,0,0;
car 128,0,128 -> obstacle; door 128,128,0; pavement 128,128,128 and road 128,64,0 -> ground;
sky 0,128,128; vegetation 0,128,0; window 0,0,128. Any other colour (JPEG-style noise or
anti-aliasing, if present) becomes unlabeled.

Held-out split used for the shipped model `facade-deeplab`: the test.txt images listed under
"heldout" in models/facade-deeplab.splits.json (136 of 645, pinned; never trained or tuned on),
`heldout(stem)`. `--subset heldout` writes only those; `--subset recipe_validation` (or `validation`)
the images of that pinned split, to choose between recipes without looking at the held-out set;
`--subset trainable` the images training takes (in none of the three).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from data.classes import CLASS_ID, UNLABELED
from converters.facade_set import MODELS_DIR, FacadeSet
from data.io import InputError

# upstream colour (R, G, B) -> our class id
COLOUR_MAP: dict[tuple[int, int, int], int] = {
    (0, 0, 0): UNLABELED,                  # various (void)
    (128, 0, 0): CLASS_ID["building"],
    (128, 0, 128): CLASS_ID["obstacle"],   # car
    (128, 128, 0): CLASS_ID["door"],
    (128, 128, 128): CLASS_ID["ground"],   # pavement
    (128, 64, 0): CLASS_ID["ground"],      # road
    (0, 128, 128): CLASS_ID["sky"],
    (0, 128, 0): CLASS_ID["vegetation"],
    (0, 0, 128): CLASS_ID["window"],
}

def colour_to_ids(rgb: np.ndarray) -> np.ndarray:
    """(h, w) uint8 class ids from an (h, w, 3) RGB colour-coded LabelMeFacade label image."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"expected an RGB label image (h, w, 3), got shape {rgb.shape}")
    code = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    out = np.full(code.shape, UNLABELED, np.uint8)
    for (r, g, b), cid in COLOUR_MAP.items():
        out[code == ((r << 16) | (g << 8) | b)] = cid
    return out


def read_labels(path: Path) -> np.ndarray:
    """Our class ids from one colour-coded label PNG."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"cannot read label image {path}; replace or remove it")
    return colour_to_ids(bgr[..., ::-1])


LABELMEFACADE = FacadeSet("LabelMeFacade", MODELS_DIR / "facade-deeplab.splits.json", read_labels)


def pinned_splits() -> dict[str, frozenset[str]]:
    return LABELMEFACADE.pinned_splits()


def heldout(stem: str) -> bool:
    """True for the test.txt images held out from training and tuning of `facade-deeplab`
    (the pinned list in models/facade-deeplab.splits.json)."""
    return LABELMEFACADE.heldout(stem)


def image_path(src: Path, stem: str) -> Path:
    return LABELMEFACADE.image_path(src, stem)


def read_split(src: Path, split: str | Path) -> list[str]:
    """Image stems listed in a split file (`images/<stem>.jpg` per line), relative to SRC or absolute."""
    path = Path(split)
    if not path.is_absolute() and not path.is_file():
        path = Path(src) / split
    if not path.is_file():
        raise InputError(f"split file {path} does not exist; pass --split train.txt or test.txt (in {src})")
    stems = [Path(line.strip()).stem for line in path.read_text().splitlines() if line.strip()]
    if not stems:
        raise InputError(f"split file {path} lists no images")
    return stems


def convert(src: Path, out: Path, split: str | Path | None = None, subset: str = "all") -> list[str]:
    """Write the dataset folder `out` from the LabelMeFacade folder `src`; return the stems written.

    `split`: a split file (e.g. "test.txt"); None: every image in src/images. `subset`: one of
    converters.facade_set.SUBSETS."""
    LABELMEFACADE.check_folder(src)
    stems = read_split(src, split) if split else LABELMEFACADE.all_stems(src)
    return LABELMEFACADE.convert(src, out, LABELMEFACADE.select(stems, subset))


def main(argv=None) -> int:
    def add_split(parser):
        parser.add_argument("--split", default=None, help="split file to take the images from (e.g. test.txt); "
                                                          "default: every image")
    return LABELMEFACADE.main(argv, lambda src, args: read_split(src, args.split) if args.split
                              else LABELMEFACADE.all_stems(src), add_split)


if __name__ == "__main__":
    sys.exit(main())
