"""The built-in scene's layout: the building, the ground, what stands in front, and the camera path.

World frame (metres): z up, ground plane z = 0, the front facade in the plane y = 0 spanning
x in [-10, 10], the building extending to y = +10; cameras stand in front (y < 0) looking +y.
`build_geometry(rng)` returns a triangle soup with a class, a material and a ground-truth sampling
flag per triangle; `camera_path(config, rng)` the views. `scenes.synthetic` shades and renders them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from data.classes import CLASS_ID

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


def build_geometry(rng) -> dict:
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


def camera_path(config: SceneConfig, rng) -> dict:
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


def quaternion(R: np.ndarray) -> np.ndarray:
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


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --------------------------------------------------------------------------------------------
# Textures and shading
# --------------------------------------------------------------------------------------------
