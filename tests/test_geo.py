"""GPS from the photos' EXIF, and camera centres scored against it after a similarity."""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet
from data.geotags import GeoTag, parse_crs, read_geotag, to_crs, utm_crs
from scenes.georef import write_geotagged_jpeg
from tasks.georef import GeorefInputs, georeference, no_georef


def _jpeg_with_gps(path, latitude, longitude, altitude):
    write_geotagged_jpeg(path, np.full((120, 160, 3), 90, np.uint8), GeoTag(latitude, longitude, altitude))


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


def test_exif_gps_of_a_real_phone_photo(shared_dir):
    """Lund street's first photo (an iPhone 4S): 55 deg 41' 53.4" N, 13 deg 11' 43.4" E, 37 m."""
    tag = read_geotag(shared_dir / "datasets" / "lund-street" / "images" / "01.jpg")
    assert tag.latitude == pytest.approx(55 + 41 / 60 + 53.4 / 3600, abs=1e-9)
    assert tag.longitude == pytest.approx(13 + 11 / 60 + 43.4 / 3600, abs=1e-9)
    assert tag.altitude == pytest.approx(37.0)


def test_camera_centres_brought_onto_their_gps_by_a_similarity():
    """A walk of 20 photos: the model is the site turned, shifted and 1/17 of its size; GPS holds
    0.5 m of noise and one photo 40 m off. The fit finds the scale and leaves the outlier out."""
    rng = np.random.default_rng(0)
    crs = utm_crs(55.6982, 13.1945)
    origin = to_crs([GeoTag(55.6982, 13.1945, 37.0)], crs)[0]
    true = origin + np.stack([np.linspace(0, 170, 20), 8 * np.sin(np.linspace(0, 3, 20)), np.zeros(20)], 1)
    gps = true + rng.normal(0, 0.5, true.shape)
    gps[7, 0] += 40.0
    angle = 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    centres = ((true - origin) @ R.T) / 17.0 + np.array([3.0, -1.0, 2.0])
    forward = np.array([1.0, 0.0, 0.0])                            # upright photos facing east
    down = np.array([0.0, 0.0, -1.0])
    axes = np.stack([np.cross(down, forward), down, forward]) @ R.T  # camera axes in the model frame
    poses = np.stack([np.concatenate([axes, -(axes @ c)[:, None]], 1) for c in centres])
    names = [f"{k:02d}" for k in range(20)]
    cameras = CameraSet(names, np.repeat(np.eye(3)[None], 20, 0), np.zeros((20, 5)), poses,
                        np.full(20, 16), np.full(20, 12))
    inputs = GeorefInputs(crs=parse_crs(crs, "test"), gps=dict(zip(names, gps)), gps_source="EXIF")
    similarity, block = georeference(cameras, inputs, {n: 1.0 for n in names})
    assert block["method"] == "gps" and block["crs"] == "EPSG:32633"
    assert block["scale"] == pytest.approx(17.0, rel=0.01)
    assert block["offset"] == [float(v) for v in np.round(gps.mean(0))]
    errors = {p["name"]: np.hypot(*p["error_m"][:2]) for p in block["residuals"]["points"]}
    assert block["residuals"]["gps_horizontal_median_m"] < 1.0 and errors["07"] > 35
    turned = similarity.R @ R                                      # identity where the model is upright and headed
    assert np.degrees(np.arccos(np.clip((np.trace(turned) - 1) / 2, -1, 1))) < 1.0
    aligned = similarity.apply(cameras.centers) + block["offset"]
    assert np.median(np.linalg.norm(aligned - true, axis=1)) < 0.5
    assert block["cameras"]["00"] == pytest.approx(aligned[0].tolist())
    few = GeorefInputs(crs=inputs.crs, gps=dict(list(inputs.gps.items())[:2]))
    assert georeference(cameras, few, {n: 1.0 for n in names}) == (None, no_georef())
    assert georeference(cameras, GeorefInputs(), {}) == (None, no_georef())


# --- the georeferencing inputs: every header form, every bad input at the front door ---------------

