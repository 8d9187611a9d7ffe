"""Labelled point clouds as LAS 1.4 (laspy), the format GIS and point-cloud tools read.

Point format 7 (xyz, RGB, classification), our class ids written as ASPRS codes by `LAS_CODE` (the
contract's table), the class names in a Classification Lookup VLR, and per-point columns (votes,
agreement, ...) as extra bytes with descriptions. A `.laz` path is written compressed, which needs a
LAZ backend (`lazrs`, an optional package): `LAZ_AVAILABLE` says whether one is installed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np

from data.classes import CLASS_NAMES, NUM_CLASSES, UNLABELED
from data.io import atomic_path

# Class name -> ASPRS classification code (the contract's table): the standard code where ASPRS has
# the class (1 unclassified, 2 ground, 5 high vegetation, 6 building), user-definable codes (64-255)
# for the others.
LAS_CODE: dict[str, int] = {"unlabeled": 1, "building": 6, "window": 64, "door": 65, "sky": 66,
                            "vegetation": 5, "ground": 2, "obstacle": 67}
LAS_CODE_OF_ID = np.array([LAS_CODE[name] for name in CLASS_NAMES], np.uint8)  # indexed by class id
_ID_OF_CODE = np.full(256, UNLABELED, np.uint8)
_ID_OF_CODE[LAS_CODE_OF_ID] = np.arange(NUM_CLASSES)

POINT_FORMAT = 7  # xyz + RGB; format 8 would add near infrared, which photos do not have
LAZ_AVAILABLE = bool(laspy.LazBackend.detect_available())
# The coordinates' span in steps stays below 2^30, half of int32's range, so that no rounding of the
# scale or of a coordinate can push the far corner past int32.
_MAX_STEPS = 2**30
GEO_SCALE_M = 0.001  # a georeferenced cloud's step: millimetres


@dataclass
class LasCloud:
    """A LAS file's points: xyz float64 (N, 3), rgb uint8 (N, 3), labels uint8 (our class ids),
    extra {extra-bytes name: array}."""
    xyz: np.ndarray
    rgb: np.ndarray
    labels: np.ndarray
    extra: dict[str, np.ndarray]


def write_las(path, xyz, rgb, labels, extra: dict[str, np.ndarray] | None = None,
              descriptions: dict[str, str] | None = None, crs=None, offset=None) -> None:
    """Write points, RGB (uint8, stored as 16 bit: v * 257), class ids (as `LAS_CODE`) and `extra`
    per-point columns as extra bytes, each with its description (at most 32 characters) from
    `descriptions`; bool columns are stored as uint8 0/1 (extra bytes have no bool type).

    Coordinates are integers times a scale plus an offset: the offset is the min corner and the
    scale the smallest power of ten at which the cloud spans at most 2^30 steps. A fixed scale
    (0.1 mm, say) would not do, since an SfM model's unit is arbitrary, not the metre. This one is
    at most 10 * extent / 2^30; the extent is at most twice the largest coordinate M and float32
    (the PLY clouds' type) spaces numbers of size M at least M * 6e-8 apart, so rounding to the
    scale moves a point by less than a sixth of float32's spacing at M.

    A georeferenced cloud (`crs`, a pyproj CRS, and `offset`: the CRS coordinates of the local
    frame's origin) is written in the CRS, xyz + offset, with its WKT in the header, the offset as
    the header's and millimetre steps (2^30 of them span 1,000 km).
    """
    xyz = np.asarray(xyz, np.float64)
    if crs is not None:
        xyz = xyz + np.asarray(offset, np.float64)
    labels = np.asarray(labels)
    if labels.size and labels.max() >= NUM_CLASSES:
        raise ValueError(f"labels hold ids outside the class table (0..{NUM_CLASSES - 1})")
    header = laspy.LasHeader(version="1.4", point_format=POINT_FORMAT)
    header.global_encoding.wkt = True  # required for formats 6-10
    if crs is None:
        header.offsets, header.scales = _offset_and_scale(xyz)  # SfM's own frame: no CRS to write
    else:
        header.offsets, header.scales = np.asarray(offset, np.float64), np.full(3, GEO_SCALE_M)
        header.add_crs(crs)
    columns = {name: np.asarray(values) for name, values in (extra or {}).items()}
    columns = {name: values.astype(np.uint8) if values.dtype == bool else values
               for name, values in columns.items()}
    header.add_extra_dims([laspy.ExtraBytesParams(name, values.dtype, (descriptions or {}).get(name, ""))
                           for name, values in columns.items()])
    header.vlrs.append(_class_lookup())
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(len(xyz), header=header))
    las.x, las.y, las.z = xyz.T
    las.red, las.green, las.blue = np.asarray(rgb, np.uint16).T * np.uint16(257)
    las.classification = LAS_CODE_OF_ID[labels]
    for name, values in columns.items():
        las[name] = values
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        las.write(f, do_compress=Path(path).suffix.lower() == ".laz")


def read_las(path) -> LasCloud:
    """Read a LAS or LAZ file: colours back to 8 bit (the high byte), codes back to class ids
    (codes of no class in the table, e.g. from another tool, read as unlabeled)."""
    las = laspy.read(path)
    rgb = np.stack([las.red, las.green, las.blue], axis=1) >> 8
    return LasCloud(xyz=np.stack([las.x, las.y, las.z], axis=1).astype(np.float64),
                    rgb=rgb.astype(np.uint8),
                    labels=_ID_OF_CODE[np.asarray(las.classification)],
                    extra={name: np.asarray(las[name]) for name in las.point_format.extra_dimension_names})


def _offset_and_scale(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(xyz) == 0:
        return np.zeros(3), np.ones(3)
    low = xyz.min(axis=0)
    extent = float((xyz.max(axis=0) - low).max())
    scale = 10.0 ** np.ceil(np.log10(extent / _MAX_STEPS)) if extent > 0 else 1.0  # one point: any scale
    return low, np.full(3, scale)


def _class_lookup() -> laspy.vlrs.known.ClassificationLookupVlr:
    """The Classification Lookup VLR (LASF_Spec, record 0): all 256 entries of the LAS 1.4 spec,
    each code with our class name, or empty where no class has that code."""
    lookup = laspy.vlrs.known.ClassificationLookupVlr()
    names = dict(zip(LAS_CODE_OF_ID.tolist(), CLASS_NAMES))
    for code in range(256):
        lookup[code] = names.get(code, "")
    return lookup
