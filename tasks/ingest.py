"""Ingest: read a dataset's photos once, EXIF-oriented and downscaled, for every later stage.

Decoding 3072x2048 JPEGs is slow and every stage needs the same downscaled pixels, so Ingest
writes them as lossless PNGs (`images/<name>.png`) with a table of sizes, and the known
calibration rescaled to the working resolution (`camera.txt`). Unreadable images fail here, first,
with their file named.
"""
from __future__ import annotations

from pathlib import Path

import luigi
import numpy as np
import pyarrow as pa

from data.cameras import Intrinsics, parse_camera_line
from data.dataset import Dataset
from data.io import InputError, read_rgb, read_table, write_png, write_table
from tasks.base import Stage
from tasks.params import positive, shared_parameter

IMAGES_DIR, IMAGES_TABLE, CAMERA_FILE = "images", "images.parquet", "camera.txt"
IMAGES_SCHEMA = pa.schema([
    ("name", pa.string()), ("source", pa.string()),
    ("width", pa.int32()), ("height", pa.int32()),
    ("original_width", pa.int32()), ("original_height", pa.int32()),
])


def ingest_images(dataset: Dataset, max_image_size: int, out_dir: Path, progress=None) -> dict:
    """Write downscaled images and camera.txt into out_dir; return the images table's columns."""
    rows = {name: [] for name in IMAGES_SCHEMA.names}
    names = dataset.image_names
    for i, name in enumerate(names):
        image, (width, height) = dataset.read_image(name, max_image_size)
        write_png(out_dir / IMAGES_DIR / f"{name}.png", image)
        for key, value in (("name", name), ("source", dataset.image_path(name).name),
                           ("width", image.shape[1]), ("height", image.shape[0]),
                           ("original_width", width), ("original_height", height)):
            rows[key].append(value)
        if progress:
            progress(i + 1, len(names), name)
    intrinsics = dataset.intrinsics
    if intrinsics is not None:
        sizes = set(zip(rows["original_width"], rows["original_height"]))
        if sizes != {(intrinsics.width, intrinsics.height)}:
            raise InputError(f"{dataset.camera_path} is for {intrinsics.width}x{intrinsics.height} "
                             f"images but {dataset.images_dir} holds {sorted(sizes)}: fix camera.txt or "
                             "remove it to let SfM estimate the calibration")
        scaled = intrinsics.scaled(rows["width"][0], rows["height"][0])
        (out_dir / CAMERA_FILE).write_text(scaled.to_colmap_line() + "\n")
    return rows


class IngestedImages:
    """Read access to an Ingest folder: names, sizes, pixels, the known calibration."""

    def __init__(self, ingest_dir: Path):
        self.dir = Path(ingest_dir)
        self.table = read_table(self.dir / IMAGES_TABLE)
        self.names: list[str] = self.table.column("name").to_pylist()

    @property
    def images_dir(self) -> Path:
        return self.dir / IMAGES_DIR

    def path(self, name: str) -> Path:
        return self.images_dir / f"{name}.png"

    def read(self, name: str) -> np.ndarray:
        return read_rgb(self.path(name))

    def size(self, name: str) -> tuple[int, int]:
        i = self.names.index(name)
        return self.table.column("width")[i].as_py(), self.table.column("height")[i].as_py()

    def original_size(self, name: str) -> tuple[int, int]:
        i = self.names.index(name)
        return self.table.column("original_width")[i].as_py(), self.table.column("original_height")[i].as_py()

    @property
    def intrinsics(self) -> Intrinsics | None:
        path = self.dir / CAMERA_FILE
        return parse_camera_line(path.read_text(), str(path)) if path.is_file() else None


class Ingest(Stage):
    stage = "ingest"
    publishes = {"images_dir": IMAGES_DIR}
    max_image_size = shared_parameter(luigi.IntParameter, "max_image_size", check=positive, example="1600",
                                      description="longest image side after downscaling on read")

    def requires(self):
        return self.scene_task() or []

    def dataset_inputs(self) -> list[Path]:
        """The photos Ingest takes (not other files in images/) and camera.txt."""
        dataset = self.dataset_reader()
        return [*dataset.photo_inputs(), dataset.camera_path]

    def build(self, out_dir: Path) -> dict:
        with self.step("images ingested") as progress:
            rows = ingest_images(self.dataset_reader(), self.max_image_size, out_dir, progress)
        write_table(out_dir / IMAGES_TABLE, rows, IMAGES_SCHEMA)
        return {"images": len(rows["name"])}
