"""Georeferencing (pure core of SfM's last step): the sparse model brought into a local metric
frame of a coordinate reference system, from the photos' GPS and the ground control points.

1. Inputs (`read_inputs`, the same call at the front door and in SfM): the photos' EXIF GPS,
   `geo.txt` where positions sit outside the photos (its lines win), `gcp_list.txt`; all in one
   output CRS, by pyproj: `--crs`, or "auto" (the GCP file's CRS where it is projected in metres, else
   geo.txt's, else the UTM zone of the site).
2. GPS (`gps_similarity`): a similarity from the registered camera centres to their GPS positions,
   robust to a few wrong fixes, with the model held upright by its cameras' level x axes.
3. GCPs (`gcp_similarity`): each point triangulated from its marks (the point nearest to their
   rays), then the least-squares similarity onto the surveyed positions of the control points;
   check points are held out of the fit and scored.
The local frame is the CRS minus `offset` (a whole-metre point near the site), so coordinates stay
small enough for float32 PLY files; the LAS file adds the offset back.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.cameras import CameraSet, pixel_rays
from data.dataset import Dataset
from data.geotags import (GroundControl, crs_name, in_metres, parse_crs, read_gcp_list, read_geo_txt, read_geotag,
                          to_crs, to_geotags, transform_points, utm_crs)
from data.io import InputError
from scoring.poses import umeyama

log = logging.getLogger("luigi-interface")

AUTO_CRS = "auto"
GPS_INLIER_M = 15.0        # a fix farther off horizontally is left out of the GPS fit
GPS_SIGMA_M = (3.0, 6.0)   # a phone's fix, per horizontal axis and vertically (the fit's weights)
LEVEL_SIGMA_DEG = 2.0      # an upright photo's x axis, off level by about this
RANSAC_PAIRS = 2000
MIN_CONTROL_POINTS = 3     # a similarity needs three points off a line
MIN_MARKS = 2              # a point is triangulated from two photos or more
MIN_RAY_ANGLE_DEG = 1.0    # ... whose rays meet at this angle at least


@dataclass
class GeorefInputs:
    """What a dataset says of where it is, in the output CRS (`crs`, a pyproj CRS)."""
    crs: object = None
    gps: dict[str, np.ndarray] = field(default_factory=dict)      # image stem -> (x, y, z), z NaN unknown
    gps_source: str = ""                                          # "EXIF", "geo.txt" or both
    control: list[GroundControl] = field(default_factory=list)    # positions in `crs`
    warnings: list[str] = field(default_factory=list)

    @property
    def empty(self) -> bool:
        return not self.gps and not self.control


def _photo_size(path: Path) -> tuple[int, int]:
    """(width, height) of a photo as the pipeline reads it (EXIF orientation applied)."""
    from PIL import Image
    with Image.open(path) as image:
        width, height = image.size
        if image.getexif().get(0x0112, 1) in (5, 6, 7, 8):  # turned a quarter: sides swap
            width, height = height, width
    return width, height


def check_output_crs(value: str) -> str | None:
    """The --crs parameter's check: None where pyproj knows it as a projected CRS in metres."""
    if value == AUTO_CRS:
        return None
    try:
        crs = parse_crs(value, "--crs")
    except InputError as err:
        return str(err).removeprefix("--crs: ")
    if not in_metres(crs):
        return f"{value} is not a projected CRS in metres (e.g. a UTM zone: EPSG:32633)"
    return None


