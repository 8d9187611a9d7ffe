"""Cameras as plain arrays, the one representation the dense stages and the evaluator share.

Conventions (COLMAP's): `cam_from_world` maps world to camera, x_cam = R @ x_world + t; image
coordinates are continuous with the top-left pixel's centre at (0.5, 0.5), so pixel (row, col)
holds u in [col, col + 1). OpenCV puts pixel centres on integers: use `K_opencv` for cv2 calls.
Distortion is stored as OpenCV's (k1, k2, p1, p2, k3), which covers COLMAP's pinhole, radial and
OPENCV models exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from data.io import InputError

# COLMAP camera model -> how its params map onto (fx, fy, cx, cy, k1, k2, p1, p2, k3).
_MODELS = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


@dataclass(frozen=True)
class Intrinsics:
    """One camera's calibration: model name and COLMAP params at a given image size."""
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        if self.model not in _MODELS:
            raise InputError(f"camera model {self.model} is not supported; use one of {', '.join(_MODELS)}")
        if len(self.params) != len(_MODELS[self.model]):
            raise InputError(f"camera model {self.model} takes {len(_MODELS[self.model])} params "
                             f"({' '.join(_MODELS[self.model])}), got {len(self.params)}")

    def problem(self) -> str | None:
        """What makes this calibration impossible for its image size, or None."""
        p = self.named()
        if self.width <= 0 or self.height <= 0:
            return f"the image size {self.width}x{self.height} is not positive"
        if not all(np.isfinite(v) for v in p.values()):
            return "a parameter is not a finite number"
        if p["fx"] <= 0 or p["fy"] <= 0:
            return f"the focal length ({p['fx']:g}, {p['fy']:g}) must be positive"
        if not (0 < p["cx"] < self.width and 0 < p["cy"] < self.height):
            return f"the principal point ({p['cx']:g}, {p['cy']:g}) lies outside the {self.width}x{self.height} image"
        return None

    def named(self) -> dict[str, float]:
        values = dict(zip(_MODELS[self.model], self.params))
        if "f" in values:
            values["fx"] = values["fy"] = values.pop("f")
        return values

    @property
    def K(self) -> np.ndarray:
        p = self.named()
        return np.array([[p["fx"], 0, p["cx"]], [0, p["fy"], p["cy"]], [0, 0, 1]], dtype=np.float64)

    @property
    def dist(self) -> np.ndarray:
        p = self.named()
        return np.array([p.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], dtype=np.float64)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera for an image resized to width x height (distortion is unitless)."""
        sx, sy = width / self.width, height / self.height
        scale = {"f": (sx + sy) / 2, "fx": sx, "cx": sx, "fy": sy, "cy": sy}
        params = tuple(v * scale.get(name, 1.0) for name, v in zip(_MODELS[self.model], self.params))
        return Intrinsics(self.model, width, height, params)

    def to_colmap_line(self) -> str:
        return " ".join([self.model, str(self.width), str(self.height)] + [repr(float(p)) for p in self.params])


def parse_camera_line(text: str, source: str = "camera.txt") -> Intrinsics:
    """Parse one camera in COLMAP's syntax: `MODEL WIDTH HEIGHT params...` (comments allowed)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if len(lines) != 1:
        raise InputError(f"{source} must hold exactly one camera line such as "
                         f"'PINHOLE 3072 2048 fx fy cx cy'; found {len(lines)} lines")
    words = lines[0].split()
    try:
        if words[0].isdigit():
            words = words[1:]  # a COLMAP cameras.txt row with its CAMERA_ID first
        intrinsics = Intrinsics(words[0], int(words[1]), int(words[2]), tuple(float(w) for w in words[3:]))
    except (IndexError, ValueError) as err:
        if isinstance(err, InputError):
            raise InputError(f"{source}: {err}") from None
        raise InputError(f"{source}: cannot parse camera line {lines[0]!r} ({err}); expected "
                         "'MODEL WIDTH HEIGHT params...' as in COLMAP's cameras.txt") from err
    problem = intrinsics.problem()
    if problem:
        raise InputError(f"{source}: {problem} in {lines[0]!r}; fix it (e.g. 'PINHOLE 3072 2048 2760 2760 1536 1024') "
                         "or remove the file to let SfM estimate the calibration")
    return intrinsics


