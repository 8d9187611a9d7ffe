"""The built-in scene at 12, 48 and 96 views: time per image per stage and peak RSS, one run.

Each view count runs `FullPipeline` with the pipeline's defaults (pairing `auto`: exhaustive up to
30 images, retrieval beyond) in a child process of its own, after another child has rendered the
scene, so each peak RSS (`ru_maxrss` of the run's process and of any process it waited for) is that
run's alone. Prints per view count the seconds per image of every stage, their sum and its ratio to
the smallest view count's, peak RSS, how long the next run's check of the whole chain takes
(`FullPipeline.complete()` in a fresh process: every stage folder's files stat'ed), the pairs matched (the pairing's
and SfM's after its first mapping; and, from ground truth, the share of truly overlapping pairs kept by both and by the
pairing alone, and of each image's 10 most overlapping partners), registered images and pose
errors. With `--exhaustive-at N` it also maps that scene from every pair (`--pairing
exhaustive`, same cached Ingest, Segment and Features) and prints the same pairing and pose
figures beside the default's.

    .venv/bin/python bench/bench_scale.py                                 # 12, 48, 96 views
    .venv/bin/python bench/bench_scale.py --views 12 48 --exhaustive-at 48
    .venv/bin/python bench/bench_scale.py --layout street --views 48 --exhaustive-at 48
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
                       ("height", args.height)):
        config.set("BuiltinScene", key, str(value))


def child(args) -> dict:
    """One step in this process: render the scene, run the pipeline, or map it from every pair."""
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
    task = SfM(output_root=str(output), segmenter=args.segmenter, pairing="exhaustive")
    ok = luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    if not ok:
        return {"ok": False}
    requires = task.requires()
    match_dir = Path(requires["match"].output().path)
    truth = GroundTruth(task.dataset_reader())
    images, sfm_dir = IngestedImages(Path(requires["ingest"].output().path)), Path(task.output().path)
    sfm, _ = sfm_block(images, SparseModel(sfm_dir), truth)
    return {"ok": True, "peak_rss_gib": peak_rss_gib(), "sfm": sfm,
            "timings_s": {"match": stage_record(match_dir)["seconds"], "sfm": stage_record(sfm_dir)["seconds"]},
            "matching": pairing_block(stage_record(match_dir)["summary"], read_pairs(match_dir),
                                      read_added_pairs(sfm_dir), images.names, truth)}


def run_child(args, step: str, views: int) -> dict:
    command = [sys.executable, __file__, "--child", step, "--child-views", str(views), "--seed", str(args.seed),
               "--layout", args.layout, "--width", str(args.width), "--height", str(args.height),
               "--segmenter", args.segmenter, "--output", args.output]
    done = subprocess.run(command, stdout=subprocess.PIPE, text=True)
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise SystemExit(f"{step} at {views} views failed (exit {done.returncode}): see {args.output}")
    result = json.loads(lines[-1])
    if not result.get("ok"):
        raise SystemExit(f"{step} at {views} views failed: see {args.output}")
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
            f"{s.get('registered')}/{s.get('images')} | {fmt(s.get('rotation_error_deg_median'), '.4f')} | "
            f"{fmt(s.get('position_error_median'), '.4f')} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, nargs="+", default=[12, 48, 96], help="view counts, the first the base")
    parser.add_argument("--seed", type=int, default=0, help="built-in scene's seed")
    parser.add_argument("--layout", choices=LAYOUTS, default="facade",
                        help="built-in scene's layout: street for an unordered survey whose pairs overlap sparsely")
    parser.add_argument("--width", type=int, default=SceneConfig.width, help="built-in scene's image width")
    parser.add_argument("--height", type=int, default=SceneConfig.height, help="built-in scene's image height")
    parser.add_argument("--segmenter", default="facade-deeplab")
    parser.add_argument("--exhaustive-at", type=int, default=0, help="also map this view count from every pair")
    parser.add_argument("--output", default="", help="output folder to keep (default: a temporary one)")
    parser.add_argument("--json", default="", help="also write the figures to this JSON file")
    parser.add_argument("--child", choices=["render", "pipeline", "check", "exhaustive"], help=argparse.SUPPRESS)
    parser.add_argument("--child-views", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.output = args.output or tempfile.mkdtemp(prefix="bench_scale_")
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
    exhaustive = None
    if args.exhaustive_at:
        if args.exhaustive_at not in runs:
            run_child(args, "render", args.exhaustive_at)
        exhaustive = run_child(args, "exhaustive", args.exhaustive_at)

    base = args.views[0]
    per_image = {v: {k: s / v for k, s in r["timings_s"].items()} for v, r in runs.items()}
    stages = [k for k in STAGE_ORDER if any(k in p for p in per_image.values())]
    print()
    print(f"# bench_scale: built-in scene, {args.layout} layout, seed {args.seed}, {args.width}x{args.height}, "
          f"segmenter {args.segmenter}, output {args.output}")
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
    print()
    print("Pairing and poses (pairs: the pairing's + those SfM matched after its first mapping; % of all: both over "
          "every pair; overlap kept: truly overlapping pairs matched by either, and by the pairing alone; partners "
          "kept: each image's 10 most overlapping partners matched; match s: ConstrainedMatch's, SfM's added pairs "
          "are matched in its own seconds):")
    print()
    print("| run | views | pairing | pairs | % of all | overlap kept % | by pairing % | partners kept % | match s | "
          "registered | rotation err deg | position err |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for v in args.views:
        print(pairing_line("default", v, runs[v]))
    if exhaustive:
        print(pairing_line("exhaustive", args.exhaustive_at, exhaustive))
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "exhaustive": exhaustive}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