from data.dataset import Dataset  # noqa: E402
from data.geotags import crs_name, read_gcp_list, read_geo_txt  # noqa: E402
from data.io import InputError  # noqa: E402
from tasks.check_inputs import check_dataset  # noqa: E402
from tasks.georef import check_output_crs, read_inputs  # noqa: E402

ROWS = ["313371.25 5154602.5 403.1 100.5 80.25 a.jpg gcp1", "313371.25 5154602.5 403.1 40 60 b.jpg gcp1",
        "313391.0 5154610.0 401.0 20 30 a.jpg gcp2", "313391.0 5154610.0 401.0 30 30 b.jpg gcp2",
        "313380.0 5154590.0 410.0 50 50 a.jpg gcp3", "313380.0 5154590.0 410.0 52 49 b.jpg gcp3",
        "313385.0 5154595.0 405.0 60 20 a.jpg check_1", "313385.0 5154595.0 405.0 61 21 b.jpg check_1"]


def _geo_dataset(root, gcp_lines=None, geo_lines=None, gps=(True, True)):
    (root / "images").mkdir(parents=True)
    for name, tagged in zip(("a", "b"), gps):
        if tagged:
            _jpeg_with_gps(root / "images" / f"{name}.jpg", 46.5191, 6.5668, 400.0)
        else:
            from PIL import Image
            Image.new("RGB", (160, 120), (90, 90, 90)).save(root / "images" / f"{name}.jpg")
    if gcp_lines is not None:
        (root / "gcp_list.txt").write_text("\n".join(gcp_lines) + "\n")
    if geo_lines is not None:
        (root / "geo.txt").write_text("\n".join(geo_lines) + "\n")
    return Dataset(root)


@pytest.mark.parametrize("header, epsg", [("EPSG:32632", 32632), ("+proj=utm +zone=32 +datum=WGS84 +units=m +no_defs", 32632),
                                          ("WGS84 UTM 32N", 32632), ("wgs84 utm 54s", 32754), ("WGS84", 4326)])
def test_gcp_files_in_every_header_form_parse(tmp_path, header, epsg):
    path = tmp_path / "gcp_list.txt"
    path.write_text(f"{header}\n# a comment line\n" + "\n".join(ROWS[:2]) + "\n\n" + "313391 5154610 401 20 30 a.jpg\n")
    gcps = read_gcp_list(path)
    assert gcps.crs.to_epsg() == epsg
    first = gcps.points[0]
    assert first.name == "gcp1" and first.position == (313371.25, 5154602.5, 403.1) and not first.check
    assert first.marks == {"a": (100.5, 80.25), "b": (40.0, 60.0)}
    assert gcps.points[1].name == "313391.000_5154610.000_401.000" and gcps.lines[("gcp1", "b")] == 4


def test_check_points_are_held_out_and_a_geographic_gcp_file_lands_in_utm(tmp_path):
    from pyproj import Transformer
    to_lonlat = Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True)
    rows = []
    for row in ROWS:
        x, y, z, *rest = row.split()
        lon, lat = to_lonlat.transform(float(x), float(y))
        rows.append(f"{lon:.10f} {lat:.10f} {z} {' '.join(rest)}")
    dataset = _geo_dataset(tmp_path / "ds", ["WGS84"] + rows)
    inputs = read_inputs(dataset)
    assert crs_name(inputs.crs) == "EPSG:32632"                          # the site's zone
    assert [p.check for p in inputs.control] == [False, False, False, True]
    assert inputs.control[0].position == pytest.approx((313371.25, 5154602.5, 403.1), abs=1e-3)
    assert read_inputs(dataset, "EPSG:2056").crs.to_epsg() == 2056         # --crs: Swiss LV95
    assert set(inputs.gps) == {"a", "b"} and inputs.gps_source == "EXIF"


