"""The geometric step's cost: LabelGeometry's core (walls, ground, cues, corrections) timed on the
dense clouds of finished runs, in seconds per million points, and the memory it allocates (numpy
arrays, traced by tracemalloc) on top of its inputs.

Each RUN is a dataset's output folder (OUTPUT/<dataset name>); its newest geometry-* folder names
the MVS, LabelTransfer, LabelDiffusion and SfM folders it was built from.

    .venv/bin/python bench/bench_geometry.py output/synthetic-seed0-12views-960x720 [RUN ...] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.chdir(ROOT)

TARGET_S_PER_MILLION = 10.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per cloud (the best is printed)")
    args = parser.parse_args()
    from data.ply import ply_normals, ply_xyz, read_ply
    from tasks.base import stage_record
    from tasks.geometry import GeometryParams, refine_with_geometry
    from tasks.label_transfer import LabelledClouds
    from tasks.mvs import DenseResult
    from tasks.sfm import SparseModel, read_georef

    worst = 0.0
    for run in args.runs:
        folders = sorted(run.glob("geometry-*"), key=lambda p: p.stat().st_mtime)
        if not folders:
            print(f"{run}: no geometry-* folder (run the pipeline first)")
            return 1
        upstream = {name.split("-")[0]: run / name for name in stage_record(folders[-1])["upstream"]}
        dense = read_ply(DenseResult(upstream["mvs"]).ply_path)
        xyz, normals = ply_xyz(dense), ply_normals(dense)
        diffused = LabelledClouds(upstream["diffusion"]).columns("dense", ("label", "margin"))
        probabilities = LabelledClouds(upstream["transfer"]).probabilities("dense")
        cameras = SparseModel(upstream["sfm"]).cameras
        georef = read_georef(upstream["sfm"])
        times = []
        for attempt in range(args.repeat):
            if attempt == 0:
                tracemalloc.start()
            started = time.perf_counter()
            corrected, structure = refine_with_geometry(xyz, normals, diffused["label"], diffused["margin"],
                                                        probabilities, cameras, georef, GeometryParams())
            times.append(time.perf_counter() - started)
            if attempt == 0:
                _, peak = tracemalloc.get_traced_memory()
                tracemalloc.stop()
        best = min(times[1:] or times)  # the first run also pays for tracing
        per_million = best / len(xyz) * 1e6
        worst = max(worst, per_million)
        print(f"{run.name}: {len(xyz):,} points, {len(structure.walls) if structure else 0} walls, "
              f"{int((corrected.rule != 0).sum()):,} relabelled; {best:.2f} s (best of {len(times)}) = "
              f"{per_million:.2f} s per million points; {peak / 2**20:.0f} MiB allocated at most")
    print(f"target <= {TARGET_S_PER_MILLION:.0f} s per million points: {'met' if worst <= TARGET_S_PER_MILLION else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
