"""File formats written by the stages, always atomically (temporary path, then rename).

A killed run must never leave a file that a rerun would take as finished, so every writer
here writes beside its target and renames into place.
"""
from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


class InputError(ValueError):
    """Bad user input: the message names the file at fault and what to do about it."""


class MachineFault(RuntimeError):
    """The machine, not the input: a full disk or an unwritable output, named with what to do."""


class ReportedFailure(RuntimeError):
    """An outcome already reported in full elsewhere (a batch's summary names each failed dataset)."""


# Errors whose message is the whole story: logged in one line, never with a traceback.
USER_FACING_ERRORS = (InputError, MachineFault, ReportedFailure)


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike):
    """Yield a temporary path beside `final`; rename it onto `final` only if the block succeeds."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        yield tmp
        os.replace(tmp, final)
    finally:
        if tmp.exists() and tmp.is_file():
            tmp.unlink()


def write_json(path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def write_text(path, text: str) -> None:
    """A UTF-8 text file, replaced whole (a reader never sees half of it)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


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


def read_columns(path) -> dict[str, np.ndarray]:
    """A table of plain columns as {name: numpy array} (strings as object arrays)."""
    table = read_table(path)
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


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


def read_label_map(path, expected_shape: tuple[int, int] | None = None, num_classes: int | None = None) -> np.ndarray:
    """Read a single-channel label PNG (pixel value = class id) as uint8. With num_classes, every
    value must be a class id below it (8- or 16-bit PNGs; nothing is wrapped or clipped)."""
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None:
        raise InputError(f"cannot read label map {path}: replace it with a single-channel PNG")
    if labels.ndim != 2:
        raise InputError(f"label map {path} has {labels.shape[2]} channels; it must be a "
                         "single-channel PNG whose pixel values are class ids")
    if labels.dtype not in (np.uint8, np.uint16):
        raise InputError(f"label map {path} holds {labels.dtype} pixels; it must be an 8-bit PNG of class ids")
    if expected_shape is not None and labels.shape != tuple(expected_shape):
        raise InputError(f"label map {path} is {labels.shape[1]}x{labels.shape[0]} but its image "
                         f"is {expected_shape[1]}x{expected_shape[0]}: labels must match the image size")
    if num_classes is not None:
        bad = labels >= num_classes
        if bad.any():
            values = np.unique(labels[bad])
            raise InputError(f"label map {path} holds values {values[:8].tolist()} in {int(bad.sum())} pixels; "
                             f"class ids are 0..{num_classes - 1} (0 = unlabeled): fix the map or remove it")
    elif labels.dtype != np.uint8:
        raise InputError(f"label map {path} is a 16-bit PNG; write class ids as an 8-bit PNG")
    return labels.astype(np.uint8)


def write_label_map(path, labels: np.ndarray) -> None:
    write_png(path, labels.astype(np.uint8))


def _jpeg_problem(data: bytes) -> str | None:
    """Walk a JPEG's markers to the end of its image (EOI): what is missing, or None. Data after
    the EOI (a phone's trailer) is fine; a file cut short has no EOI for its image."""
    if data[:2] != b"\xff\xd8":
        return "it does not start like a JPEG"
    pos, n = 2, len(data)
    while pos < n:
        if data[pos] != 0xFF:
            return f"it is damaged at byte {pos}"
        marker = data[pos + 1] if pos + 1 < n else None
        if marker is None:
            break
        if marker == 0xD9:
            return None
        if marker == 0xFF or 0xD0 <= marker <= 0xD7 or marker == 0x01:  # fill bytes, standalone markers
            pos += 1 if marker == 0xFF else 2
            continue
        if pos + 4 > n:
            break
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
        if marker == 0xDA:  # entropy-coded data up to the next marker that is not a restart or a stuffed 0xFF
            while True:
                pos = data.find(b"\xff", pos)
                if pos < 0 or pos + 1 >= n:
                    return "it is cut short (truncated): copy the photo again"
                follower = data[pos + 1]
                if follower == 0x00 or 0xD0 <= follower <= 0xD7 or follower == 0xFF:
                    pos += 1 if follower == 0xFF else 2
                    continue
                break
    return "it is cut short (truncated): copy the photo again"


def _png_problem(data: bytes) -> str | None:
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return "it does not start like a PNG"
    pos = 8
    while pos + 8 <= len(data):
        length, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        pos += 12 + length
        if kind == b"IEND":
            return None if pos <= len(data) else "it is cut short (truncated): copy it again"
    return "it is cut short (truncated): copy it again"


def image_file_problem(path) -> str | None:
    """Why a JPEG or PNG file would not decode completely (OpenCV fills a cut-off JPEG with grey
    and says nothing), or None. Other formats are left to the decoder."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".jpg", ".jpeg", ".png"):
        return None
    data = path.read_bytes()
    if not data:
        return "it is empty (0 bytes): copy it again"
    return _jpeg_problem(data) if suffix in (".jpg", ".jpeg") else _png_problem(data)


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