@dataclass
class CameraSet:
    """N posed cameras: names, intrinsics (K, dist), cam_from_world (N, 3, 4), image sizes."""
    names: list[str]
    K: np.ndarray
    dist: np.ndarray
    cam_from_world: np.ndarray
    widths: np.ndarray
    heights: np.ndarray
    image_ids: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.image_ids is None:
            self.image_ids = np.arange(1, len(self.names) + 1)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:, :, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:, :, 3]

    @property
    def centers(self) -> np.ndarray:
        """Projection centres in world coordinates, C = -R^T t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def world_from_cam(self, i: int) -> np.ndarray:
        """Camera i's 3x4 world-from-camera pose [R^T | C]: camera-frame points to world ones."""
        return np.concatenate([self.R[i].T, self.centers[i][:, None]], axis=1)

    def K_opencv(self, i: int) -> np.ndarray:
        K = self.K[i].copy()
        K[:2, 2] -= 0.5
        return K

    def is_distorted(self, i: int) -> bool:
        return bool(np.any(self.dist[i] != 0))

    def index(self, name: str) -> int:
        return self.names.index(name)

    def subset(self, indices) -> "CameraSet":
        indices = np.asarray(indices)
        return CameraSet([self.names[i] for i in indices], self.K[indices], self.dist[indices],
                         self.cam_from_world[indices], self.widths[indices], self.heights[indices],
                         self.image_ids[indices])

    def projection(self, i: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """What `project_chunk` needs for camera i: (3x4 matrix, dist or None, K); without
        distortion K is folded into the pose, (u d, v d, d) = K [R | t] X."""
        K = self.K[i].astype(np.float64)
        if self.is_distorted(i):
            return self.cam_from_world[i].astype(np.float64), self.dist[i].astype(np.float64), K
        return K @ self.cam_from_world[i].astype(np.float64), None, K

    def project(self, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points into camera i: (uv (N, 2) in COLMAP pixels, depth (N,))."""
        points3 = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            u, v, depth = project_chunk(points3, self.projection(i))
        return np.stack([u, v], axis=1), depth

    @classmethod
    def from_reconstruction(cls, reconstruction, registered_only: bool = True) -> "CameraSet":
        """Cameras of a pycolmap.Reconstruction, sorted by image name."""
        images = sorted((im for im in reconstruction.images.values() if im.has_pose or not registered_only),
                        key=lambda im: im.name)
        names, Ks, dists, poses, widths, heights, ids = [], [], [], [], [], [], []
        for image in images:
            camera = reconstruction.cameras[image.camera_id]
            intr = Intrinsics(camera.model.name, camera.width, camera.height, tuple(camera.params))
            names.append(image.name)
            Ks.append(intr.K)
            dists.append(intr.dist)
            poses.append(image.cam_from_world().matrix())
            widths.append(camera.width)
            heights.append(camera.height)
            ids.append(image.image_id)
        return cls(names, np.array(Ks).reshape(-1, 3, 3), np.array(dists).reshape(-1, 5),
                   np.array(poses).reshape(-1, 3, 4), np.array(widths), np.array(heights), np.array(ids))

    @classmethod
    def from_colmap_model(cls, path) -> "CameraSet":
        """Read a COLMAP model folder (text or binary) with a clear error when it is broken."""
        import pycolmap
        path = Path(path)
        try:
            reconstruction = pycolmap.Reconstruction(str(path))
        except Exception as err:  # pycolmap raises bare RuntimeErrors / ValueErrors
            raise InputError(f"cannot read the COLMAP model in {path} ({err}); it must hold "
                             "cameras, images and points3D as .txt or .bin") from err
        cameras = cls.from_reconstruction(reconstruction)
        if len(cameras) == 0:
            raise InputError(f"the COLMAP model in {path} has no posed images")
        return cameras


def project_chunk(points3: np.ndarray, projection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, depth) of (N, 1, 3) float64 world points under `CameraSet.projection(i)`.

    `cv2.transform` does the 3x4 product ~10x faster than numpy's matmul here and never starts
    BLAS threads (they stall on a loaded 2-core machine); OpenCV's (k1, k2, p1, p2, k3)
    distortion is applied in place on contiguous arrays. This is the hot loop of LabelTransfer.
    """
    matrix, dist, K = projection
    h = cv2.transform(points3, matrix).reshape(-1, 3)
    depth = h[:, 2]
    x = h[:, 0] / depth
    y = h[:, 1] / depth
    if dist is None:
        return x, y, depth
    k1, k2, p1, p2, k3 = (float(c) for c in dist)
    r2 = x * x
    r2 += y * y
    radial = r2 * k3
    radial += k2
    radial *= r2
    radial += k1
    radial *= r2
    radial += 1.0
    u = x * radial
    v = y * radial
    if p1 or p2:
        xy2 = x * y
        xy2 *= 2.0
        u += p1 * xy2
        v += p2 * xy2
        x *= x
        x *= 2.0
        x += r2
        u += p2 * x  # p2 (r2 + 2 x^2)
        y *= y
        y *= 2.0
        y += r2
        v += p1 * y  # p1 (r2 + 2 y^2)
    u *= K[0, 0]
    u += K[0, 2]
    v *= K[1, 1]
    v += K[1, 2]
    return u, v, depth


def pixel_rays(cameras: CameraSet, i: int, uv: np.ndarray) -> np.ndarray:
    """Normalised undistorted rays (N, 3) with z = 1 for COLMAP pixel coordinates uv (N, 2)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if cameras.is_distorted(i):
        pts = cv2.undistortPoints(uv.reshape(-1, 1, 2) - 0.5, cameras.K_opencv(i), cameras.dist[i],
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10))
        xy = pts.reshape(-1, 2)
    else:
        K = cameras.K[i]
        xy = np.empty_like(uv)
        xy[:, 0] = (uv[:, 0] - K[0, 2]) / K[0, 0]
        xy[:, 1] = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def image_rays(cameras: CameraSet, i: int, height: int, width: int) -> np.ndarray:
    """Rays (H, W, 3), z = 1, through every pixel centre of camera i."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return pixel_rays(cameras, i, np.stack([u.ravel(), v.ravel()], 1)).reshape(height, width, 3)