def test_geo_txt_positions_win_over_exif(tmp_path):
    dataset = _geo_dataset(tmp_path / "ds", geo_lines=["EPSG:32632", "a.jpg 313000.5 5154000.25 399.5"])
    inputs = read_inputs(dataset)
    assert inputs.gps["a"] == pytest.approx((313000.5, 5154000.25, 399.5))
    assert inputs.gps["b"][0] == pytest.approx(to_crs([GeoTag(46.5191, 6.5668, 400.0)], "EPSG:32632")[0][0])
    assert inputs.gps_source == "EXIF and geo.txt" and inputs.warnings == []
    (dataset.root / "geo.txt").write_text("EPSG:32632\na.jpg 313000.5 5154000.25\n")
    assert read_inputs(dataset).warnings == ["1 photo position(s) have no altitude (e.g. a): the alignment leaves "
                                             "them out; give geo.txt a z column"]
    assert read_geo_txt(dataset.root / "geo.txt").crs.to_epsg() == 32632


@pytest.mark.parametrize("gcp_lines, geo_lines, words", [
    (["EPSG:99999"] + ROWS, None, ["gcp_list.txt line 1", "'EPSG:99999' is not a coordinate reference system"]),
    (["EPSG:32632"] + ROWS + ["313371.25 5154602.5 403.1 10 10 missing.jpg gcp1"], None,
     ["gcp_list.txt line 10", "image missing is not in"]),
    (["EPSG:32632"] + ROWS[:-1] + ["313385.0 5154595.0 405.0 161 21 b.jpg check_1"], None,
     ["gcp_list.txt line 9", "mark (161, 21) lies outside b.jpg (160x120)"]),
    (["EPSG:32632"] + ROWS[:4] + ROWS[6:], None, ["gcp_list.txt holds 2 usable control point(s)", "needs 3"]),
    (["EPSG:32632", "313371 5154602 x 10 10 a.jpg gcp1"], None, ["gcp_list.txt line 2", "must be numbers"]),
    (None, ["EPSG:32632", "a.jpg 313000 5154000 400", "b.jpg 313000"], ["geo.txt line 3", "expected 'image_name x y"]),
    (None, ["EPSG:32632", "c.jpg 313000 5154000 400"], ["geo.txt gives positions of 1 image(s) not in"]),
], ids=["unknown-crs", "missing-image", "mark-outside", "two-usable", "bad-number", "geo-short-line", "geo-unknown-image"])
def test_bad_geo_inputs_are_one_line_at_the_front_door(tmp_path, gcp_lines, geo_lines, words):
    dataset = _geo_dataset(tmp_path / "ds", gcp_lines, geo_lines)
    problems, _ = check_dataset(dataset, "facade-deeplab")
    assert len(problems) == 1 and "\n" not in problems[0], problems
    assert all(w in problems[0] for w in words), problems[0]


def test_gps_on_some_photos_only_is_a_warning_and_bad_crs_parameters_are_refused(tmp_path):
    dataset = _geo_dataset(tmp_path / "ds", gps=(True, False))
    problems, warnings = check_dataset(dataset, "facade-deeplab")
    assert problems == [] and any("1 of 2 photos carry a position (none in b)" in w for w in warnings), warnings
    assert check_output_crs("auto") is None and check_output_crs("EPSG:32633") is None
    assert "not a projected CRS in metres" in check_output_crs("EPSG:4326")
    assert "is not a coordinate reference system" in check_output_crs("EPSG:99999")
    with pytest.raises(InputError, match="UTM zone 61 does not exist"):
        parse_crs("WGS84 UTM 61N", "gcp_list.txt line 1")


def test_las_of_a_georeferenced_cloud_is_in_its_crs_to_the_millimetre(tmp_path):
    import laspy
    from data.las import read_las, write_las
    local = np.array([[0.0, 0.0, 0.0], [12.3456, -7.891, 3.2109]])
    offset = [313356.0, 5154601.0, 405.0]
    crs = parse_crs("EPSG:32632", "test")
    write_las(tmp_path / "cloud.las", local.astype(np.float32), np.zeros((2, 3), np.uint8), np.zeros(2, np.uint8),
              crs=crs, offset=offset)
    las = laspy.read(tmp_path / "cloud.las")
    assert las.header.parse_crs() == crs
    assert np.abs(read_las(tmp_path / "cloud.las").xyz - (local.astype(np.float32) + offset)).max() < 0.0006
