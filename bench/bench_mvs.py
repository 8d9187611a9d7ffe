"""Dense matching: every MVS backend on one scene, in one run, scored like Evaluate.

Builds the pipeline up to SfM once (Ingest, Segment, Features, ConstrainedMatch, Mask, SfM through
`luigi.build` into one output), then the MVS stage once per backend on the same inputs. Prints
per backend: seconds per view, depth-map and fusion seconds, dense points, accuracy /
completeness / F-score at tau = 1 % of the object's size, points farther than 10 tau from the
truth, per-class completeness; and MVS time against Features + ConstrainedMatch + SfM of the same
run. A backend that cannot run here (no CUDA for patchmatch-cuda) is listed with the reason.

    .venv/bin/python bench/bench_mvs.py                          # built-in scene, seed 0, --segmenter gt
    .venv/bin/python bench/bench_mvs.py --seed 7                 # a training seed
    .venv/bin/python bench/bench_mvs.py --dataset PATH --segmenter facade-deeplab
    .venv/bin/python bench/bench_mvs.py --param mvs_neighbours=2 --param mvs_consistent_pairs=2

Without ground truth (gt/points.ply) the scores are n/a; times and points still print.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root


def parse_param(text: str) -> tuple[str, object]:
    name, _, value = text.partition("=")
    if not name or not value:
        raise argparse.ArgumentTypeError(f"--param {text!r}: give NAME=VALUE, e.g. mvs_neighbours=2")
    try:
        return name, json.loads(value)
    except json.JSONDecodeError:
        return name, value


def fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="", help="dataset folder (default: the built-in scene)")
    parser.add_argument("--seed", type=int, default=0, help="built-in scene's seed")
    parser.add_argument("--views", type=int, default=12, help="built-in scene's views")
    parser.add_argument("--segmenter", default="gt")
    parser.add_argument("--param", type=parse_param, action="append", default=[],
                        help="an MVS parameter for every backend, NAME=VALUE (repeatable)")
    parser.add_argument("--output", default="", help="output folder to keep (default: a temporary one)")
    parser.add_argument("--json", default="", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    import luigi
    import numpy as np

    from data.ply import ply_xyz, read_ply
    from scoring.clouds import nearest_distances
    from tasks.base import stage_record
    from scoring.truth import GroundTruth
    from tasks.evaluate import mvs_block, sfm_block
    from tasks.ingest import IngestedImages
    from tasks.mvs import MVS, DenseResult, backend_problem
    from tasks.mvs.backends import BACKENDS
    from tasks.sfm import SparseModel

    output = Path(args.output) if args.output else Path(tempfile.mkdtemp(prefix="bench_mvs_"))
    common = {"dataset": args.dataset, "output_root": str(output), "segmenter": args.segmenter,
              **dict(args.param)}
    if not args.dataset:
        luigi.configuration.get_config().set("BuiltinScene", "seed", str(args.seed))
        luigi.configuration.get_config().set("BuiltinScene", "views", str(args.views))
    first = MVS(**common)
    requires = first.requires()
    if not luigi.build(list(requires.values()), local_scheduler=True, workers=1, log_level="WARNING"):
        raise SystemExit(f"the stages before MVS failed: see {output}")
    sfm_dir = Path(requires["sfm"].output().path)
    upstream = requires["sfm"].requires()
    sparse_dirs = {"features": Path(upstream["match"].requires()["features"].output().path),
                   "match": Path(upstream["match"].output().path), "sfm": sfm_dir}
    sparse_seconds = {k: stage_record(d)["seconds"] for k, d in sparse_dirs.items()}
    sparse_total = sum(sparse_seconds.values())
    truth = GroundTruth(first.dataset_reader())
    images = IngestedImages(Path(requires["ingest"].output().path))
    sparse = SparseModel(sfm_dir)
    _, to_truth = sfm_block(images, sparse, truth)
    n_views = len(sparse.cameras)

    rows = {}
    for name in BACKENDS:
        problem = backend_problem(name)
        if problem:
            rows[name] = {"skipped": problem}
            continue
        task = MVS(**common, mvs_backend=name)
        started = time.perf_counter()
        if not luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING"):
            rows[name] = {"skipped": f"MVS failed: see {output}"}
            continue
        wall = time.perf_counter() - started
        result = DenseResult(Path(task.output().path))
        stats = result.stats()
        xyz = ply_xyz(read_ply(result.ply_path))
        block = mvs_block(xyz, stats, truth, to_truth)
        far = None
        if to_truth is not None and truth.xyz is not None and len(xyz):
            far = 100 * float(np.mean(nearest_distances(to_truth(xyz), truth.xyz)[0] > 10 * truth.tau))
        seconds = stage_record(Path(task.output().path))["seconds"]
        rows[name] = {"seconds": seconds, "wall": wall, "per_view_s": stats["depth_seconds"] / max(n_views, 1),
                      "depth_s": stats["depth_seconds"], "fusion_s": stats["fusion_seconds"],
                      "points": block["dense_points"], "accuracy": block["accuracy"],
                      "completeness": block["completeness"], "fscore": block["fscore"], "tau": block["tau"],
                      "far_10tau_pct": far, "per_class": block.get("per_class"),
                      "ratio_to_sparse": seconds / sparse_total}

    scene = Path(args.dataset).name if args.dataset else f"built-in scene, seed {args.seed}, {args.views} views"
    print()
    print(f"# bench_mvs: {scene}, segmenter {args.segmenter}, {n_views} registered views"
          + (f", {dict(args.param)}" if args.param else ""))
    print()
    print(f"Features {sparse_seconds['features']:.1f} s + ConstrainedMatch {sparse_seconds['match']:.1f} s + "
          f"SfM {sparse_seconds['sfm']:.1f} s = {sparse_total:.1f} s")
    print()
    print("| backend | MVS s | s / view (depth) | fusion s | MVS / sparse | points | accuracy | completeness | F | "
          "> 10 tau % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        if "skipped" in r:
            print(f"| {name} | not run: {r['skipped']} |||||||||")
            continue
        print(f"| {name} | {r['seconds']:.1f} | {r['per_view_s']:.2f} | {r['fusion_s']:.1f} | "
              f"{r['ratio_to_sparse']:.2f} | {r['points']:,} | {fmt(r['accuracy'], '.4f')} | "
              f"{fmt(r['completeness'], '.4f')} | {fmt(r['fscore'], '.4f')} | {fmt(r['far_10tau_pct'], '.3f')} |")
    for name, r in rows.items():
        if r.get("per_class"):
            print()
            print(f"{name}, per class at tau = {r['tau']:.3f}: " + ", ".join(
                f"{c} completeness {s['completeness']:.3f} / accuracy {fmt(s['accuracy'], '.4f')}"
                for c, s in r["per_class"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"sparse_seconds": sparse_seconds, "backends": rows}, indent=2))
    print(f"\noutputs in {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
