"""Features: keypoints and descriptors of one image (pure core; the Luigi task wraps it).

Keypoints are (N, 4) float32 rows `x, y, scale, orientation` in COLMAP's pixel convention (the
top-left pixel's centre is at (0.5, 0.5)), ready for `pycolmap.Database.write_keypoints`.

- "sift": COLMAP's own CPU SIFT (`pycolmap.FeatureExtractor`, VLFeat-based, L1-root normalised
  descriptors stored as uint8), the same features `pycolmap.extract_features` would compute.
  `max_features` is COLMAP's `max_num_features`: it limits detections (COLMAP drops the finest
  scales first) *before* a detection is given up to two orientations, so an image has up to
  twice as many rows. All are kept, as COLMAP keeps them: the finest scales locate best, and
  dropping them cost pose accuracy (Herz-Jesu: 0.138 deg against 0.120 deg with all rows).
- "opencv-sift" (the default): OpenCV's SIFT (`cv2.SIFT_create`) with its precise upscaling of
  the first octave (no half-pixel localisation bias), descriptors made RootSIFT rows as COLMAP
  stores its own (L1-normalised, square root, x 512 as uint8), so that COLMAP's matcher, mapper
  and retrieval take them as they take "sift". Its contrast threshold is half COLMAP's peak
  threshold (OpenCV's and COLMAP's are on the same scale), and an image keeps its
  `1.25 x max_features` rows of highest contrast (10,240 by default; "sift" keeps 11,000-14,000
  on Fountain's 1600-px photos). About a third of "sift"'s extraction time, as OpenCV's SIFT
  runs on every core. Both settings were chosen on the built-in scene's training seeds 3, 5 and 8
  (12 views; docs/ARCHITECTURE.md, Features): the threshold at 960x720, the budget rendered at
  1600x1200, where more rows locate better but match and map slower; at 1.25 x matching and
  mapping take as long as with "sift", and the poses' summed errors are still smaller than
  "sift"'s.
- "orb": OpenCV's ORB (as in the semantic photogrammetry paper), 32-byte binary descriptors,
  coordinates shifted by +0.5 from OpenCV's integer pixel centres; scale is OpenCV's keypoint
  `size` / 2 (radius of the described patch), orientation in radians.
"""
from __future__ import annotations

import math
import tempfile
import threading
from pathlib import Path
from typing import Callable, Iterable

import cv2
import luigi
import numpy as np
import pyarrow as pa
from luigi.util import inherits

from data.io import InputError, read_rgb, read_table, write_table
from tasks.base import log, stage_record
from tasks.blocks import BLOCK_IMAGES, BlockedStage, ImageBlock
from tasks.params import at_least, shared_parameter
from tasks.threads import map_in_threads
from tasks.ingest import Ingest, IngestedImages

METHODS = ("opencv-sift", "sift", "orb")
SIFT_METHODS = ("opencv-sift", "sift")  # 128-byte RootSIFT rows, which COLMAP's matcher takes
# images per COLMAP extraction call, at least: a whole block in one call (each call opens its
# database and starts its threads: calls of 4 images took 5 % longer than one of 8 on Herz-Jesu)
SIFT_CHUNK_IMAGES = BLOCK_IMAGES
SIFT_PROGRESS_STEPS = 20   # and at most this many calls per stage
COLMAP_SIFT_BUDGET = 8192  # COLMAP's SiftExtractionOptions.max_num_features, its detection budget
SIFT_DIM = 128
OPENCV_SIFT_CONTRAST = 0.01  # cv2's contrastThreshold: COLMAP's is 0.02 (its peak threshold 0.02 / 3 layers)
OPENCV_SIFT_BUDGET_FACTOR = 1.25  # rows kept per unit of max_features (chosen: module docstring)
ORB_DIM = 32

_local = threading.local()


def _sift_extractor(max_features: int):
    """One COLMAP SIFT extractor per thread and per feature budget (creation costs ~ms, reuse is safe)."""
    import pycolmap
    cache = getattr(_local, "sift", None)
    if cache is None:
        cache = _local.sift = {}
    if max_features not in cache:
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = 1
        options.sift.max_num_features = int(max_features)
        cache[max_features] = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)
    return cache[max_features]


def _as_uint8_image(rgb: np.ndarray) -> np.ndarray:
    image = np.asarray(rgb)
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {image.shape}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating) and image.max(initial=0) <= 1.0:
            image = image * 255.0
        image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def _opencv_features(detector, grey: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """An OpenCV detector's keypoints in COLMAP's convention (+0.5; scale: `size` / 2; radians)
    and its descriptors as it gives them, (0, width) uint8 where it finds none."""
    cv_keypoints, descriptors = detector.detectAndCompute(grey, None)
    if descriptors is None or len(cv_keypoints) == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0, width), np.uint8)
    kp = np.array([(k.pt[0] + 0.5, k.pt[1] + 0.5, k.size / 2.0, np.deg2rad(k.angle))
                   for k in cv_keypoints], dtype=np.float32).reshape(-1, 4)
    return kp, descriptors


