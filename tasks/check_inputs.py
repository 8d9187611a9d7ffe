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
from scoring.truth import GroundTruth
from tasks.georef import AUTO_CRS, read_inputs
from tasks.pairing import located, spatial_problem
from tasks.segment import GT_SEGMENTER, segmenter_problem

MIN_IMAGES = 2


def _decoded_size(path: Path, exact: bool) -> tuple[int, int] | None:
    """(width, height) of an image as the pipeline reads it (EXIF orientation applied), or None
    if it does not decode. Not exact: decoded at 1/8 scale (fast for JPEG), sizes rounded up."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if exact else cv2.IMREAD_REDUCED_GRAYSCALE_8)
    return None if image is None else (image.shape[1], image.shape[0])


def _eighth(size: tuple[int, int]) -> tuple[int, int]:
    return -(-size[0] // 8), -(-size[1] // 8)


def _check_images(dataset: Dataset, problems: list[str], exact: bool) -> dict[str, tuple[int, int]]:
    """Problems with the photos; returns each sound photo's decoded size (exact, or at 1/8)."""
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
        try:
            problem = image_file_problem(path)
        except OSError as err:
            problem = f"it cannot be read ({err.strerror})"
        size = None if problem else _decoded_size(path, exact)
        if problem or size is None:
            problems.append(f"image {path} cannot be used: {problem or 'it does not decode as an image'}; "
                            f"replace it or remove it from {dataset.images_dir}")
        else:
            sizes[path.stem] = size
    return sizes


def _check_camera(dataset: Dataset, sizes: dict[str, tuple[int, int]], exact: bool, problems: list[str]) -> None:
    try:
        intrinsics = dataset.intrinsics
    except InputError as err:
        problems.append(str(err))
        return
    if intrinsics is None:
        return
    expected = (intrinsics.width, intrinsics.height)
    odd = [name for name, size in sizes.items() if size != (expected if exact else _eighth(expected))]
    if odd:
        problems.append(f"{dataset.camera_path} is for {expected[0]}x{expected[1]} images but "
                        f"{len(odd)} of {len(sizes)} photos have another size (e.g. {dataset.image_path(odd[0]).name}): "
                        "fix camera.txt, or remove it to let SfM estimate the calibration")


def _check_labels(dataset: Dataset, sizes: dict[str, tuple[int, int]], exact: bool, into: list[str]) -> None:
    missing = [name for name in sizes if not dataset.label_path(name).is_file()]
    if missing:
        into.append(f"{len(missing)} of {len(sizes)} images have no label map in {dataset.labels_dir} "
                    f"(e.g. {dataset.label_path(missing[0]).name})")
    for name, size in sizes.items():
        path = dataset.label_path(name)
        if name in missing:
            continue
        try:
            labels = read_label_map(path, num_classes=NUM_CLASSES)
        except InputError as err:
            into.append(str(err))
            continue
        label_size = (labels.shape[1], labels.shape[0])
        if (label_size if exact else _eighth(label_size)) != size:
            into.append(f"label map {path} is {label_size[0]}x{label_size[1]}, not the size of image "
                        f"{dataset.image_path(name).name}: labels must match their image's size")


def check_dataset(dataset: Dataset, segmenter: str, needs_labels: bool = False,
                  crs: str | None = AUTO_CRS, pairing: str = "auto") -> tuple[list[str], list[str]]:
    """(problems, warnings) of a dataset for a run with this segmenter; each names its file.
    `needs_labels`: the run scores a segmenter, so labels/ is required and checked as for gt.
    `crs`: the georeferencing inputs (GPS, geo.txt, gcp_list.txt) are read for that output CRS
    as SfM will read them (None: the run does not reach SfM); `pairing` "spatial" needs two
    photos with a position."""
    problems, warnings = [], []
    if not dataset.root.is_dir():
        what = "is a file, not a folder" if dataset.root.exists() else "does not exist"
        return [f"dataset folder {dataset.root} {what}; pass --dataset PATH of a folder that holds images/"], []
    exact = dataset.has_labels  # label maps must match their photo's size to the pixel
    sizes = _check_images(dataset, problems, exact)
    _check_camera(dataset, sizes, exact, problems)
    problem = segmenter_problem(segmenter)
    if problem:
        problems.append(f"--segmenter {segmenter}: {problem}")
    if segmenter == GT_SEGMENTER or needs_labels:
        if not dataset.has_labels:
            why = "--segmenter gt needs" if segmenter == GT_SEGMENTER else "scoring a segmenter needs"
            problems.append(f"{why} ground-truth label maps in {dataset.labels_dir}; that folder does not exist"
                            + (": pass a model instead, e.g. --segmenter facade-deeplab"
                               if segmenter == GT_SEGMENTER else ""))
        else:
            _check_labels(dataset, sizes, exact, problems)
    else:
        if dataset.has_labels:
            label_warnings: list[str] = []
            _check_labels(dataset, sizes, exact, label_warnings)
            warnings += [f"{w}; it is left out of the segmentation scores" for w in label_warnings]
    if dataset.resource_forks:
        forks = dataset.resource_forks
        warnings.append(f"{len(forks)} macOS metadata file(s) in {dataset.images_dir} (e.g. {forks[0].name}) are "
                        "not photos and are skipped; delete them to silence this")
    if dataset.has_labels and not problems:
        orphans = dataset.orphan_label_maps()
        if orphans:
            warnings.append(f"{len(orphans)} label map(s) in {dataset.labels_dir} have no photo of their name in "
                            f"{dataset.images_dir} (e.g. {orphans[0].name}) and are not used")
    if crs is not None and not problems:
        try:
            inputs = read_inputs(dataset, crs)
        except InputError as err:
            problems.append(str(err))
        else:
            warnings += inputs.warnings
            problem = spatial_problem(len(located(inputs.gps)), f"in {dataset.images_dir}") if pairing == "spatial" \
                else None
            if problem:
                problems.append(problem)
    GroundTruth(dataset, warnings)  # what Evaluate will not be able to score, said now
    return problems, warnings
