"""The built-in synthetic scene: a procedural building facade with exact ground truth.

`generate_scene(out_dir, config)` ray-casts a small street scene with Open3D's RaycastingScene and
writes a dataset folder as the contract fixes it:

    images/view_000.png ...   RGB renders (2x2 supersampled)
    labels/view_000.png ...   class ids (data.classes), one ray through each pixel centre
    camera.txt                PINHOLE W H fx fy cx cy (shared by all views)
    gt/sparse/                COLMAP text model (cameras.txt, images.txt, empty points3D.txt)
    gt/points.ply             surface points seen by >= 2 views, with `label` (and `views`)
    gt/scene.json             seed, sizes, region-of-interest box, class pixel fractions

World frame (metres): z up, ground plane z = 0, the front facade in the plane y = 0 spanning
x in [-10, 10], the building extending to y = +10; cameras stand in front (y < 0) looking +y.
Rays that miss all geometry see the sky, a function of ray direction only (at infinity).

Every surface colour is a solid procedural texture of world position (planar patterns and
three-plane noise on seeded tiles) times Lambert shading with a fixed sun, sun shadows and
ambient light, so a point looks the same from every view. Output is deterministic per seed.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from data.cameras import Intrinsics
from data.classes import CLASS_ID, CLASS_NAMES, NUM_CLASSES
from data.io import atomic_path, write_json, write_label_map, write_png
from data.ply import write_ply

BUILDING, WINDOW, DOOR = CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]
SKY, VEGETATION = CLASS_ID["sky"], CLASS_ID["vegetation"]
GROUND, OBSTACLE = CLASS_ID["ground"], CLASS_ID["obstacle"]

# Materials (albedo functions below).
(PLASTER, STONE, FRAME, GLASS, DOORWOOD, ROOF, GROUNDMAT, KERB, CAR_PAINT, CAR_GLASS, TYRE,
 METAL, SIGN, FOLIAGE, BARK) = range(15)

# Scene layout constants (metres).
FACADE_X = 10.0          # facade spans x in [-10, 10] at y = 0
BUILDING_DEPTH = 10.0    # building spans y in [0, 10]
WALL_TOP = 11.0
RIDGE_Z = 14.0
BBOX_MIN = (-15.0, -9.0, -0.1)   # region of interest: building + ground + what stands in front
BBOX_MAX = (15.0, 11.0, 14.3)
GT_SPACING = 0.06        # mean spacing of ground-truth points (m)
SUN = np.array([-0.45, -0.65, 0.62]) / np.linalg.norm([-0.45, -0.65, 0.62])  # towards the sun
SUN_RGB = np.array([1.0, 0.96, 0.88]) * 0.85
AMBIENT_RGB = np.array([0.42, 0.45, 0.52])
TILE = 1024              # noise tile size (texels)
_NOISE_ROT = np.array([[2.0, -1.0, 2.0], [2.0, 2.0, -1.0], [-1.0, 2.0, 2.0]]) / 3.0  # oblique planes
_RAYS_PER_CHUNK = 400_000


@dataclass(frozen=True)
class SceneConfig:
    seed: int = 0
    n_views: int = 12
    width: int = 960
    height: int = 720


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------
class _Builder:
    """Triangle soup with per-triangle class, material and 'sample for ground truth' flag."""

    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.tris: list[np.ndarray] = []
        self.cls: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.sample: list[np.ndarray] = []
        self.n = 0

    def mesh(self, verts, tris, cls: int, mat: int, sample: bool = True):
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        self.verts.append(verts)
        self.tris.append(tris + self.n)
        self.n += len(verts)
        self.cls.append(np.full(len(tris), cls, np.uint8))
        self.mat.append(np.full(len(tris), mat, np.uint8))
        self.sample.append(np.full(len(tris), sample, bool))

    def quad(self, a, b, c, d, cls, mat, sample=True):
        self.mesh([a, b, c, d], [[0, 1, 2], [0, 2, 3]], cls, mat, sample)

    def box(self, lo, hi, cls, mat, sample=True):
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        v = [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
             [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
        f = [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
             [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
        self.mesh(v, f, cls, mat, sample)

    def arrays(self):
        verts = np.concatenate(self.verts)
        tris = np.concatenate(self.tris)
        return verts, tris, np.concatenate(self.cls), np.concatenate(self.mat), np.concatenate(self.sample)


class _WallFrame:
    """A wall in local coordinates (a along the wall, w into the wall, z up) mapped to world."""

    def __init__(self, kind: str):
        self.kind = kind

    def point(self, a, w, z):
        if self.kind == "front":      # plane y = 0, inward +y
            return (a, w, z)
        if self.kind == "left":       # plane x = -10, inward +x
            return (-FACADE_X + w, a, z)
        return (FACADE_X - w, a, z)  # "right": plane x = +10, inward -x

    def box(self, b: _Builder, a0, a1, w0, w1, z0, z1, cls, mat):
        p, q = np.array(self.point(a0, w0, z0)), np.array(self.point(a1, w1, z1))
        b.box(np.minimum(p, q), np.maximum(p, q), cls, mat)

    def quad(self, b: _Builder, corners, cls, mat):
        b.quad(*[self.point(*c) for c in corners], cls, mat)


def _wall_with_openings(b: _Builder, frame: _WallFrame, a_range, z_range, openings):
    """The wall plane minus its openings, and each opening's reveals, pane/leaf, frame, sill."""
    xs = sorted({a_range[0], a_range[1], *[o[0] for o in openings], *[o[1] for o in openings]})
    zs = sorted({z_range[0], z_range[1], *[o[2] for o in openings], *[o[3] for o in openings]})
    for a0, a1 in zip(xs[:-1], xs[1:]):
        for z0, z1 in zip(zs[:-1], zs[1:]):
            am, zm = (a0 + a1) / 2, (z0 + z1) / 2
            if any(o[0] < am < o[1] and o[2] < zm < o[3] for o in openings):
                continue
            frame.quad(b, [(a0, 0, z0), (a1, 0, z0), (a1, 0, z1), (a0, 0, z1)], BUILDING, PLASTER)
    for a0, a1, z0, z1, depth, kind in openings:
        d = depth
        frame.quad(b, [(a0, 0, z0), (a0, d, z0), (a0, d, z1), (a0, 0, z1)], BUILDING, PLASTER)
        frame.quad(b, [(a1, 0, z0), (a1, d, z0), (a1, d, z1), (a1, 0, z1)], BUILDING, PLASTER)
        frame.quad(b, [(a0, 0, z1), (a1, 0, z1), (a1, d, z1), (a0, d, z1)], BUILDING, PLASTER)
        leaf_cls, leaf_mat = (WINDOW, GLASS) if kind == "window" else (DOOR, DOORWOOD)
        frame.quad(b, [(a0, d, z0), (a1, d, z0), (a1, d, z1), (a0, d, z1)], leaf_cls, leaf_mat)
        if kind == "window":
            frame.quad(b, [(a0, 0, z0), (a1, 0, z0), (a1, d, z0), (a0, d, z0)], BUILDING, STONE)
            fw, fd = 0.07, 0.05
            for box in ((a0, a0 + fw, z0, z1), (a1 - fw, a1, z0, z1), (a0, a1, z0, z0 + fw),
                        (a0, a1, z1 - fw, z1)):
                frame.box(b, box[0], box[1], d - fd, d, box[2], box[3], BUILDING, FRAME)
            am, zt = (a0 + a1) / 2, z0 + 0.68 * (z1 - z0)
            frame.box(b, am - 0.03, am + 0.03, d - fd, d, z0, z1, BUILDING, FRAME)
            frame.box(b, a0, a1, d - fd, d, zt - 0.03, zt + 0.03, BUILDING, FRAME)
            frame.box(b, a0 - 0.08, a1 + 0.08, -0.1, 0.0, z0 - 0.07, z0, BUILDING, STONE)  # sill
            frame.box(b, a0 - 0.15, a1 + 0.15, -0.06, 0.0, z1, z1 + 0.18, BUILDING, STONE)  # lintel
        else:
            fw, fd = 0.1, 0.06
            for box in ((a0, a0 + fw, z0, z1), (a1 - fw, a1, z0, z1), (a0, a1, z1 - fw, z1)):
                frame.box(b, box[0], box[1], d - fd, d, box[2], box[3], BUILDING, FRAME)
            frame.box(b, a0 - 0.05, a1 + 0.05, -0.3, d, 0.0, 0.05, BUILDING, STONE)       # step
            frame.box(b, a0 - 0.2, a1 + 0.2, -0.08, 0.0, z1, z1 + 0.25, BUILDING, STONE)   # lintel