def read_inputs(dataset: Dataset, crs: str = AUTO_CRS) -> GeorefInputs:
    """The dataset's GPS and GCPs in the output CRS; InputError (file and line) for what the run
    cannot take, `warnings` for what it leaves out."""
    inputs = GeorefInputs()
    names = dataset.image_names
    exif = {name: read_geotag(dataset.image_path(name)) for name in names}
    exif = {name: tag for name, tag in exif.items() if tag is not None}
    geo_path, gcp_path = dataset.geo_path, dataset.gcp_path
    geo = read_geo_txt(geo_path) if geo_path.exists() else None
    gcps = read_gcp_list(gcp_path) if gcp_path.exists() else None
    if geo is not None:
        unknown = sorted(set(geo.positions) - set(names))
        if unknown:
            raise InputError(f"{geo_path} gives positions of {len(unknown)} image(s) not in {dataset.images_dir} "
                             f"(e.g. {unknown[0]}): fix the names or remove those lines")
    if gcps is not None:
        sizes = {}
        for point in gcps.points:
            for image, (x, y) in point.marks.items():
                where = f"{gcp_path} line {gcps.lines[(point.name, image)]}"
                if image not in names:
                    raise InputError(f"{where}: image {image} is not in {dataset.images_dir}; fix the name or "
                                     "remove the line")
                if image not in sizes:
                    sizes[image] = _photo_size(dataset.image_path(image))
                width, height = sizes[image]
                if not (0 <= x <= width and 0 <= y <= height):
                    raise InputError(f"{where}: mark ({x:g}, {y:g}) lies outside {dataset.image_path(image).name} "
                                     f"({width}x{height}); marks are pixels from its top-left corner")
        usable = [p for p in gcps.points if not p.check and len(p.marks) >= MIN_MARKS]
        if len(usable) < MIN_CONTROL_POINTS:
            raise InputError(f"{gcp_path} holds {len(usable)} usable control point(s) (not a check point, marked in "
                             f"{MIN_MARKS} or more photos); aligning to them needs {MIN_CONTROL_POINTS}: mark more "
                             "points, or remove the file to align by GPS")
    if crs != AUTO_CRS:
        output = parse_crs(crs, "--crs")
    elif gcps is not None and in_metres(gcps.crs):
        output = gcps.crs
    elif geo is not None and in_metres(geo.crs):
        output = geo.crs
    else:  # a geographic CRS, or one in feet: the site's UTM zone (metres)
        anchor = _site(exif, geo, gcps)
        if anchor is None:
            return inputs
        output = parse_crs(utm_crs(*anchor), "the site's UTM zone")
    inputs.crs = output
    gps = {}
    if exif:
        positions = to_crs(list(exif.values()), output)
        gps.update(zip(exif, positions))
    if geo is not None:
        listed = list(geo.positions)
        moved = transform_points(np.array([geo.positions[n] for n in listed], float).reshape(-1, 3), geo.crs, output)
        gps.update(zip(listed, moved))
    inputs.gps = gps
    inputs.gps_source = " and ".join(s for s, on in (("EXIF", bool(exif)), (geo_path.name, geo is not None)) if on)
    no_altitude = [name for name, xyz in gps.items() if not np.isfinite(xyz[2])]
    if no_altitude:
        inputs.warnings.append(f"{len(no_altitude)} photo position(s) have no altitude (e.g. {no_altitude[0]}): "
                               "the alignment leaves them out; give geo.txt a z column")
    if gps and len(gps) < len(names):
        missing = [n for n in names if n not in gps]
        inputs.warnings.append(f"{len(gps)} of {len(names)} photos carry a position (none in "
                               f"{', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}): the alignment "
                               "uses those")
    if gcps is not None:
        positions = transform_points(np.array([p.position for p in gcps.points], float), gcps.crs, output)
        inputs.control = [GroundControl(p.name, tuple(float(v) for v in xyz), p.check, p.marks)
                          for p, xyz in zip(gcps.points, positions)]
    return inputs


def _site(exif, geo, gcps) -> tuple[float, float] | None:
    """(latitude, longitude) of somewhere on the site, or None where nothing is geolocated."""
    if exif:  # the median: one photo's wrong fix does not move the zone
        return (float(np.median([t.latitude for t in exif.values()])),
                float(np.median([t.longitude for t in exif.values()])))
    for source in (gcps, geo):
        if source is None:
            continue
        xyz = source.points[0].position if source is gcps else next(iter(source.positions.values()), None)
        if xyz is None:
            continue
        [tag] = to_geotags(np.array([xyz], float), source.crs)
        return tag.latitude, tag.longitude
    return None


