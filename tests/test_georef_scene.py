"""Georeferencing with an exact answer: the built-in scene's geolocated variant (12 views, 960x720,
phone-like GPS in the JPEGs' EXIF, six surveyed points of which three are check points) through
SfM, against the scene's true camera centres and surveyed positions."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import luigi
import numpy as np
import pytest

from data.dataset import Dataset
from tasks.sfm import SfM, SparseModel, read_georef

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out


@pytest.fixture(scope="module")
def geo_scene(tmp_path_factory) -> Path:
    from scenes.synthetic import SceneConfig, generate_scene
    root = tmp_path_factory.mktemp("geo") / "facade-geo"
    generate_scene(root, SceneConfig(geo=True))
    return root


def _sfm(dataset: Path, output: Path) -> Path:
    task = SfM(dataset=str(dataset), output_root=str(output), segmenter="gt")
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    return Path(task.output().path)


def _centre_errors(sfm_dir: Path, dataset: Path) -> np.ndarray:
    """Georeferenced camera centres minus the true ones, in the CRS (metres)."""
    georef = read_georef(sfm_dir)
    origin = np.array(json.loads(Dataset(dataset).gt_scene_path.read_text())["geo"]["origin"])
    truth = Dataset(dataset).gt_cameras()
    index = {name: k for k, name in enumerate(truth.names)}
    model = SparseModel(sfm_dir).cameras
    true = np.array([truth.centers[index[name]] for name in model.names]) + origin
    return model.centers + np.array(georef["offset"]) - true


def test_ground_control_points_put_the_model_within_two_centimetres(geo_scene, tmp_path):
    sfm_dir = _sfm(geo_scene, tmp_path / "out")
    georef = read_georef(sfm_dir)
    residuals = georef["residuals"]
    print(f"GCPs: check-point RMSE {residuals['checkpoint_rmse_m']:.4f} m, control {residuals['gcp_rmse_m']:.4f} m")
    assert georef["method"] == "gcp" and georef["crs"] == "EPSG:32632"
    assert residuals["checkpoint_rmse_m"] <= 0.02
    assert residuals["gcp_rmse_m"] <= residuals["checkpoint_rmse_m"]
    assert sorted(p["kind"] for p in residuals["points"] if p["kind"] != "gps") == ["check"] * 3 + ["gcp"] * 3
    assert np.median(np.linalg.norm(_centre_errors(sfm_dir, geo_scene), axis=1)) < 0.1
    record = json.loads((sfm_dir / "stage.json").read_text())
    assert record["summary"]["georef"] == georef


def test_gps_alone_puts_the_cameras_within_phone_accuracy(geo_scene, tmp_path):
    dataset = tmp_path / "facade-geo"
    shutil.copytree(geo_scene, dataset)
    (dataset / "gcp_list.txt").unlink()
    sfm_dir = _sfm(dataset, tmp_path / "out")
    georef = read_georef(sfm_dir)
    errors = _centre_errors(sfm_dir, dataset)
    horizontal = float(np.median(np.hypot(errors[:, 0], errors[:, 1])))
    truth = Dataset(dataset).gt_cameras()
    true_spread = np.linalg.norm(truth.centers - truth.centers.mean(0), axis=1).mean()
    cameras = SparseModel(sfm_dir).cameras
    model = cameras.centers
    scale_error = np.linalg.norm(model - model.mean(0), axis=1).mean() / true_spread - 1
    index = {name: k for k, name in enumerate(truth.names)}
    turned = [cameras.R[k] @ truth.R[index[name]].T for k, name in enumerate(cameras.names)]
    tilt = np.median([np.degrees(np.arccos(np.clip((np.trace(m) - 1) / 2, -1, 1))) for m in turned])
    print(f"GPS only: camera centres {horizontal:.2f} m horizontally from the truth (median), scale error "
          f"{100 * scale_error:+.1f} %, orientation {tilt:.2f} deg off, GPS residual median "
          f"{georef['residuals']['gps_horizontal_median_m']:.2f} m")
    assert georef["method"] == "gps" and georef["residuals"]["checkpoint_rmse_m"] is None
    assert horizontal <= 2.5
    assert abs(scale_error) < 0.15
    assert tilt < 3.0                                   # upright: the cameras' level x axes hold the tilt
