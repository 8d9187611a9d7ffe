"""File formats written by the stages, always atomically (temporary path, then rename).

A killed run must never leave a file that a rerun would take as finished, so every writer
here writes beside its target and renames into place.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


class InputError(ValueError):
    """Bad user input: the message names the file at fault and what to do about it."""


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike):
    """Yield a temporary path beside `final`; rename it onto `final` only if the block succeeds."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists() and tmp.is_file():
            tmp.unlink()


def write_json(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def read_json(path):
    return json.loads(Path(path).read_text())


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_table(path, columns: dict | pa.Table, schema: pa.Schema | None = None) -> None:
    """Write columns (name -> array or list) as Parquet, cast to `schema` when given."""
    table = columns if isinstance(columns, pa.Table) else pa.table(
        {k: _to_arrow(v) for k, v in columns.items()})
    if schema is not None:
        table = table.select(schema.names).cast(schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _to_arrow(values):
    if isinstance(values, np.ndarray) and values.ndim == 2:
        flat = pa.array(values.reshape(-1))
        return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
    return values


def read_table(path) -> pa.Table:
    return pq.read_table(path)


def column_2d(table: pa.Table, name: str) -> np.ndarray:
    """A fixed-size-list column as an (N, k) numpy array."""
    column = table.column(name).combine_chunks()
    width = column.type.list_size
    return column.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)


def write_png(path, image: np.ndarray) -> None:
    """Write an 8- or 16-bit PNG (RGB input is converted to OpenCV's BGR)."""
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        ok, buffer = cv2.imencode(".png", image)
        if not ok:
            raise OSError(f"could not encode PNG for {path}")
        tmp.write_bytes(buffer.tobytes())


def read_label_map(path, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a single-channel label PNG (pixel value = class id) as uint8."""
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None:
        raise InputError(f"cannot read label map {path}: replace it with a single-channel PNG")
    if labels.ndim != 2:
        raise InputError(f"label map {path} has {labels.shape[2]} channels; it must be a "
                         "single-channel PNG whose pixel values are class ids")
    if expected_shape is not None and labels.shape != tuple(expected_shape):
        raise InputError(f"label map {path} is {labels.shape[1]}x{labels.shape[0]} but its image "
                         f"is {expected_shape[1]}x{expected_shape[0]}: labels must match the image size")
    return labels.astype(np.uint8)


def write_label_map(path, labels: np.ndarray) -> None:
    write_png(path, labels.astype(np.uint8))


def read_rgb(path) -> np.ndarray:
    """Read an image as RGB uint8, EXIF orientation applied (OpenCV's default)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot read image {path}: the file is damaged or not an image; "
                         "remove it from images/ or replace it")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_mask(path) -> np.ndarray:
    """Read a mask PNG as bool (True = excluded from dense matching)."""
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise InputError(f"cannot read mask {path}")
    return mask > 0
