"""The built-in scene at 12, 48 and 96 views: time per image per stage and peak RSS, one run.

Each view count runs `FullPipeline` with the pipeline's defaults (pairing `auto`: exhaustive up to
30 images, retrieval beyond) in a child process of its own, after another child has rendered the
scene, so each peak RSS (`ru_maxrss` of the run's process and of any process it waited for) is that
run's alone. Prints per view count the seconds per image of every stage, their sum and its ratio to
the smallest view count's, peak RSS, how long the next run's check of the whole chain takes
(`FullPipeline.complete()` in a fresh process: every stage folder's files stat'ed), the pairs matched (the pairing's
and SfM's after its first mapping; and, from ground truth, the share of truly overlapping pairs kept by both and by the
pairing alone, and of each image's 10 most overlapping partners), registered images and pose
errors. With `--sparse-at N` it also runs the sparse stages alone at that view count (same cached
Ingest, Segment and Features; ConstrainedMatch too where the pairing is the same) once per
`--sparse PAIRING/MAPPER` (default: every pair, mapped incrementally), and prints the same
pairing and pose figures with SfM's seconds beside the default's: two mappers on one pairing are
two mappers on the same matches. `--geo` renders the photos with GPS in their EXIF (phone-like
noise, `scenes.georef`), which spatial pairing and georeferencing read; `--spatial-sweep K ...`
then also prints, at `--sparse-at`, how the spatial pairs alone (each photo's K nearest by GPS,
`tasks.pairing.spatial_pairs`) hold the truly overlapping pairs, for each K.

    .venv/bin/python bench/bench_scale.py                                 # 12, 48, 96 views
    .venv/bin/python bench/bench_scale.py --views 12 48 --sparse-at 48
    .venv/bin/python bench/bench_scale.py --layout street --views 48 --sparse-at 48
    .venv/bin/python bench/bench_scale.py --layout street --geo --views --sparse-at 48 \
        --sparse retrieval/auto spatial/auto                              # the pairings alone
    .venv/bin/python bench/bench_scale.py --layout street --geo --views --sparse-at 240 \
        --sparse auto/incremental auto/global                             # two mappers, same matches
    .venv/bin/python bench/bench_scale.py --layout street --geo --views --sparse-at 48 --sparse \
        --spatial-sweep 3 5 8 10 15 20                                    # spatial neighbours, tuning
    .venv/bin/python bench/bench_scale.py --views 96 --width 320 --height 240   # the chain check, quickly

On the facade layout every pair of views overlaps (an arc before one building), so only the share
of each image's closest partners says how well retrieval pairs; the street layout (buildings side
by side, photos in no order) is where the share of truly overlapping pairs kept means something.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root

from scenes.layout import LAYOUTS, SceneConfig  # noqa: E402 (after the path is set)

STAGE_ORDER = ("ingest", "segment", "features", "match", "mask", "sfm", "mvs", "transfer", "diffusion", "mesh",
               "evaluate")


def peak_rss_gib() -> float:
    """The largest resident set of this process and of the processes it waited for (GiB)."""
    kib = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    return kib / 2 ** 20


def peak_stage(output: Path) -> str | None:
    """The stage of this process that raised its peak RSS to the last value its stages recorded."""
    from data.io import read_json
    built = [read_json(p) for p in output.glob("*/*/stage.json")]
    built = sorted((r["built"]["finished"], r["built"].get("peak_rss_mib", 0), r["stage"]) for r in built
                   if r.get("built", {}).get("pid") == os.getpid())
    if not built:
        return None
    top = max(peak for _, peak, _ in built)
    return next(stage for _, peak, stage in built if peak == top)


def _configure(args, views: int) -> None:
    import luigi
    config = luigi.configuration.get_config()
    for key, value in (("seed", args.seed), ("views", views), ("layout", args.layout), ("width", args.width),
                       ("height", args.height), ("geo", str(args.geo).lower())):
        config.set("BuiltinScene", key, str(value))


def child(args) -> dict:
    """One step in this process: render the scene, run the pipeline, or run its sparse stages
    with one pairing and one mapper (`--child-sparse`)."""
    import luigi

    from tasks.builtin_scene import BuiltinScene
    from tasks.base import stage_record
    _configure(args, args.child_views)
    output = Path(args.output)
    if args.child == "render":
        ok = luigi.build([BuiltinScene(output_root=str(output))], local_scheduler=True, workers=1,
                         log_level="WARNING")
        return {"ok": ok}
    if args.child == "pipeline":
        from data.io import read_json
        from workflow import FullPipeline
        task = FullPipeline(output=str(output), segmenter=args.segmenter)
        ok = luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
        report = read_json(task.index_path()) if ok else {}
        return {"ok": ok, "peak_rss_gib": peak_rss_gib(), "peak_stage": peak_stage(output),
                "timings_s": report.get("timings_s", {}),
                "matching": report.get("matching", {}), "sfm": report.get("sfm", {}),
                "mvs_fscore": (report.get("mvs") or {}).get("fscore")}
    if args.child == "sweep":
        return {"ok": True, "sweep": spatial_sweep(BuiltinScene(output_root=str(output)).dataset_root(),
                                                   args.spatial_sweep)}
    if args.child == "check":  # the next run's check of the chain, in a fresh process as a rerun makes it
        from workflow import FullPipeline
        task = FullPipeline(output=str(output), segmenter=args.segmenter)
        started = time.perf_counter()
        whole = task.complete()
        return {"ok": whole, "complete_s": time.perf_counter() - started}
    from scoring.truth import GroundTruth
    from tasks.evaluate import pairing_block, sfm_block
    from tasks.ingest import IngestedImages
    from tasks.match import read_pairs
    from tasks.sfm import SfM, SparseModel, read_added_pairs
    pairing, mapper = args.child_sparse.split("/")
    task = SfM(output_root=str(output), segmenter=args.segmenter, pairing=pairing, mapper=mapper)
    ok = luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    if not ok:
        return {"ok": False}
    requires = task.requires()
    match_dir = Path(requires["match"].output().path)
    truth = GroundTruth(task.dataset_reader())
    images, sfm_dir = IngestedImages(Path(requires["ingest"].output().path)), Path(task.output().path)
    sfm, _ = sfm_block(images, SparseModel(sfm_dir), truth)
    sfm["mapper"] = stage_record(sfm_dir)["summary"]["mapper"]
    return {"ok": True, "peak_rss_gib": peak_rss_gib(), "sfm": sfm,
            "timings_s": {"match": stage_record(match_dir)["seconds"], "sfm": stage_record(sfm_dir)["seconds"]},
            "matching": pairing_block(stage_record(match_dir)["summary"], read_pairs(match_dir),
                                      read_added_pairs(sfm_dir), images.names, truth)}


def spatial_sweep(root: Path, counts: list[int]) -> list[dict]:
    """Per neighbour count: the spatial pairs alone by the photos' GPS, against the truth."""
    from data.dataset import Dataset
    from scoring.truth import GroundTruth
    from tasks.evaluate import pair_overlap
    from tasks.georef import read_inputs
    from tasks.pairing import spatial_pairs
    dataset = Dataset(root)
    truth, names = GroundTruth(dataset), dataset.image_names
    overlap = pair_overlap(truth.xyz, truth.cameras.subset([truth.cameras.names.index(n) for n in names]))
    overlapping, positions = overlap.pairs(), read_inputs(dataset).gps
    rows = []
    for k in counts:
        pairs = {tuple(sorted(pair)) for pair in spatial_pairs(names, positions, k)}
        rows.append({"neighbours": k, "pairs": len(pairs), "pairs_share": len(pairs) / (len(names) * (len(names) - 1) / 2),
                     "overlapping_kept": len(pairs & overlapping) / len(overlapping),
                     "overlapping_share": len(pairs & overlapping) / len(pairs),
                     "closest_partners_kept": overlap.closest_kept(pairs)})
    return rows


