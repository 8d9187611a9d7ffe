"""ConstrainedMatch's COLMAP side: the match sets written into COLMAP databases and verified there.

- `write_database`: cameras, rigs, frames, images, keypoints and matches, as COLMAP 3.12+ reads them.
- `verify_matches`: COLMAP's geometric verification on the CPU, leaving two-view geometries ready
  for incremental mapping.
- `verify_subset`: a subset of a verified set (the label-constrained matches of the unconstrained
  ones): each pair keeps that set's model where it accepts most of the subset, its inliers those
  among the subset, and the other pairs are verified on their own.
- `add_verified_matches`: pairs added to a verified database (SfM's pairs found after a first model).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from data.cameras import Intrinsics
from data.io import InputError

# COLMAP's default focal length guess when nothing is known: 1.2 x the longest side.
DEFAULT_FOCAL_FACTOR = 1.2


def _camera_for(intrinsics: Intrinsics | None, width: int, height: int, name: str):
    import pycolmap
    if intrinsics is not None:
        if abs(width / height - intrinsics.width / intrinsics.height) > 0.01 * intrinsics.width / intrinsics.height:
            raise InputError(
                f"image {name} is {width}x{height} but camera.txt describes a "
                f"{intrinsics.width}x{intrinsics.height} camera (another aspect ratio): all images must "
                "come from that camera at its orientation; remove camera.txt or the odd images")
        scaled = intrinsics.scaled(width, height)
        camera = pycolmap.Camera.create_from_model_name(1, scaled.model, 1.0, width, height)
        camera.params = np.asarray(scaled.params, dtype=np.float64)
        camera.has_prior_focal_length = True
    else:
        focal = DEFAULT_FOCAL_FACTOR * max(width, height)
        camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", focal, width, height)
        camera.has_prior_focal_length = False
    return camera


def two_view_geometry_options(seed: int | None = 0, **overrides):
    """COLMAP's TwoViewGeometryOptions (defaults), seeded for repeatable runs.

    `overrides` set attributes by name; names starting with `ransac_` set `options.ransac.<rest>`.
    """
    import pycolmap
    options = pycolmap.TwoViewGeometryOptions()
    if seed is not None:
        options.ransac.random_seed = int(seed)
    for key, value in overrides.items():
        if key.startswith("ransac_"):
            setattr(options.ransac, key[len("ransac_"):], value)
        else:
            setattr(options, key, value)
    return options


def write_database(database_path, images: list[dict], keypoints: Mapping[str, np.ndarray],
                   matches: Mapping[tuple[str, str], np.ndarray], intrinsics: Intrinsics | None = None,
                   descriptors: Mapping[str, np.ndarray] | None = None) -> dict[str, int]:
    """Write a fresh COLMAP database; returns {name: image_id}.

    `images`: dicts with `name` (stem), `width`, `height` and optional `file` (the file name under the
    image folder that mapping reads colours from; default `<name>.png`). One camera per distinct
    image size, shared by those images: `intrinsics` scaled to the size (prior focal flag set), or a
    SIMPLE_RADIAL guess (f = 1.2 x longest side, centred principal point). One trivial rig per
    camera and one frame per image, as COLMAP 3.12+ expects.
    """
    import pycolmap
    database_path = Path(database_path)
    database_path.parent.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm", "-journal"):
        p = Path(str(database_path) + suffix)
        if p.exists():
            p.unlink()
    names = [im["name"] for im in images]
    if len(set(names)) != len(names):
        raise ValueError("image names must be unique")
    ids: dict[str, int] = {}
    with pycolmap.Database.open(str(database_path)) as db:
        cameras: dict[tuple[int, int], int] = {}
        for im in images:
            size = (int(im["width"]), int(im["height"]))
            if size not in cameras:
                camera = _camera_for(intrinsics, *size, im["name"])
                camera_id = db.write_camera(camera)
                camera = db.read_camera(camera_id)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(camera.sensor_id)
                rig_id = db.write_rig(rig)
                cameras[size] = (camera_id, rig_id)
            camera_id, rig_id = cameras[size]
            image = pycolmap.Image(name=im.get("file", f"{im['name']}.png"), camera_id=camera_id)
            image_id = db.write_image(image)
            image = db.read_image(image_id)
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(image.data_id)
            db.write_frame(frame)
            ids[im["name"]] = image_id
            kp = np.ascontiguousarray(keypoints[im["name"]], dtype=np.float32).reshape(-1, 4)
            db.write_keypoints(image_id, kp)
            if descriptors is not None:
                desc = np.ascontiguousarray(descriptors[im["name"]], np.uint8)
                kind = (pycolmap.FeatureExtractorType.SIFT if desc.shape[1] == 128
                        else pycolmap.FeatureExtractorType.UNDEFINED)
                db.write_descriptors(image_id, pycolmap.FeatureDescriptors(kind, desc))
        seen = set()
        for (a, b), m in matches.items():
            m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
            ia, ib = ids[a], ids[b]
            if ia == ib:
                raise ValueError(f"pair ({a}, {b}) matches an image with itself")
            key = (min(ia, ib), max(ia, ib))
            if key in seen:
                raise ValueError(f"pair ({a}, {b}) is given twice")
            seen.add(key)
            if len(m) and (m.min() < 0 or m[:, 0].max() >= len(keypoints[a])
                           or m[:, 1].max() >= len(keypoints[b])):
                raise ValueError(f"pair ({a}, {b}): match indices out of range of the keypoints")
            _write_matches(db, ia, ib, m)
    return ids


def _write_matches(db, image_id1: int, image_id2: int, matches: np.ndarray) -> None:
    """One pair's (M, 2) matches into an open database, the smaller image id first."""
    if image_id1 > image_id2:
        image_id1, image_id2, matches = image_id2, image_id1, matches[:, ::-1]
    db.write_matches(image_id1, image_id2, np.ascontiguousarray(matches, dtype=np.uint32))