def _roof_z(y: float) -> float:
    """Height of the gable roof's underside plane (front slope for y < 5, back slope beyond)."""
    eave_y0, eave_y1, eave_z = -0.55, BUILDING_DEPTH + 0.55, 10.95
    ridge_y = BUILDING_DEPTH / 2
    if y <= ridge_y:
        return eave_z + (y - eave_y0) * (RIDGE_Z - eave_z) / (ridge_y - eave_y0)
    return eave_z + (eave_y1 - y) * (RIDGE_Z - eave_z) / (eave_y1 - ridge_y)


def _blob(rng, centre, radii, resolution, cls, mat, b: _Builder):
    """A noisy ellipsoid (tree crown, bush): a sphere displaced by smooth random waves."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    v = np.asarray(sphere.vertices)
    disp = np.ones(len(v))
    for freq, amp in ((2.5, 0.12), (5.0, 0.07), (9.0, 0.04)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        disp += amp * np.sin(freq * v @ axis + rng.uniform(0, 2 * np.pi))
    v = v * disp[:, None] * np.asarray(radii) + np.asarray(centre)
    b.mesh(v, np.asarray(sphere.triangles), cls, mat)


def _build_geometry(rng) -> dict:
    b = _Builder()
    H = WALL_TOP
    # Front facade: 5 bays of 4 m, 3 floors; main door in the middle bay, a side door at x = -8.
    openings = []
    for bay in (-8.0, -4.0, 0.0, 4.0, 8.0):
        if bay == 0.0:
            openings.append((-0.9, 0.9, 0.0, 2.9, 0.35, "door"))
        elif bay == -8.0:
            openings.append((-8.55, -7.45, 0.0, 2.4, 0.3, "door"))
        else:
            openings.append((bay - 0.8, bay + 0.8, 1.0, 2.8, 0.25, "window"))
        openings.append((bay - 0.75, bay + 0.75, 4.4, 6.3, 0.25, "window"))
        openings.append((bay - 0.7, bay + 0.7, 7.9, 9.8, 0.3, "window"))
    front = _WallFrame("front")
    _wall_with_openings(b, front, (-FACADE_X, FACADE_X), (0.0, H), openings)
    # Plinth (interrupted by the doors), pilasters, string courses, stepped cornice.
    doors = sorted((o[0], o[1]) for o in openings if o[5] == "door")
    edges = [-FACADE_X - 0.08] + [e for d in doors for e in d] + [FACADE_X + 0.08]
    for x0, x1 in zip(edges[0::2], edges[1::2]):
        b.box((x0, -0.08, 0.0), (x1, 0.0, 0.5), BUILDING, STONE)
    for xc in (-10.0, -6.0, -2.0, 2.0, 6.0, 10.0):
        x0, x1 = max(xc - 0.25, -FACADE_X), min(xc + 0.25, FACADE_X)
        b.box((x0, -0.18, 0.5), (x1, 0.0, 10.4), BUILDING, STONE)
    for z0 in (3.5, 7.0):
        b.box((-FACADE_X, -0.1, z0), (FACADE_X, 0.0, z0 + 0.18), BUILDING, STONE)
    b.box((-10.3, -0.25, 10.4), (10.3, 0.0, 10.65), BUILDING, STONE)
    b.box((-10.35, -0.45, 10.65), (10.35, 0.0, 11.0), BUILDING, STONE)
    # Side walls with windows, back wall, gables, roof.
    for kind in ("left", "right"):
        side = _WallFrame(kind)
        side_open = [(a - 0.6, a + 0.6, z0, z1, 0.25, "window")
                     for a in (3.0, 7.0) for z0, z1 in ((1.0, 2.8), (4.4, 6.3), (7.9, 9.8))]
        _wall_with_openings(b, side, (0.0, BUILDING_DEPTH), (0.0, H), side_open)
        x = -FACADE_X if kind == "left" else FACADE_X
        ridge_y = BUILDING_DEPTH / 2
        gable = [(x, 0.0, H), (x, BUILDING_DEPTH, H), (x, BUILDING_DEPTH, _roof_z(BUILDING_DEPTH)),
                 (x, ridge_y, RIDGE_Z), (x, 0.0, _roof_z(0.0))]
        b.mesh(gable, [[0, 1, 2], [0, 2, 3], [0, 3, 4]], BUILDING, PLASTER)
    b.quad((-FACADE_X, BUILDING_DEPTH, 0), (FACADE_X, BUILDING_DEPTH, 0), (FACADE_X, BUILDING_DEPTH, H),
           (-FACADE_X, BUILDING_DEPTH, H), BUILDING, PLASTER)
    rx, ey0, ey1, ez = 10.4, -0.55, BUILDING_DEPTH + 0.55, 10.95
    b.quad((-rx, ey0, ez), (rx, ey0, ez), (rx, 5.0, RIDGE_Z), (-rx, 5.0, RIDGE_Z), BUILDING, ROOF)
    b.quad((-rx, 5.0, RIDGE_Z), (rx, 5.0, RIDGE_Z), (rx, ey1, ez), (-rx, ey1, ez), BUILDING, ROOF)
    # Ground: the region of interest as one piece (sampled for ground truth), the rest to 1 km.
    gx0, gy0, gx1, gy1, far = BBOX_MIN[0], BBOX_MIN[1], BBOX_MAX[0], BBOX_MAX[1], 1000.0
    b.quad((gx0, gy0, 0), (gx1, gy0, 0), (gx1, gy1, 0), (gx0, gy1, 0), GROUND, GROUNDMAT)
    for lo, hi in (((-far, -far), (far, gy0)), ((-far, gy1), (far, far)),
                   ((-far, gy0), (gx0, gy1)), ((gx1, gy0), (far, gy1))):
        b.quad((lo[0], lo[1], 0), (hi[0], lo[1], 0), (hi[0], hi[1], 0), (lo[0], hi[1], 0),
               GROUND, GROUNDMAT, sample=False)
    b.box((-60.0, -7.15, 0.0), (60.0, -7.0, 0.12), GROUND, KERB)
    # Obstacles: a car, two lamp posts, a sign, bollards.
    cx, cy = -4.6 + rng.uniform(-1.0, 1.0), -4.3 + rng.uniform(-0.3, 0.3)
    b.box((cx - 2.1, cy - 0.9, 0.32), (cx + 2.1, cy + 0.9, 1.05), OBSTACLE, CAR_PAINT)
    b.box((cx - 1.2, cy - 0.8, 1.05), (cx + 0.9, cy + 0.8, 1.5), OBSTACLE, CAR_GLASS)
    b.box((cx - 1.15, cy - 0.75, 1.5), (cx + 0.85, cy + 0.75, 1.55), OBSTACLE, CAR_PAINT)
    wheel = o3d.geometry.TriangleMesh.create_cylinder(radius=0.33, height=0.24, resolution=16)
    wheel.rotate(wheel.get_rotation_matrix_from_xyz((np.pi / 2, 0, 0)), center=(0, 0, 0))
    wv, wt = np.asarray(wheel.vertices), np.asarray(wheel.triangles)
    for dx in (-1.35, 1.35):
        for dy in (-0.8, 0.8):
            b.mesh(wv + (cx + dx, cy + dy, 0.33), wt, OBSTACLE, TYRE)
    for px in (2.9 + rng.uniform(-0.4, 0.4), -8.9 + rng.uniform(-0.4, 0.4)):
        b.box((px - 0.07, -2.67, 0.0), (px + 0.07, -2.53, 4.5), OBSTACLE, METAL)
        b.box((px - 0.12, -2.9, 4.5), (px + 0.12, -2.3, 4.65), OBSTACLE, METAL)
    sx = 5.1 + rng.uniform(-0.4, 0.4)
    b.box((sx - 0.04, -2.04, 0.0), (sx + 0.04, -1.96, 2.6), OBSTACLE, METAL)
    b.box((sx - 0.4, -2.1, 1.9), (sx + 0.4, -2.04, 2.5), OBSTACLE, SIGN)
    for bx in (-1.6, 1.6):
        b.box((bx - 0.1, -1.9, 0.0), (bx + 0.1, -1.7, 0.9), OBSTACLE, METAL)
    # Vegetation: two trees and three bushes in front of ground-floor windows.
    for tx, ty, r, zc in ((6.8 + rng.uniform(-0.6, 0.6), -6.0, 2.2, 4.6),
                          (-12.3 + rng.uniform(-0.4, 0.4), -3.2, 2.0, 4.8)):
        b.box((tx - 0.17, ty - 0.17, 0.0), (tx + 0.17, ty + 0.17, zc - 0.6 * r), VEGETATION, BARK)
        _blob(rng, (tx, ty, zc), (r, r, 0.85 * r), 14, VEGETATION, FOLIAGE, b)
    for bx in (-4.0, 4.0, 8.0):
        _blob(rng, (bx + rng.uniform(-0.3, 0.3), -0.95, 0.4), (0.9, 0.55, 0.65), 8,
              VEGETATION, FOLIAGE, b)
    verts, tris, cls, mat, sample = b.arrays()
    v0, v1, v2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    cross = np.cross(v1 - v0, v2 - v0)
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > 1e-12
    normals = cross[keep] / area2[keep, None]
    return {"verts": verts, "tris": tris[keep], "cls": cls[keep], "mat": mat[keep],
            "sample": sample[keep], "normals": normals.astype(np.float32), "areas": area2[keep] / 2,
            "car_colour": rng.choice([[0.55, 0.08, 0.07], [0.1, 0.2, 0.5], [0.75, 0.75, 0.72],
                                      [0.15, 0.35, 0.2]])}


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------
def _look_rotation(heading, pitch, roll):
    """World-to-camera rotation (COLMAP: x right, y down, z forward) from angles in radians."""
    forward = np.array([np.sin(heading) * np.cos(pitch), np.cos(heading) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R


def _cameras(config: SceneConfig, rng) -> dict:
    W, H, n = config.width, config.height, config.n_views
    f = W * rng.uniform(0.92, 0.96)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    half_vfov = np.arctan(H / 2 / f)
    # An arc in front of the facade, walked from one end to the other: the distance changes
    # slowly along it (near at one end, far at the other) so that neighbours move mostly
    # sideways (good for rectified stereo) while the whole set spans ~18-26 m.
    near, far = rng.uniform(17.5, 19.0), rng.uniform(25.0, 27.0)
    if rng.random() < 0.5:
        near, far = far, near
    phase_h = rng.uniform(0, 2 * np.pi)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    Rs, ts, Cs = [], [], []
    for i in range(n):
        yaw = np.radians(-35 + 70 * s[i] + rng.uniform(-0.5, 0.5))
        dist = near + (far - near) * s[i] + rng.uniform(-0.1, 0.1)
        height = 2.75 + 1.15 * np.sin(2 * np.pi * 0.8 * s[i] + phase_h) + rng.uniform(-0.1, 0.1)
        C = np.array([dist * np.sin(yaw), -dist * np.cos(yaw), height])
        target = np.array([rng.uniform(-0.8, 0.8), 0.0])
        heading = np.arctan2(target[0] - C[0], target[1] - C[1])
        # Pitch: the ridge (top of the building) a few degrees below the image's top edge,
        # but keep the foot of the facade in view where the field of view allows.
        ridge = np.array([target[0], BUILDING_DEPTH / 2, RIDGE_Z])
        ridge_elev = np.arctan2(ridge[2] - C[2], np.linalg.norm(ridge[:2] - C[:2]))
        base_elev = np.arctan2(-C[2], np.linalg.norm(target - C[:2]))
        pitch = ridge_elev + np.radians(rng.uniform(4.0, 7.0)) - half_vfov
        low = base_elev - np.radians(1.5) + half_vfov        # pitch that keeps the facade foot
        pitch = min(pitch, max(low, ridge_elev + np.radians(2.0) - half_vfov))
        R = _look_rotation(heading, pitch, np.radians(rng.uniform(-1.0, 1.0)))
        Rs.append(R)
        ts.append(-R @ C)
        Cs.append(C)
    return {"K": K, "R": np.array(Rs), "t": np.array(ts), "C": np.array(Cs)}


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0."""
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --------------------------------------------------------------------------------------------
# Textures and shading
# --------------------------------------------------------------------------------------------
def _noise_tile(rng, n: int = TILE) -> np.ndarray:
    """Periodic 1/f noise (all octaves from 3 texels to the tile), zero mean, unit std."""
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where((f > 0) & (f < 1 / 3), 1.0 / np.maximum(f, 1e-9), 0.0)
    spec = amp * (rng.normal(size=amp.shape) + 1j * rng.normal(size=amp.shape))
    tile = np.fft.irfft2(spec, s=(n, n))
    tile = (tile - tile.mean()) / tile.std()
    return tile.astype(np.float32)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _hash01(i, j, k: int) -> np.ndarray:
    """Integer hash of lattice cells to [0, 1)."""
    h = (np.asarray(i, np.int64) * 73856093) ^ (np.asarray(j, np.int64) * 19349663) ^ (k * 83492791)
    h &= 0xFFFFFFFF
    for _ in range(2):
        h ^= h >> 16
        h = (h * 0x45D9F3B) & 0xFFFFFFFF
    h ^= h >> 16
    return (h / 4294967296.0).astype(np.float32)


