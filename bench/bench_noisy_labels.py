"""What noisy label maps cost, in one run: the built-in scene with its true label maps as the
segmenter (`--segmenter gt`), clean and corrupted both ways (`scenes.corruption`: systematic,
windows +6 px in every view, and per-view, each view's growth in -6..+6 px; 30 % of every map in
wrong blobs), each with MVS's label check on (the default) and off.

Prints per run the dense cloud's completeness and its ratio to the clean run's (the same check),
accuracy, and the dense labels' accuracy: final (after geometry), before geometry, fused, and the
ceiling that the views' labels allow (`label_transfer.dense_views`). This is the figure README
states for `--mvs-label-check`.

    .venv/bin/python bench/bench_noisy_labels.py                       # seed 0, 12 views, 960x720
    .venv/bin/python bench/bench_noisy_labels.py --seed 7 --output OUT   # a training seed, kept
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)  # luigi.cfg and models/ are found from the repository root


def run(dataset: Path, output: Path, label_check: bool) -> dict:
    import luigi

    from workflow import FullPipeline

    pipeline = FullPipeline(dataset=str(dataset), output=str(output), segmenter="gt", mvs_label_check=label_check)
    if not luigi.build([pipeline], local_scheduler=True, workers=1, log_level="WARNING"):
        raise SystemExit(f"the pipeline failed on {dataset}: see {output}")
    return json.loads(Path(pipeline.index_path()).read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--corruption-seed", type=int, default=1)
    parser.add_argument("--output", default=None, help="output folder (default: a temporary one)")
    args = parser.parse_args()
    from scenes.corruption import corrupt_dataset
    from scenes.synthetic import SceneConfig, generate_scene

    output = Path(args.output or tempfile.mkdtemp(prefix="bench-noisy-"))
    name = f"seed{args.seed}-{args.views}views-{args.width}x{args.height}"
    clean = output / "datasets" / f"clean-{name}"
    if not clean.is_dir():
        generate_scene(clean, SceneConfig(seed=args.seed, n_views=args.views, width=args.width, height=args.height))
    datasets = {"clean": clean}
    for kind in ("systematic", "per-view"):
        datasets[kind] = output / "datasets" / f"{kind}-{name}"
        if not datasets[kind].is_dir():
            corrupt_dataset(clean, datasets[kind], seed=args.corruption_seed, kind=kind)
    print(f"built-in scene seed {args.seed}, {args.views} views at {args.width}x{args.height}, --segmenter gt; "
          f"output {output}")
    print(f"{'labels':12s} {'check':6s} {'completeness':>12s} {'of clean':>9s} {'accuracy':>9s} {'labels: final':>14s} "
          f"{'before geometry':>16s} {'fused':>7s} {'views allow':>12s}")
    clean_completeness = {}
    for label_check in (True, False):
        for kind, dataset in datasets.items():
            report = run(dataset, output / "runs", label_check)
            mvs, transfer = report["mvs"], report["label_transfer"]
            if kind == "clean":
                clean_completeness[label_check] = mvs["completeness"]
            ratio = mvs["completeness"] / clean_completeness[label_check]
            print(f"{kind:12s} {'on' if label_check else 'off':6s} {mvs['completeness']:12.4f} {100 * ratio:8.1f}% "
                  f"{mvs['accuracy']:9.4f} {transfer['dense']['accuracy']:14.4f} "
                  f"{transfer['dense_before_geometry']['accuracy']:16.4f} {transfer['dense_fused']['accuracy']:7.4f} "
                  f"{transfer['dense_views']['accuracy_ceiling']:12.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
