"""Georeferencing against the truth: the built-in scene's geolocated variant through FullPipeline,
once with its ground control points and once with the photos' GPS alone.

Renders the variant (`--BuiltinScene-geo true`: 12 views at 960x720 by default, JPEG photos with
phone-like GPS, gcp_list.txt of six points, three of them check points), runs the default command
on it and on a copy without gcp_list.txt, and prints for each: the method, check-point and
control-point RMSE, the camera centres' horizontal and vertical median error against the true
ones in the CRS, the scale error, and for the labelled LAS whether laspy reads the run's CRS from
its header and how far its points lie from the true surface in CRS coordinates (median distance
to the nearest ground-truth point, which are 2 cm apart), beside the same cloud placed by the true
cameras (what dense matching alone leaves).

    .venv/bin/python bench/bench_georef.py
    .venv/bin/python bench/bench_georef.py --seed 1000 --output OUT
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root


def figures(dataset: Path, output: Path, segmenter: str) -> dict:
    import laspy
    import luigi

    from data.dataset import Dataset
    from data.ply import ply_xyz, read_ply
    from scoring.clouds import neighbour_search
    from scoring.poses import pose_errors
    from tasks.sfm import SfM, SparseModel, read_georef
    from workflow import FullPipeline

    pipeline = FullPipeline(dataset=str(dataset), output=str(output), segmenter=segmenter)
    if not luigi.build([pipeline], local_scheduler=True, workers=1, log_level="WARNING"):
        raise SystemExit(f"the pipeline failed on {dataset}: see {output}")
    sfm_dir = Path(SfM(dataset=str(dataset), output_root=str(output), segmenter=segmenter).output().path)
    georef = read_georef(sfm_dir)
    data = Dataset(dataset)
    scene = json.loads(data.gt_scene_path.read_text())
    origin = np.array(scene["geo"]["origin"])
    truth = data.gt_cameras()
    index = {name: k for k, name in enumerate(truth.names)}
    model = SparseModel(sfm_dir).cameras
    true_centres = np.array([truth.centers[index[name]] for name in model.names])
    errors = model.centers + np.array(georef["offset"]) - (true_centres + origin)
    spread = np.linalg.norm(true_centres - true_centres.mean(0), axis=1).mean()
    scale_error = np.linalg.norm(model.centers - model.centers.mean(0), axis=1).mean() / spread - 1
    report = json.loads(Path(pipeline.index_path()).read_text())
    las_path = Path(pipeline.index_path()).parent / report["artefacts"]["dense_labeled_las"]
    las = laspy.read(las_path)
    points = np.stack([las.x, las.y, las.z], axis=1)
    gt = ply_xyz(read_ply(data.gt_dir / "points.ply")) + origin
    search = neighbour_search(gt - origin)
    distance, _ = search(points - origin, 1)
    # the same cloud placed by the true cameras instead (a similarity from the SfM centres to the true
    # ones): what the dense matching alone leaves, which georeferencing cannot beat
    s, R, t = pose_errors(model, truth)["transform"]
    local = points - np.array(georef["offset"])
    by_truth, _ = search(s * local @ R.T + t, 1)
    return {"method": georef["method"], "crs": georef["crs"], "residuals": georef["residuals"],
            "horizontal": float(np.median(np.hypot(errors[:, 0], errors[:, 1]))),
            "vertical": float(np.median(np.abs(errors[:, 2]))), "scale_error": float(scale_error),
            "las_crs": str(las.header.parse_crs().to_epsg()), "las_points": len(points),
            "las_to_truth_median": float(np.median(distance)), "by_truth_median": float(np.median(by_truth)),
            "report_georef": report.get("georef", {}).get("method")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--segmenter", default="facade-deeplab")
    parser.add_argument("--output", default=None, help="output folder (default: a temporary one)")
    args = parser.parse_args()
    from scenes.synthetic import SceneConfig, generate_scene

    output = Path(args.output or tempfile.mkdtemp(prefix="bench-georef-"))
    with_gcps = output / "datasets" / "gcp" / f"synthetic-seed{args.seed}-geo"
    gps_only = output / "datasets" / "gps" / f"synthetic-seed{args.seed}-geo-gps"
    if not with_gcps.is_dir():
        generate_scene(with_gcps, SceneConfig(seed=args.seed, geo=True))
    if not gps_only.is_dir():
        shutil.copytree(with_gcps, gps_only)
        (gps_only / "gcp_list.txt").unlink()
    print(f"built-in scene seed {args.seed}, geolocated variant, segmenter {args.segmenter}; output {output}")
    for label, dataset in (("GCPs", with_gcps), ("GPS only", gps_only)):
        f = figures(dataset, output / "runs", args.segmenter)
        r = f["residuals"]
        fmt = lambda v, spec=".4f": "n/a" if v is None else format(v, spec)  # noqa: E731
        print(f"{label}: method {f['method']} ({f['crs']}), check-point RMSE {fmt(r['checkpoint_rmse_m'])} m, "
              f"control-point RMSE {fmt(r['gcp_rmse_m'])} m, GPS residual median {fmt(r['gps_horizontal_median_m'], '.2f')} m")
        print(f"  camera centres against the truth: horizontal median {f['horizontal']:.3f} m, vertical median "
              f"{f['vertical']:.3f} m, scale error {100 * f['scale_error']:+.2f} %")
        print(f"  LAS: CRS EPSG:{f['las_crs']} from its header, {f['las_points']} points, median "
              f"{f['las_to_truth_median']:.3f} m from the true surface in CRS coordinates ({f['by_truth_median']:.3f} m "
              f"placed by the true cameras instead); report.json georef {f['report_georef']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
