"""Sparse reconstruction: our stages against plain pycolmap on the same images, in one run.

Plain pycolmap: `extract_features`, `match_exhaustive`, `incremental_mapping`, COLMAP's defaults
(with `camera.txt`: one shared camera with those parameters, held fixed in bundle adjustment).
Ours: Ingest, Segment, Features, ConstrainedMatch, SfM through `luigi.build` into a temporary
output, with the pipeline's default segmenter and feature type unless --segmenter or
--feature-type say otherwise. Both work on the images that our Ingest wrote (downscaled to
--max-image-size), so the comparison is on identical pixels. Prints wall time per step and two
ratios ours / plain: the sparse stages as issue 15 counts them (Segment + Features +
ConstrainedMatch + SfM against extract + match + map), and the same without Segment (the steps
plain COLMAP also does); Ingest is shown apart. Then pose errors against gt/sparse for both.

    .venv/bin/python bench/bench_sparse.py                                  # herzjesu-p8, camera.txt
    .venv/bin/python bench/bench_sparse.py --dataset ../shared/datasets/fountain-p11
    .venv/bin/python bench/bench_sparse.py --no-calibration                 # camera.txt ignored

Our ConstrainedMatch matches once (with the default `--matcher auto` and ratio scope "all", COLMAP's
matcher for SIFT; the exact matcher otherwise), takes the constrained set out of the
unconstrained one, and verifies both (the report compares them); `--baseline` only changes which
database SfM maps. `--repeats N` runs both N times, alternating, and prints each step's median
and the median of the runs' ratios (each run's too). `--json` writes `ratio_with_segment` and
`ratio_without_segment` (those medians) and every run's seconds.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root


def link_dataset(source: Path, dest: Path, calibration: bool) -> Path:
    """A dataset folder of links to source's images/, labels/ and gt/; camera.txt only if asked."""
    dest.mkdir(parents=True)
    for name in ("images", "labels", "gt"):
        if (source / name).exists():
            (dest / name).symlink_to((source / name).resolve())
    if calibration and (source / "camera.txt").is_file():
        shutil.copyfile(source / "camera.txt", dest / "camera.txt")
    return dest


def run_ours(dataset: Path, output: Path, args) -> dict:
    import luigi

    from tasks.base import stage_record
    from tasks.sfm import SfM, SparseModel
    chosen = {name: value for name, value in (("segmenter", args.segmenter), ("feature_type", args.feature_type))
              if value}
    task = SfM(dataset=str(dataset), output_root=str(output), max_image_size=args.max_image_size,
               semantic=not args.baseline, ratio_scope=args.ratio_scope, matcher=args.matcher, **chosen)
    started = time.perf_counter()
    ok = luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    wall = time.perf_counter() - started
    if not ok:
        raise SystemExit(f"our pipeline failed on {dataset}: see {output}")
    requires = task.requires()
    dirs = {"sfm": Path(task.output().path), "match": Path(requires["match"].output().path),
            "ingest": Path(requires["ingest"].output().path)}
    match_requires = requires["match"].requires()
    dirs["features"] = Path(match_requires["features"].output().path)
    dirs["segment"] = Path(match_requires["segment"].output().path)
    seconds = {key: stage_record(path)["seconds"] for key, path in dirs.items()}
    return {"seconds": seconds, "wall": wall, "dirs": dirs, "cameras": SparseModel(dirs["sfm"]).cameras,
            "segmenter": match_requires["segment"].segmenter, "feature_type": task.feature_type,
            "matching": stage_record(dirs["match"])["summary"]}


def run_plain(image_dir: Path, work: Path, intrinsics, num_images: int) -> dict:
    import pycolmap

    from data.cameras import CameraSet
    from tasks.sfm import _stem
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    camera_mode = pycolmap.CameraMode.AUTO
    if intrinsics is not None:
        reader.camera_model = intrinsics.model
        reader.camera_params = ",".join(f"{p:.10g}" for p in intrinsics.params)
        camera_mode = pycolmap.CameraMode.SINGLE
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    seconds = {}
    t = time.perf_counter()
    pycolmap.extract_features(str(database), str(image_dir), camera_mode=camera_mode, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    seconds["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    pycolmap.match_exhaustive(str(database), device=pycolmap.Device.cpu)
    seconds["match"] = time.perf_counter() - t
    options = pycolmap.IncrementalPipelineOptions()
    if intrinsics is not None:  # a known calibration is held fixed
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
    t = time.perf_counter()
    (work / "sparse").mkdir()
    models = pycolmap.incremental_mapping(str(database), str(image_dir), str(work / "sparse"), options)
    seconds["map"] = time.perf_counter() - t
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D())) if models else None
    cameras = None
    if best is not None:
        cameras = CameraSet.from_reconstruction(best)
        cameras.names = [_stem(n) for n in cameras.names]
    return {"seconds": seconds, "cameras": cameras, "images": num_images,
            "reprojection": best.compute_mean_reprojection_error() if best else None,
            "points3d": best.num_points3D() if best else 0}