def triangulate(cameras: CameraSet, marks: dict[str, tuple[float, float]], scale: dict[str, float]
                ) -> tuple[np.ndarray | None, int]:
    """The point nearest (least squares) to the rays of its marks in the registered cameras
    (original-photo pixels times each photo's `scale` to the model's images), and how many
    marks it used; None where fewer than MIN_MARKS are in registered photos, their rays meet at
    less than MIN_RAY_ANGLE_DEG, or the point lies behind one of the cameras."""
    index = {name: k for k, name in enumerate(cameras.names)}
    used = [image for image in marks if image in index]
    if len(used) < MIN_MARKS:
        return None, len(used)
    A, b, directions = np.zeros((3, 3)), np.zeros(3), []
    for image in used:
        k = index[image]
        x, y = marks[image]
        ray = pixel_rays(cameras, k, np.array([[x * scale[image], y * scale[image]]]))[0]
        d = cameras.R[k].T @ ray
        d /= np.linalg.norm(d)
        directions.append(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cameras.centers[k]
    spread = max(np.degrees(np.arccos(np.clip(np.dot(a, c), -1, 1))) for a in directions for c in directions)
    if spread < MIN_RAY_ANGLE_DEG:
        return None, len(used)
    X = np.linalg.lstsq(A, b, rcond=None)[0]
    if any(np.dot(X - cameras.centers[index[image]], d) <= 0 for image, d in zip(used, directions)):
        return None, len(used)
    return X, len(used)


@dataclass
class Similarity:
    """local = scale * R @ model + t."""
    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(X, float) @ self.R.T + self.t


def model_up(cameras: CameraSet) -> np.ndarray:
    """The model's up direction from its cameras: photos are taken upright, so every camera's x
    axis is level (up is the direction they are all perpendicular to) and its -y axis points up
    more or less. Where the x axes are all alike (a street walked facing one way) they fix up only
    about them, and the mean -y axis (biased by the mean pitch) gives the rest."""
    x_axes = cameras.R[:, 0, :]
    mean_up = -cameras.R[:, 1, :].mean(axis=0)
    values, vectors = np.linalg.eigh(x_axes.T @ x_axes)
    if values[1] > 0.05 * values[2]:
        up = vectors[:, 0]
    else:
        along = vectors[:, 2]
        up = mean_up - np.dot(mean_up, along) * along
    up = up / np.linalg.norm(up)
    return up if np.dot(up, mean_up) >= 0 else -up


def gps_similarity(cameras: CameraSet, gps: dict[str, np.ndarray], offset: np.ndarray) -> Similarity | None:
    """The similarity from the model to the local frame by the cameras' GPS. A phone's altitude is
    off by metres and camera centres rarely spread much in height (along a street they lie near a
    line), so a free 3D fit would tilt the model by tens of degrees for a few metres of residual:
    the model is first turned upright (`model_up`), heading, scale and shift come from a RANSAC
    over pairs of horizontal positions (inliers within GPS_INLIER_M), then a least-squares fit
    of all seven parameters weighs the positions (GPS_SIGMA_M) against the cameras' x axes being
    level (LEVEL_SIGMA_DEG), which holds the tilt that GPS heights cannot."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation
    names = located(cameras, gps)
    if len(names) < MIN_CONTROL_POINTS:
        return None
    index = {name: k for k, name in enumerate(cameras.names)}
    upright = Rotation.align_vectors([[0.0, 0.0, 1.0]], [model_up(cameras)])[0].as_matrix()
    centres = cameras.centers[[index[n] for n in names]] @ upright.T
    target = np.array([gps[n] for n in names]) - offset
    c2 = centres[:, 0] + 1j * centres[:, 1]
    g2 = target[:, 0] + 1j * target[:, 1]
    pairs = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    rng = np.random.default_rng(0)
    if len(pairs) > RANSAC_PAIRS:
        pairs = [tuple(rng.choice(len(names), 2, replace=False)) for _ in range(RANSAC_PAIRS)]
    best = None
    for i, j in pairs:
        if abs(c2[j] - c2[i]) < 1e-12:
            continue
        z = (g2[j] - g2[i]) / (c2[j] - c2[i])               # scale and heading as one complex number
        inliers = np.abs(z * c2 + (g2[i] - z * c2[i]) - g2) < GPS_INLIER_M
        if best is None or inliers.sum() > best.sum():
            best = inliers
    if best is None or best.sum() < 2:
        return None
    c0, g0 = c2[best].mean(), g2[best].mean()
    z = np.sum((g2[best] - g0) * np.conj(c2[best] - c0)) / np.sum(np.abs(c2[best] - c0) ** 2)
    scale, heading = abs(z), np.angle(z)
    R0 = np.array([[np.cos(heading), -np.sin(heading), 0], [np.sin(heading), np.cos(heading), 0], [0, 0, 1]]) @ upright
    shift = g0 - z * c0
    t0 = np.array([shift.real, shift.imag, np.median(target[best, 2] - scale * centres[best, 2])])
    model, gps_at = cameras.centers[[index[n] for n in names]][best], target[best]
    x_axes = cameras.R[:, 0, :]
    sigma = np.array([GPS_SIGMA_M[0], GPS_SIGMA_M[0], GPS_SIGMA_M[1]])
    level = np.radians(LEVEL_SIGMA_DEG)

    def residuals(p):
        R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        position = (np.exp(p[3]) * model @ R.T + p[4:] - gps_at) / sigma
        return np.concatenate([position.ravel(), (x_axes @ R.T)[:, 2] / level])

    fit = least_squares(residuals, np.concatenate([np.zeros(3), [np.log(scale)], t0]))
    R = Rotation.from_rotvec(fit.x[:3]).as_matrix() @ R0
    return Similarity(float(np.exp(fit.x[3])), R, fit.x[4:])


def located(cameras: CameraSet, gps: dict[str, np.ndarray]) -> list[str]:
    """The registered cameras whose photo has a whole position (x, y and altitude)."""
    return [name for name in cameras.names if name in gps and np.all(np.isfinite(gps[name]))]


def gcp_similarity(points: dict[str, np.ndarray], control: list[GroundControl], offset: np.ndarray
                   ) -> Similarity | None:
    fit = [p for p in control if not p.check and p.name in points]
    if len(fit) < MIN_CONTROL_POINTS:
        return None
    s, R, t = umeyama(np.array([points[p.name] for p in fit]), np.array([p.position for p in fit]) - offset)
    return Similarity(float(s), R, t)


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _rmse(errors: list[np.ndarray]) -> float | None:
    return float(np.sqrt(np.mean([float(e @ e) for e in errors]))) if errors else None


def no_georef() -> dict:
    """The `georef` block of a model left in SfM's own frame."""
    return {"method": "none", "crs": None, "offset": None, "scale": None, "gps_source": None, "cameras": {},
            "residuals": {"gps_horizontal_median_m": None, "gps_vertical_median_m": None, "gcp_rmse_m": None,
                          "checkpoint_rmse_m": None, "points": []}}


def georeference(cameras: CameraSet, inputs: GeorefInputs, scale: dict[str, float]
                 ) -> tuple[Similarity | None, dict]:
    """The similarity from the model's frame to the local metric frame and the `georef` block of
    report.json (method, crs, offset, scale in metres per model unit, cameras {name: CRS position},
    residuals: medians, RMSEs and per point its kind, CRS position and error); (None, `no_georef`)
    where nothing is geolocated or too little of it registered."""
    block = no_georef()
    block["gps_source"] = inputs.gps_source or None
    if inputs.empty:
        return None, block
    model_points, marks_used = {}, {}
    for point in inputs.control:
        X, used = triangulate(cameras, point.marks, scale)
        marks_used[point.name] = used
        if X is not None:
            model_points[point.name] = X
    fit = [p for p in inputs.control if not p.check and p.name in model_points]
    gps_registered = located(cameras, inputs.gps)
    anchor = ([p.position for p in fit] if len(fit) >= MIN_CONTROL_POINTS else
              [inputs.gps[n] for n in gps_registered])
    if len(anchor) < MIN_CONTROL_POINTS:
        log.warning("sfm: %d registered photo(s) with a position and %d control point(s) triangulated: too few to "
                    "georeference (%d needed); the model stays in SfM's own frame and scale", len(gps_registered),
                    len(fit), MIN_CONTROL_POINTS)
        return None, block
    if inputs.control and len(fit) < MIN_CONTROL_POINTS:
        lost = [p.name for p in inputs.control if not p.check and p.name not in model_points]
        log.warning("sfm: %d control point(s) could not be triangulated (%s: marked in fewer than %d registered "
                    "photos, or rays too close to parallel): the control points are not used", len(lost),
                    ", ".join(lost), MIN_MARKS)
    offset = np.round(np.mean(np.asarray(anchor, float), axis=0))
    if len(fit) >= MIN_CONTROL_POINTS:
        similarity, method = gcp_similarity(model_points, inputs.control, offset), "gcp"
    else:
        similarity, method = gps_similarity(cameras, inputs.gps, offset), "gps"
    if similarity is None:  # no two fixes within GPS_INLIER_M of one similarity
        log.warning("sfm: the photos' positions agree with no similarity of the model (no two within %g m): the "
                    "model stays in SfM's own frame and scale", GPS_INLIER_M)
        return None, block
    residuals = block["residuals"]
    points = residuals["points"]
    index = {name: k for k, name in enumerate(cameras.names)}
    horizontal, vertical = [], []
    for name in gps_registered:
        error = similarity.apply(cameras.centers[index[name]][None])[0] - (inputs.gps[name] - offset)
        horizontal.append(float(np.hypot(error[0], error[1])))
        vertical.append(float(abs(error[2])))
        points.append({"name": name, "kind": "gps", "position": [float(v) for v in inputs.gps[name]],
                       "error_m": [float(e) for e in error]})
    fit_errors, check_errors = [], []
    for point in inputs.control:
        entry = {"name": point.name, "kind": "check" if point.check else "gcp", "marks": marks_used[point.name],
                 "position": [float(v) for v in point.position], "error_m": None}
        if point.name in model_points:
            error = similarity.apply(model_points[point.name][None])[0] - (np.array(point.position) - offset)
            entry["error_m"] = [float(e) for e in error]
            (check_errors if point.check else fit_errors).append(error)
        points.append(entry)
    residuals.update({"gps_horizontal_median_m": _median(horizontal), "gps_vertical_median_m": _median(vertical),
                      "gcp_rmse_m": _rmse(fit_errors) if method == "gcp" else None,
                      "checkpoint_rmse_m": _rmse(check_errors)})
    centres = similarity.apply(cameras.centers) + offset
    block.update({"method": method, "crs": crs_name(inputs.crs), "offset": [float(v) for v in offset],
                  "scale": similarity.scale,
                  "cameras": {name: [float(v) for v in c] for name, c in zip(cameras.names, centres)}})
    return similarity, block
