"""A COLMAP workspace from our cameras, sparse points and per-view arrays: what COLMAP's dense
tools (`pycolmap.stereo_fusion`, `pycolmap.patch_match_stereo`) read.

Layout (`ws`): images/<name>.png, sparse/ (binary model whose points carry their tracks: COLMAP
takes depth ranges and overlaps from them), stereo/{depth_maps,normal_maps}/, stereo/*.cfg.
Pinhole cameras only: COLMAP's dense tools work in undistorted image geometry.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from data.cameras import CameraSet
from data.io import write_png


def image_names(cameras: CameraSet) -> list[str]:
    """The file name of each camera's image in the workspace."""
    return [f"{name}.png" for name in cameras.names]


def write_workspace(ws: Path, cameras: CameraSet, images, sparse) -> list[str]:
    """images/ and sparse/ of a workspace in `ws` (sparse = (xyz, point_index, camera_index));
    returns the image names. Raises ValueError for distorted cameras."""
    import pycolmap
    if any(cameras.is_distorted(k) for k in range(len(cameras))):
        raise ValueError("COLMAP's dense tools need undistorted (pinhole) cameras")
    names = image_names(cameras)
    for sub in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps", "stereo/consistency_graphs"):
        (ws / sub).mkdir(parents=True, exist_ok=True)
    text = ws / "sparse_text"
    _write_text_model(text, cameras, names, *sparse)
    pycolmap.Reconstruction(str(text)).write_binary(str(ws / "sparse"))
    for k, name in enumerate(names):
        write_png(ws / "images" / name, images[k])
    return names


def _write_text_model(folder, cameras: CameraSet, names: list[str], sparse_xyz, point_index,
                             camera_index) -> None:
    """A COLMAP text model whose points carry their tracks (stereo_fusion reads overlaps from them)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(sparse_xyz, dtype=np.float64).reshape(-1, 3)
    point_index = np.asarray(point_index, dtype=np.int64)
    camera_index = np.asarray(camera_index, dtype=np.int64)
    cam_lines, img_lines = [], []
    obs: dict[int, list[tuple[int, int]]] = {}
    for k in range(len(cameras)):
        K = cameras.K[k]
        cam_lines.append(f"{k + 1} PINHOLE {int(cameras.widths[k])} {int(cameras.heights[k])} "
                         + _num(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        pts = point_index[camera_index == k]
        uv, _ = cameras.project(k, xyz[pts]) if len(pts) else (np.zeros((0, 2)), None)
        q = _rotation_to_quaternion(cameras.R[k])
        t = cameras.t[k]
        img_lines.append(f"{k + 1} {_num(*q, *t)} {k + 1} {names[k]}")
        img_lines.append(" ".join(f"{_num(u, v)} {p + 1}" for (u, v), p in zip(uv, pts)))
        for idx2d, p in enumerate(pts):
            obs.setdefault(int(p), []).append((k + 1, idx2d))
    pt_lines = []
    for p, track in sorted(obs.items()):
        if len(track) < 2:
            continue
        X = xyz[p]
        pt_lines.append(f"{p + 1} {_num(*X)} 128 128 128 0.5 "
                        + " ".join(f"{a} {b}" for a, b in track))
    (Path(folder) / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (Path(folder) / "images.txt").write_text("\n".join(img_lines) + "\n")
    (Path(folder) / "points3D.txt").write_text("\n".join(pt_lines) + "\n")


def _num(*values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
    y = math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2
    z = math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2
    x = math.copysign(x, R[2, 1] - R[1, 2])
    y = math.copysign(y, R[0, 2] - R[2, 0])
    z = math.copysign(z, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)
