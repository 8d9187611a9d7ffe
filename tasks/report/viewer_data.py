"""What report.html's 3D viewer draws: the labelled dense cloud, subsampled and packed for the page.

Layout of the points block (base64, little-endian), read by viewer/src/main.js: positions as
uint16 per axis in the cloud's box (3 x N; a 40 m box gives 0.6 mm steps, far below the cloud's
own accuracy, at a third of float32's bytes), then colours (3 x N uint8). Points are sorted by
class, so each class is one contiguous range (`classes[k].start/count`): the class ids need no bytes.
"""
from __future__ import annotations

import base64

import numpy as np

from data.cameras import CameraSet
from data.classes import CLASS_NAMES, PALETTE

FRUSTUM_SHARE = 0.06  # a camera's drawn frustum is this share of the scene's radius deep
SUBSAMPLE_SEED = 0
BOX_MARGIN = 0.05


def subsample(n_points: int, max_points: int) -> np.ndarray:
    """Indices of at most max_points of n_points, chosen at random but the same on every run."""
    if n_points <= max_points:
        return np.arange(n_points)
    return np.sort(np.random.default_rng(SUBSAMPLE_SEED).choice(n_points, max_points, replace=False))


def camera_frusta(cameras: CameraSet, depth: float) -> list[dict]:
    """Each camera's centre and the four image corners at `depth` in front of it (world frame)."""
    frusta = []
    for i, name in enumerate(cameras.names):
        w, h = float(cameras.widths[i]), float(cameras.heights[i])
        corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)
        rays = corners @ np.linalg.inv(cameras.K[i]).T * depth            # camera frame, z = depth
        world = (rays - cameras.t[i]) @ cameras.R[i]
        frusta.append({"name": name, "center": cameras.centers[i].round(4).tolist(),
                       "corners": world.round(4).tolist()})
    return frusta


def quantisation_box(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The box the positions are quantised in: the 0.1-99.9 % range of the points, grown by
    BOX_MARGIN of its size, so that a few far outliers of MVS do not coarsen the steps for the
    rest (those outside are left out of the page)."""
    lo, hi = np.percentile(xyz, (0.1, 99.9), axis=0)
    margin = BOX_MARGIN * (hi - lo)
    lo, hi = lo - margin, hi + margin
    return lo, np.where(hi > lo, hi, lo + 1.0)


def viewer_payload(xyz: np.ndarray, rgb: np.ndarray, labels: np.ndarray, cameras: CameraSet,
                   max_points: int, point_size: float = 2.0) -> tuple[dict, str]:
    """The viewer's metadata (JSON-ready) and its points block (base64): at most max_points of the
    cloud inside its quantisation box, the cameras, and a first view from behind and above the
    middle camera, looking at the cloud."""
    total = len(xyz)
    xyz = np.asarray(xyz, np.float64)
    lo, hi = quantisation_box(xyz) if total else (np.zeros(3), np.ones(3))
    inside = np.flatnonzero(np.all((xyz >= lo) & (xyz <= hi), axis=1))
    keep = inside[subsample(len(inside), max_points)]
    order = keep[np.argsort(labels[keep], kind="stable")]
    xyz, rgb, labels = xyz[order], rgb[order], labels[order]
    if len(xyz):
        target = np.median(xyz, axis=0)
        radius = float(np.linalg.norm(np.percentile(xyz, 99, axis=0) - np.percentile(xyz, 1, axis=0))) / 2
    else:
        target, radius = (lo + hi) / 2, 1.0
    radius = max(radius, 1e-6)
    quantised = np.rint((xyz - lo) / (hi - lo) * 65535).astype("<u2")
    block = quantised.tobytes() + np.ascontiguousarray(rgb, np.uint8).tobytes()

    # up: the cameras' mean up direction (image rows grow downwards: up is -y in each camera)
    up = -cameras.R[:, 1, :].mean(axis=0) if len(cameras) else np.array([0.0, 0.0, 1.0])
    up /= max(np.linalg.norm(up), 1e-12)
    if len(cameras):
        middle = len(cameras) // 2
        away = cameras.centers[middle] - target
        reach = float(np.max(np.linalg.norm(cameras.centers - target, axis=1)))
        distance = max(2.2 * radius, 1.5 * reach)                         # the cameras in view too
        away = away / max(np.linalg.norm(away), 1e-12) + 0.35 * up        # from a little above them
        eye = target + away / np.linalg.norm(away) * distance
    else:
        eye = target + np.array([0.0, -2.2 * radius, 0.0])
    classes, start = [], 0
    for class_id in np.unique(labels):
        count = int(np.sum(labels == class_id))
        classes.append({"id": int(class_id), "name": CLASS_NAMES[class_id], "colour": PALETTE[class_id].tolist(),
                        "start": start, "count": count})
        start += count
    meta = {"count": int(len(xyz)), "total_points": int(total), "outside_box": int(total - len(inside)),
            "box_min": lo.tolist(), "box_max": hi.tolist(), "target": target.tolist(),
            "eye": eye.tolist(), "up": up.tolist(), "radius": radius, "point_size": point_size,
            "classes": classes, "cameras": camera_frusta(cameras, FRUSTUM_SHARE * radius)}
    return meta, base64.b64encode(block).decode("ascii")


def mesh_payload(vertices: np.ndarray, rgb: np.ndarray, triangles: np.ndarray, face_labels: np.ndarray,
                 box: tuple[list, list], max_faces: int) -> tuple[dict, str]:
    """The labelled mesh for the viewer, at most about max_faces faces: each class's faces apart
    (so each class is one mesh to show or hide, and decimation cannot blur a face's label),
    each decimated by Open3D's quadric simplification to its share of max_faces. Block layout:
    the triangles' vertex indices (uint32, per class from 0), then positions (uint16 per axis in
    the points' box), then colours (uint8)."""
    import open3d as o3d
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    keep_share = min(1.0, max_faces / max(len(triangles), 1))
    indices, positions, colours, classes = [], [], [], []
    index_start = vertex_start = 0
    for class_id in np.unique(face_labels):
        part = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                         o3d.utility.Vector3iVector(triangles[face_labels == class_id]))
        part.vertex_colors = o3d.utility.Vector3dVector(rgb / 255.0)
        part.remove_unreferenced_vertices()
        target = max(1, int(len(part.triangles) * keep_share))
        if target < len(part.triangles):
            part = part.simplify_quadric_decimation(target)
        part_vertices = np.asarray(part.vertices)
        inside = np.all((part_vertices >= lo) & (part_vertices <= hi), axis=1)
        faces = np.asarray(part.triangles)
        faces = faces[inside[faces].all(axis=1)]          # as for the points: nothing outside the box
        indices.append(faces.astype("<u4").ravel())
        positions.append(np.rint((np.clip(part_vertices, lo, hi) - lo) / (hi - lo) * 65535).astype("<u2"))
        colours.append(np.clip(np.rint(np.asarray(part.vertex_colors) * 255), 0, 255).astype(np.uint8))
        classes.append({"id": int(class_id), "name": CLASS_NAMES[class_id], "colour": PALETTE[class_id].tolist(),
                        "index_start": index_start, "index_count": int(faces.size),
                        "vertex_start": vertex_start, "vertex_count": int(len(part_vertices))})
        index_start += faces.size
        vertex_start += len(part_vertices)
    block = b"".join(a.tobytes() for a in indices + positions + colours)
    meta = {"faces": int(index_start // 3), "total_faces": int(len(triangles)), "vertices": int(vertex_start),
            "classes": classes}
    return meta, base64.b64encode(block).decode("ascii")
