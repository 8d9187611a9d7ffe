"""What the facade-label converters share: pinned splits, and writing a set as a dataset folder.

Each labelled facade set (LabelMeFacade, CMP Facade, Paris Art-Deco) is a `FacadeSet`: where its
photos and labels lie, how its labels map to our class ids, and its pinned splits, a JSON file in
`models/` listing stems per split:

- `heldout`: scored once per shipped model, never trained or tuned on;
- `recipe_validation`: choosing between training recipes, checkpoints and offsets;
- `validation`: logged during training;
- training takes every other stem (`trainable_stems`).

A converted set is a dataset folder as `../shared/CONTRACT.md` fixes it (`images/<stem>.<ext>` copied
byte for byte, `labels/<stem>.png` single-channel class ids, 0 = unlabeled, ignored when scoring),
which `luigi --module workflow EvaluateSegmentation --dataset OUT` scores.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from data.classes import CLASS_ID, CLASS_NAMES, SCORED_CLASSES
from data.io import InputError, write_label_map

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
SPLIT_NAMES = ("heldout", "recipe_validation", "validation")
SUBSETS = ("all", "trainable", *SPLIT_NAMES)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@lru_cache(maxsize=None)
def read_pinned_splits(path: Path) -> dict[str, frozenset[str]]:
    splits = json.loads(Path(path).read_text())
    return {name: frozenset(stems) for name, stems in splits.items() if isinstance(stems, list)}


def lookup_table(mapping: dict[int, int], default: int, size: int = 256) -> np.ndarray:
    """(size,) uint8 table: upstream id -> our class id (ids not in `mapping` -> `default`)."""
    table = np.full(size, default, np.uint8)
    for upstream, ours in mapping.items():
        table[upstream] = ours
    return table


@dataclass(frozen=True)
class FacadeSet:
    title: str                                   # "CMP Facade"
    splits_file: Path                            # models/<name>.splits.json
    read_labels: Callable[[Path], np.ndarray]    # label file -> (h, w) uint8 class ids of ours
    annotated: tuple[str, ...] = tuple(CLASS_NAMES[c] for c in SCORED_CLASSES)   # the classes it labels

    @property
    def annotated_ids(self) -> tuple[int, ...]:
        """Our ids of the classes the set labels: those it can score (a facade-only set's macro F1
        over every class would count its missing trees and roads as the model's misses)."""
        return tuple(CLASS_ID[c] for c in self.annotated)

    def pinned_splits(self) -> dict[str, frozenset[str]]:
        return read_pinned_splits(self.splits_file)

    def heldout(self, stem: str) -> bool:
        """True for the stems held out from training and tuning (the pinned list)."""
        return stem in self.pinned_splits()["heldout"]

    def check_folder(self, src: Path) -> None:
        if not (Path(src) / "images").is_dir() or not (Path(src) / "labels").is_dir():
            raise InputError(f"{src} is not a {self.title} folder: it needs images/ and labels/")

    def all_stems(self, src: Path) -> list[str]:
        return sorted(p.stem for p in (Path(src) / "images").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def image_path(self, src: Path, stem: str) -> Path:
        """The photo of `stem` under src/images (any of the usual extensions, any case)."""
        for ext in IMAGE_SUFFIXES:
            for suffix in (ext, ext.upper()):
                p = Path(src) / "images" / f"{stem}{suffix}"
                if p.is_file():
                    return p
        raise InputError(f"{self.title} image {stem} is missing in {Path(src) / 'images'}")

    def label_path(self, src: Path, stem: str) -> Path:
        return Path(src) / "labels" / f"{stem}.png"

    def select(self, stems: list[str], subset: str) -> list[str]:
        """The stems of `subset` (SUBSETS) among `stems`."""
        if subset not in SUBSETS:
            raise ValueError(f"subset must be one of {', '.join(SUBSETS)}, got {subset!r}")
        if subset == "all":
            return list(stems)
        if subset == "trainable":
            left_out = frozenset().union(*(self.pinned_splits()[name] for name in SPLIT_NAMES))
            return [s for s in stems if s not in left_out]
        return [s for s in stems if s in self.pinned_splits()[subset]]

    def load(self, src: Path, stem: str) -> tuple[Path, np.ndarray]:
        """(photo path, our class ids) of one stem."""
        image, label = self.image_path(src, stem), self.label_path(src, stem)
        if not label.is_file():
            raise InputError(f"{self.title} label {label} is missing for image {image}")
        return image, self.read_labels(label)

    def convert(self, src: Path, out: Path, stems: list[str]) -> list[str]:
        """Write the dataset folder `out` with `stems` of the set at `src`; return them."""
        src, out = Path(src), Path(out)
        self.check_folder(src)
        (out / "images").mkdir(parents=True, exist_ok=True)
        (out / "labels").mkdir(parents=True, exist_ok=True)
        for stem in stems:
            image, ids = self.load(src, stem)
            shutil.copyfile(image, out / "images" / image.name)
            write_label_map(out / "labels" / f"{stem}.png", ids)
        return stems

    def main(self, argv=None, stems_of: Callable[[Path, argparse.Namespace], list[str]] | None = None,
             add_arguments: Callable[[argparse.ArgumentParser], None] | None = None) -> int:
        """The converter's command line: SRC OUT [--subset ...] (and whatever `add_arguments` adds;
        `stems_of(src, args)` lists the stems to choose from, by default every image)."""
        parser = argparse.ArgumentParser(description=f"Convert {self.title} into a dataset folder "
                                                     f"(images/, labels/ with our class ids; void -> 0).")
        parser.add_argument("src", type=Path, help=f"the {self.title} folder (images/, labels/)")
        parser.add_argument("out", type=Path, help="dataset folder to write")
        parser.add_argument("--subset", choices=SUBSETS, default="all",
                            help="heldout: only the images held out from facade-deeplab's training and tuning; "
                                 "recipe_validation, validation: that pinned split; trainable: the rest")
        if add_arguments:
            add_arguments(parser)
        args = parser.parse_args(argv)
        try:
            self.check_folder(args.src)
            stems = self.select(stems_of(args.src, args) if stems_of else self.all_stems(args.src), args.subset)
            self.convert(args.src, args.out, stems)
        except InputError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        print(f"wrote {len(stems)} images with labels to {args.out}")
        return 0
