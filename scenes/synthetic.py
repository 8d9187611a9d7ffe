"""The built-in synthetic scene: a procedural building facade with exact ground truth.

`generate_scene(out_dir, config)` ray-casts a small street scene with Open3D's RaycastingScene and
writes a dataset folder as the contract fixes it:

    images/view_000.png ...   RGB renders (2x2 supersampled)
    labels/view_000.png ...   class ids (data.classes), one ray through each pixel centre
    camera.txt                PINHOLE W H fx fy cx cy (shared by all views)
    gt/sparse/                COLMAP text model (cameras.txt, images.txt, empty points3D.txt)
    gt/points.ply             surface points seen by >= 2 views, with `label` (and `views`)
    gt/scene.json             seed, sizes, region-of-interest box, class pixel fractions

World frame (metres): z up, ground plane z = 0, cameras in front of the facade (y < y0) looking
+y. The seed draws the building (`scenes.layout.building_plan`: its size and place, storeys, bays,
window and door sizes, recess depths, roof, decoration, plaster colour and forecourt), the
obstacles, the vegetation, the textures, the clouds and the camera path, so scenes of two seeds
share no building surface. Rays that miss all geometry see the sky, a function of ray direction
only (at infinity).

Every surface colour is a solid procedural texture of world position (planar patterns and
three-plane noise on seeded tiles) times Lambert shading with a fixed sun, sun shadows and
ambient light, so a point looks the same from every view. Output is deterministic per seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from data.cameras import Intrinsics
from data.dataset import Dataset
from data.classes import CLASS_NAMES, NUM_CLASSES
from data.io import atomic_path, write_json, write_label_map, write_png
from data.ply import write_ply
from scenes import georef

from scenes.layout import (  # noqa: F401 (SceneConfig is part of this module's interface)
    BARK, CAR_GLASS, CAR_PAINT, DOORWOOD, FOLIAGE, FRAME, GLASS, GROUNDMAT, GT_SPACING, KERB, METAL, PLASTER,
    LAYOUTS, ROOF, SIGN, SKY, STONE, TYRE, SceneConfig, quat_to_matrix, quaternion, scene_cameras, scene_geometry,
    street)

SUN = np.array([-0.45, -0.65, 0.62]) / np.linalg.norm([-0.45, -0.65, 0.62])  # towards the sun
SUN_RGB = np.array([1.0, 0.96, 0.88]) * 0.85
AMBIENT_RGB = np.array([0.42, 0.45, 0.52])
TILE = 1024              # noise tile size (texels)
_NOISE_ROT = np.array([[2.0, -1.0, 2.0], [2.0, 2.0, -1.0], [-1.0, 2.0, 2.0]]) / 3.0  # oblique planes
_RAYS_PER_CHUNK = 400_000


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
            reach = 150.0 + self.g["detail_reach"]
            p = np.clip(p, -reach, reach)
        a, b, axis = self.planar(p, n)
        fine = self.noise3(0, p, n, 100.0)
        coarse = self.look(1, a * 9.0 + self.offsets[2, 1], b * 9.0 + self.offsets[2, 0])
        col = lambda rgb: np.asarray(rgb, np.float32)[None, :]  # noqa: E731
        if m == PLASTER:
            streak = self.look(1, a * 60 + self.offsets[3, 0], b * 2.5 + self.offsets[3, 1])
            v = 1 + 0.15 * fine + 0.10 * coarse + 0.05 * streak
            return self.plaster(p) * v[:, None] + 0.03 * coarse[:, None] * col([1.0, 0.6, 0.0])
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

    def plaster(self, p) -> np.ndarray:
        """Plaster colour: the plan's, on a street the colour of the building nearest in x."""
        plans = self.g["plans"]
        if len(plans) == 1:
            return np.asarray(plans[0].plaster_rgb, np.float32)[None, :]
        x = self.g["to_local"](p)[:, 0]
        nearest = np.argmin(np.abs(x[:, None] - np.array([plan.x0 for plan in plans])[None, :]), axis=1)
        return np.asarray([plan.plaster_rgb for plan in plans], np.float32)[nearest]

    def _ground(self, p, fine, coarse):
        if self.g["to_local"] is not None:
            p = self.g["to_local"](p)
        x, y = p[:, 0], p[:, 1]
        reach = self.g["detail_reach"]
        fade = np.clip((90.0 - np.hypot(np.maximum(np.abs(x) - reach, 0.0), y)) / 50.0, 0.0, 1.0)  # none far away
        fine = fine * fade
        rgb = np.empty((len(p), 3))
        kind = self.g["plans"][0].forecourt
        (bx0, _), (bx1, by1) = self.g["ground_box"]
        forecourt = (y > -7.0) & (x > bx0 - 3.0) & (x < bx1 + 3.0) & (y < by1 + 1.0)
        road = y <= -7.0
        lawn = ~forecourt & ~road
        if kind == "paving":
            row, c, _, joint = self.blocks(x, y, 0.5, 0.5, 0.01)
            joint = 1 - (1 - joint) * fade
            tone = 0.85 + 0.25 * _hash01(row, c, 37)
            v = tone * (1 + 0.12 * fine + 0.05 * coarse) * (0.6 + 0.4 * joint)
            rgb[forecourt] = np.array([0.62, 0.60, 0.56]) * v[forecourt, None]
        elif kind == "gravel":
            v = 1 + 0.45 * fine + 0.12 * coarse
            rgb[forecourt] = np.array([0.66, 0.60, 0.50]) * v[forecourt, None]
        else:
            lawn |= forecourt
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
    bmin, bmax = g["bbox"]
    inside = np.all((p >= bmin) & (p <= bmax), axis=1)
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


