"""How well a model's camera centres agree with the photos' GPS: a robust similarity from the
centres to the GPS positions in a metric CRS (UTM of the site by default), then the horizontal and
vertical residuals per photo. Phone GPS is good to a few metres, so the figure says whether the
model's shape and scale are those of the site, not millimetres."""
from __future__ import annotations

import numpy as np

from data.cameras import CameraSet
from data.geotags import GeoTag, to_crs, utm_crs
from scoring.poses import robust_similarity


def gps_residuals(cameras: CameraSet, tags: dict[str, GeoTag], crs: str | None = None,
                  threshold_m: float = 10.0) -> dict:
    """Residuals of the registered cameras' centres against their photos' GPS (by name), after a
    similarity fitted with RANSAC (`robust_similarity`, inliers within threshold_m) on the photos
    that have GPS and an altitude. Returns crs, photos (registered with GPS), inliers, scale
    (metres per model unit), gps_horizontal_median_m, gps_vertical_median_m and per_photo
    {name: [horizontal, vertical]}; the medians are None where fewer than three photos qualify."""
    names = [n for n in cameras.names if n in tags and tags[n].altitude is not None]
    result = {"crs": crs, "photos": len(names), "inliers": 0, "scale": None,
              "gps_horizontal_median_m": None, "gps_vertical_median_m": None, "per_photo": {}}
    if len(names) < 3:
        return result
    crs = crs or utm_crs(tags[names[0]].latitude, tags[names[0]].longitude)
    geo = to_crs([tags[n] for n in names], crs)
    origin = geo.mean(0)
    index = {n: k for k, n in enumerate(cameras.names)}
    centres = cameras.centers[[index[n] for n in names]]
    s, R, t, inliers = robust_similarity(centres, geo - origin, threshold_m)
    aligned = s * centres @ R.T + t
    horizontal = np.linalg.norm(aligned[:, :2] - (geo - origin)[:, :2], axis=1)
    vertical = np.abs(aligned[:, 2] - (geo - origin)[:, 2])
    result.update({"crs": crs, "inliers": int(inliers.sum()), "scale": float(s),
                   "gps_horizontal_median_m": float(np.median(horizontal)),
                   "gps_vertical_median_m": float(np.median(vertical)),
                   "per_photo": {n: [float(h), float(v)] for n, h, v in zip(names, horizontal, vertical)}})
    return result