def _config_name(config) -> str:
    import pycolmap
    if hasattr(config, "name"):
        return config.name
    return pycolmap.TwoViewGeometryConfiguration(int(config)).name


def _verify_database(database_path, num_threads: int = -1, seed: int | None = 0, two_view_options=None) -> None:
    """COLMAP's geometric verification of every matched pair of the database that has no
    two-view geometry yet (those verified already are left as they are)."""
    import pycolmap
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = int(num_threads)
    pycolmap.geometric_verification(str(database_path), verifier_options=verifier,
                                    two_view_geometry_options=two_view_options or two_view_geometry_options(seed))


def add_verified_matches(database_path, files: Mapping[str, str], matches: Mapping[tuple[str, str], np.ndarray],
                         num_threads: int = -1, seed: int | None = 0) -> dict[tuple[str, str], int]:
    """Matches of pairs the database does not hold yet, written into it (images by name:
    `files[name]` is the image's name in the database) and verified as `verify_matches` verifies,
    the pairs already there untouched. Returns each added pair's inliers."""
    import pycolmap
    with pycolmap.Database.open(str(database_path)) as db:
        ids = {name: db.read_image_with_name(files[name]).image_id for pair in matches for name in pair}
        for (a, b), m in matches.items():
            if db.exists_matches(ids[a], ids[b]):
                raise ValueError(f"pair ({a}, {b}) is in {database_path} already")
            _write_matches(db, ids[a], ids[b], np.asarray(m, np.int64).reshape(-1, 2))
    _verify_database(database_path, num_threads, seed)
    with pycolmap.Database.open(str(database_path)) as db:
        return {(a, b): (len(db.read_two_view_geometry(ids[a], ids[b]).inlier_matches)
                         if db.exists_two_view_geometry(ids[a], ids[b]) else 0) for a, b in matches}


def verify_matches(database_path, images: list[dict], keypoints: Mapping[str, np.ndarray],
                   matches: Mapping[tuple[str, str], np.ndarray], intrinsics: Intrinsics | None = None,
                   num_threads: int = -1, seed: int | None = 0, two_view_options=None,
                   descriptors: Mapping[str, np.ndarray] | None = None, progress=None) -> dict[str, list]:
    """Write the database (see `write_database`) and run COLMAP's geometric verification on it;
    `progress(done, total, message)` when verification ends (COLMAP's one call says nothing on the way).

    Returns a per-pair table as columns: image1, image2 (names, in the order of `matches`),
    matches (tentative), inliers (verified), config (COLMAP's two-view configuration name, e.g.
    CALIBRATED, UNCALIBRATED, PLANAR; UNDEFINED/DEGENERATE when verification failed).
    """
    ids = write_database(database_path, images, keypoints, matches, intrinsics, descriptors)
    _verify_database(database_path, num_threads, seed, two_view_options)
    if progress:
        progress(len(matches), len(matches), "")
    return _verified_table(database_path, ids, matches)


