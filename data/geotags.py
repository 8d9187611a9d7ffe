"""Where the photos were taken and what was surveyed: the georeferencing inputs of a dataset.

- EXIF GPS (latitude, longitude, altitude; WGS84), read with Pillow from the GPS IFD as cameras and
  phones write it (degrees, minutes, seconds as rationals; N/S and E/W references; altitude below
  sea level flagged by GPSAltitudeRef = 1).
- `geo.txt`: a CRS on the first line, then `image_name x y z` per line (OpenDroneMap's format), for
  photos whose positions sit outside them.
- `gcp_list.txt`: OpenDroneMap's ground control points, a CRS on the first line (`EPSG:NNNN`, a
  proj string, or the older `WGS84` / `WGS84 UTM 54N` forms), then `geo_x geo_y geo_z im_x im_y
  image_name [gcp_name]` per mark; a point whose name starts with `check` is a check point, held
  out of the fit and reported. In a geographic CRS, x is the longitude and y the latitude.
Every reader names the file and line of what it cannot take (InputError).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data.io import InputError

GEO_FILE, GCP_FILE = "geo.txt", "gcp_list.txt"
_OLD_UTM = re.compile(r"^WGS84\s+UTM\s+(\d{1,2})\s*([NS])$", re.IGNORECASE)


@dataclass(frozen=True)
class GeoTag:
    latitude: float       # degrees, north positive
    longitude: float      # degrees, east positive
    altitude: float | None  # metres above sea level, None where the photo has none


def _degrees(dms, ref: str, negative: str) -> float:
    d, m, s = (float(v) for v in dms)
    value = d + m / 60.0 + s / 3600.0
    return -value if str(ref).upper().startswith(negative) else value


def read_geotag(path: Path) -> GeoTag | None:
    """The photo's EXIF GPS position, or None where it has none (or one that does not parse)."""
    from PIL import ExifTags, Image, UnidentifiedImageError
    try:
        with Image.open(path) as image:
            gps = image.getexif().get_ifd(ExifTags.IFD.GPSInfo)
    except (OSError, UnidentifiedImageError, ValueError):
        return None
    tags = {ExifTags.GPSTAGS.get(k, k): v for k, v in gps.items()}
    try:
        latitude = _degrees(tags["GPSLatitude"], tags.get("GPSLatitudeRef", "N"), "S")
        longitude = _degrees(tags["GPSLongitude"], tags.get("GPSLongitudeRef", "E"), "W")
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    if not (np.isfinite(latitude) and np.isfinite(longitude) and abs(latitude) <= 90 and abs(longitude) <= 180):
        return None
    altitude = None
    if "GPSAltitude" in tags:
        try:
            altitude = float(tags["GPSAltitude"])
            if tags.get("GPSAltitudeRef") in (1, b"\x01"):
                altitude = -altitude
        except (TypeError, ValueError, ZeroDivisionError):
            altitude = None
    return GeoTag(latitude, longitude, altitude)


