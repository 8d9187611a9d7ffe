"""A geotagged capture through the default command: registered photos, the mapper, the dense
cloud, and how the georeferenced camera centres agree with the photos' EXIF GPS.

Runs `FullPipeline` with the pipeline's defaults into --output (a temporary folder unless given;
a rerun there reuses what is finished) and prints from its report.json the registered photos and
mapper, sparse and dense points, and `georef`: the method and CRS, the horizontal and vertical
median residuals of the camera centres against their GPS after the alignment (a similarity,
RANSAC, `tasks.georef`), the scale, each photo's residuals with --per-photo, and where report.html
is.

    .venv/bin/python bench/bench_gps.py                                   # ../shared lund-street
    .venv/bin/python bench/bench_gps.py --dataset DATASET --output OUT --per-photo
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(ROOT.parent / "shared/datasets/lund-street"))
    parser.add_argument("--output", default=None, help="output root (default: a temporary folder)")
    parser.add_argument("--per-photo", action="store_true", help="print every photo's residuals")
    args = parser.parse_args()
    import luigi

    from data.io import read_json
    from workflow import FullPipeline

    output = Path(args.output or tempfile.mkdtemp(prefix="bench-gps-"))
    pipeline = FullPipeline(dataset=args.dataset, output=str(output))
    started = time.perf_counter()
    if not luigi.build([pipeline], local_scheduler=True, workers=1, log_level="WARNING"):
        print(f"the pipeline failed: see {output}")
        return 1
    seconds = time.perf_counter() - started
    report = read_json(pipeline.index_path())
    sfm, mvs, georef = report["sfm"], report["mvs"], report["georef"]
    print(f"dataset {args.dataset}: {sfm['images']} photos; pipeline {seconds:.0f} s")
    print(f"registered {sfm['registered']}/{sfm['images']} ({sfm['mapper']} mapper), {sfm['points3d']} sparse points, "
          f"{mvs['dense_points']} dense points, {report['label_transfer']['dense']['points']} labelled")
    residuals = georef["residuals"]
    if georef["method"] == "none":
        print("not georeferenced (no GPS, or fewer than three registered photos with it)")
        return 0
    print(f"georeferenced by {georef['method']} ({georef['gps_source']}) in {georef['crs']}: camera centres against "
          f"their GPS, horizontal median {residuals['gps_horizontal_median_m']:.2f} m, vertical median "
          f"{residuals['gps_vertical_median_m']:.2f} m; scale {georef['scale']:.3f} m per SfM unit")
    if args.per_photo:
        for point in residuals["points"]:
            if point["kind"] == "gps":
                dx, dy, dz = point["error_m"]
                print(f"  {point['name']}: {np.hypot(dx, dy):.2f} m horizontal, {abs(dz):.2f} m vertical")
    print(f"report: {Path(pipeline.index_path()).with_suffix('.html')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
