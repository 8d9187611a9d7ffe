"""GPS from the photos' EXIF, and camera centres scored against it after a similarity."""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet
from data.geotags import GeoTag, read_geotag, to_crs, utm_crs
from scoring.gps import gps_residuals


def _jpeg_with_gps(path, latitude, longitude, altitude):
    from PIL import ExifTags, Image
    exif = Image.Exif()
    gps = exif.get_ifd(ExifTags.IFD.GPSInfo)

    def dms(value):
        value = abs(value)
        d, rest = int(value), (abs(value) - int(value)) * 60
        return (float(d), float(int(rest)), round((rest - int(rest)) * 60, 4))
    gps[ExifTags.GPS.GPSLatitudeRef] = "N" if latitude >= 0 else "S"
    gps[ExifTags.GPS.GPSLatitude] = dms(latitude)
    gps[ExifTags.GPS.GPSLongitudeRef] = "E" if longitude >= 0 else "W"
    gps[ExifTags.GPS.GPSLongitude] = dms(longitude)
    gps[ExifTags.GPS.GPSAltitudeRef] = 1 if altitude < 0 else 0
    gps[ExifTags.GPS.GPSAltitude] = abs(altitude)
    Image.new("RGB", (16, 12), (90, 90, 90)).save(path, exif=exif)


def test_exif_gps_is_read_with_its_hemispheres_and_altitude_sign(tmp_path):
    _jpeg_with_gps(tmp_path / "a.jpg", 55.6982, 13.1945, 37.0)
    _jpeg_with_gps(tmp_path / "b.jpg", -33.8568, -151.2153, -4.5)
    a, b = read_geotag(tmp_path / "a.jpg"), read_geotag(tmp_path / "b.jpg")
    assert a.latitude == pytest.approx(55.6982, abs=1e-6) and a.longitude == pytest.approx(13.1945, abs=1e-6)
    assert a.altitude == pytest.approx(37.0)
    assert b.latitude == pytest.approx(-33.8568, abs=1e-6) and b.longitude == pytest.approx(-151.2153, abs=1e-6)
    assert b.altitude == pytest.approx(-4.5)
    from PIL import Image
    Image.new("RGB", (16, 12)).save(tmp_path / "none.jpg")
    assert read_geotag(tmp_path / "none.jpg") is None
    assert utm_crs(55.6982, 13.1945) == "EPSG:32633" and utm_crs(-33.86, 151.21) == "EPSG:32756"


def test_camera_centres_against_gps_after_a_similarity():
    """A walk of 20 photos: the model is the site turned, shifted and 1/17 of its size; GPS holds
    0.5 m of noise and one photo 40 m off. The fit finds the scale and leaves the outlier out."""
    rng = np.random.default_rng(0)
    site = GeoTag(55.6982, 13.1945, 37.0)
    crs = utm_crs(site.latitude, site.longitude)
    origin = to_crs([site], crs)[0]
    true = origin + np.stack([np.linspace(0, 170, 20), 8 * np.sin(np.linspace(0, 3, 20)), np.zeros(20)], 1)
    gps = true + rng.normal(0, 0.5, true.shape)
    gps[7, 0] += 40.0
    from pyproj import Transformer
    back = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = back.transform(gps[:, 0], gps[:, 1])
    tags = {f"{k:02d}": GeoTag(float(la), float(lo), float(z)) for k, (la, lo, z) in enumerate(zip(lat, lon, gps[:, 2]))}
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    centres = ((true - origin) @ R.T) / 17.0 + np.array([3.0, -1.0, 2.0])
    poses = np.stack([np.concatenate([np.eye(3), -c[:, None]], 1) for c in centres])
    cameras = CameraSet(list(tags), np.repeat(np.eye(3)[None], 20, 0), np.zeros((20, 5)), poses,
                        np.full(20, 16), np.full(20, 12))
    result = gps_residuals(cameras, tags)
    assert result["crs"] == "EPSG:32633" and result["photos"] == 20 and result["inliers"] == 19
    assert result["scale"] == pytest.approx(17.0, rel=0.01)
    assert result["gps_horizontal_median_m"] < 1.0 and result["per_photo"]["07"][0] > 35
    assert gps_residuals(cameras, dict(list(tags.items())[:2]))["gps_horizontal_median_m"] is None
