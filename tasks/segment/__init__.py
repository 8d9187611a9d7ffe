"""Segment stage: label maps, confidences and class probabilities of every image.

The model core is `tasks.segment.model` (`ModelConfig`, `OnnxSegmenter`); this module holds the
stage's files (each reader beside its writer), the loop over a block of images and the thin Luigi
tasks. `--segmenter gt` takes the dataset's own label maps instead of a model.
"""
from __future__ import annotations

import queue
import time
from pathlib import Path
from typing import Sequence

import cv2
import luigi
import numpy as np
import pyarrow as pa
from luigi.util import inherits

from data.classes import NUM_CLASSES
from data.dataset import Dataset
from data.io import InputError, read_label_map, read_table, write_label_map, write_png, write_table
from tasks.blocks import BlockedStage, ImageBlock
from tasks.ingest import Ingest, IngestedImages
from tasks.params import shared_parameter
from tasks.segment.model import (CLASSES_PER_GROUP, ClassProbabilities, ModelConfig, OnnxSegmenter, default_threads,
                                 upsample_probabilities)
from tasks.threads import map_in_threads

GT_SEGMENTER = "gt"
LABELS_DIR, CONFIDENCE_DIR, SEGMENT_TABLE = "labels", "confidence", "segment.parquet"
PROBABILITIES_DIR = "probabilities"