class _Shader:
    def __init__(self, geometry: dict, seed_rng, threads: int = 0):
        self.g = geometry
        self.tiles = [_noise_tile(seed_rng) for _ in range(2)]
        self.offsets = seed_rng.uniform(0, TILE, size=(8, 2))
        self.threads = threads
        self.scene = _raycaster(geometry)

    # -- noise ----------------------------------------------------------------------------
    def look(self, ch: int, u, v) -> np.ndarray:
        """Bilinear lookup in a periodic noise tile at texel coordinates (u, v) (float32).

        Callers keep |u|, |v| below ~16000 texels (remap's fixed-point coordinates)."""
        n = u.size
        if n == 0:
            return np.zeros(0, np.float32)
        u = np.asarray(u, np.float32)
        v = np.asarray(v, np.float32)
        cols = 1024
        pad = (-n) % cols
        mu = np.pad(u, (0, pad)).reshape(-1, cols)
        mv = np.pad(v, (0, pad)).reshape(-1, cols)
        out = cv2.remap(self.tiles[ch], mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return out.reshape(-1)[:n]

    def noise3(self, ch: int, p: np.ndarray, n: np.ndarray, per_metre: float) -> np.ndarray:
        """Solid noise of world position (unit std): lookups on three oblique planes, each
        weighted by how parallel it is to the surface (normal n), so no plane degenerates."""
        q = (p @ (_NOISE_ROT.T * per_metre)).astype(np.float32)
        w = (n @ _NOISE_ROT.T).astype(np.float32) ** 2
        o = self.offsets
        s = (w[:, 0] * self.look(ch, q[:, 1] + o[0, 0], q[:, 2] + o[0, 1])
             + w[:, 1] * self.look(ch, q[:, 2] + o[1, 0], q[:, 0] + o[1, 1])
             + w[:, 2] * self.look(ch, q[:, 0] + o[2, 0], q[:, 1] + o[2, 1]))
        return s / np.sqrt(np.sum(w * w, axis=1))

    # -- materials ------------------------------------------------------------------------
    @staticmethod
    def planar(p, n):
        """In-plane coordinates (a horizontal, b vertical on walls) by dominant normal axis."""
        axis = np.argmax(np.abs(n), axis=1)
        a = np.where(axis == 0, p[:, 1], p[:, 0])
        b = np.where(axis == 2, p[:, 1], p[:, 2])
        return a, b, axis

    @staticmethod
    def blocks(a, b, bw, bh, joint, stagger=0.5):
        row = np.floor(b / bh)
        a2 = a + stagger * bw * np.mod(row, 2)
        col = np.floor(a2 / bw)
        fa, fb = a2 - col * bw, b - row * bh
        d = np.minimum(np.minimum(fa, bw - fa), np.minimum(fb, bh - fb))
        return row, col, fb, _smoothstep(0.0, joint, d)

    def albedo(self, p, n, mat) -> np.ndarray:
        out = np.zeros((len(p), 3), np.float32)
        for m in np.unique(mat):
            sel = np.nonzero(mat == m)[0]
            out[sel] = self._material(int(m), p[sel], n[sel])
        return np.clip(out, 0.0, 1.0)

    def _material(self, m, p, n):
        if m == GROUNDMAT:      # far ground: fine detail fades out, keep texel coordinates small
            p = np.clip(p, -150.0, 150.0)
        a, b, axis = self.planar(p, n)
        fine = self.noise3(0, p, n, 100.0)
        coarse = self.look(1, a * 9.0 + self.offsets[2, 1], b * 9.0 + self.offsets[2, 0])
        col = lambda rgb: np.asarray(rgb, np.float32)[None, :]  # noqa: E731
        if m == PLASTER:
            streak = self.look(1, a * 60 + self.offsets[3, 0], b * 2.5 + self.offsets[3, 1])
            v = 1 + 0.15 * fine + 0.10 * coarse + 0.05 * streak
            return col([0.86, 0.76, 0.62]) * v[:, None] + 0.03 * coarse[:, None] * col([1.0, 0.6, 0.0])
        if m == STONE:
            row, c, _, joint = self.blocks(a + 0.37 * axis, b, 0.6, 0.3, 0.012)
            tone = 0.85 + 0.3 * _hash01(row, c, 11)
            v = tone * (1 + 0.12 * fine + 0.05 * coarse) * (0.55 + 0.45 * joint)
            return col([0.78, 0.74, 0.68]) * v[:, None]
        if m == FRAME:
            return col([0.88, 0.88, 0.85]) * (1 + 0.07 * fine + 0.03 * coarse)[:, None]
        if m == GLASS:
            refl = self.look(1, a * 7 + self.offsets[4, 0], b * 7 + self.offsets[4, 1])
            curtain = _smoothstep(0.1, 0.6, self.look(0, a * 2.3 + self.offsets[5, 0],
                                                      b * 0.8 + self.offsets[5, 1]))
            folds = 0.5 + 0.5 * np.sin(2 * np.pi * a / 0.13 + 2.5 * self.look(1, a * 20, b * 3))
            glass = col([0.10, 0.13, 0.17]) + 0.22 * _smoothstep(-0.3, 1.8, refl)[:, None] * col([0.8, 0.85, 0.9])
            drape = col([0.62, 0.52, 0.40]) * (0.55 + 0.35 * folds)[:, None]
            rgb = glass * (1 - curtain[:, None]) + drape * curtain[:, None]
            return rgb * (1 + 0.15 * fine)[:, None]
        if m == DOORWOOD:
            grain = self.look(0, a * 140 + self.offsets[6, 0], b * 5 + self.offsets[6, 1])
            return col([0.42, 0.25, 0.13]) * (1 + 0.25 * grain + 0.12 * fine + 0.08 * coarse)[:, None]
        if m == ROOF:
            row, c, fb, joint = self.blocks(p[:, 0], p[:, 1], 0.3, 0.28, 0.01)
            tone = 0.8 + 0.35 * _hash01(row, c, 23)
            v = tone * (0.7 + 0.3 * fb / 0.28) * (1 + 0.1 * fine) * (0.6 + 0.4 * joint)
            return col([0.62, 0.30, 0.20]) * v[:, None]
        if m == GROUNDMAT:
            return self._ground(p, fine, coarse)
        if m == KERB:
            _, _, _, joint = self.blocks(a, b, 1.0, 0.5, 0.01, stagger=0.0)
            return col([0.70, 0.70, 0.68]) * ((1 + 0.12 * fine) * (0.6 + 0.4 * joint))[:, None]
        if m == CAR_PAINT:
            return col(self.g["car_colour"]) * (1 + 0.08 * fine + 0.1 * coarse)[:, None]
        if m == CAR_GLASS:
            refl = self.look(1, a * 9, b * 9)
            return col([0.08, 0.09, 0.11]) + 0.12 * _smoothstep(-0.5, 1.5, refl)[:, None] * (1 + 0.2 * fine)[:, None]
        if m == TYRE:
            return col([0.07, 0.07, 0.07]) * (1 + 0.25 * fine)[:, None]
        if m == METAL:
            return col([0.45, 0.46, 0.48]) * (1 + 0.12 * fine + 0.06 * coarse)[:, None]
        if m == SIGN:
            blob = _smoothstep(-0.2, 0.2, self.look(0, a * 40 + self.offsets[7, 0], b * 40))[:, None]
            return (col([0.1, 0.25, 0.6]) * blob + col([0.9, 0.9, 0.88]) * (1 - blob)) * (1 + 0.05 * fine)[:, None]
        if m == FOLIAGE:
            coarse = self.noise3(1, p, n, 9.0)
            v = np.clip(1 + 0.45 * fine + 0.25 * coarse, 0.15, None)
            return col([0.16, 0.32, 0.10]) * v[:, None] + 0.04 * coarse[:, None] * col([1, 0.6, 0])
        if m == BARK:
            grain = self.look(0, a * 120, b * 8)
            return col([0.30, 0.22, 0.15]) * (1 + 0.25 * grain + 0.1 * fine)[:, None]
        raise ValueError(f"unknown material {m}")

    def _ground(self, p, fine, coarse):
        x, y = p[:, 0], p[:, 1]
        fade = np.clip((90.0 - np.hypot(x, y)) / 50.0, 0.0, 1.0)    # no fine detail far away
        fine = fine * fade
        rgb = np.empty((len(p), 3))
        paved = (y > -7.0) & (np.abs(x) < 18.0) & (y < 12.0)
        road = y <= -7.0
        lawn = ~paved & ~road
        row, c, _, joint = self.blocks(x, y, 0.5, 0.5, 0.01)
        joint = 1 - (1 - joint) * fade
        tone = 0.85 + 0.25 * _hash01(row, c, 37)
        v = tone * (1 + 0.12 * fine + 0.05 * coarse) * (0.6 + 0.4 * joint)
        rgb[paved] = np.array([0.62, 0.60, 0.56]) * v[paved, None]
        va = 1 + 0.25 * fine + 0.1 * coarse
        asphalt = np.array([0.30, 0.30, 0.31]) * va[:, None]
        dash = (np.abs(y + 13.0) < 0.1) & (np.mod(x, 6.0) < 3.0)
        asphalt[dash] = np.array([0.85, 0.85, 0.80]) * (1 + 0.05 * fine[dash, None])
        rgb[road] = asphalt[road]
        vl = 1 + 0.3 * fine + 0.15 * coarse
        rgb[lawn] = np.array([0.30, 0.42, 0.16]) * vl[lawn, None]
        return rgb

    # -- lighting -------------------------------------------------------------------------
    def shade(self, p, n, mat) -> np.ndarray:
        """Lit colour in [0, 1] of surface points (float32) with normals facing the viewer."""
        lam = n @ SUN.astype(np.float32)
        lit = np.nonzero(lam > 0)[0]
        vis = np.zeros(len(p), np.float32)
        if len(lit):
            rays = np.empty((len(lit), 6), np.float32)
            rays[:, :3] = p[lit] + 2e-3 * n[lit]
            rays[:, 3:] = SUN
            occluded = self.scene.test_occlusions(o3d.core.Tensor(rays), nthreads=self.threads).numpy()
            vis[lit] = ~occluded
        light = (AMBIENT_RGB.astype(np.float32)[None, :] * (0.8 + 0.2 * n[:, 2:3])
                 + SUN_RGB.astype(np.float32)[None, :] * (np.maximum(lam, 0) * vis)[:, None])
        return self.albedo(p, n, mat) * light

    def sky(self, d: np.ndarray) -> np.ndarray:
        """Sky colour as a function of ray direction only (unit vectors)."""
        e = d[:, 2]
        t = _smoothstep(0.0, 0.6, e) ** 0.8
        horizon, zenith = np.array([0.80, 0.86, 0.93]), np.array([0.33, 0.53, 0.84])
        rgb = horizon[None, :] * (1 - t[:, None]) + zenith[None, :] * t[:, None]
        up = e > 0.005
        if np.any(up):
            du = d[up]
            proj = du[:, :2] / np.maximum(du[:, 2:3], 0.03)
            k = 70.0
            n1 = self.look(0, proj[:, 0] * k + self.offsets[6, 1], proj[:, 1] * k + self.offsets[7, 1])
            n2 = self.look(1, proj[:, 0] * k * 2.9 + 13.0, proj[:, 1] * k * 2.9 + 71.0)
            density = _smoothstep(0.1, 1.3, n1 + 0.35 * n2) * _smoothstep(0.02, 0.12, du[:, 2])
            grey = 0.97 - 0.12 * _smoothstep(0.0, 1.5, n1 - 0.5 * n2)
            cloud = np.array([0.96, 0.96, 0.97])[None, :] * grey[:, None]
            rgb[up] = rgb[up] * (1 - density[:, None]) + cloud * density[:, None]
        return rgb


# --------------------------------------------------------------------------------------------
# Rendering and ground truth
# --------------------------------------------------------------------------------------------
def _render_view(shader: _Shader, K, R, C, width, height, rng) -> tuple[np.ndarray, np.ndarray]:
    """Colour (mean of 2x2 rays per pixel) and labels (one ray through each pixel centre)."""
    g = shader.g
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    image = np.zeros((height, width, 3), np.float32)
    labels = np.zeros((height, width), np.uint8)
    offsets = np.array([(0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75), (0.5, 0.5)])
    ns = len(offsets)
    rows_per_chunk = max(1, _RAYS_PER_CHUNK // (width * ns))
    xs = ((np.arange(width)[:, None] + offsets[None, :, 0] - cx) / fx).astype(np.float32)  # (W, ns)
    Rf = R.astype(np.float32)
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        ys = ((np.arange(r0, r1)[:, None] + offsets[None, :, 1] - cy) / fy).astype(np.float32)  # (h, ns)
        n_rays = (r1 - r0) * width * ns
        rays = np.empty((r1 - r0, width, ns, 6), np.float32)
        rays[..., :3] = C
        # world direction = R^T (x, y, 1): unnormalised, so t_hit is the depth along the optical axis
        rays[..., 3:] = (xs[None, :, :, None] * Rf[0] + ys[:, None, :, None] * Rf[1] + Rf[2])
        rays = rays.reshape(n_rays, 6)
        hit = shader.scene.cast_rays(o3d.core.Tensor(rays), nthreads=shader.threads)
        t = hit["t_hit"].numpy()
        ok = np.isfinite(t)
        idx = np.nonzero(ok)[0]
        tri = hit["primitive_ids"].numpy()[idx].astype(np.int64)
        dirs = rays[idx, 3:]
        p = rays[idx, :3] + t[idx, None] * dirs
        n = g["normals"][tri]
        n[np.einsum("ij,ij->i", n, dirs) > 0] *= -1
        colour = np.empty((n_rays, 3), np.float32)
        colour[idx] = shader.shade(p, n, g["mat"][tri])
        miss = np.nonzero(~ok)[0]
        dm = rays[miss, 3:]
        colour[miss] = shader.sky(dm / np.linalg.norm(dm, axis=1, keepdims=True))
        colour = colour.reshape(r1 - r0, width, ns, 3)
        image[r0:r1] = colour[:, :, :4].mean(axis=2)
        lab = np.full(n_rays, SKY, np.uint8)
        lab[idx] = g["cls"][tri]
        labels[r0:r1] = lab.reshape(r1 - r0, width, ns)[:, :, 4]
    image = image * 255.0 + rng.standard_normal(size=image.shape, dtype=np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), labels


def _gt_points(shader: _Shader, cams: dict, width: int, height: int, rng):
    """Points sampled uniformly on the surfaces in the box, kept where >= 2 views see them."""
    g = shader.g
    idx = np.nonzero(g["sample"])[0]
    verts, tris = g["verts"], g["tris"][idx]
    counts = np.floor(g["areas"][idx] / GT_SPACING ** 2 + rng.random(len(idx))).astype(np.int64)
    tri = np.repeat(idx, counts)
    tv = np.repeat(tris, counts, axis=0)
    r1, r2 = rng.random(len(tri)), rng.random(len(tri))
    s1 = np.sqrt(r1)
    p = ((1 - s1)[:, None] * verts[tv[:, 0]] + (s1 * (1 - r2))[:, None] * verts[tv[:, 1]]
         + (s1 * r2)[:, None] * verts[tv[:, 2]])
    inside = np.all((p >= BBOX_MIN) & (p <= BBOX_MAX), axis=1)
    p, tri = p[inside], tri[inside]
    views = np.zeros(len(p), np.int64)
    first = np.full(len(p), -1, np.int64)
    K = cams["K"]
    for i in range(len(cams["R"])):
        R, t, C = cams["R"][i], cams["t"][i], cams["C"][i]
        cam = p @ R.T + t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * cam[:, 0] / z + K[0, 2]
            v = K[1, 1] * cam[:, 1] / z + K[1, 2]
        cand = np.nonzero((z > 0.1) & (u >= 0) & (u < width) & (v >= 0) & (v < height))[0]
        rays = np.hstack([p[cand], C[None, :] - p[cand]]).astype(np.float32)
        occluded = shader.scene.test_occlusions(o3d.core.Tensor(rays), tnear=1e-4, tfar=1 - 1e-4,
                                                nthreads=shader.threads).numpy()
        seen = cand[~occluded]
        views[seen] += 1
        first[seen] = np.where(first[seen] < 0, i, first[seen])
    keep = views >= 2
    p, tri, views, first = p[keep], tri[keep], views[keep], first[keep]
    n = g["normals"][tri]
    towards = cams["C"][first] - p
    n = np.where((np.sum(n * towards, axis=1) < 0)[:, None], -n, n)
    rgb = shader.shade(p.astype(np.float32), n, g["mat"][tri])
    rgb = np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)
    return p, rgb, g["cls"][tri], views


def raycasting_scene(seed: int = 0) -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray]:
    """The scene of a seed for exact depth/visibility queries, and each triangle's class id
    (index it with the `primitive_ids` of a hit). The geometry depends on the seed only."""
    g = _build_geometry(np.random.default_rng([seed, 2]))
    return _raycaster(g), g["cls"]


