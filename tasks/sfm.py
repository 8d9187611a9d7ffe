"""SfM: COLMAP's incremental, global or hierarchical mapping on the verified matches, tables of the
model, pose errors (pure core).

- `reconstruct`: pycolmap.incremental_mapping (or global_mapping, GLOMAP; or hierarchical_mapping)
  on a database written by `tasks.match.verification.verify_matches`; a known calibration
  (cameras with the prior-focal flag) is held fixed unless `refine_intrinsics`; the largest model
  is kept and written (binary) to `out_dir`.
  `--mapper auto` maps globally from AUTO_GLOBAL_FROM photos up, incrementally below, and with
  the other mapper too where the first registers fewer than AUTO_OTHER_BELOW of the photos; a
  final model under MIN_REGISTERED_SHARE stops the run in one line, above it the photos left out
  are logged and listed (`left_out`, with why).
- `pairs_to_add`: where the pairing matched only some pairs (retrieval, sequential), the images
  that did not register with every image they were not matched with, then the unmatched pairs
  the first model shows overlapping (`overlapping_views`), at most as many pairs again as the
  pairing matched; SfM matches, verifies and adds them to its database and maps again, keeping
  the second model where it registers at least as many images. Where the pairing's pairs hold no
  initial pair (a dense capture's nearest views), the first mapping starts again from a pair seen
  at most `RELAXED_INIT_ANGLE_DEG` apart.
- `reconstruction_tables`: cameras, images, points and tracks as numpy columns, ready for
  `data.io.write_table`.
- `write_sparse_ply`: the 3D points with their colours, via `data.ply.write_ply`.
Pose errors against ground truth are `scoring.poses`'.
"""
from __future__ import annotations

import functools
import logging
import shutil
from pathlib import Path
from typing import Iterable

import luigi
import numpy as np
import pyarrow as pa
import scipy.sparse
from luigi.util import inherits

from data.cameras import CameraSet
from data.io import InputError, column_2d, read_columns, read_table, write_table
from data.ply import write_ply
from tasks.base import Stage, stage_record
from tasks.params import checked, semantic_parameter
from tasks.ingest import Ingest, IngestedImages
from tasks.features import Features
from tasks.georef import AUTO_CRS, check_output_crs, georeference, read_inputs
from tasks.match import ConstrainedMatch, database_path, matching_inputs, read_pairs
from tasks.match.verification import add_verified_matches
from tasks.segment import Segment

log = logging.getLogger("semantic_photogrammetry")


def _stem(name: str) -> str:
    return Path(name).stem


def mapping_options(fixed_intrinsics: bool, seed: int | None = 0, num_threads: int = -1):
    """COLMAP's IncrementalPipelineOptions (defaults), with intrinsics fixed when asked, seeded."""
    import pycolmap
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = int(num_threads)
    if seed is not None:
        options.random_seed = int(seed)
        options.mapper.random_seed = int(seed)
        options.triangulation.random_seed = int(seed)
    if fixed_intrinsics:
        options.ba_refine_focal_length = False
        options.ba_refine_principal_point = False
        options.ba_refine_extra_params = False
        options.mapper.abs_pose_refine_focal_length = False
        options.mapper.abs_pose_refine_extra_params = False
    return options


# COLMAP starts from a pair whose points are seen 16 degrees apart, halving that twice where no pair
# allows it. On a dense capture a retrieval's pairs are all closer: 96 views along the built-in arc,
# 0.8 degrees apart, each with its 5 most similar, span at most 3.8 degrees. From 4 (then 2, 1) the
# first model starts, and the views further apart give the angles from there.
RELAXED_INIT_ANGLE_DEG = 4.0


MAPPERS = ("auto", "incremental", "global", "hierarchical")
# A model of fewer than this share of the photos stops the run after SfM (what is left out would be
# most of the survey); above it the later stages run on the registered photos, and the report lists
# the others.
MIN_REGISTERED_SHARE = 0.25
# `auto` maps globally from this many photos up, incrementally below (docs/ARCHITECTURE.md, "Mapping").
AUTO_GLOBAL_FROM = 240
# ... and with the other mapper too where the first registers fewer than this share or cannot start
# (forward motion gives incremental mapping no initial pair: Lund street), keeping the larger model.
AUTO_OTHER_BELOW = 0.5


