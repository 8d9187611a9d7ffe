"""A dataset folder as the contract fixes it: images/, optional labels/, camera.txt, gt/.

Images are known by their file stem (`0000.jpg` -> `0000`): label maps, masks and ground-truth
cameras are matched to images by stem.
"""
from __future__ import annotations

from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from data.cameras import CameraSet, Intrinsics, parse_camera_line
from data.classes import NUM_CLASSES
from data.geotags import GCP_FILE, GEO_FILE
from data.io import InputError, image_file_problem, read_label_map, read_rgb

IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}


def scaled_size(width: int, height: int, max_image_size: int) -> tuple[int, int]:
    """Size after downscaling so that the longest side is at most max_image_size (never upscale)."""
    if max_image_size <= 0 or max(width, height) <= max_image_size:
        return width, height
    scale = max_image_size / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def is_resource_fork(path: Path) -> bool:
    """macOS's AppleDouble companion `._NAME` of a file copied from a Mac."""
    return path.name.startswith("._")


def find_child(folder: Path, name: str) -> Path:
    """folder/name, or the sub-folder whose name is `name` in another letter case (`Images/`)."""
    exact = folder / name
    if exact.is_dir() or not folder.is_dir():
        return exact
    return next((child for child in sorted(folder.iterdir()) if child.is_dir() and child.name.lower() == name), exact)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (image.shape[1], image.shape[0]) == tuple(size):
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def resize_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (labels.shape[1], labels.shape[0]) == tuple(size):
        return labels
    return cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)


class Dataset:
    """Read-only view of a dataset folder; every accessor fails with a message naming the file."""

    def __init__(self, root, name: str | None = None):
        self.root = Path(root).expanduser().resolve()
        self.name = name or self.root.name

    @cached_property
    def images_dir(self) -> Path:
        return find_child(self.root, "images")

    @cached_property
    def labels_dir(self) -> Path:
        return find_child(self.root, "labels")

    @property
    def camera_path(self) -> Path:
        return self.root / "camera.txt"

    @property
    def gt_dir(self) -> Path:
        return self.root / "gt"

    @property
    def geo_path(self) -> Path:
        """Photo positions kept outside the photos (`data.geotags.read_geo_txt`)."""
        return self.root / GEO_FILE

    @property
    def gcp_path(self) -> Path:
        """Ground control points (`data.geotags.read_gcp_list`)."""
        return self.root / GCP_FILE

    @cached_property
    def image_paths(self) -> list[Path]:
        if not self.root.is_dir():
            what = "is a file, not a folder" if self.root.exists() else "does not exist"
            raise InputError(f"dataset folder {self.root} {what}; pass --dataset PATH of a "
                             "folder that holds images/")
        if not self.images_dir.is_dir():
            raise InputError(f"dataset {self.root} has no images/ folder: put the photos in "
                             f"{self.images_dir}")
        entries = sorted(p for p in self.images_dir.iterdir()
                         if p.suffix.lower() in IMAGE_EXTENSIONS and not is_resource_fork(p))
        dangling = [p.name for p in entries if p.is_symlink() and not p.exists()]
        if dangling:
            raise InputError(f"{', '.join(dangling)} in {self.images_dir}: a symbolic link to a file that does not "
                             "exist; restore what it points to or remove the link")
        paths = [p for p in entries if p.is_file()]
        if not paths:
            raise InputError(f"{self.images_dir} holds no images ({', '.join(sorted(IMAGE_EXTENSIONS))}, "
                             "any letter case): add the photos there")
        stems: dict[str, list[str]] = {}
        for path in paths:
            stems.setdefault(path.stem, []).append(path.name)
        shared = [" and ".join(names) for names in stems.values() if len(names) > 1]
        if shared:
            raise InputError(f"{'; '.join(shared)} in {self.images_dir} share a name stem; rename all but one "
                             "of each, images are matched to labels by stem")
        return paths

    @cached_property
    def resource_forks(self) -> list[Path]:
        """macOS's `._NAME` companions of photos in images/ (AppleDouble metadata, not images),
        which a copy from a Mac leaves behind: skipped, and named once by the front door."""
        if not self.images_dir.is_dir():
            return []
        return sorted(p for p in self.images_dir.iterdir() if is_resource_fork(p))

    def photo_inputs(self) -> list[Path]:
        """What a cache id covers of images/: its photos (not other files there), or the folder
        itself when it cannot be listed as photos (the front door says why)."""
        try:
            return self.image_paths
        except InputError:
            return [self.images_dir]

    @property
    def image_names(self) -> list[str]:
        return [p.stem for p in self.image_paths]

    def image_path(self, name: str) -> Path:
        return next(p for p in self.image_paths if p.stem == name)

    def read_image(self, name: str, max_image_size: int = 0) -> tuple[np.ndarray, tuple[int, int]]:
        """RGB image downscaled on read, and its original (width, height)."""
        path = self.image_path(name)
        problem = image_file_problem(path)
        if problem:
            raise InputError(f"image {path} cannot be used: {problem}, or remove it from {self.images_dir}")
        image = read_rgb(path)
        original = (image.shape[1], image.shape[0])
        return resize_image(image, scaled_size(*original, max_image_size)), original

    @property
    def has_labels(self) -> bool:
        return self.labels_dir.is_dir()

    @cached_property
    def _label_files(self) -> dict[str, Path]:
        """Label maps by image name: `NAME.png` in any letter case, as photos are."""
        if not self.labels_dir.is_dir():
            return {}
        return {p.stem: p for p in sorted(self.labels_dir.iterdir())
                if p.suffix.lower() == ".png" and p.is_file() and not is_resource_fork(p)}

    def label_path(self, name: str) -> Path:
        return self._label_files.get(name, self.labels_dir / f"{name}.png")

    def orphan_label_maps(self) -> list[Path]:
        """Label maps in labels/ with no photo of their name in images/."""
        names = set(self.image_names)
        return [p for stem, p in self._label_files.items() if stem not in names]

    def read_labels(self, name: str, original_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
        """Ground-truth label map of an image (checked against its original size), resized to size."""
        path = self.label_path(name)
        if not path.is_file():
            raise InputError(f"no label map {path} for image {self.image_path(name).name}: every image "
                             "needs one to use --segmenter gt (or pass a model as --segmenter)")
        labels = read_label_map(path, expected_shape=(original_size[1], original_size[0]), num_classes=NUM_CLASSES)
        return resize_labels(labels, size)

    @cached_property
    def intrinsics(self) -> Intrinsics | None:
        """The known calibration from camera.txt at the stored resolution, if the dataset has one."""
        path = self.camera_path
        if not path.is_file():
            return None
        try:
            text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is fine
        except (OSError, UnicodeDecodeError) as err:
            raise InputError(f"cannot read {path} ({err}): write it as plain text, one line such as "
                             "'PINHOLE 3072 2048 fx fy cx cy'") from None
        return parse_camera_line(text, source=str(path))

    @property
    def gt_sparse_dir(self) -> Path:
        return self.gt_dir / "sparse"

    def gt_cameras(self) -> CameraSet | None:
        """Ground-truth cameras (names as stems), or None when the dataset has none."""
        if not self.gt_sparse_dir.is_dir():
            return None
        cameras = CameraSet.from_colmap_model(self.gt_sparse_dir)
        cameras.names = [Path(n).stem for n in cameras.names]
        return cameras

    @property
    def gt_scene_path(self) -> Path:
        """gt/scene.json: what a synthetic scene knows of itself (seed, box, units, the building)."""
        return self.gt_dir / "scene.json"

    @property
    def gt_points_path(self) -> Path:
        return self.gt_dir / "points.ply"