def raycasting_scene(seed: int = 0, layout: str = "facade") -> tuple[o3d.t.geometry.RaycastingScene, np.ndarray]:
    """The scene of a seed for exact depth/visibility queries, and each triangle's class id
    (index it with the `primitive_ids` of a hit). The geometry depends on the seed and layout only."""
    g = scene_geometry(seed, layout)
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
        q, t = quaternion(cams["R"][i]), cams["t"][i]
        img_lines.append(" ".join([str(i + 1)] + [repr(float(x)) for x in (*q, *t)] + ["1", name]))
        img_lines.append("")
    pts_lines = ["# 3D point list with one line of data per point:",
                 "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                 "# Number of points: 0, mean track length: 0"]
    for fname, lines in (("cameras.txt", cam_lines), ("images.txt", img_lines), ("points3D.txt", pts_lines)):
        with atomic_path(folder / fname) as tmp:
            tmp.write_text("\n".join(lines) + "\n")


def _plan_dict(plan) -> dict:
    return {**dataclasses.asdict(plan), "plaster_rgb": list(plan.plaster_rgb)}


def generate_scene(out_dir: Path, config: SceneConfig = SceneConfig()) -> dict:
    """Render the synthetic scene into the dataset folder out_dir; return the scene.json dict."""
    out_dir = Path(out_dir)
    if config.n_views < 2 or config.width < 16 or config.height < 16:
        raise ValueError(f"synthetic scene needs >= 2 views of at least 16x16 pixels, got {config}")
    geometry = scene_geometry(config.seed, config.layout)  # an unknown layout stops here
    shader = _Shader(geometry, np.random.default_rng([config.seed, 1]))
    cams = scene_cameras(config)
    # Pose as pycolmap will read it back (quaternion round trip), so renders and gt agree exactly.
    cams["R"] = np.array([quat_to_matrix(quaternion(R)) for R in cams["R"]])
    cams["t"] = -np.einsum("nij,nj->ni", cams["R"], cams["C"])
    K = cams["K"]
    intr = Intrinsics("PINHOLE", config.width, config.height, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    stems = [f"view_{i:03d}" for i in range(config.n_views)]
    names = [stem + (".jpg" if config.geo else ".png") for stem in stems]
    if config.geo:
        tags, _ = georef.gps_fixes(cams["C"], np.random.default_rng([config.seed, 9]))
    counts = np.zeros(NUM_CLASSES, np.int64)
    for i, (stem, name) in enumerate(zip(stems, names)):
        image, labels = _render_view(shader, K, cams["R"][i], cams["C"][i], config.width, config.height,
                                     np.random.default_rng([config.seed, 1000 + i]))
        if config.geo:
            georef.write_geotagged_jpeg(out_dir / "images" / name, image, tags[i])
        else:
            write_png(out_dir / "images" / name, image)
        write_label_map(out_dir / "labels" / f"{stem}.png", labels)
        counts += np.bincount(labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    with atomic_path(out_dir / "camera.txt") as tmp:
        tmp.write_text(intr.to_colmap_line() + "\n")
    _write_colmap_model(out_dir / "gt" / "sparse", intr, cams, names)
    xyz, rgb, labels, views = _gt_points(shader, cams, config.width, config.height,
                                         np.random.default_rng([config.seed, 7]))
    write_ply(out_dir / "gt" / "points.ply", xyz, rgb, labels=labels, views=views.astype(np.uint16))
    geo = None
    if config.geo:
        crs, origin = georef.site_frame()
        # a street's photos share no point that most of them see, where a surveyor's targets stand
        points = [] if config.layout == "street" else georef.write_control_points(
            out_dir, cams, names, config.width, config.height, xyz, views, shader.scene,
            np.random.default_rng([config.seed, 10]))
        geo = {"crs": crs, "origin": [float(v) for v in origin], "frame": "CRS position = origin + world position",
               "gps_sigma_m": {"horizontal_per_axis": georef.GPS_SIGMA_M[0], "vertical": georef.GPS_SIGMA_M[1]},
               "mark_sigma_px": georef.MARK_SIGMA_PX, "control_points": points}
    bmin, bmax = (np.array(corner) for corner in geometry["bbox"])
    plans = geometry["plans"]
    centres = np.array([(plan.x0, plan.y0, 0.0) for plan in plans])
    if geometry["to_world"] is not None:
        centres = geometry["to_world"](centres)
    dist = np.linalg.norm(cams["C"][:, None, :2] - centres[None, :, :2], axis=2).min(axis=1)  # to the nearest facade's centre
    frame = "local: world = turned by yaw_deg about (x0, y0)" if config.layout == "facade" else "the street's"
    facades = [{"plane_y": plan.y0, "x_range": [plan.x0 - plan.half_width, plan.x0 + plan.half_width],
                "wall_top_z": plan.wall_top, "ridge_z": plan.ridge_z, "depth": plan.depth,
                "frame": frame, "yaw_deg": plan.yaw_deg, "pivot": [plan.x0, plan.y0]} for plan in plans]
    scene = {
        "seed": config.seed, "layout": config.layout, "n_views": config.n_views, "width": config.width,
        "height": config.height, "bbox_min": bmin.tolist(), "bbox_max": bmax.tolist(),
        "classes": {CLASS_NAMES[c]: round(float(counts[c] / counts.sum()), 6) for c in range(NUM_CLASSES)},
        "units": "metre", "up": [0.0, 0.0, 1.0], "ground_z": 0.0,
        **({"facade": facades[0], "plan": _plan_dict(plans[0])} if config.layout == "facade" else
           {"street": {"frame": "the facades' frame is the street's: world = turned by yaw_deg about the origin",
                       "yaw_deg": street(config.seed).yaw_deg, "facades": facades,
                       "plans": [_plan_dict(plan) for plan in plans]}}),
        "sky": "rays that miss all geometry (at infinity), label sky",
        "sun_direction": SUN.tolist(),
        "focal_px": float(K[0, 0]),
        "camera_distance_m": [float(dist.min()), float(dist.max())],
        "camera_height_m": [float(cams["C"][:, 2].min()), float(cams["C"][:, 2].max())],
        "gt_points": int(len(xyz)), "gt_spacing_m": GT_SPACING,
        **({"geo": geo} if geo else {}),
    }
    write_json(Dataset(out_dir).gt_scene_path, scene)
    return scene


def main(argv=None):
    parser = argparse.ArgumentParser(description="Render the built-in synthetic scene (a facade, or a "
                                                 "street of them) into a dataset folder.")
    parser.add_argument("out", type=Path, help="output dataset folder")
    defaults = SceneConfig()
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--views", type=int, default=defaults.n_views)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument("--layout", choices=LAYOUTS, default=defaults.layout)
    args = parser.parse_args(argv)
    config = SceneConfig(seed=args.seed, n_views=args.views, width=args.width, height=args.height,
                         layout=args.layout)
    start = time.perf_counter()
    scene = generate_scene(args.out, config)
    print(f"wrote {args.out}: {config.n_views} views {config.width}x{config.height}, "
          f"{scene['gt_points']} gt points, {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