def _probability_files(folder: Path, name: str) -> list[Path]:
    return [Path(folder) / f"{name}.{k}.png" for k in range(NUM_CLASSES // CLASSES_PER_GROUP)]


def write_probabilities(folder: Path, name: str, probabilities: ClassProbabilities) -> None:
    """Each class's probability on the grid of the model's logits (`ClassProbabilities.groups`: a
    whole-image model's output cropped to the image, 512 x 341 for a 3:2 photo of any size; a
    tiled model's, the image's size), quantised to 1/255, four classes per lossless PNG:
    <name>.0.png holds classes 0-3, <name>.1.png 4-7."""
    for group, path in zip(probabilities.groups, _probability_files(folder, name)):
        write_png(path, group)


def read_probabilities(folder: Path, name: str, image_hw: Sequence[int]) -> np.ndarray:
    """(H, W, NUM_CLASSES) uint8 for an image of `image_hw`: `write_probabilities`' grids
    (value/255 = probability) resized as Segment resized them for its labels."""
    parts = []
    for path in _probability_files(folder, name):
        group = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if group is None or group.ndim != 3 or group.shape[2] != CLASSES_PER_GROUP:
            raise InputError(f"cannot read {path} as {CLASSES_PER_GROUP} classes' probabilities: run Segment again "
                             "(delete its folder)")
        parts.append(upsample_probabilities(group, image_hw))
    return np.concatenate(parts, axis=2)


SEGMENT_SCHEMA = pa.schema([
    ("name", pa.string()), ("seconds", pa.float32()), ("mean_confidence", pa.float32()),
    ("class_fractions", pa.list_(pa.float32(), NUM_CLASSES)),
])


# images segmented at once (each network on one core, reading and PNG work beside it), where the
# largest is at most TWO_IN_FLIGHT_PIXELS: an image in flight holds up to ~55 bytes per pixel (a
# tiled model's full-size float logits: 1.3 GB at 24 MP)
IMAGES_IN_FLIGHT = 2
TWO_IN_FLIGHT_PIXELS = 8_000_000


def segment_images(images: IngestedImages, names: Sequence[str], dataset: Dataset, segmenter: str, out_dir: Path,
                   progress=None) -> dict:
    """Label the ingested images `names`: labels/<name>.png, confidence/<name>.png (value/255), each
    class's probability (`write_probabilities`) and the segment table's columns (`seconds`: from an
    image's start to its end, `IMAGES_IN_FLIGHT` images at a time up to `TWO_IN_FLIGHT_PIXELS`, one
    beyond). `segmenter` "gt" takes the dataset's labels/ (confidence 1; the probabilities are those
    labels, one-hot).

    The network is three fifths of an image's CPU time on a 1600-px photo (0.16 of 0.27 s; reading
    the photo 0.04 s); reading, resizing and PNG encoding release the GIL, so two images in threads
    keep both cores busy, each image's network in a session of its own on its share of the CPUs
    (Herz-Jesu's 8 photos on 2 CPUs: 1.1-1.2 s; with the softmax and resizing of float maps at full
    size, before the maps were kept on the model's grid, 1.5-1.6 s; 1.7-1.8 s with both networks
    on both CPUs, whose threads wait on each other)."""
    largest = max((w * h for w, h in map(images.size, names)), default=0)
    in_flight = min(IMAGES_IN_FLIGHT, default_threads()) if largest <= TWO_IN_FLIGHT_PIXELS else 1
    if segmenter == GT_SEGMENTER:
        if not dataset.has_labels:
            raise InputError(f"--segmenter gt needs ground-truth label maps in {dataset.labels_dir}; "
                             "that folder does not exist: pass a model instead, e.g. --segmenter facade-deeplab "
                             "(shipped in models/)")
        models = None
    else:
        config = ModelConfig.load(segmenter)
        models = queue.SimpleQueue()  # a session per image in flight: one session's runs share its threads
        for _ in range(in_flight):
            models.put(OnnxSegmenter(config, threads=max(1, default_threads() // in_flight)))

    def label(name: str) -> tuple[float, float, np.ndarray]:
        started = time.perf_counter()
        if models is None:
            labels = dataset.read_labels(name, images.original_size(name), images.size(name))
            confidence = np.ones(labels.shape, np.float32)
        else:
            model = models.get()
            try:
                probabilities = model.probabilities(images.read(name))
            finally:
                models.put(model)
            labels, confidence = probabilities.labels, probabilities.confidence
            write_probabilities(out_dir / PROBABILITIES_DIR, name, probabilities)
        write_label_map(out_dir / LABELS_DIR / f"{name}.png", labels)
        write_png(out_dir / CONFIDENCE_DIR / f"{name}.png", cv2.convertScaleAbs(confidence, alpha=255.0))
        fractions = np.bincount(labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES] / labels.size
        return time.perf_counter() - started, float(confidence.mean()), fractions

    rows = {name: [] for name in SEGMENT_SCHEMA.names}
    for i, (name, (seconds, mean_confidence, fractions)) in enumerate(zip(names, map_in_threads(label, names,
                                                                                              in_flight))):
        rows["name"].append(name)
        rows["seconds"].append(seconds)
        rows["mean_confidence"].append(mean_confidence)
        rows["class_fractions"].append(fractions)
        if progress:
            progress(i + 1, len(names), name)
    return rows


class SegmentedImages:
    """Read access to a Segment folder: label maps and confidences by image name."""

    def __init__(self, segment_dir: Path):
        self.dir = Path(segment_dir)
        self.names: list[str] = read_table(self.dir / SEGMENT_TABLE).column("name").to_pylist()

    @property
    def labels_dir(self) -> Path:
        return self.dir / LABELS_DIR

    def labels(self, name: str) -> np.ndarray:
        return read_label_map(self.labels_dir / f"{name}.png")

    def confidence(self, name: str) -> np.ndarray:
        return cv2.imread(str(self.dir / CONFIDENCE_DIR / f"{name}.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255

    def probability_maps(self, names: Sequence[str]) -> Sequence[np.ndarray]:
        """`probabilities` of each name, read when indexed (a survey's maps need not all be in memory)."""
        segmented = self

        class Maps(Sequence):
            def __len__(self):
                return len(names)

            def __getitem__(self, i):
                return segmented.probabilities(names[i])

        return Maps()

    def probabilities(self, name: str) -> np.ndarray:
        """(H, W, NUM_CLASSES) uint8, value/255 = the class's probability; for ground-truth label
        maps (no probabilities stored) the labels one-hot."""
        folder = self.dir / PROBABILITIES_DIR
        labels = self.labels(name)
        if folder.is_dir():
            return read_probabilities(folder, name, labels.shape)
        one_hot = np.zeros(labels.shape + (NUM_CLASSES,), np.uint8)
        np.put_along_axis(one_hot, labels[..., None].astype(np.intp), 255, axis=2)
        return one_hot


def segmenter_problem(segmenter: str) -> str | None:
    """Why `--segmenter` cannot run (no such model, its config or ONNX file missing or unreadable),
    or None: checked when a task is created, so that nothing runs with a model that is not there."""
    if segmenter == GT_SEGMENTER:
        return None
    try:
        ModelConfig.load(segmenter)
    except InputError as err:
        return str(err)
    return None


def segmenter_fingerprint(segmenter: str) -> str:
    """What identifies a segmenter's results: "gt", or the digest of its config and ONNX file, so
    that a retrained model reruns Segment and everything after it."""
    return GT_SEGMENTER if segmenter == GT_SEGMENTER else ModelConfig.load(segmenter).digest()


@inherits(Ingest)
class Segment(BlockedStage):
    """Label maps, confidences and class probabilities of every image, in blocks of images that
    workers share."""
    stage = "segment"
    publishes = {"labels_dir": LABELS_DIR, "confidence_dir": CONFIDENCE_DIR}
    block_tables = (SEGMENT_TABLE,)
    segmenter = shared_parameter(luigi.Parameter, "segmenter", check=segmenter_problem, example="facade-deeplab",
                                 description="a model name (models/<name>.json), the path of a model "
                                 "config, or gt: the dataset's labels/")

    def requires(self):
        return {"ingest": self.clone(Ingest)}

    def config_params(self) -> dict:
        return {**super().config_params(), "segmenter": segmenter_fingerprint(self.segmenter)}

    def dataset_inputs(self) -> list[Path]:
        return [self.dataset_reader().labels_dir] if self.segmenter == GT_SEGMENTER else []

    def build_block(self, names: list[str], out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        with self.step("images segmented") as progress:
            rows = segment_images(images, names, self.dataset_reader(), self.segmenter, out_dir, progress)
        write_table(out_dir / SEGMENT_TABLE, rows, SEGMENT_SCHEMA)
        return {"images": len(names)}

    def combine_blocks(self, out_dir: Path, block_dirs: list[Path]) -> dict:
        table = pa.concat_tables([read_table(block / SEGMENT_TABLE) for block in block_dirs])
        write_table(out_dir / SEGMENT_TABLE, table, SEGMENT_SCHEMA)
        seconds = self.work_seconds()  # not the rows' sum: images overlap in a block
        return {"images": table.num_rows, "seconds_per_image": seconds / table.num_rows if table.num_rows else 0.0}


@inherits(Segment)
class SegmentBlock(ImageBlock):
    stage = "segment_block"
    stage_class = Segment


Segment.block_class = SegmentBlock