def verify_subset(database_path, images: list[dict], keypoints: Mapping[str, np.ndarray],
                  matches: Mapping[tuple[str, str], np.ndarray], verified_database,
                  intrinsics: Intrinsics | None = None, num_threads: int = -1, seed: int | None = 0,
                  two_view_options=None, progress=None) -> tuple[dict[str, list], int]:
    """`verify_matches` for matches that are a subset of those of `verified_database` (written by
    `verify_matches` with the same `images`): the label-constrained matches of the unconstrained
    ones, with ratio scope "all". A pair whose verified model accepts most of its matches here,
    and at least COLMAP's `min_num_inliers`, keeps that model (configuration and matrices), its
    inliers those of the model's among `matches`: a model that disagreed with it could not have
    more of them. Every other pair (no model, or one carried by matches the labels removed, such
    as the sky's pure rotation) is verified on its own, as `verify_matches` verifies. On Herz-Jesu
    and the built-in scene every pair keeps its model, with exactly the inliers a verification of
    its own finds, and the second verification is saved (0.4 s of Herz-Jesu's 4.3 s of matching).
    `progress` as `verify_matches` calls it. Returns `verify_matches`' table and the number of
    pairs verified on their own."""
    import pycolmap
    options = two_view_options or two_view_geometry_options(seed)
    with pycolmap.Database.open(str(verified_database)) as source:
        verified_files = [im.name for im in sorted(source.read_all_images(), key=lambda im: im.image_id)]
    if verified_files != [im.get("file", f"{im['name']}.png") for im in images]:
        raise ValueError(f"{verified_database} holds other images than those given")
    ids = write_database(database_path, images, keypoints, matches, intrinsics)
    kept_models = 0
    with pycolmap.Database.open(str(verified_database)) as source, pycolmap.Database.open(str(database_path)) as db:
        for (a, b), m in matches.items():
            id1, id2 = sorted((ids[a], ids[b]))
            if not len(m) or not source.exists_two_view_geometry(id1, id2):
                continue
            m = np.asarray(m, np.int64).reshape(-1, 2)
            geometry = source.read_two_view_geometry(id1, id2)
            inliers = np.asarray(geometry.inlier_matches, np.int64).reshape(-1, 2)
            kept = inliers[np.isin(match_keys(inliers), match_keys(m if ids[a] < ids[b] else m[:, ::-1]))]
            if len(kept) >= options.min_num_inliers and 2 * len(kept) > len(m):
                geometry.inlier_matches = np.ascontiguousarray(kept, np.uint32)
                db.write_two_view_geometry(id1, id2, geometry)
                kept_models += 1
    with_matches = sum(1 for m in matches.values() if len(m))
    if kept_models < with_matches:  # the pairs left without a model; those that have one stay as they are
        _verify_database(database_path, num_threads, seed, options)
    if progress:
        progress(len(matches), len(matches), "")
    return _verified_table(database_path, ids, matches), with_matches - kept_models


def match_keys(matches: np.ndarray) -> np.ndarray:
    """One int64 per (idx1, idx2) row of (M, 2) matches."""
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    return matches[:, 0] * (1 << 32) + matches[:, 1]


def _verified_table(database_path, ids: Mapping[str, int], matches: Mapping[tuple[str, str], np.ndarray]) -> dict:
    """`verify_matches`' per-pair table, from a verified database."""
    import pycolmap
    with pycolmap.Database.open(str(database_path)) as db:
        pair_ids, geometries = db.read_two_view_geometries()
    by_pair = {}
    for pair_id, geometry in zip(pair_ids, geometries):
        by_pair[tuple(pycolmap.pair_id_to_image_pair(pair_id))] = geometry
    table = {"image1": [], "image2": [], "matches": [], "inliers": [], "config": []}
    for (a, b), m in matches.items():
        key = (min(ids[a], ids[b]), max(ids[a], ids[b]))
        geometry = by_pair.get(key)
        table["image1"].append(a)
        table["image2"].append(b)
        table["matches"].append(int(len(m)))
        if geometry is None:
            table["inliers"].append(0)
            table["config"].append("UNDEFINED")
        else:
            table["inliers"].append(int(len(geometry.inlier_matches)))
            table["config"].append(_config_name(geometry.config))
    return table