def _raycaster(g: dict) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(g["verts"].astype(np.float32)),
                        o3d.core.Tensor(g["tris"].astype(np.uint32)))
    return scene


def _write_colmap_model(folder: Path, intr: Intrinsics, cams: dict, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    cam_lines = ["# Camera list with one line of data per camera:",
                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 "# Number of cameras: 1", "1 " + intr.to_colmap_line()]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                 "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(names)}, mean observations per image: 0"]
    for i, name in enumerate(names):
        q, t = _quaternion(cams["R"][i]), cams["t"][i]
        img_lines.append(" ".join([str(i + 1)] + [repr(float(x)) for x in (*q, *t)] + ["1", name]))
        img_lines.append("")
    pts_lines = ["# 3D point list with one line of data per point:",
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                 "# Number of points: 0, mean track length: 0"]
    for fname, lines in (("cameras.txt", cam_lines), ("images.txt", img_lines), ("points3D.txt", pts_lines)):
        with atomic_path(folder / fname) as tmp:
            tmp.write_text("\n".join(lines) + "\n")


def generate_scene(out_dir: Path, config: SceneConfig = SceneConfig()) -> dict:
    """Render the synthetic scene into the dataset folder out_dir; return the scene.json dict."""
    out_dir = Path(out_dir)
    if config.n_views < 2 or config.width < 16 or config.height < 16:
        raise ValueError(f"synthetic scene needs >= 2 views of at least 16x16 pixels, got {config}")
    geometry = _build_geometry(np.random.default_rng([config.seed, 2]))
    shader = _Shader(geometry, np.random.default_rng([config.seed, 1]))
    cams = _cameras(config, np.random.default_rng([config.seed, 3]))
    # Pose as pycolmap will read it back (quaternion round trip), so renders and gt agree exactly.
    cams["R"] = np.array([_quat_to_matrix(_quaternion(R)) for R in cams["R"]])
    cams["t"] = -np.einsum("nij,nj->ni", cams["R"], cams["C"])
    K = cams["K"]
    intr = Intrinsics("PINHOLE", config.width, config.height, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    names = [f"view_{i:03d}.png" for i in range(config.n_views)]
    counts = np.zeros(NUM_CLASSES, np.int64)
    for i, name in enumerate(names):
        image, labels = _render_view(shader, K, cams["R"][i], cams["C"][i], config.width, config.height,
                                     np.random.default_rng([config.seed, 1000 + i]))
        write_png(out_dir / "images" / name, image)
        write_label_map(out_dir / "labels" / name, labels)
        counts += np.bincount(labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    with atomic_path(out_dir / "camera.txt") as tmp:
        tmp.write_text(intr.to_colmap_line() + "\n")
    _write_colmap_model(out_dir / "gt" / "sparse", intr, cams, names)
    xyz, rgb, labels, views = _gt_points(shader, cams, config.width, config.height,
                                         np.random.default_rng([config.seed, 7]))
    write_ply(out_dir / "gt" / "points.ply", xyz, rgb, labels=labels, views=views.astype(np.uint16))
    bmin, bmax = np.array(BBOX_MIN), np.array(BBOX_MAX)
    dist = np.linalg.norm(cams["C"][:, :2], axis=1)
    scene = {
        "seed": config.seed, "n_views": config.n_views, "width": config.width, "height": config.height,
        "bbox_min": bmin.tolist(), "bbox_max": bmax.tolist(),
        "size": float(np.linalg.norm(bmax - bmin)),
        "classes": {CLASS_NAMES[c]: round(float(counts[c] / counts.sum()), 6) for c in range(NUM_CLASSES)},
        "units": "metre", "up": [0.0, 0.0, 1.0], "ground_z": 0.0,
        "facade": {"plane_y": 0.0, "x_range": [-FACADE_X, FACADE_X], "wall_top_z": WALL_TOP,
                   "ridge_z": RIDGE_Z, "depth": BUILDING_DEPTH},
        "sky": "rays that miss all geometry (at infinity), label sky",
        "sun_direction": SUN.tolist(),
        "focal_px": float(K[0, 0]),
        "camera_distance_m": [float(dist.min()), float(dist.max())],
        "camera_height_m": [float(cams["C"][:, 2].min()), float(cams["C"][:, 2].max())],
        "gt_points": int(len(xyz)), "gt_spacing_m": GT_SPACING,
    }
    write_json(out_dir / "gt" / "scene.json", scene)
    return scene


def main(argv=None):
    parser = argparse.ArgumentParser(description="Render the built-in synthetic facade scene "
                                                 "into a dataset folder.")
    parser.add_argument("out", type=Path, help="output dataset folder")
    defaults = SceneConfig()
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--views", type=int, default=defaults.n_views)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    args = parser.parse_args(argv)
    config = SceneConfig(seed=args.seed, n_views=args.views, width=args.width, height=args.height)
    start = time.perf_counter()
    scene = generate_scene(args.out, config)
    print(f"wrote {args.out}: {config.n_views} views {config.width}x{config.height}, "
          f"{scene['gt_points']} gt points, {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