def utm_crs(latitude: float, longitude: float) -> str:
    """The EPSG code of the UTM zone (WGS84) a position lies in, e.g. "EPSG:32633"."""
    zone = int((longitude + 180.0) // 6.0) % 60 + 1
    return f"EPSG:{(32600 if latitude >= 0 else 32700) + zone}"


WGS84 = "EPSG:4326"


def transform_points(points: np.ndarray, source, target) -> np.ndarray:
    """(N, 3) points from CRS `source` to CRS `target` (pyproj CRSs or what pyproj takes for
    one): x and y converted, z passed through (in a geographic CRS x is the longitude)."""
    from pyproj import Transformer
    points = np.asarray(points, float).reshape(-1, 3)
    if source == target:
        return points
    x, y = Transformer.from_crs(source, target, always_xy=True).transform(points[:, 0], points[:, 1])
    return np.stack([np.asarray(x, float), np.asarray(y, float), points[:, 2]], axis=1)


def to_crs(tags: list[GeoTag], crs) -> np.ndarray:
    """(N, 3) coordinates of the tags in `crs` (x, y, altitude; NaN altitude where a tag has none)."""
    lon_lat = [(t.longitude, t.latitude, np.nan if t.altitude is None else t.altitude) for t in tags]
    return transform_points(np.array(lon_lat, float), WGS84, crs)


def to_geotags(points: np.ndarray, crs) -> list[GeoTag]:
    """The GeoTags (WGS84) of (N, 3) points in `crs`, z taken as the altitude."""
    lon_lat = transform_points(points, crs, WGS84)
    return [GeoTag(float(lat), float(lon), float(z)) for lon, lat, z in lon_lat]


def parse_crs(text: str, where: str):
    """A pyproj CRS from a header line (`where` names the file and line for the error)."""
    from pyproj import CRS
    from pyproj.exceptions import CRSError
    text = text.strip()
    old = _OLD_UTM.match(text)
    if old:
        zone, hemisphere = int(old.group(1)), old.group(2).upper()
        if not 1 <= zone <= 60:
            raise InputError(f"{where}: UTM zone {zone} does not exist (1-60)")
        text = f"EPSG:{(32600 if hemisphere == 'N' else 32700) + zone}"
    elif text.upper() == "WGS84":
        text = "EPSG:4326"
    try:
        return CRS.from_user_input(text)
    except CRSError:
        raise InputError(f"{where}: {text!r} is not a coordinate reference system pyproj knows; write "
                         "one as EPSG:NNNN (e.g. EPSG:32633) or a proj string") from None


def crs_name(crs) -> str:
    """"EPSG:NNNN" where the CRS has a code, else its WKT (which `parse_crs` reads back whole)."""
    code = crs.to_epsg()
    return f"EPSG:{code}" if code else crs.to_wkt()


def in_metres(crs) -> bool:
    """Whether a CRS is projected with metre axes (the local frame and every figure are metres)."""
    return bool(crs.is_projected) and crs.axis_info[0].unit_name in ("metre", "meter")


def _rows(path: Path) -> tuple[object, list[tuple[int, list[str]]]]:
    try:
        lines = Path(path).read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text file (UTF-8): write it as plain text") from None
    except OSError as err:
        raise InputError(f"{path} cannot be read ({err.strerror}): give this user access to it or remove "
                         "it") from None
    numbered = [(k, line.split("#", 1)[0].split()) for k, line in enumerate(lines, 1)]
    numbered = [(k, fields) for k, fields in numbered if fields]
    if not numbered:
        raise InputError(f"{path} is empty: its first line names the coordinate reference system (e.g. EPSG:32633)")
    k, header = numbered[0]
    return parse_crs(" ".join(header), f"{path} line {k}"), numbered[1:]


def _numbers(fields: list[str], where: str, what: str) -> list[float]:
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise InputError(f"{where}: {what} must be numbers, got {' '.join(fields)!r}") from None
    if not all(np.isfinite(values)):
        raise InputError(f"{where}: {what} must be finite numbers, got {' '.join(fields)!r}")
    return values


@dataclass(frozen=True)
class GeoFile:
    """geo.txt: each image's position (x, y, z) in `crs`."""
    crs: object
    positions: dict[str, tuple[float, float, float]]


def read_geo_txt(path: Path) -> GeoFile:
    crs, rows = _rows(path)
    positions = {}
    for k, fields in rows:
        where = f"{path} line {k}"
        if len(fields) < 3:
            raise InputError(f"{where}: expected 'image_name x y [z]', got {' '.join(fields)!r}")
        x, y, *z = _numbers(fields[1:4], where, "x, y and z")
        name = Path(fields[0]).stem
        if name in positions:
            raise InputError(f"{where}: {fields[0]} has a position already; give each image one line")
        positions[name] = (x, y, z[0] if z else float("nan"))
    return GeoFile(crs, positions)


@dataclass(frozen=True)
class GroundControl:
    """One surveyed point: its name, CRS position, whether it is a check point, and its marks
    {image stem: (x, y)} in the original photo's pixels (top-left corner of the image at 0, 0)."""
    name: str
    position: tuple[float, float, float]
    check: bool
    marks: dict[str, tuple[float, float]]


@dataclass(frozen=True)
class GcpFile:
    crs: object
    points: list[GroundControl]
    lines: dict[tuple[str, str], int]     # (point, image) -> line, to name in errors


def read_gcp_list(path: Path) -> GcpFile:
    """gcp_list.txt's points, each with its marks; points without a name are named by position."""
    crs, rows = _rows(path)
    points: dict[str, dict] = {}
    lines = {}
    for k, fields in rows:
        where = f"{path} line {k}"
        if len(fields) < 6:
            raise InputError(f"{where}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]', "
                             f"got {' '.join(fields)!r}")
        gx, gy, gz, ix, iy = _numbers(fields[:5], where, "geo_x geo_y geo_z im_x im_y")
        image = Path(fields[5]).stem
        name = fields[6] if len(fields) > 6 else f"{gx:.3f}_{gy:.3f}_{gz:.3f}"
        point = points.setdefault(name, {"position": (gx, gy, gz), "marks": {}})
        if np.max(np.abs(np.subtract(point["position"], (gx, gy, gz)))) > 1e-6:
            raise InputError(f"{where}: point {name} is at {gx} {gy} {gz} here but elsewhere at "
                             f"{' '.join(str(v) for v in point['position'])}; one point, one position")
        if image in point["marks"]:
            raise InputError(f"{where}: point {name} is marked in {fields[5]} twice; keep one mark")
        point["marks"][image] = (ix, iy)
        lines[(name, image)] = k
    return GcpFile(crs, [GroundControl(name, p["position"], name.lower().startswith("check"), p["marks"])
                         for name, p in points.items()], lines)
