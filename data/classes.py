"""The class table (schema "facade"): ids, names and display colours fixed by the contract."""
from __future__ import annotations

import numpy as np

UNLABELED = 0
# A keypoint's label where its class is left out of matching and retrieval (the sky, by default):
# it matches nothing and describes nothing.
IGNORED_LABEL = 255

# id -> (name, RGB colour); order is the id.
FACADE_CLASSES: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("unlabeled", (255, 255, 255)),
    ("building", (0, 0, 255)),
    ("window", (0, 255, 0)),
    ("door", (255, 0, 255)),
    ("sky", (255, 255, 0)),
    ("vegetation", (0, 128, 0)),
    ("ground", (128, 128, 128)),
    ("obstacle", (255, 0, 0)),
)

CLASS_NAMES: tuple[str, ...] = tuple(name for name, _ in FACADE_CLASSES)
NUM_CLASSES = len(CLASS_NAMES)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}
# (NUM_CLASSES, 3) uint8 palette: PALETTE[label_map] colours a label map.
PALETTE = np.array([colour for _, colour in FACADE_CLASSES], dtype=np.uint8)
# The classes that are scored (everything but "unlabeled").
SCORED_CLASSES: tuple[int, ...] = tuple(range(1, NUM_CLASSES))


def class_ids(names) -> list[int]:
    """Map class names to ids, with an error that lists the valid names."""
    ids = []
    for name in names:
        if name not in CLASS_ID:
            raise ValueError(f"unknown class {name!r}; valid classes: {', '.join(CLASS_NAMES[1:])}")
        ids.append(CLASS_ID[name])
    return ids


def known_ids(labels) -> np.ndarray:
    """Class ids with those outside the class table made unlabeled."""
    labels = np.asarray(labels)
    return np.where(labels < NUM_CLASSES, labels, UNLABELED)


def colourise(label_map: np.ndarray) -> np.ndarray:
    """RGB picture of a label map in the contract's colours (ids out of range become unlabeled)."""
    return PALETTE[known_ids(label_map)]
