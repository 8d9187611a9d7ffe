"""Ingest: downscaled images, their table, and the known calibration at the working size."""
import numpy as np
import pytest

from data.dataset import Dataset
from data.io import InputError, read_rgb, write_png
from tasks.ingest import IngestedImages, ingest_images


def make_dataset(root, size=(400, 300), camera="PINHOLE 400 300 350 350 200 150"):
    for name in ("a", "b"):
        write_png(root / "images" / f"{name}.png", np.full((size[1], size[0], 3), 100, np.uint8))
    if camera:
        (root / "camera.txt").write_text(camera + "\n")
    return Dataset(root)


def test_ingest_downscales_and_scales_the_calibration(tmp_path):
    dataset = make_dataset(tmp_path / "ds")
    out = tmp_path / "ingest"
    rows = ingest_images(dataset, 200, out)
    assert rows["width"] == [200, 200] and rows["height"] == [150, 150]
    assert rows["original_width"] == [400, 400]
    assert read_rgb(out / "images" / "a.png").shape == (150, 200, 3)
    intrinsics = (out / "camera.txt").read_text().split()
    assert intrinsics[:3] == ["PINHOLE", "200", "150"]
    np.testing.assert_allclose([float(v) for v in intrinsics[3:]], [175, 175, 100, 75])


def test_camera_txt_of_another_size_is_refused(tmp_path):
    dataset = make_dataset(tmp_path / "ds", camera="PINHOLE 3072 2048 2759 2764 1520 1006")
    with pytest.raises(InputError, match="camera.txt is for 3072x2048"):
        ingest_images(dataset, 0, tmp_path / "ingest")


def test_ingested_images_reader(tmp_path):
    from data.io import write_table
    from tasks.ingest import IMAGES_SCHEMA
    dataset = make_dataset(tmp_path / "ds", camera=None)
    out = tmp_path / "ingest"
    write_table(out / "images.parquet", ingest_images(dataset, 0, out), IMAGES_SCHEMA)
    images = IngestedImages(out)
    assert images.names == ["a", "b"] and images.size("b") == (400, 300)
    assert images.intrinsics is None and images.read("a").shape == (300, 400, 3)
