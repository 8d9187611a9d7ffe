"""Mask: the configured classes, dilated, become the excluded pixels."""
import numpy as np

from data.io import read_mask
from tasks.mask import class_mask, write_masks


def test_class_mask_selects_classes_and_dilates():
    labels = np.ones((9, 9), np.uint8)
    labels[4, 4] = 4
    labels[0, 0] = 7
    assert class_mask(labels, [4]).sum() == 1
    assert class_mask(labels, [4, 7]).sum() == 2
    grown = class_mask(labels, [4], dilation_px=1)  # a disc of radius 1: the pixel and its 4 neighbours
    cross = np.zeros((9, 9), bool)
    cross[4, 3:6] = cross[3:6, 4] = True
    np.testing.assert_array_equal(grown, cross)
    assert not class_mask(labels, []).any()


def test_write_masks_writes_pngs_and_fractions(tmp_path):
    labels = np.zeros((4, 5), np.uint8)
    labels[:2] = 4
    rows = write_masks(["a"], {"a": labels}.get, [4], 0, tmp_path / "out")
    assert rows["masked_fraction"] == [0.5]
    np.testing.assert_array_equal(read_mask(tmp_path / "out" / "masks" / "a.png"), labels == 4)
