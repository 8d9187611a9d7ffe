"""The built-in scene's geolocated variant: the photos as JPEG with phone-like GPS in their EXIF,
and a `gcp_list.txt` of surveyed points marked in the photos, so that georeferencing has an
exact answer.

The scene's world frame (metres, z up) is laid east-north-up at SITE: CRS position = `origin` +
world position, in the site's UTM zone. Each photo's GPS fix is its true centre plus noise
(GPS_SIGMA_M: an RMS horizontal error of 3 m, i.e. 3 / sqrt(2) per axis, and 5 m vertically);
the GCPs are N_POINTS surface points seen by at least three quarters of the photos (as a surveyor places
targets where most photos see them), spread by farthest-point sampling, every other one a check
point; their marks are the true projections plus MARK_SIGMA_PX
of noise, in the photo's pixels from its top-left corner.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from data.geotags import GCP_FILE, GeoTag, to_crs, to_geotags, utm_crs
from data.io import atomic_path

SITE = GeoTag(46.5191, 6.5668, 400.0)     # where the scene's origin stands (UTM zone 32 N)
GPS_SIGMA_M = (3.0 / np.sqrt(2.0), 5.0)   # per horizontal axis, vertical
MARK_SIGMA_PX = 0.5
N_POINTS, MIN_VIEWS_SHARE = 6, 0.75
JPEG_QUALITY = 95


def site_frame() -> tuple[str, np.ndarray]:
    """(CRS, origin): the CRS coordinates of the world frame's origin."""
    crs = utm_crs(SITE.latitude, SITE.longitude)
    return crs, to_crs([SITE], crs)[0]


def _dms(value: float) -> tuple[float, float, float]:
    value = abs(value)
    degrees = int(value)
    minutes = int((value - degrees) * 60)
    return float(degrees), float(minutes), round((value - degrees - minutes / 60) * 3600, 6)


def write_geotagged_jpeg(path: Path, image: np.ndarray, tag: GeoTag) -> None:
    """An RGB image as JPEG with `tag` in its EXIF GPS IFD."""
    from PIL import ExifTags, Image
    exif = Image.Exif()
    gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
    gps[ExifTags.GPS.GPSLatitudeRef] = "N" if tag.latitude >= 0 else "S"
    gps[ExifTags.GPS.GPSLatitude] = _dms(tag.latitude)
    gps[ExifTags.GPS.GPSLongitudeRef] = "E" if tag.longitude >= 0 else "W"
    gps[ExifTags.GPS.GPSLongitude] = _dms(tag.longitude)
    gps[ExifTags.GPS.GPSAltitudeRef] = 0 if tag.altitude >= 0 else 1
    gps[ExifTags.GPS.GPSAltitude] = abs(tag.altitude)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="JPEG", quality=JPEG_QUALITY, exif=exif)


def gps_fixes(centres: np.ndarray, rng) -> tuple[list[GeoTag], np.ndarray]:
    """Phone-like fixes of the true camera centres (world frame): the tags and their CRS positions."""
    crs, origin = site_frame()
    noise = rng.normal(0.0, 1.0, centres.shape) * np.array([GPS_SIGMA_M[0], GPS_SIGMA_M[0], GPS_SIGMA_M[1]])
    positions = origin + centres + noise
    return to_geotags(positions, crs), positions


def write_control_points(out_dir: Path, cams: dict, names: list[str], width: int, height: int,
                         xyz: np.ndarray, views: np.ndarray, raycaster: o3d.t.geometry.RaycastingScene,
                         rng) -> list[dict]:
    """gcp_list.txt of N_POINTS surface points (every other one a check point) marked where
    visible; returns [{name, check, world, marks}]."""
    crs, origin = site_frame()
    least = max(2, int(np.ceil(MIN_VIEWS_SHARE * len(names))))
    candidates = np.flatnonzero(views >= least)
    if len(candidates) < N_POINTS:
        raise ValueError(f"the scene has {len(candidates)} points seen by {least} views: too few for GCPs")
    pool = xyz[candidates]
    chosen = [int(np.argmin(np.linalg.norm(pool - pool.mean(0), axis=1)))]
    distance = np.linalg.norm(pool - pool[chosen[0]], axis=1)
    while len(chosen) < N_POINTS:
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(pool - pool[chosen[-1]], axis=1))
    K = cams["K"]
    points, lines = [], [crs]
    for k, index in enumerate(chosen):
        X = pool[index]
        check = k % 2 == 1
        name = f"check{k // 2 + 1}" if check else f"gcp{k // 2 + 1}"
        marks = {}
        for i, image in enumerate(names):
            cam = cams["R"][i] @ X + cams["t"][i]
            if cam[2] <= 0.1:
                continue
            u, v = K[0, 0] * cam[0] / cam[2] + K[0, 2], K[1, 1] * cam[1] / cam[2] + K[1, 2]
            if not (0 <= u < width and 0 <= v < height):
                continue
            ray = np.hstack([X, cams["C"][i] - X]).astype(np.float32)[None]
            if raycaster.test_occlusions(o3d.core.Tensor(ray), tnear=1e-4, tfar=1 - 1e-4).numpy()[0]:
                continue
            u, v = np.array([u, v]) + rng.normal(0.0, MARK_SIGMA_PX, 2)
            marks[image] = (float(np.clip(u, 0, width)), float(np.clip(v, 0, height)))
        geo = origin + X
        for image, (u, v) in marks.items():
            lines.append(f"{geo[0]:.4f} {geo[1]:.4f} {geo[2]:.4f} {u:.3f} {v:.3f} {image} {name}")
        points.append({"name": name, "check": check, "world": [float(v) for v in X], "marks": len(marks)})
    with atomic_path(out_dir / GCP_FILE) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return points
