"""The CMP Facade and Paris Art-Deco converters and the pinned splits of every facade set."""
from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from converters import labelmefacade as lmf
from converters.cmpfacade import CMP_FACADE
from converters.facade_set import SPLIT_NAMES
from converters.parisartdeco import PARIS_ARTDECO
from data.classes import CLASS_ID, UNLABELED
from data.io import InputError, read_label_map

B, W, D, S = (CLASS_ID[c] for c in ("building", "window", "door", "sky"))


def _write_palette_png(path, ids):
    from PIL import Image
    image = Image.fromarray(ids.astype(np.uint8), mode="P")
    image.putpalette([v for i in range(256) for v in ((i * 37) % 256, (i * 91) % 256, (i * 53) % 256)])
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def _photo(path, shape):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((*shape, 3), 90, np.uint8))


def test_cmp_palette_indices_map_to_our_classes(tmp_path):
    """Ids 0-12 of label_names.txt: facade and its parts are building, window and door themselves,
    background, blind, balcony and shop unlabeled; OpenCV would read the palette's colours."""
    src = tmp_path / "cmp"
    upstream = np.arange(13, dtype=np.uint8).reshape(1, 13).repeat(3, axis=0)
    _write_palette_png(src / "labels" / "cmp_b0001.png", upstream)
    _photo(src / "images" / "cmp_b0001.jpg", upstream.shape)
    expected = np.array([UNLABELED, UNLABELED, B, W, D, B, B, UNLABELED, UNLABELED, B, B, B, UNLABELED], np.uint8)
    np.testing.assert_array_equal(CMP_FACADE.read_labels(src / "labels" / "cmp_b0001.png"), expected[None].repeat(3, 0))
    out = tmp_path / "out"
    assert CMP_FACADE.main([str(src), str(out)]) == 0
    np.testing.assert_array_equal(read_label_map(out / "labels" / "cmp_b0001.png"), expected[None].repeat(3, 0))
    assert (out / "images" / "cmp_b0001.jpg").read_bytes() == (src / "images" / "cmp_b0001.jpg").read_bytes()


def test_cmp_refuses_a_colour_label_file(tmp_path):
    path = tmp_path / "labels" / "x.png"
    path.parent.mkdir()
    assert cv2.imwrite(str(path), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="not a palette PNG"):
        CMP_FACADE.read_labels(path)


def test_artdeco_ids_map_to_our_classes(tmp_path):
    """Upstream id + 1: void, door, shop, balcony, window, wall, sky, roof."""
    src = tmp_path / "artdeco"
    (src / "labels").mkdir(parents=True)
    assert cv2.imwrite(str(src / "labels" / "facade_1.png"), np.arange(8, dtype=np.uint8)[None].repeat(2, 0))
    _photo(src / "images" / "facade_1.png", (2, 8))
    expected = np.array([UNLABELED, D, UNLABELED, UNLABELED, W, B, S, B], np.uint8)
    np.testing.assert_array_equal(PARIS_ARTDECO.read_labels(src / "labels" / "facade_1.png"), expected[None].repeat(2, 0))


def test_a_converter_names_a_missing_label_and_a_folder_that_is_not_a_set(tmp_path, capsys):
    src = tmp_path / "artdeco"
    _photo(src / "images" / "facade_1.png", (2, 8))
    (src / "labels").mkdir()
    assert PARIS_ARTDECO.main([str(src), str(tmp_path / "out")]) == 2
    assert "facade_1.png is missing" in capsys.readouterr().err
    assert CMP_FACADE.main([str(tmp_path / "nowhere"), str(tmp_path / "out2")]) == 2
    assert "is not a CMP Facade folder" in capsys.readouterr().err


# (count, sha256 of the sorted stems joined by newlines)[:16] of each pinned split.
PINNED = {CMP_FACADE: {"heldout": (60, "592559369c60d372"), "recipe_validation": (40, "4e2f4ed999093938"),
                       "validation": (10, "3ae402ae1f892f2a")},
          PARIS_ARTDECO: {"heldout": (16, "abe44c2da500536a"), "recipe_validation": (10, "ff9fb847d0ab49e1"),
                          "validation": (4, "51be50b3c3b94554")}}


@pytest.mark.parametrize("facade_set", list(PINNED), ids=lambda s: s.title)
def test_pinned_splits_are_the_shipped_ones(facade_set):
    """A changed split would score the model on its training images: the files are pinned."""
    splits = facade_set.pinned_splits()
    for name, (count, digest) in PINNED[facade_set].items():
        stems = sorted(splits[name])
        assert len(stems) == count, name
        assert hashlib.sha256("\n".join(stems).encode()).hexdigest()[:16] == digest, name
    for i, a in enumerate(SPLIT_NAMES):
        for b in SPLIT_NAMES[i + 1:]:
            assert not splits[a] & splits[b], (a, b)


@pytest.mark.parametrize("facade_set, folder", [(CMP_FACADE, "cmp-facade-base"), (PARIS_ARTDECO, "paris-artdeco")],
                         ids=["CMP Facade", "Paris Art-Deco"])
def test_training_takes_none_of_the_pinned_images(shared_dir, facade_set, folder):
    src = shared_dir / "segmentation" / folder
    stems = facade_set.all_stems(src)
    splits = facade_set.pinned_splits()
    pinned = frozenset().union(*splits.values())
    assert pinned <= set(stems), "every pinned stem is in ../shared"
    trainable = facade_set.select(stems, "trainable")
    assert not set(trainable) & pinned and len(trainable) == len(stems) - len(pinned)
    assert facade_set.select(stems, "heldout") == sorted(splits["heldout"])


def test_labelmefacade_trainable_leaves_out_every_pinned_split(shared_dir):
    from training.train_segmenter import split_labelmefacade  # numpy-only at import time
    src = shared_dir / "segmentation" / "labelmefacade"
    stems = lmf.read_split(src, "train.txt") + lmf.read_split(src, "test.txt")
    train, _ = split_labelmefacade(src)
    assert sorted(lmf.LABELMEFACADE.select(stems, "trainable")) == train