def errors(cameras, truth) -> dict:
    from scoring.poses import pose_errors
    if cameras is None:
        return {"registered": 0}
    if truth is None:
        return {"registered": len(cameras)}
    result = pose_errors(cameras, truth)
    result.pop("transform", None)
    result.pop("per_image", None)
    result["registered"] = len(cameras)
    return result


def sparse_seconds(o: dict, p: dict) -> tuple[float, float]:
    """Our sparse stages' seconds without Segment (Features, ConstrainedMatch, SfM), and plain's."""
    return o["features"] + o["match"] + o["sfm"], p["extract"] + p["match"] + p["map"]


def sparse_ratios(ours: dict, plain: dict) -> dict:
    """One run's seconds per step and its ratios ours / plain, with Segment and without."""
    o, p = ours["seconds"], plain["seconds"]
    ours_sparse, plain_total = sparse_seconds(o, p)
    return {"ours_seconds": o, "plain_seconds": p, "ours_wall": ours["wall"],
            "ratio_with_segment": (ours_sparse + o["segment"]) / plain_total,
            "ratio_without_segment": ours_sparse / plain_total, "ratio_wall": ours["wall"] / plain_total}


def fmt(value, spec):
    return "n/a" if value is None else format(value, spec)


def main(argv=None) -> int:
    from tasks.features import METHODS
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default=str(ROOT / ".." / "shared" / "datasets" / "herzjesu-p8"))
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--no-calibration", action="store_true", help="ignore the dataset's camera.txt (both runs)")
    parser.add_argument("--segmenter", default="",
                        help="our Segment stage's model (default: the pipeline's, luigi.cfg); 'gt' takes labels/")
    parser.add_argument("--feature-type", default="", choices=("",) + METHODS,
                        help="our Features stage's (default: the pipeline's, luigi.cfg)")
    parser.add_argument("--baseline", action="store_true", help="map our unconstrained matches (--semantic false)")
    parser.add_argument("--ratio-scope", default="all", choices=["all", "label"], help="ConstrainedMatch's ratio_scope")
    parser.add_argument("--matcher", default="auto", choices=["auto", "exact", "colmap"],
                        help="ConstrainedMatch's matcher (auto: colmap for SIFT with ratio scope all)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="run both this many times, alternating, and report each step's median (this "
                             "machine's timings vary by 5-10 %% from run to run)")
    parser.add_argument("--keep", default="", help="keep the work folder here instead of a temporary one")
    parser.add_argument("--json", default="", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    from data.dataset import Dataset
    from tasks.ingest import IngestedImages
    source = Path(args.dataset).expanduser().resolve()
    if not (source / "images").is_dir():
        raise SystemExit(f"{source} has no images/ folder: pass --dataset PATH")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_sparse_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        calibration = not args.no_calibration and (source / "camera.txt").is_file()
        dataset = link_dataset(source, work / "data" / source.name, calibration)
        truth = Dataset(dataset).gt_cameras()

        runs = []
        for k in range(max(1, args.repeats)):  # each of ours from scratch, into an output of its own
            ours = run_ours(dataset, work / f"ours-{k}", args)
            images = IngestedImages(ours["dirs"]["ingest"])
            intrinsics = None
            if calibration:
                w, h = images.size(images.names[0])
                intrinsics = images.intrinsics.scaled(w, h)
            (work / f"plain-{k}").mkdir()
            plain = run_plain(images.dir / "images", work / f"plain-{k}", intrinsics, len(images.names))
            runs.append(sparse_ratios(ours, plain))

        o = {key: median(run["ours_seconds"][key] for run in runs) for key in runs[0]["ours_seconds"]}
        p = {key: median(run["plain_seconds"][key] for run in runs) for key in runs[0]["plain_seconds"]}
        ours_sparse, plain_total = sparse_seconds(o, p)
        with_segment = ours_sparse + o["segment"]
        ratio_with = median(run["ratio_with_segment"] for run in runs)
        ratio_without = median(run["ratio_without_segment"] for run in runs)
        e_ours, e_plain = errors(ours["cameras"], truth), errors(plain["cameras"], truth)
        n = len(images.names)
        from tasks.match import resolved_matcher
        matcher = resolved_matcher(args.matcher, ours["feature_type"], args.ratio_scope)
        print()
        kind = ("baseline (unconstrained)" if args.baseline
                else f"semantic (label-constrained, ratio scope {args.ratio_scope})") + f", matcher {matcher}"
        print(f"# bench_sparse: {source.name}, {n} images at {args.max_image_size} px, "
              f"{'camera.txt held fixed' if calibration else 'no calibration'}, ours: {ours['feature_type']}, "
              f"{kind} matches, segmenter {ours['segmenter']}")
        print()
        if len(runs) > 1:
            print(f"Medians of {len(runs)} runs of each, alternating: each step's seconds, and of the totals and "
                  "the wall time the median of the runs' ratios (not the ratio of the medians beside them); the "
                  "last run's accuracy and matches.")
            print()
        print("| step | ours (s) | plain pycolmap (s) | ours / plain |")
        print("|---|---|---|---|")
        print(f"| features / extract | {o['features']:.1f} | {p['extract']:.1f} | {o['features'] / p['extract']:.2f} |")
        print(f"| matching + verification | {o['match']:.1f} | {p['match']:.1f} | {o['match'] / p['match']:.2f} |")
        print(f"| mapping | {o['sfm']:.1f} | {p['map']:.1f} | {o['sfm'] / p['map']:.2f} |")
        print(f"| segment | {o['segment']:.1f} | - | - |")
        print(f"| **sparse stages with Segment** | **{with_segment:.1f}** | **{plain_total:.1f}** | "
              f"**{ratio_with:.2f}** |")
        print(f"| sparse stages without Segment | {ours_sparse:.1f} | {plain_total:.1f} | {ratio_without:.2f} |")
        print(f"| (ours only) ingest | {o['ingest']:.1f} | - | - |")
        wall, wall_ratio = median(run["ours_wall"] for run in runs), median(run["ratio_wall"] for run in runs)
        print(f"| (ours) luigi.build wall, all of it | {wall:.1f} | {plain_total:.1f} | {wall_ratio:.2f} |")
        print()
        print("| accuracy vs gt/sparse | ours | plain pycolmap |")
        print("|---|---|---|")
        print(f"| registered | {e_ours['registered']}/{n} | {e_plain['registered']}/{n} |")
        for key, label, spec, scale in (("rotation_error_deg_median", "rotation error median (deg)", ".4f", 1),
                                        ("rotation_error_deg_max", "rotation error max (deg)", ".4f", 1),
                                        ("position_error_median", "position error median (mm)", ".2f", 1000),
                                        ("position_error_max", "position error max (mm)", ".2f", 1000)):
            a, b = e_ours.get(key), e_plain.get(key)
            print(f"| {label} | {fmt(a * scale if a is not None else None, spec)} | "
                  f"{fmt(b * scale if b is not None else None, spec)} |")
        m = ours["matching"]
        print()
        print(f"ours: good matches unconstrained {m['good_matches_unconstrained']}, constrained "
              f"{m['good_matches_constrained']} ({fmt(m.get('good_matches_change_pct'), '+.1f')} %), inlier ratio "
              f"{fmt(m['inlier_ratio_unconstrained'], '.3f')} -> {fmt(m['inlier_ratio_constrained'], '.3f')}")
        print(f"plain: {plain['points3d']} points, mean reprojection error {fmt(plain['reprojection'], '.3f')} px")
        if len(runs) > 1:
            print("each run's ratio with Segment: " + ", ".join(f"{run['ratio_with_segment']:.2f}" for run in runs)
                  + "; without: " + ", ".join(f"{run['ratio_without_segment']:.2f}" for run in runs))
        print(f"ratio ours/plain{' (median of the runs)' if len(runs) > 1 else ''}: sparse stages with Segment "
              f"{ratio_with:.2f}, without {ratio_without:.2f} (target <= 1.0)")
        if args.json:
            Path(args.json).write_text(json.dumps({
                "dataset": source.name, "calibration": calibration, "images": n,
                "ours_seconds": o, "plain_seconds": p, "ours_sparse_s": ours_sparse, "plain_s": plain_total,
                "ratio_with_segment": ratio_with, "ratio_without_segment": ratio_without, "runs": runs,
                "ours_errors": e_ours, "plain_errors": e_plain, "matching": m}, indent=2, default=str))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
