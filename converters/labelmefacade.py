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
the images of that pinned split, to choose between recipes without looking at the held-out set.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from data.classes import CLASS_ID, UNLABELED
from data.io import InputError, write_label_map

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

# The shipped model's pinned splits (stems): heldout, validation, recipe_validation.
SPLITS_FILE = Path(__file__).resolve().parents[1] / "models" / "facade-deeplab.splits.json"


@lru_cache(maxsize=1)
def pinned_splits() -> dict[str, frozenset[str]]:
    splits = json.loads(SPLITS_FILE.read_text())
    return {name: frozenset(stems) for name, stems in splits.items() if isinstance(stems, list)}


def heldout(stem: str) -> bool:
    """True for the test.txt images held out from training and tuning of `facade-deeplab`
    (the pinned list in models/facade-deeplab.splits.json)."""
    return stem in pinned_splits()["heldout"]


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


def all_stems(src: Path) -> list[str]:
    return sorted(p.stem for p in (Path(src) / "images").iterdir()
                  if p.suffix.lower() in (".jpg", ".jpeg", ".png"))


def image_path(src: Path, stem: str) -> Path:
    """The image file of `stem` under src/images (any of the usual extensions)."""
    for ext in (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG"):
        p = Path(src) / "images" / f"{stem}{ext}"
        if p.is_file():
            return p
    raise InputError(f"LabelMeFacade image {stem} is missing in {Path(src) / 'images'}")


SUBSETS = ("all", "trainable", "heldout", "recipe_validation", "validation")


def convert(src: Path, out: Path, split: str | Path | None = None, subset: str = "all") -> list[str]:
    """Write the dataset folder `out` from the LabelMeFacade folder `src`; return the stems written.

    `split`: a split file (e.g. "test.txt"); None: every image in src/images. `subset`: "all",
    "trainable" (images without `heldout(stem)`) or a pinned split's name (SUBSETS)."""
    src, out = Path(src), Path(out)
    if not (src / "images").is_dir() or not (src / "labels").is_dir():
        raise InputError(f"{src} is not a LabelMeFacade folder: it needs images/ and labels/")
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {', '.join(SUBSETS)}, got {subset!r}")
    stems = read_split(src, split) if split else all_stems(src)
    if subset == "trainable":
        stems = [s for s in stems if not heldout(s)]
    elif subset != "all":
        stems = [s for s in stems if s in pinned_splits()[subset]]
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)
    for stem in stems:
        image = image_path(src, stem)
        label = src / "labels" / f"{stem}.png"
        if not label.is_file():
            raise InputError(f"LabelMeFacade label {label} is missing for image {image}")
        ids = read_labels(label)
        shutil.copyfile(image, out / "images" / image.name)
        write_label_map(out / "labels" / f"{stem}.png", ids)
    return stems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Convert colour-coded LabelMeFacade into a dataset folder "
                                                 "(images/, labels/ with our class ids; void -> 0).")
    parser.add_argument("src", type=Path, help="LabelMeFacade folder (images/, labels/, train.txt, test.txt)")
    parser.add_argument("out", type=Path, help="dataset folder to write")
    parser.add_argument("--split", default=None, help="split file to take the images from (e.g. test.txt); "
                                                      "default: every image")
    parser.add_argument("--subset", choices=SUBSETS, default="all",
                        help="heldout: only the images held out from facade-deeplab's training "
                             "(use with --split test.txt); recipe_validation, validation: that pinned split")
    args = parser.parse_args(argv)
    try:
        stems = convert(args.src, args.out, args.split, args.subset)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {len(stems)} images with labels to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