def opencv_sift_rows(max_features: int) -> int:
    """The rows "opencv-sift" keeps an image (OpenCV keeps ties with the last, a few more)."""
    return round(OPENCV_SIFT_BUDGET_FACTOR * max_features)


def _opencv_sift(grey: np.ndarray, max_features: int) -> tuple[np.ndarray, np.ndarray]:
    """"opencv-sift" keypoints and descriptors of a grey image (see the module's docstring)."""
    sift = cv2.SIFT_create(nfeatures=opencv_sift_rows(max_features), contrastThreshold=OPENCV_SIFT_CONTRAST,
                           enable_precise_upscale=True)
    kp, descriptors = _opencv_features(sift, grey, SIFT_DIM)
    root = np.sqrt(descriptors / np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-12))
    return kp, np.minimum(np.rint(root * 512.0), 255).astype(np.uint8)


def extract_features(rgb: np.ndarray, method: str = "sift",
                     max_features: int = COLMAP_SIFT_BUDGET) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 4) float32 [x, y, scale, orientation] and descriptors (N, D) uint8.

    `rgb` is an (H, W, 3) RGB or (H, W) grey uint8 image. SIFT (either): D = 128; ORB: D = 32
    (cv2.ORB_create). At most `max_features` detections (<= 0: no limit for ORB, COLMAP's default
    detection budget for SIFT).
    """
    method = method.lower()
    image = _as_uint8_image(rgb)
    sift_budget = max_features if max_features > 0 else COLMAP_SIFT_BUDGET
    if method == "sift":
        import pycolmap
        # COLMAP's own RGB -> grey conversion, as in pycolmap.extract_features
        bitmap = pycolmap.Bitmap.from_array(image)
        if not bitmap.is_grey:
            bitmap = bitmap.clone_as_grey()
        keypoints, descriptors = _sift_extractor(sift_budget).extract(bitmap)
        kp = pycolmap.keypoints_to_matrix(keypoints).astype(np.float32, copy=False)
        desc = np.asarray(descriptors.todict()["data"], dtype=np.uint8)
        if len(kp) == 0:
            return np.zeros((0, 4), np.float32), np.zeros((0, SIFT_DIM), np.uint8)
        return kp, desc
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if method == "opencv-sift":
        return _opencv_sift(grey, sift_budget)
    if method == "orb":
        orb = cv2.ORB_create(nfeatures=max(int(max_features), 1) if max_features > 0 else 100000)
        kp, desc = _opencv_features(orb, grey, ORB_DIM)
        desc = np.ascontiguousarray(desc, dtype=np.uint8)
        if max_features > 0 and len(kp) > max_features:
            kp, desc = kp[:max_features], desc[:max_features]
        return kp, desc
    raise ValueError(f"unknown feature method {method!r}; use one of {', '.join(METHODS)}")


def extract_many(load: Callable[[str], np.ndarray], names: Iterable[str], method: str = "sift",
                 max_features: int = COLMAP_SIFT_BUDGET, num_threads: int = 2,
                 progress=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`extract_features` over many images from a loader; returns {name: (keypoints, descriptors)}
    in the order of `names`; `progress(done, total, name)` as each image is taken, in that order.

    `load(name)` returns the RGB image of `name`, called inside the worker so that only
    `num_threads` images are in memory at once. OpenCV's extractors run in parallel threads (they
    release the GIL; on Sceaux Castle two threads took 0.74 x one's time although OpenCV's SIFT is
    itself parallel); pycolmap's SIFT holds the GIL, so for it over files prefer `extract_folder`,
    which runs COLMAP's own multi-threaded extractor.
    """
    names = list(names)
    out = {}

    def work(name):
        return extract_features(load(name), method=method, max_features=max_features)

    threads = 1 if method.lower() == "sift" else num_threads
    for name, features in zip(names, map_in_threads(work, names, threads)):
        out[name] = features
        if progress:
            progress(len(out), len(names), name)
    return out


def affine_to_keypoints(affine: np.ndarray) -> np.ndarray:
    """COLMAP's stored keypoints (N, 6) [x, y, a11, a12, a21, a22] -> (N, 4) [x, y, scale, orientation]."""
    affine = np.asarray(affine, np.float64).reshape(len(affine), -1)
    if affine.shape[1] == 4:
        return affine.astype(np.float32)
    if affine.shape[1] == 2:
        return np.hstack([affine, np.ones((len(affine), 1)), np.zeros((len(affine), 1))]).astype(np.float32)
    x, y, a11, a12, a21, a22 = affine.T
    scale = (np.hypot(a11, a21) + np.hypot(a12, a22)) / 2
    return np.stack([x, y, scale, np.arctan2(a21, a11)], axis=1).astype(np.float32)