def global_options(fixed_intrinsics: bool, seed: int | None = 0, num_threads: int = 1):
    """COLMAP's GlobalPipelineOptions (GLOMAP: rotation averaging, then global positioning and
    bundle adjustment), seeded, with intrinsics fixed when asked."""
    import pycolmap
    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = options.mapper.num_threads = int(num_threads)
    if seed is not None:
        options.random_seed = options.mapper.random_seed = int(seed)
        options.mapper.rotation_averaging.random_seed = int(seed)
        options.mapper.global_positioning.random_seed = int(seed)
        options.mapper.retriangulation.random_seed = int(seed)
    options.mapper.global_positioning.use_gpu = False
    options.mapper.bundle_adjustment.ceres.use_gpu = False
    if fixed_intrinsics:
        options.mapper.bundle_adjustment.refine_focal_length = False
        options.mapper.bundle_adjustment.refine_extra_params = False
    return options


def hierarchical_options(fixed_intrinsics: bool, seed: int | None = 0, num_threads: int = 1,
                         init_min_tri_angle: float | None = None):
    """COLMAP's HierarchicalPipelineOptions: the images clustered into overlapping leaves of at
    most `clustering_options.leaf_max_num_images` (COLMAP's 500: a smaller survey is one leaf,
    mapped as incremental mapping maps it), each mapped incrementally with `mapping_options`,
    one leaf at a time (as one thread: the same model on every run), the leaves merged."""
    import pycolmap
    options = pycolmap.HierarchicalPipelineOptions()
    incremental = mapping_options(fixed_intrinsics, seed=seed, num_threads=num_threads)
    if init_min_tri_angle is not None:
        incremental.mapper.init_min_tri_angle = float(init_min_tri_angle)
    incremental.ba_refine_sensor_from_rig = False  # one camera a photo: no rig to refine (COLMAP warns of it)
    incremental.num_threads = -1  # COLMAP ignores (and warns of) a leaf's own count: `num_threads` is the budget
    options.incremental_options = incremental
    options.num_workers, options.num_threads = 1, int(num_threads)
    return options


