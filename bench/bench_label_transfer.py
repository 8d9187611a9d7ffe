"""Benchmark of LabelTransfer's dense methods: z-buffered voting vs the plain per-point loop, and
the fusion of every view's class probabilities; then LabelDiffusion's graph and diffusion of the
fused probabilities, in seconds per million points.

    .venv/bin/python bench/bench_label_transfer.py [--points 1000000 --cameras 30 --width 1024
        --height 768 --loop-points 1500 --repeats 3 --splat-radius 1 --k1 0]

The scene is random but shaped like the real thing: a 24 m x 12 m facade with protruding boxes
(pillars, a porch, cars) in front of it and a ground plane, sampled uniformly on its surfaces and
shuffled; the cameras stand on a 100-degree arc 16 m from the facade, looking at it; the label
maps are blocky random class maps (0..7, some unlabeled) and the confidences blocky random values.
Both methods run in this one process, on the same scene, so their ratio is meaningful even on a
loaded machine. The loop runs on a random subset of points (--loop-points) against all cameras;
the vectorised method is also run on that subset, and the two results are compared.
Throughput = points x cameras / seconds (every point-camera pair is projected and tested).
Each point has its face's normal and a colour per face (with noise), as an MVS cloud has.
Memory: the process's peak RSS (resource.getrusage) before and after the timed runs, and the peak
of numpy allocations inside one transfer (tracemalloc; numpy reports its buffers to it).
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from data.cameras import CameraSet  # noqa: E402
from tasks.diffusion import DiffusionParams, diffuse_labels, diffusion_graph  # noqa: E402
from tasks.label_transfer import (TransferParams, fuse_probabilities, transfer_labels,  # noqa: E402
                                  transfer_labels_loop)


def make_scene(n_points: int, n_cameras: int, width: int, height: int, k1: float, seed: int = 0):
    """Points on a facade scene (with normals and colours), cameras on an arc, blocky label,
    confidence and probability maps."""
    rng = np.random.default_rng(seed)
    # Axis-aligned boxes (x0, x1, y0, y1, z0, z1); world y points down, the facade is z = 0 seen
    # from z < 0, the ground is y = 6. The facade and ground are thin slabs: only their visible
    # face is sampled (see below).
    boxes = np.array([
        [-12, 12, -6, 6, 0, 0],          # facade
        [-12, 12, 6, 6, -20, 0],         # ground
        [-9, -8, -6, 6, -1.5, -0.5],     # pillars
        [-3, -2, -6, 6, -1.5, -0.5],
        [2, 3, -6, 6, -1.5, -0.5],
        [8, 9, -6, 6, -1.5, -0.5],
        [-2, 2, -2, 6, -4, -2],          # porch block
        [-7, -3, 4.5, 6, -7, -5],        # cars
        [4, 8, 4.5, 6, -9, -7],
    ], dtype=np.float64)
    faces = []  # (origin, edge a, edge b, area)
    for x0, x1, y0, y1, z0, z1 in boxes:
        corners = {"x": (x0, x1), "y": (y0, y1), "z": (z0, z1)}
        for axis, other in (("x", ("y", "z")), ("y", ("x", "z")), ("z", ("x", "y"))):
            lo, hi = corners[axis]
            for value in ((lo,) if lo == hi else (lo, hi)):
                (a0, a1), (b0, b1) = corners[other[0]], corners[other[1]]
                if a1 == a0 or b1 == b0:
                    continue
                origin = {axis: value, other[0]: a0, other[1]: b0}
                ea = {axis: 0, other[0]: a1 - a0, other[1]: 0}
                eb = {axis: 0, other[0]: 0, other[1]: b1 - b0}
                as_vec = lambda d: np.array([d["x"], d["y"], d["z"]], dtype=np.float64)  # noqa: E731
                faces.append((as_vec(origin), as_vec(ea), as_vec(eb), (a1 - a0) * (b1 - b0)))
    areas = np.array([f[3] for f in faces])
    face = rng.choice(len(faces), size=n_points, p=areas / areas.sum())
    origin = np.array([f[0] for f in faces])[face]
    ea = np.array([f[1] for f in faces])[face]
    eb = np.array([f[2] for f in faces])[face]
    s, t = rng.random((2, n_points, 1))
    points = origin + s * ea + t * eb
    points += rng.normal(scale=0.005, size=points.shape)  # a little MVS-like noise
    normals = np.cross(ea, eb)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    face_colours = rng.integers(40, 220, size=(len(faces), 3))
    colours = np.clip(face_colours[face] + rng.normal(scale=8, size=(n_points, 3)), 0, 255).astype(np.uint8)

    focal = 0.9 * width
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    poses = []
    for angle in np.radians(np.linspace(-50, 50, n_cameras)):
        centre = np.array([16 * np.sin(angle), -1.0 + rng.normal(scale=0.5), -16 * np.cos(angle)])
        target = np.array([0.0, 1.0, 0.0]) + rng.normal(scale=0.5, size=3)
        z = (target - centre) / np.linalg.norm(target - centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        poses.append(np.hstack([R, (-R @ centre)[:, None]]))
    dist = np.zeros((n_cameras, 5))
    dist[:, 0] = k1
    cameras = CameraSet([f"{i:04d}" for i in range(n_cameras)], np.tile(K, (n_cameras, 1, 1)), dist,
                        np.array(poses), np.full(n_cameras, width), np.full(n_cameras, height))
    label_maps, confidences, probability_maps = [], [], []
    for _ in range(n_cameras):
        cells = rng.integers(0, 8, size=(height // 24 + 1, width // 24 + 1)).astype(np.uint8)
        label_maps.append(cv2.resize(cells, (width, height), interpolation=cv2.INTER_NEAREST))
        conf = rng.uniform(0.3, 1.0, size=(height // 48 + 1, width // 48 + 1)).astype(np.float32)
        confidences.append(cv2.resize(conf, (width, height), interpolation=cv2.INTER_LINEAR))
        cells = np.round(255 * rng.dirichlet(np.ones(8), size=(height // 24 + 1) * (width // 24 + 1))).astype(np.uint8)
        cells = cells.reshape(height // 24 + 1, width // 24 + 1, 8)
        probability_maps.append(np.concatenate([cv2.resize(cells[..., k:k + 4], (width, height),
                                                           interpolation=cv2.INTER_NEAREST) for k in (0, 4)], axis=2))
    return points, normals, colours, cameras, label_maps, confidences, probability_maps


PROJECTIONS_TARGET = 10e6  # points x cameras per second, voting and fusion alike
DIFFUSION_TARGET_S = 10.0  # seconds per million points, graph and diffusion together


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--cameras", type=int, default=30)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--height", type=int, default=768)
    parser.add_argument("--loop-points", type=int, default=1500,
                        help="points in the per-point loop's sample (0 skips the loop)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the vectorised method")
    parser.add_argument("--splat-radius", type=int, default=1)
    parser.add_argument("--depth-tolerance", type=float, default=0.01)
    parser.add_argument("--chunk-size", type=int, default=TransferParams().chunk_size)
    parser.add_argument("--k1", type=float, default=0.0, help="radial distortion of every camera")
    parser.add_argument("--no-confidence", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    points, normals, colours, cameras, label_maps, confidences, probability_maps = make_scene(args.points, args.cameras, args.width,
                                                          args.height, args.k1, args.seed)
    params = TransferParams(depth_tolerance=args.depth_tolerance, splat_radius=args.splat_radius,
                            use_confidence=not args.no_confidence, chunk_size=args.chunk_size)
    conf = None if args.no_confidence else confidences
    pairs = args.points * args.cameras
    print(f"scene: {args.points} points x {args.cameras} cameras at {args.width}x{args.height}, "
          f"k1={args.k1}, {params} (built in {time.perf_counter() - t0:.1f} s)")
    rss_before = peak_rss_mib()

    times, cpu_times = [], []
    for _ in range(max(1, args.repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        result = transfer_labels(points, cameras, label_maps, conf, params)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    best, median = min(times), float(np.median(times))
    vec_rate = pairs / best
    print(f"transfer_labels (z-buffer on): wall {', '.join(f'{t:.2f}' for t in times)} s "
          f"(cpu {', '.join(f'{t:.2f}' for t in cpu_times)} s); best {best:.2f} s = "
          f"{vec_rate / 1e6:.1f} M projections/s (median {pairs / median / 1e6:.1f} M/s; "
          f"per cpu-second {pairs / min(cpu_times) / 1e6:.1f} M/s)")
    print(f"  labeled {100 * np.mean(result.labels > 0):.1f} %, ambiguous {100 * result.ambiguous.mean():.2f} %, "
          f"mean votes {result.votes.mean():.1f}, mean agreement {result.agreement[result.votes > 0].mean():.3f}")
    fusion_times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        fused = fuse_probabilities(points, cameras, probability_maps, params)
        fusion_times.append(time.perf_counter() - t0)
    fusion_rate = pairs / min(fusion_times)
    print(f"fuse_probabilities (z-buffer on, {probability_maps[0].shape[2]} classes, classes summed): "
          f"wall {', '.join(f'{t:.2f}' for t in fusion_times)} s; best {min(fusion_times):.2f} s = "
          f"{fusion_rate / 1e6:.1f} M projections/s; labeled {100 * np.mean(fused.labels > 0):.1f} %")
    diffusion = DiffusionParams()
    diffusion_times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        graph = diffusion_graph(points, normals, colours, diffusion)
        t1 = time.perf_counter()
        diffused = diffuse_labels(fused.probabilities, fused.views, graph, diffusion)
        diffusion_times.append((t1 - t0, time.perf_counter() - t1))
    graph_s, steps_s = min(diffusion_times, key=sum)
    diffusion_per_million = (graph_s + steps_s) / args.points * 1e6
    print(f"diffusion ({diffusion}): graph {graph_s:.2f} s + {diffusion.iterations} steps {steps_s:.2f} s = "
          f"{diffusion_per_million:.2f} s per million points (best of {len(diffusion_times)}); "
          f"{100 * np.mean(diffused.labels != fused.labels):.1f} % relabelled")
    rss_after = peak_rss_mib()

    tracemalloc.start()
    transfer_labels(points, cameras, label_maps, conf, params)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"memory: peak RSS {rss_before:.0f} MiB after building the scene, {rss_after:.0f} MiB after "
          f"the timed runs; peak allocations inside one transfer {traced_peak / 2**20:.0f} MiB "
          f"(inputs: points {points.nbytes / 2**20:.0f} MiB, label maps "
          f"{sum(m.nbytes for m in label_maps) / 2**20:.0f} MiB, confidences "
          f"{sum(c.nbytes for c in confidences) / 2**20:.0f} MiB)")

    if args.loop_points > 0:
        rng = np.random.default_rng(args.seed + 1)
        sample = points[np.sort(rng.choice(args.points, size=min(args.loop_points, args.points),
                                           replace=False))]
        loop_pairs = len(sample) * args.cameras
        t0, c0 = time.perf_counter(), time.process_time()
        loop = transfer_labels_loop(sample, cameras, label_maps, conf, params)
        loop_time, loop_cpu = time.perf_counter() - t0, time.process_time() - c0
        loop_rate = loop_pairs / loop_time
        same = transfer_labels(sample, cameras, label_maps, conf, params)
        agree = (np.array_equal(loop.labels, same.labels) and np.array_equal(loop.votes, same.votes)
                 and np.array_equal(loop.ambiguous, same.ambiguous)
                 and np.allclose(loop.agreement, same.agreement, rtol=1e-6, atol=0))
        print(f"transfer_labels_loop on {len(sample)} points x {args.cameras} cameras: wall "
              f"{loop_time:.2f} s (cpu {loop_cpu:.2f} s) = {loop_rate / 1e6:.3f} M projections/s; "
              f"same answer as transfer_labels on that sample: {agree}")
        print(f"speed-up (vectorised best / loop): {vec_rate / loop_rate:.0f}x")
    for name, rate in (("voting", vec_rate), ("fusion", fusion_rate)):
        print(f"target >= {PROJECTIONS_TARGET / 1e6:.0f} M projections/s, {name}: "
              f"{'met' if rate >= PROJECTIONS_TARGET else 'NOT met'}")
    print(f"target <= {DIFFUSION_TARGET_S:.0f} s per million points, diffusion: "
          f"{'met' if diffusion_per_million <= DIFFUSION_TARGET_S else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