def extract_folder(image_dir, files: Iterable[str], method: str = "sift", max_features: int = COLMAP_SIFT_BUDGET,
                   num_threads: int = -1, progress=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Features of image files under `image_dir`, keyed by file stem (the image name).

    SIFT runs `pycolmap.extract_features` (COLMAP's multi-threaded CPU extractor, the same
    features as `extract_features` gives per image) into a scratch database and reads them back;
    OpenCV's extractors run `extract_features` in threads. Same conventions and `max_features` cap as
    `extract_features`. `progress(done, total, message)` as images finish (for SIFT, after each
    chunk of images COLMAP extracts in one call).
    """
    image_dir = Path(image_dir)
    files = list(files)
    stems = [Path(f).stem for f in files]
    if len(set(stems)) != len(stems):
        raise ValueError("image files must have distinct stems")
    for f in files:
        if not (image_dir / f).is_file():
            raise InputError(f"image {image_dir / f} does not exist")
    if method.lower() != "sift":
        threads = num_threads if num_threads > 0 else 2
        by_stem = dict(zip(stems, files))
        return extract_many(lambda s: read_rgb(image_dir / by_stem[s]), stems, method, max_features, threads,
                            progress)
    import pycolmap
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = int(num_threads)
    options.sift.max_num_features = int(max_features) if max_features > 0 else COLMAP_SIFT_BUDGET
    out = {}
    with tempfile.TemporaryDirectory(prefix="features-") as tmp:
        database = Path(tmp) / "features.db"
        # in chunks, so that progress can be told between them (COLMAP says nothing on the way)
        chunk = max(SIFT_CHUNK_IMAGES, math.ceil(len(files) / SIFT_PROGRESS_STEPS))
        for start in range(0, len(files), chunk):
            pycolmap.extract_features(str(database), str(image_dir), image_names=files[start:start + chunk],
                                      camera_mode=pycolmap.CameraMode.PER_IMAGE, extraction_options=options,
                                      device=pycolmap.Device.cpu)
            if progress:
                done = min(start + chunk, len(files))
                progress(done, len(files), stems[done - 1])
        with pycolmap.Database.open(str(database)) as db:
            for stem, f in zip(stems, files):
                image = db.read_image_with_name(f)
                if image is None:
                    raise InputError(f"COLMAP could not read image {image_dir / f}: replace or remove it")
                if db.num_keypoints_for_image(image.image_id) == 0:
                    out[stem] = (np.zeros((0, 4), np.float32), np.zeros((0, SIFT_DIM), np.uint8))
                    continue
                kp = affine_to_keypoints(db.read_keypoints(image.image_id))
                desc = np.asarray(db.read_descriptors(image.image_id).todict()["data"], np.uint8)
                out[stem] = (kp, desc)
    return out


# --- the Luigi task -------------------------------------------------------------------------

def write_features(path: Path, keypoints: np.ndarray, descriptors: np.ndarray) -> None:
    columns = {name: keypoints[:, i] for i, name in enumerate(("x", "y", "scale", "orientation"))}
    width = descriptors.shape[1]
    columns["descriptor"] = pa.FixedSizeBinaryArray.from_buffers(
        pa.binary(width), len(descriptors), [None, pa.py_buffer(np.ascontiguousarray(descriptors).tobytes())])
    write_table(path, columns)


def read_features(features_dir: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints (N, 4) float32 and descriptors (N, D) uint8 of one image."""
    table = read_table(Path(features_dir) / "keypoints" / f"{name}.parquet")
    keypoints = np.stack([table.column(c).to_numpy() for c in ("x", "y", "scale", "orientation")], axis=1)
    column = table.column("descriptor").combine_chunks()
    width = column.type.byte_width
    descriptors = np.frombuffer(column.buffers()[1], dtype=np.uint8)[
        column.offset * width:(column.offset + len(column)) * width].reshape(len(column), width)
    return keypoints.astype(np.float32), descriptors


@inherits(Ingest)
class Features(BlockedStage):
    """Keypoints and descriptors of every image, in blocks of images that workers share."""
    stage = "features"
    feature_type = shared_parameter(luigi.ChoiceParameter, "feature_type", choices=METHODS, example="opencv-sift",
                                    description="keypoint detector and descriptor")
    max_features = shared_parameter(luigi.IntParameter, "max_features", check=at_least(0), example="8192",
                                    description="most detections per image (0: no limit)")

    def requires(self):
        return {"ingest": self.clone(Ingest)}

    def build_block(self, names: list[str], out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        with self.step(f"images with {self.feature_type} features") as progress:
            features = extract_folder(images.images_dir, [images.path(n).name for n in names],
                                      self.feature_type, self.max_features, progress=progress)
        for name, (keypoints, descriptors) in features.items():
            write_features(out_dir / "keypoints" / f"{name}.parquet", keypoints, descriptors)
        return {"keypoints": {name: len(keypoints) for name, (keypoints, _) in features.items()}}

    def combine_blocks(self, out_dir: Path, block_dirs: list[Path]) -> dict:
        counts = [n for block in block_dirs for n in stage_record(block)["summary"]["keypoints"].values()]
        log.info("%s: %d keypoints per image", self.stage, np.mean(counts))
        return {"images": len(counts), "mean_keypoints": float(np.mean(counts))}


@inherits(Features)
class FeaturesBlock(ImageBlock):
    stage = "features_block"
    stage_class = Features


Features.block_class = FeaturesBlock
