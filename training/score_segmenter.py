"""Score a segmenter on a pinned split of every facade set, in one table.

    python -m training.score_segmenter --segmenter models/facade-deeplab.json --subset recipe_validation
    python -m training.score_segmenter --segmenter CANDIDATE.json --subset heldout --json scores.json

Each set's split is written once as a dataset folder under `--work` (converters.facade_set), then
scored by the pipeline's own `EvaluateSegmentation` (the same Segment stage, at the images' own
resolution up to --max-image-size), so the figures are those a user gets from
`luigi --module workflow EvaluateSegmentation --dataset DIR`. Pixel accuracy and macro F1 are taken
over the classes each set labels (`FacadeSet.annotated`: CMP has no sky or trees to score); the
per-class F1 of building, window and door are printed for every set.

The held-out splits are for one look per shipped model (models/MODEL_CARD.md): choose on
recipe_validation.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from converters.cmpfacade import CMP_FACADE
from converters.facade_set import SPLIT_NAMES
from converters.labelmefacade import LABELMEFACADE, read_split
from converters.parisartdeco import PARIS_ARTDECO
from scoring.segmentation import segmentation_scores

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_SEGMENTATION = REPO_ROOT.parent / "shared" / "segmentation"
# name -> (set, folder in ../shared/segmentation, the split files its stems come from or None: every image)
SETS = {"labelmefacade": (LABELMEFACADE, "labelmefacade", ("train.txt", "test.txt")),
        "cmp": (CMP_FACADE, "cmp-facade-base", None),
        "artdeco": (PARIS_ARTDECO, "paris-artdeco", None)}
SHOWN_CLASSES = ("building", "window", "door")


def dataset_folder(name: str, subset: str, shared: Path, work: Path) -> Path:
    """The dataset folder of `subset` of set `name` under `work`, written where absent."""
    facade_set, folder, split_files = SETS[name]
    out = work / f"{name}-{subset}"
    if not (out / "labels").is_dir():
        src = shared / folder
        facade_set.check_folder(src)
        stems = ([s for f in split_files for s in read_split(src, f)] if split_files
                 else facade_set.all_stems(src))
        tmp = out.with_name(out.name + ".tmp")
        facade_set.convert(src, tmp, facade_set.select(stems, subset))
        tmp.rename(out)
    return out


def score(dataset: Path, segmenter: str, output: Path, max_image_size: int) -> np.ndarray:
    """The confusion matrix of `segmenter` on `dataset` from the report of EvaluateSegmentation,
    run as a user runs it (its own process, from the repository root)."""
    command = [str(Path(sys.executable).with_name("luigi")), "--module", "workflow", "EvaluateSegmentation",
               "--dataset", str(dataset.resolve()), "--segmenter", segmenter, "--output", str(output.resolve()),
               "--max-image-size", str(max_image_size), "--local-scheduler", "--log-level", "WARNING"]
    if subprocess.run(command, cwd=REPO_ROOT).returncode != 0:
        raise SystemExit(f"EvaluateSegmentation failed on {dataset}; see the log above")
    report = json.loads((output / dataset.name / "segmentation_report.json").read_text())
    return np.asarray(report["segmentation"]["confusion"], np.int64)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.score_segmenter", description=__doc__.split("\n\n")[0])
    parser.add_argument("--segmenter", required=True, help="a model name in models/ or a config .json")
    parser.add_argument("--subset", choices=SPLIT_NAMES, default="recipe_validation")
    parser.add_argument("--sets", nargs="+", choices=list(SETS), default=list(SETS))
    parser.add_argument("--shared", type=Path, default=SHARED_SEGMENTATION, help="../shared/segmentation")
    parser.add_argument("--work", type=Path, default=Path("runs/score"), help="dataset folders and outputs")
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--json", type=Path, help="also write the scores here")
    args = parser.parse_args(argv)
    results = {}
    for name in args.sets:
        dataset = dataset_folder(name, args.subset, args.shared, args.work)
        confusion = score(dataset, args.segmenter, args.work / "output", args.max_image_size)
        scores = segmentation_scores(confusion, SETS[name][0].annotated_ids)
        results[name] = {"images": len(list((dataset / "labels").iterdir())), "accuracy": scores["accuracy"],
                         "macro_f1": scores["f1"], "macro_classes": scores["macro_classes"],
                         **{f"{c}_f1": scores["per_class"][c]["f1"] for c in SHOWN_CLASSES}}
    print(f"{args.segmenter} on {args.subset}:")
    print(f"{'set':<14} {'images':>6} {'pixel acc.':>10} {'macro F1':>9} " + " ".join(f"{c:>9}" for c in SHOWN_CLASSES))
    for name, r in results.items():
        print(f"{name:<14} {r['images']:>6} {r['accuracy']:>10.4f} {r['macro_f1']:>9.4f} "
              + " ".join(f"{r[c + '_f1']:>9.4f}" for c in SHOWN_CLASSES))
    if args.json:
        args.json.write_text(json.dumps({"segmenter": args.segmenter, "subset": args.subset, "sets": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