def run_child(args, step: str, views: int, sparse: str = "") -> dict:
    command = [sys.executable, __file__, "--child", step, "--child-views", str(views), "--seed", str(args.seed),
               "--layout", args.layout, "--width", str(args.width), "--height", str(args.height),
               "--segmenter", args.segmenter, "--output", args.output, *(["--geo"] if args.geo else []),
               *(["--child-sparse", sparse] if sparse else []),
               *(["--spatial-sweep", *map(str, args.spatial_sweep)] if args.spatial_sweep else [])]
    done = subprocess.run(command, stdout=subprocess.PIPE, text=True)
    lines = done.stdout.strip().splitlines()
    what = f"{step} {sparse}".strip()
    if done.returncode != 0 or not lines:
        raise SystemExit(f"{what} at {views} views failed (exit {done.returncode}): see {args.output}")
    result = json.loads(lines[-1])
    if not result.get("ok"):
        raise SystemExit(f"{what} at {views} views failed: see {args.output}")
    return result


def fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def pairing_line(label: str, views: int, r: dict) -> str:
    m, s = r["matching"], r["sfm"]
    share = lambda key: fmt(None if m.get(key) is None else 100 * m[key], ".1f")  # noqa: E731
    return (f"| {label} | {views} | {m.get('pairing')} | {m.get('pairs')} + {m.get('pairs_added_by_sfm')} | "
            f"{share('pairs_matched_share')} | "
            f"{share('overlapping_pairs_kept')} | {share('overlapping_pairs_kept_by_pairing')} | "
            f"{share('closest_partners_kept')} | {r['timings_s'].get('match', 0):.1f} | "
            f"{s.get('mapper')} | {fmt(r['timings_s'].get('sfm'), '.1f')} | {s.get('registered')}/{s.get('images')} | "
            f"{fmt(s.get('rotation_error_deg_median'), '.4f')} | "
            f"{fmt(s.get('position_error_median'), '.4f')} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, nargs="*", default=[12, 48, 96],
                        help="view counts of whole runs, the first the base (none: --sparse-at alone)")
    parser.add_argument("--seed", type=int, default=0, help="built-in scene's seed")
    parser.add_argument("--layout", choices=LAYOUTS, default="facade",
                        help="built-in scene's layout: street for an unordered survey whose pairs overlap sparsely")
    parser.add_argument("--width", type=int, default=SceneConfig.width, help="built-in scene's image width")
    parser.add_argument("--height", type=int, default=SceneConfig.height, help="built-in scene's image height")
    parser.add_argument("--segmenter", default="facade-deeplab")
    parser.add_argument("--geo", action="store_true", help="photos with GPS in their EXIF")
    parser.add_argument("--sparse-at", type=int, default=0, help="also run the sparse stages alone at this view count")
    parser.add_argument("--sparse", nargs="*", default=["exhaustive/incremental"],
                        help="PAIRING/MAPPER of each --sparse-at run (none: no run)")
    parser.add_argument("--spatial-sweep", type=int, nargs="*", default=[],
                        help="at --sparse-at (with --geo): the spatial pairs alone for each of these neighbour counts")
    parser.add_argument("--output", default="", help="output folder to keep (default: a temporary one)")
    parser.add_argument("--json", default="", help="also write the figures to this JSON file")
    parser.add_argument("--child", choices=["render", "pipeline", "check", "sparse", "sweep"], help=argparse.SUPPRESS)
    parser.add_argument("--child-sparse", default="", help=argparse.SUPPRESS)
    parser.add_argument("--child-views", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.output = args.output or tempfile.mkdtemp(prefix="bench_scale_")
    for run in args.sparse:
        if run.count("/") != 1:
            parser.error(f"--sparse {run}: give PAIRING/MAPPER, e.g. spatial/auto")
    if not args.views and not args.sparse_at:
        parser.error("nothing to run: give --views, --sparse-at or both")
    if any(k < 1 for k in args.spatial_sweep):
        parser.error("--spatial-sweep: neighbour counts are 1 or more")
    if args.spatial_sweep and not (args.geo and (args.sparse_at or args.child)):
        parser.error("--spatial-sweep needs --geo (the photos' GPS) and --sparse-at (the view count)")
    if args.child:
        print(json.dumps(child(args)))
        return 0

    runs = {}
    for views in args.views:
        run_child(args, "render", views)
        runs[views] = run_child(args, "pipeline", views)
        runs[views]["complete_s"] = run_child(args, "check", views)["complete_s"]
        print(f"{views} views: {sum(runs[views]['timings_s'].values()):.0f} s, peak RSS "
              f"{runs[views]['peak_rss_gib']:.2f} GiB (reached in {runs[views]['peak_stage']})", flush=True)
    sparse, sweep = {}, []
    if args.sparse_at:
        if args.sparse_at not in runs:
            run_child(args, "render", args.sparse_at)
        for run in args.sparse:
            sparse[run] = run_child(args, "sparse", args.sparse_at, run)
            print(f"{run} at {args.sparse_at} views: SfM {sparse[run]['timings_s']['sfm']:.1f} s", flush=True)
        sweep = run_child(args, "sweep", args.sparse_at)["sweep"] if args.spatial_sweep else []

    print()
    print(f"# bench_scale: built-in scene, {args.layout} layout{' with GPS' if args.geo else ''}, seed {args.seed}, "
          f"{args.width}x{args.height}, segmenter {args.segmenter}, output {args.output}")
    if runs:
        whole_runs(args, runs)
    if runs or sparse:
        print()
        print("Pairing and poses (pairs: the pairing's + those SfM matched after its first mapping; % of all: both over "
              "every pair; overlap kept: truly overlapping pairs matched by either, and by the pairing alone; partners "
              "kept: each image's 10 most overlapping partners matched; match s: ConstrainedMatch's, SfM's added pairs "
              "are matched in its own seconds; sfm s: SfM's, its mapping included):")
        print()
        print("| run | views | pairing | pairs | % of all | overlap kept % | by pairing % | partners kept % | match s | "
              "mapper | sfm s | registered | rotation err deg | position err |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for v in args.views:
            print(pairing_line("default", v, runs[v]))
        for run, result in sparse.items():
            print(pairing_line(run, args.sparse_at, result))
    if sweep:
        print()
        print(f"Spatial pairs alone at {args.sparse_at} views (each photo with its K nearest by GPS; overlap kept: "
              "of the pairs that truly overlap, the share paired; precision: of the pairs, the share that truly "
              "overlap):")
        print()
        print("| K | pairs | % of all | overlap kept % | precision % | partners kept % |")
        print("|---|---|---|---|---|---|")
        for row in sweep:
            print(f"| {row['neighbours']} | {row['pairs']} | {100 * row['pairs_share']:.1f} | "
                  f"{100 * row['overlapping_kept']:.1f} | {100 * row['overlapping_share']:.1f} | "
                  f"{100 * row['closest_partners_kept']:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "sparse": sparse, "spatial_sweep": sweep}, indent=2))
    return 0


def whole_runs(args, runs: dict) -> None:
    """The whole runs' table: seconds per image per stage, peak RSS, the chain check."""
    base = args.views[0]
    per_image = {v: {k: s / v for k, s in r["timings_s"].items()} for v, r in runs.items()}
    stages = [k for k in STAGE_ORDER if any(k in p for p in per_image.values())]
    print()
    print("Seconds per image per stage:")
    print()
    print("| views | " + " | ".join(stages) + f" | total | total / {base} views' | peak RSS GiB | peak in "
          "| complete() s |")
    print("|---" * (len(stages) + 6) + "|")
    for v in args.views:
        total = sum(per_image[v].values())
        ratio = total / sum(per_image[base].values())
        print(f"| {v} | " + " | ".join(fmt(per_image[v].get(k), ".2f") for k in stages)
              + f" | {total:.2f} | {ratio:.2f} | {runs[v]['peak_rss_gib']:.2f} | {runs[v]['peak_stage']} "
              f"| {runs[v]['complete_s']:.3f} |")


if __name__ == "__main__":
    sys.exit(main())