def reconstruct(database_path, image_dir, out_dir, refine_intrinsics: bool = False,
                seed: int | None = 0, num_threads: int = 1, min_registered: int = 2,
                options=None, progress=None, init_min_tri_angle: float | None = None,
                mapper: str = "incremental"):
    """Incremental (or, `mapper="global"`, global; `"hierarchical"`, hierarchical) mapping;
    returns the largest pycolmap.Reconstruction (also written to out_dir).

    When the database's cameras carry a known calibration (prior focal flag, as `verify_matches`
    sets from camera.txt) it is held fixed (no focal, principal point or distortion refinement)
    unless `refine_intrinsics`; guessed cameras get COLMAP's default refinement (focal and
    distortion). Fewer than `min_registered` registered images raise `data.io.InputError` naming
    the images that did not register. `init_min_tri_angle` (degrees) relaxes the initial pair's
    triangulation angle. `options` (IncrementalPipelineOptions) overrides all that.
    One thread by default: multi-threaded bundle adjustment sums in an order that depends on
    timing, so two runs of the same inputs would differ in the last digits and, through MVS, in
    the dense point count; a cached result must equal a fresh one. `progress(done, total, message)`
    as images register (counted over every model COLMAP starts), and with the chosen model's count.
    """
    import pycolmap
    database_path, out_dir = Path(database_path), Path(out_dir)
    if not database_path.is_file():
        raise FileNotFoundError(f"no COLMAP database at {database_path}")
    with pycolmap.Database.open(str(database_path)) as db:
        cameras = db.read_all_cameras()
        names = sorted(im.name for im in db.read_all_images())
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
        id_to_name = {im.image_id: im.name for im in db.read_all_images()}
    known = bool(cameras) and all(c.has_prior_focal_length for c in cameras)
    fixed = known and not refine_intrinsics
    if options is None and mapper == "global":
        options = global_options(fixed, seed=seed, num_threads=num_threads)
    elif options is None and mapper == "hierarchical":
        options = hierarchical_options(fixed, seed=seed, num_threads=num_threads, init_min_tri_angle=init_min_tri_angle)
    elif options is None:
        options = mapping_options(fixed_intrinsics=fixed, seed=seed, num_threads=num_threads)
        if init_min_tri_angle is not None:
            options.mapper.init_min_tri_angle = float(init_min_tri_angle)
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / ".models"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    so_far = 0

    def registering(images: int):
        nonlocal so_far
        so_far += images
        if progress:  # the step ends with the chosen model's count
            progress(min(so_far, len(names) - 1), len(names), "")

    try:
        if mapper == "global":
            models = pycolmap.global_mapping(str(database_path), str(image_dir), str(work), options)
        elif mapper == "hierarchical":
            options.image_path = str(image_dir)
            models = pycolmap.hierarchical_mapping(str(database_path), str(image_dir), str(work), options)
        else:
            models = pycolmap.incremental_mapping(str(database_path), str(image_dir), str(work), options,
                                                  initial_image_pair_callback=lambda: registering(2),
                                                  next_image_callback=lambda: registering(1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    best = None
    if models:
        best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    registered = set() if best is None else {best.images[i].name for i in best.reg_image_ids()}
    if progress:
        progress(len(registered), len(names), f"{best.num_points3D() if best else 0} points")
    if len(registered) < min_registered:
        _raise_not_registered(names, registered, pair_ids, inliers, id_to_name)
    missing = [n for n in names if n not in registered]
    if missing:
        log.warning("SfM: %d of %d images did not register: %s", len(missing), len(names),
                    ", ".join(_stem(n) for n in missing))
    best.write(str(out_dir))
    return best


def registered_names(reconstruction) -> set[str]:
    """The stems of the images a reconstruction registered."""
    return {_stem(reconstruction.images[i].name) for i in reconstruction.reg_image_ids()}


def pairs_to_add(names: list[str], matched: Iterable[tuple[str, str]], registered: set[str],
                 limit: int, overlapping: dict[tuple[str, str], float] | None = None
                 ) -> tuple[list[tuple[str, str]], list[str]]:
    """Pairs to match after a first mapping, at most `limit`; exhaustive pairing leaves nothing
    to add. First each image that did not register with every image it was not matched with
    (each pair once, in `names` order), image by image while within `limit`: retrieval or a
    sliding window can leave an image without the partners that would place it. Then, with the
    room left, the unmatched pairs of `overlapping` ({pair: share}, `overlapping_views`), most
    overlapping first: the partners the model shows that retrieval missed. Returns the pairs and
    the unregistered images left out by the limit."""
    done = {frozenset(pair) for pair in matched}
    added, left_out = [], []
    for name in names:
        if name in registered:
            continue
        partners = [other for other in names if other != name and frozenset((name, other)) not in done]
        if len(added) + len(partners) > limit:
            left_out.append(name)
            continue
        done.update(frozenset((name, other)) for other in partners)
        added.extend((name, other) for other in partners)
    ranked = sorted((overlapping or {}).items(), key=lambda item: (-item[1], item[0]))
    added.extend([pair for pair, _ in ranked if frozenset(pair) not in done][:max(limit - len(added), 0)])
    return added, left_out


def frame_points(camera) -> np.ndarray:
    """(8, 2) pixel positions on a camera's frame: its corners and the middles of its sides."""
    w, h = float(camera.width), float(camera.height)
    return np.array([[0, 0], [w / 2, 0], [w, 0], [w, h / 2], [w, h], [w / 2, h], [0, h], [0, h / 2]])


def overlapping_views(reconstruction, min_share: float = 0.1, max_angle_deg: float = 60.0
                      ) -> dict[tuple[str, str], float]:
    """Pairs of registered images (stems, sorted) that the model says overlap, with how much: the
    share of one image's 3D points that fall inside the other's frame, in front of it and seen
    from within `max_angle_deg` of the directions they were seen from (beyond, a facade's far
    side or a feature too foreshortened to match), the larger of the pair's two shares; at least
    `min_share` (Evaluate's truth counts a pair as overlapping from 0.1 of the smaller view).
    Retrieval can miss a partner that a model built from its other pairs places in view; this
    finds it from the poses, occlusion aside."""
    image_ids = sorted(reconstruction.reg_image_ids())
    point_ids = list(reconstruction.point3D_ids())
    if len(image_ids) < 2 or not point_ids:
        return {}
    row = {pid: k for k, pid in enumerate(point_ids)}
    xyz = np.array([reconstruction.points3D[p].xyz for p in point_ids], np.float64)
    images = [reconstruction.images[i] for i in image_ids]
    centres = np.array([im.projection_center() for im in images], np.float64)
    observed = [np.array([row[p.point3D_id] for p in im.get_observation_points2D()], np.int64) for im in images]
    # each point's mean direction towards the cameras that see it
    seen_from = np.zeros_like(xyz)
    for k, rows in enumerate(observed):
        rays = centres[k] - xyz[rows]
        np.add.at(seen_from, rows, rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12))
    seen_from /= np.maximum(np.linalg.norm(seen_from, axis=1, keepdims=True), 1e-12)
    n, cos_max = len(images), np.cos(np.radians(max_angle_deg))
    sees = scipy.sparse.csr_matrix((np.ones(sum(map(len, observed)), np.float32),
                                    (np.repeat(np.arange(n), [len(r) for r in observed]), np.concatenate(observed))),
                                   shape=(n, len(xyz)))
    counts = np.zeros((n, n))  # (i, j): how many of i's points lie in j's frame, facing it
    for j, im in enumerate(images):
        camera, pose = reconstruction.cameras[im.camera_id], im.cam_from_world().matrix()
        local = xyz @ pose[:, :3].T + pose[:, 3]
        rays = centres[j] - xyz
        facing = np.einsum("ij,ij->i", rays, seen_from) >= cos_max * np.linalg.norm(rays, axis=1)
        candidate = np.flatnonzero((local[:, 2] > 0) & facing)
        # within the frame's undistorted extent first: a distortion model bends points far outside
        # back into the frame
        extent = np.abs(np.asarray(camera.cam_from_img(frame_points(camera)), np.float64)).max(axis=0)
        near = np.all(np.abs(local[candidate, :2] / local[candidate, 2:]) <= 1.1 * extent, axis=1)
        candidate = candidate[near]
        if len(candidate):
            uv = np.asarray(camera.img_from_cam(local[candidate]), np.float64).reshape(-1, 2)
            within = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
            inside = np.zeros(len(xyz), np.float32)
            inside[candidate[within]] = 1
            counts[:, j] = sees @ inside
    own = np.array([max(len(rows), 1) for rows in observed], np.float64)
    share = counts / own[:, None]
    share = np.maximum(share, share.T)
    stems = [_stem(im.name) for im in images]
    return {tuple(sorted((stems[i], stems[j]))): float(share[i, j])
            for i, j in zip(*np.nonzero(np.triu(share >= min_share, k=1)))}


def _verified_pairs(names, pair_ids, inliers, id_to_name) -> dict[str, int]:
    """Each image's count of verified pairs (inliers > 0) in a COLMAP database's geometries."""
    import pycolmap
    verified = {n: 0 for n in names}
    for pair_id, count in zip(pair_ids, inliers):
        if count > 0:
            for image_id in pycolmap.pair_id_to_image_pair(pair_id):
                verified[id_to_name[image_id]] += 1
    return verified


def unregistered_reasons(database_path: Path, registered: set[str]) -> dict[str, str]:
    """{image file name: why it is not in the model} for the database's images whose stems are not
    `registered` (registered_names)."""
    import pycolmap
    with pycolmap.Database.open(str(database_path)) as db:
        id_to_name = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    verified = _verified_pairs(sorted(id_to_name.values()), pair_ids, inliers, id_to_name)
    return {name: "no verified match with another photo" if verified[name] == 0 else "matched, but not placed"
            for name in sorted(verified) if _stem(name) not in registered}


def _raise_not_registered(names, registered, pair_ids, inliers, id_to_name):
    verified = _verified_pairs(names, pair_ids, inliers, id_to_name)
    lonely = [_stem(n) for n in names if verified[n] == 0]
    failed = [_stem(n) for n in names if n not in registered]
    detail = f" ({', '.join(lonely)} share no verified matches with any other image)" if lonely else ""
    raise InputError(
        f"SfM registered {len(registered)} of {len(names)} images; "
        f"not registered: {', '.join(failed)}{detail}. Make sure the photos show the same scene with "
        "plenty of overlap (neighbouring views sharing well over half of their content, taken from "
        "different positions rather than by rotating on the spot), remove unrelated photos, try a "
        "larger --max-image-size, or run with --semantic false if the label constraint removed the matches")


def reconstruction_tables(rec, all_names: list[str] | None = None) -> dict[str, dict]:
    """The model as tables ({table: {column: array or list}}) for `data.io.write_table`.

    cameras: camera_id, model, width, height, params.
    images: name (stem), file, image_id, camera_id, registered, qvec (w, x, y, z) and tvec
      (world-to-camera), cam_from_world (3x4 row-major, 12 values), camera_model, camera_params,
      num_points2D, num_observations (keypoints with a 3D point). Unregistered images get NaN poses;
      `all_names` (stems or file names) adds rows for images the model does not know at all.
    points: point3D_id, xyz, rgb, error (mean reprojection error, px), track_length.
    tracks: point3D_id, image (stem), point2D_idx, x, y (COLMAP pixels).
    """
    cams = sorted(rec.cameras.values(), key=lambda c: c.camera_id)
    cameras = {
        "camera_id": np.array([c.camera_id for c in cams], np.int64),
        "model": [c.model.name for c in cams],
        "width": np.array([c.width for c in cams], np.int64),
        "height": np.array([c.height for c in cams], np.int64),
        "params": [list(map(float, c.params)) for c in cams],
    }
    images = sorted(rec.images.values(), key=lambda im: im.name)
    rows = {k: [] for k in ("name", "file", "image_id", "camera_id", "registered", "qvec", "tvec",
                            "cam_from_world", "camera_model", "camera_params", "num_points2D",
                            "num_observations")}
    for im in images:
        camera = rec.cameras[im.camera_id]
        if im.has_pose:
            pose = im.cam_from_world()
            x, y, z, w = pose.rotation.quat
            qvec, tvec = [w, x, y, z], list(pose.translation)
            matrix = pose.matrix().reshape(-1)
        else:
            qvec, tvec, matrix = [np.nan] * 4, [np.nan] * 3, np.full(12, np.nan)
        rows["name"].append(_stem(im.name))
        rows["file"].append(im.name)
        rows["image_id"].append(im.image_id)
        rows["camera_id"].append(im.camera_id)
        rows["registered"].append(bool(im.has_pose))
        rows["qvec"].append(qvec)
        rows["tvec"].append(tvec)
        rows["cam_from_world"].append(matrix)
        rows["camera_model"].append(camera.model.name)
        rows["camera_params"].append(list(map(float, camera.params)))
        rows["num_points2D"].append(im.num_points2D())
        rows["num_observations"].append(im.num_points3D if im.has_pose else 0)
    known = set(rows["name"])
    for name in all_names or []:
        if _stem(name) not in known:
            rows["name"].append(_stem(name))
            rows["file"].append(name)
            rows["image_id"].append(-1)
            rows["camera_id"].append(-1)
            rows["registered"].append(False)
            rows["qvec"].append([np.nan] * 4)
            rows["tvec"].append([np.nan] * 3)
            rows["cam_from_world"].append(np.full(12, np.nan))
            rows["camera_model"].append("")
            rows["camera_params"].append([])
            rows["num_points2D"].append(0)
            rows["num_observations"].append(0)
    images_table = {
        "name": rows["name"], "file": rows["file"],
        "image_id": np.array(rows["image_id"], np.int64),
        "camera_id": np.array(rows["camera_id"], np.int64),
        "registered": np.array(rows["registered"], bool),
        "qvec": np.array(rows["qvec"], np.float64).reshape(-1, 4),
        "tvec": np.array(rows["tvec"], np.float64).reshape(-1, 3),
        "cam_from_world": np.array(rows["cam_from_world"], np.float64).reshape(-1, 12),
        "camera_model": rows["camera_model"], "camera_params": rows["camera_params"],
        "num_points2D": np.array(rows["num_points2D"], np.int64),
        "num_observations": np.array(rows["num_observations"], np.int64),
    }
    ids = sorted(rec.points3D.keys())
    n = len(ids)
    xyz = np.empty((n, 3), np.float64)
    rgb = np.empty((n, 3), np.uint8)
    error = np.empty(n, np.float64)
    track_length = np.empty(n, np.int64)
    t_pid, t_img, t_idx, t_xy = [], [], [], []
    stems = {im.image_id: _stem(im.name) for im in images}
    xy_of = {im.image_id: None for im in images}
    for k, pid in enumerate(ids):
        point = rec.points3D[pid]
        xyz[k] = point.xyz
        rgb[k] = point.color
        error[k] = point.error
        elements = point.track.elements
        track_length[k] = len(elements)
        for el in elements:
            if xy_of[el.image_id] is None:
                xy_of[el.image_id] = np.array([p.xy for p in rec.images[el.image_id].points2D]).reshape(-1, 2)
            t_pid.append(pid)
            t_img.append(stems[el.image_id])
            t_idx.append(el.point2D_idx)
            t_xy.append(xy_of[el.image_id][el.point2D_idx])
    t_xy = np.array(t_xy, np.float64).reshape(-1, 2)
    points = {"point3D_id": np.array(ids, np.int64), "xyz": xyz, "rgb": rgb, "error": error,
              "track_length": track_length}
    tracks = {"point3D_id": np.array(t_pid, np.int64), "image": t_img,
              "point2D_idx": np.array(t_idx, np.int64), "x": t_xy[:, 0], "y": t_xy[:, 1]}
    return {"cameras": cameras, "images": images_table, "points": points, "tracks": tracks}


def write_sparse_ply(rec, path) -> int:
    """Write the model's 3D points (xyz, rgb) as binary PLY; returns the number of points."""
    ids = sorted(rec.points3D.keys())
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    write_ply(path, xyz, rgb=rgb)
    return len(ids)


# ----------------------------------------------------------------------------- the Luigi task
MODEL_DIR, SPARSE_PLY, POINTS_TABLE, TRACKS_TABLE = "model", "sparse.ply", "points.parquet", "tracks.parquet"
ADDED_MODEL_DIR = "model-added"  # the mapping after pairs were added, kept where it registers no fewer
ADDED_PAIRS_TABLE = "pairs_added.parquet"  # the pairs SfM matched beyond the pairing's, with their inliers
ADDED_PAIRS_SCHEMA = pa.schema([("image1", pa.string()), ("image2", pa.string()), ("inliers", pa.int64())])


def read_added_pairs(sfm_dir: Path) -> dict[str, np.ndarray]:
    """The pairs an SfM folder matched beyond ConstrainedMatch's: image1, image2, inliers."""
    return read_columns(Path(sfm_dir) / ADDED_PAIRS_TABLE)


def _reconstruction(sfm_dir: Path):
    import pycolmap
    return pycolmap.Reconstruction(str(Path(sfm_dir) / MODEL_DIR))


def _registered_cameras(reconstruction) -> CameraSet:
    cameras = CameraSet.from_reconstruction(reconstruction)
    cameras.names = [_stem(n) for n in cameras.names]
    return cameras


def read_georef(sfm_dir: Path) -> dict | None:
    """The `georef` block of an SfM folder (its stage.json's) where the model was georeferenced
    (its frame is the CRS minus `offset`), None where it stays in SfM's own frame."""
    georef = stage_record(sfm_dir)["summary"].get("georef")
    return georef if georef and georef["method"] != "none" else None


@functools.lru_cache(maxsize=64)
def registered_views(sfm_dir: Path) -> tuple[str, ...]:
    """The registered images of a whole SfM folder (in `SparseModel.cameras`' order), as its
    stage.json lists them (reading COLMAP's model took 0.3 s of a 96-view chain's check); read
    once per folder and process, as a whole stage folder never changes (its name is the id of
    what it holds)."""
    return tuple(stage_record(sfm_dir)["summary"]["registered_views"])


class SparseModel:
    """Read access to an SfM folder: registered cameras (names as stems), points and tracks."""

    def __init__(self, sfm_dir: Path):
        self.dir = Path(sfm_dir)
        self.reconstruction = _reconstruction(self.dir)
        self.cameras = _registered_cameras(self.reconstruction)
        points = read_table(self.dir / POINTS_TABLE)
        self.track_lengths = points.column("track_length").to_numpy()
        self.points_xyz = column_2d(points, "xyz")
        self.points_rgb = column_2d(points, "rgb").astype(np.uint8)
        tracks = read_table(self.dir / TRACKS_TABLE)
        row_of_point = {pid: k for k, pid in enumerate(points.column("point3D_id").to_pylist())}
        camera_of_image = {name: k for k, name in enumerate(self.cameras.names)}
        self.track_point_index = np.array([row_of_point[p] for p in tracks.column("point3D_id").to_pylist()], np.int64)
        self.track_camera_index = np.array([camera_of_image[n] for n in tracks.column("image").to_pylist()], np.int64)
        self.track_xy = np.stack([tracks.column("x").to_numpy(), tracks.column("y").to_numpy()], axis=1)

    @property
    def mean_reprojection_error(self) -> float:
        return float(self.reconstruction.compute_mean_reprojection_error())


@inherits(ConstrainedMatch)
class SfM(Stage):
    """Cameras and sparse points: incremental mapping on our own verified matches."""
    stage = "sfm"
    publishes = {"sparse_ply": SPARSE_PLY, "colmap_model": MODEL_DIR}
    semantic = semantic_parameter()
    refine_intrinsics = checked(luigi.BoolParameter, "refine_intrinsics", False, example="true",
                                parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                                            description="refine a known camera.txt calibration in SfM")
    crs = checked(luigi.Parameter, "crs", AUTO_CRS, check_output_crs, "EPSG:32633",
                  description="the CRS of a georeferenced survey (from GPS or gcp_list.txt): auto takes the GCP "
                              "file's where it is projected in metres, else the site's UTM zone")
    mapper = checked(luigi.Parameter, "mapper", "auto",
                     lambda v: None if v in MAPPERS else f"must be one of {', '.join(MAPPERS)}", "global",
                     description="auto: incremental mapping below 240 photos, global from 240 up, and the other "
                                 "one too where the first registers fewer than half the photos; incremental; global "
                                 "(GLOMAP); hierarchical (leaves of up to 500 photos mapped incrementally, then "
                                 "merged)")

    def requires(self):
        return {"ingest": self.clone(Ingest), "features": self.clone(Features), "segment": self.clone(Segment),
                "match": self.clone(ConstrainedMatch)}

    def dataset_inputs(self) -> list[Path]:
        """The georeferencing files (the photos' GPS comes with them, in Ingest's id)."""
        dataset = self.dataset_reader()
        return [dataset.geo_path, dataset.gcp_path]

    def build(self, out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        kind = "constrained" if self.semantic else "unconstrained"
        database = out_dir / "database.db"
        shutil.copyfile(database_path(self.input_dir("match"), kind), database)
        matched = read_pairs(self.input_dir("match"))
        every_pair = len(matched["image1"]) == len(images.names) * (len(images.names) - 1) // 2
        reconstruction, mapper, init_angle = self.first_model(database, images, out_dir / MODEL_DIR, kind,
                                                              every_pair)
        registered_first, points_first = reconstruction.num_reg_images(), reconstruction.num_points3D()
        added = self.add_pairs(database, images, kind, reconstruction, matched, every_pair, out_dir)
        write_table(out_dir / ADDED_PAIRS_TABLE, {"image1": [a for a, _ in added], "image2": [b for _, b in added],
                                                  "inliers": np.array(list(added.values()), np.int64)},
                    ADDED_PAIRS_SCHEMA)
        if any(inliers > 0 for inliers in added.values()):
            second = self.map(database, images, out_dir / ADDED_MODEL_DIR, kind, init_angle, mapper)
            # built on every match the first had and more; as many points are not to be asked of it (the
            # added pairs merge tracks: on the facade at 48 views 27,098 points against 30,151)
            if second.num_reg_images() >= registered_first:
                shutil.rmtree(out_dir / MODEL_DIR)
                (out_dir / ADDED_MODEL_DIR).rename(out_dir / MODEL_DIR)
                reconstruction = second
            else:
                shutil.rmtree(out_dir / ADDED_MODEL_DIR)
        left_out = unregistered_reasons(database, registered_names(reconstruction))
        database.unlink()
        registered, total = reconstruction.num_reg_images(), len(images.names)
        shown = ", ".join(f"{_stem(name)} ({why})" for name, why in list(left_out.items())[:8])
        shown += f" and {len(left_out) - 8} more" if len(left_out) > 8 else ""
        if registered < MIN_REGISTERED_SHARE * total:
            raise InputError(f"SfM ({mapper} mapping) registered {registered} of {total} photos, fewer than "
                             f"{MIN_REGISTERED_SHARE:.0%}, so the run stops here; left out: {shown}. Try "
                             "--pairing exhaustive, --mapper global or incremental, a larger --max-image-size, or "
                             "photos that overlap more (neighbours sharing well over half their view)")
        if left_out:
            log.warning("sfm: the model covers %d of %d photos (%s mapping); the later stages run on those; left "
                        "out: %s", registered, total, mapper, shown)
        georef = self.georeference(reconstruction, images, out_dir)
        tables = reconstruction_tables(reconstruction, [images.path(n).name for n in images.names])
        for name, columns in tables.items():
            write_table(out_dir / f"{name}.parquet", columns)
        write_sparse_ply(reconstruction, out_dir / SPARSE_PLY)
        return {"matches": kind, "images": total, "registered": registered, "mapper": mapper,
                "left_out": {_stem(name): why for name, why in left_out.items()},
                "points3d": reconstruction.num_points3D(), "pairs_added": len(added),
                "pairs_added_verified": sum(1 for inliers in added.values() if inliers > 0),
                "registered_before_adding": registered_first, "points3d_before_adding": points_first,
                "init_min_tri_angle_deg": init_angle, "georef": georef,
                "registered_views": list(_registered_cameras(reconstruction).names)}

    def georeference(self, reconstruction, images: IngestedImages, out_dir: Path) -> dict:
        """Bring the model (and its folder's copy) into the local metric frame of the CRS by the
        photos' GPS or the ground control points (`tasks.georef`); returns the `georef` block."""
        import pycolmap
        inputs = read_inputs(self.dataset_reader(), self.crs)
        for warning in inputs.warnings:
            log.warning("sfm: %s", warning)
        scale = {name: images.size(name)[0] / images.original_size(name)[0] for name in images.names}
        similarity, georef = georeference(_registered_cameras(reconstruction), inputs, scale)
        if similarity is None:
            if inputs.empty:
                log.info("sfm: no GPS and no ground control points: the model stays in SfM's own frame and scale")
            return georef
        reconstruction.transform(pycolmap.Sim3d(similarity.scale, pycolmap.Rotation3d(similarity.R), similarity.t))
        reconstruction.write(str(out_dir / MODEL_DIR))
        residuals = georef["residuals"]
        figures = [f"{key.removesuffix('_m').replace('_', ' ')} {value:.3f} m" for key, value in residuals.items()
                   if key != "points" and value is not None]
        log.info("sfm: georeferenced by %s in %s (local frame = CRS - %s): %s", georef["method"], georef["crs"],
                 " ".join(f"{v:.0f}" for v in georef["offset"]), ", ".join(figures))
        return georef

    def first_model(self, database: Path, images: IngestedImages, model_dir: Path, kind: str,
                    every_pair: bool):
        """The first mapping: (model, the mapper that built it, the relaxed initial angle or None).
        `--mapper auto` maps globally first from AUTO_GLOBAL_FROM photos up, incrementally below;
        where that model holds fewer than AUTO_OTHER_BELOW of the photos (or none), the other
        mapper maps them too, and the model that registers more is kept."""
        total = len(images.names)
        order = [self.mapper]
        if self.mapper == "auto":
            order = ["global", "incremental"] if total >= AUTO_GLOBAL_FROM else ["incremental", "global"]
        best, first_failure = None, None
        for k, mapper in enumerate(order):
            registered = best[0].num_reg_images() if best else 0
            into = model_dir
            if k:
                if registered >= AUTO_OTHER_BELOW * total:
                    break
                hint = " (no initial pair: forward motion?)" if first_failure and order[0] == "incremental" else ""
                log.warning("sfm: %s mapping registered %d of %d photos%s; mapping them %s too", order[0], registered,
                            total, hint, "globally" if mapper == "global" else "incrementally")
                into = model_dir.with_name(f"{model_dir.name}-{mapper}")
            model, failure, init_angle = self.map_first(mapper, database, images, into, kind, every_pair)
            first_failure = failure if k == 0 else first_failure
            if model is not None and model.num_reg_images() > registered:
                if k:
                    log.info("sfm: the %s mapper registered %d of %d photos: its model is kept", mapper,
                             model.num_reg_images(), total)
                    shutil.rmtree(model_dir, ignore_errors=True)
                    into.rename(model_dir)
                best = (model, mapper, init_angle)
            elif k:
                shutil.rmtree(into, ignore_errors=True)
        if best is None:
            raise first_failure
        return best

    def map_first(self, mapper: str, database: Path, images: IngestedImages, model_dir: Path, kind: str,
                  every_pair: bool):
        """One first mapping: (model or None, its InputError or None, the relaxed initial angle or
        None). Incremental mapping (and hierarchical, whose leaves map incrementally) starts again
        from a closer pair where the pairing's pairs (not every pair) hold no initial pair."""
        try:
            return self.map(database, images, model_dir, kind, mapper=mapper), None, None
        except InputError as error:
            if mapper == "global" or every_pair:
                return None, error, None
        log.warning("sfm: no initial pair among the pairing's pairs (views close together?); mapping again "
                    "from a pair seen %g degrees apart or less", RELAXED_INIT_ANGLE_DEG)
        try:
            return (self.map(database, images, model_dir, kind, RELAXED_INIT_ANGLE_DEG, mapper), None,
                    RELAXED_INIT_ANGLE_DEG)
        except InputError as error:
            return None, error, None

    def map(self, database: Path, images: IngestedImages, model_dir: Path, kind: str,
            init_min_tri_angle: float | None = None, mapper: str = "incremental"):
        """`reconstruct` into `model_dir` with `mapper`; `init_min_tri_angle` relaxes incremental
        mapping's initial pair."""
        with self.step(f"images registered on {kind} matches ({mapper} mapping)") as progress:
            return reconstruct(database, images.images_dir, model_dir, refine_intrinsics=self.refine_intrinsics,
                               progress=progress, init_min_tri_angle=init_min_tri_angle, mapper=mapper)

    def add_pairs(self, database: Path, images: IngestedImages, kind: str, reconstruction, matched: dict,
                  every_pair: bool, out_dir: Path) -> dict:
        """`pairs_to_add` after the first mapping (at most as many pairs again as the pairing
        matched) matched as ConstrainedMatch matches and verified into `database`: {pair: inliers}
        ({} when every pair was matched, or every image registered and the model shows no
        overlapping pair unmatched)."""
        registered = registered_names(reconstruction)
        pairs, left_out = pairs_to_add(images.names, zip(matched["image1"], matched["image2"]), registered,
                                       limit=max(len(matched["image1"]), len(images.names) - 1),
                                       overlapping=None if every_pair else overlapping_views(reconstruction))
        if left_out:
            log.warning("sfm: %d images that did not register are not matched again (as many pairs again as the "
                        "pairing matched at most): %s; --pairing exhaustive matches every pair",
                        len(left_out), ", ".join(left_out[:5]) + (" ..." if len(left_out) > 5 else ""))
        if not pairs:
            return {}
        missing = sorted({a for a, _ in pairs if a not in registered})
        for_missing = sum(1 for a, _ in pairs if a not in registered)
        log.info("sfm: matching %d more pairs: %d for the %d images that did not register%s, %d that the model "
                 "shows overlapping", len(pairs), for_missing, len(missing),
                 f" ({', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''})" if missing else "",
                 len(pairs) - for_missing)
        involved = sorted({n for pair in pairs for n in pair})
        _, descriptors, labels = matching_inputs(self.input_dir("features"), self.input_dir("segment"), involved)
        with self.step("more pairs matched") as progress:
            matches = self.clone(ConstrainedMatch).match(descriptors, pairs, labels if self.semantic else None,
                                                         progress, scratch_dir=out_dir)[kind]
        added = add_verified_matches(database, {n: images.path(n).name for n in involved}, matches)
        log.info("sfm: %d of the %d added pairs verified", sum(1 for v in added.values() if v > 0), len(added))
        return added
