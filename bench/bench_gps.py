"""A geotagged capture through the default command: registered photos, the mapper, the dense
cloud, and the registered camera centres against the photos' EXIF GPS after a similarity.

Runs `FullPipeline` with the pipeline's defaults into --output (a temporary folder unless given;
a rerun there reuses what is finished), then fits a similarity (RANSAC, inliers within 10 m) from
the SfM camera centres to the GPS positions in the site's UTM zone (`scoring.gps`) and prints
the horizontal and vertical residual medians, the fitted scale, each photo's residuals with
--per-photo, and where report.html is.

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

    from data.dataset import Dataset
    from data.geotags import read_geotag
    from data.io import read_json
    from scoring.gps import gps_residuals
    from tasks.sfm import SfM, SparseModel
    from workflow import FullPipeline

    output = Path(args.output or tempfile.mkdtemp(prefix="bench-gps-"))
    pipeline = FullPipeline(dataset=args.dataset, output=str(output))
    started = time.perf_counter()
    if not luigi.build([pipeline], local_scheduler=True, workers=1, log_level="WARNING"):
        print(f"the pipeline failed: see {output}")
        return 1
    seconds = time.perf_counter() - started
    report = read_json(pipeline.index_path())
    dataset = Dataset(Path(args.dataset))
    tags = {name: read_geotag(dataset.image_path(name)) for name in dataset.image_names}
    tags = {name: tag for name, tag in tags.items() if tag is not None}
    model = SparseModel(Path(SfM(dataset=args.dataset, output_root=str(output)).output().path))
    gps = gps_residuals(model.cameras, tags)
    sfm, mvs = report["sfm"], report["mvs"]
    print(f"dataset {args.dataset}: {len(dataset.image_names)} photos, {len(tags)} with GPS; pipeline {seconds:.0f} s")
    print(f"registered {sfm['registered']}/{sfm['images']} ({sfm['mapper']} mapper), {sfm['points3d']} sparse points, "
          f"{mvs['dense_points']} dense points, {report['label_transfer']['dense'].get('points', 'n/a')} labelled")
    if gps["gps_horizontal_median_m"] is None:
        print("fewer than three registered photos with GPS: no residuals")
        return 0
    print(f"GPS after a similarity ({gps['crs']}, {gps['inliers']}/{gps['photos']} within 10 m): horizontal median "
          f"{gps['gps_horizontal_median_m']:.2f} m, vertical median {gps['gps_vertical_median_m']:.2f} m, "
          f"scale {gps['scale']:.3f} m per model unit")
    if args.per_photo:
        for name, (h, v) in gps["per_photo"].items():
            print(f"  {name}: {h:.2f} m horizontal, {v:.2f} m vertical")
    print(f"report: {Path(pipeline.index_path()).with_suffix('.html')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
