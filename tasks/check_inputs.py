"""The front door: everything about a dataset folder that can be known before any stage runs.

`check_dataset` reads every file a run will depend on, cheaply, and sorts what is wrong into
problems (the run cannot succeed: it must not start) and warnings (ground truth used only for
scoring: the run goes on, and Evaluate leaves the scores out and says so in report.json).
Parameters are checked earlier still, when a task is created (`tasks.params`).
"""
from __future__ import annotations

from pathlib import Path

import cv2

from data.classes import NUM_CLASSES
from data.dataset import Dataset
from data.io import InputError, image_file_problem, read_label_map
from data.ply import read_ply
from tasks.segment import GT_SEGMENTER, ModelConfig

MIN_IMAGES = 2


def _reduced_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image decoded at 1/8 scale (fast for JPEG), or None if it does not decode."""
    image = cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    return None if image is None else (image.shape[1], image.shape[0])


def _check_images(dataset: Dataset, problems: list[str]) -> dict[str, tuple[int, int]]:
    try:
        paths = dataset.image_paths
    except InputError as err:
        problems.append(str(err))
        return {}
    if len(paths) < MIN_IMAGES:
        problems.append(f"{dataset.images_dir} holds {len(paths)} image: a reconstruction needs at least "
                        f"{MIN_IMAGES} overlapping photos; add more")
    sizes = {}
    for path in paths:
        problem = image_file_problem(path)
        size = None if problem else _reduced_size(path)
        if problem or size is None:
            problems.append(f"image {path} cannot be used: {problem or 'it does not decode as an image'}; "
                            f"replace it or remove it from {dataset.images_dir}")
        else:
            sizes[path.stem] = size
    return sizes


def _check_labels(dataset: Dataset, sizes: dict[str, tuple[int, int]], into: list[str]) -> None:
    missing = [name for name in sizes if not dataset.label_path(name).is_file()]
    if missing:
        into.append(f"{len(missing)} of {len(sizes)} images have no label map in {dataset.labels_dir} "
                    f"(e.g. {dataset.label_path(missing[0]).name})")
    for name, (width8, height8) in sizes.items():
        path = dataset.label_path(name)
        if name in missing:
            continue
        try:
            labels = read_label_map(path, num_classes=NUM_CLASSES)
        except InputError as err:
            into.append(str(err))
            continue
        if (-(-labels.shape[1] // 8), -(-labels.shape[0] // 8)) != (width8, height8):
            into.append(f"label map {path} is {labels.shape[1]}x{labels.shape[0]}, not the size of image "
                        f"{dataset.image_path(name).name}: labels must match their image's size")


def _check_ground_truth(dataset: Dataset, warnings: list[str]) -> None:
    if dataset.gt_sparse_dir.is_dir():
        try:
            dataset.gt_cameras()
        except Exception as err:  # any reader's error
            warnings.append(f"cannot read the ground-truth cameras in {dataset.gt_sparse_dir} ({err})")
    if dataset.gt_points_path.is_file():
        try:
            points = read_ply(dataset.gt_points_path)
            if "label" not in points:
                warnings.append(f"{dataset.gt_points_path} has no 'label' vertex property: label accuracy is null")
        except Exception as err:
            warnings.append(f"cannot read the ground-truth points {dataset.gt_points_path} ({err})")


def check_dataset(dataset: Dataset, segmenter: str) -> tuple[list[str], list[str]]:
    """(problems, warnings) of a dataset for a run with this segmenter; each names its file."""
    problems, warnings = [], []
    if not dataset.root.is_dir():
        return [f"dataset folder {dataset.root} does not exist; pass --dataset PATH of a folder that holds images/"], []
    sizes = _check_images(dataset, problems)
    if dataset.camera_path.is_file():
        try:
            dataset.intrinsics
        except InputError as err:
            problems.append(str(err))
    if segmenter == GT_SEGMENTER:
        if not dataset.has_labels:
            problems.append(f"--segmenter gt needs ground-truth label maps in {dataset.labels_dir}; that folder "
                            "does not exist: pass a model instead, e.g. --segmenter facade-deeplab")
        else:
            _check_labels(dataset, sizes, problems)
    else:
        try:
            ModelConfig.load(segmenter)
        except InputError as err:
            problems.append(f"--segmenter {segmenter}: {err}")
        if dataset.has_labels:
            label_warnings: list[str] = []
            _check_labels(dataset, sizes, label_warnings)
            warnings += [f"{w}; it is left out of the segmentation scores" for w in label_warnings]
    _check_ground_truth(dataset, warnings)
    return problems, warnings
