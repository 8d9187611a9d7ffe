"""Where a photo was taken, from its EXIF: GPS latitude, longitude and altitude (WGS84).

Read with Pillow from the GPS IFD, as cameras and phones write it (degrees, minutes, seconds as
rationals; N/S and E/W references; altitude below sea level flagged by GPSAltitudeRef = 1).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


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


def to_crs(tags: list[GeoTag], crs: str) -> np.ndarray:
    """(N, 3) coordinates of the tags in `crs` (x, y, altitude; NaN altitude where a tag has none)."""
    from pyproj import Transformer
    transformer = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    x, y = transformer.transform([t.longitude for t in tags], [t.latitude for t in tags])
    z = [np.nan if t.altitude is None else t.altitude for t in tags]
    return np.stack([np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)], axis=1)
