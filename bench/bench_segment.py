"""Benchmark of segmentation speed: seconds per image (and images per second) at a given size,
one process, onnxruntime on the CPU, through the pipeline's own `OnnxSegmenter.predict` (resize or
tiles, class reduction, softmax on the model's grid, bilinear resizing of the quantised
probabilities, labels and confidence: everything Segment does per image except reading and writing
files).

    .venv/bin/python bench/bench_segment.py [--segmenter facade-deeplab] [--size 1024] [--images DIR]
        [--count 8] [--repeats 2] [--threads N]

Images: the first --count photos of --images (default ../shared LabelMeFacade, else random noise),
scaled so that their longest side is --size. The first prediction (warm-up) is not timed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from data.io import read_rgb  # noqa: E402
from tasks.segment.model import ModelConfig, OnnxSegmenter, default_threads  # noqa: E402

DEFAULT_IMAGES = Path(__file__).resolve().parents[2] / "shared" / "segmentation" / "labelmefacade" / "images"


def load_images(folder: Path, count: int, size: int) -> list[np.ndarray]:
    images = []
    if folder.is_dir():
        for path in sorted(folder.iterdir())[:count]:
            rgb = read_rgb(path)
            s = size / max(rgb.shape[:2])
            images.append(cv2.resize(rgb, (round(rgb.shape[1] * s), round(rgb.shape[0] * s)),
                                     interpolation=cv2.INTER_LINEAR))
    if not images:
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 255, (size * 3 // 4, size, 3), dtype=np.uint8) for _ in range(count)]
    return images


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--segmenter", default="facade-deeplab")
    parser.add_argument("--size", type=int, default=1024, help="longest image side")
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES)
    parser.add_argument("--count", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0: default)")
    parser.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = parser.parse_args(argv)
    config = ModelConfig.load(args.segmenter)
    segmenter = OnnxSegmenter(config, threads=args.threads or None)
    images = load_images(args.images, args.count, args.size)
    segmenter.predict(images[0])  # warm-up
    times = []
    for _ in range(args.repeats):
        for im in images:
            t = time.perf_counter()
            segmenter.predict(im)
            times.append(time.perf_counter() - t)
    result = {"segmenter": args.segmenter, "size": args.size, "images": len(images), "runs": len(times),
              "threads": args.threads or default_threads(),
              "seconds_per_image_median": float(np.median(times)), "seconds_per_image_mean": float(np.mean(times)),
              "images_per_second": float(1.0 / np.median(times))}
    print(json.dumps(result, indent=1))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
