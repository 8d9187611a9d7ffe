"""The built-in scene's layout: the building, the ground, what stands in front, and the camera path.

World frame (metres): z up, ground plane z = 0. A seed's `BuildingPlan` places the facade in its
local frame at y = y0 spanning x0 +- half_width, the building extending to y0 + depth, cameras in
front (y < y0) looking +y; an evaluation seed's building, street furniture and cameras are then
turned by yaw_deg about (x0, y0). `build_geometry(rng, plan)` returns a triangle soup with a class,
a material and a ground-truth sampling flag per triangle; `camera_path(config, plan, rng)` the
views. `scenes.synthetic` shades and renders them.
"""
from __future__ import annotations

import dataclasses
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

GT_SPACING = 0.06        # mean spacing of ground-truth points (m)
# Seeds: training renders take seeds 1..999; 0 (the built-in default) and 1000 on are evaluation
# seeds, never rendered for training. Every seed draws its own building (`building_plan`).
TRAINING_SEEDS = range(1, 1000)


def is_training_seed(seed: int) -> bool:
    return seed in TRAINING_SEEDS


@dataclass(frozen=True)
class BuildingPlan:
    """What a seed changes in the scene: the building's size, storeys, bays, openings, recesses,
    roof, decoration and materials, where it stands, and the forecourt in front of it.

    Local frame: the facade in the plane y = y0 spanning x in [x0 - half_width, x0 + half_width],
    the building extending to y0 + depth; cameras stand in front (y < y0) looking +y."""
    x0: float
    y0: float
    half_width: float
    depth: float
    storeys: int
    storey_height: float
    bays: int
    window_width: float
    window_height: float
    sill_height: float
    window_recess: float
    door_bay: int
    door_width: float
    door_height: float
    door_recess: float
    side_door_bay: int | None
    roof: str                  # "gable" or "flat"
    roof_rise: float
    pilasters: bool
    string_courses: bool
    plaster_rgb: tuple[float, float, float]
    forecourt: str             # "paving", "gravel" or "lawn"
    yaw_deg: float             # the building and its street furniture turned about (x0, y0); 0 for training seeds

    @property
    def wall_top(self) -> float:
        return self.storeys * self.storey_height + 0.5

    @property
    def ridge_z(self) -> float:
        return self.wall_top + (self.roof_rise if self.roof == "gable" else 0.35)

    @property
    def bay_width(self) -> float:
        return 2 * self.half_width / self.bays

    def bay_centre(self, k: int) -> float:
        return self.x0 - self.half_width + (k + 0.5) * self.bay_width

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Local-frame points (facade at y = y0) turned by yaw_deg about (x0, y0)."""
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        points = np.array(points, dtype=np.float64, copy=True)
        dx, dy = points[..., 0] - self.x0, points[..., 1] - self.y0
        points[..., 0], points[..., 1] = self.x0 + c * dx - s * dy, self.y0 + s * dx + c * dy
        return points

    @property
    def bbox(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Region of interest (world frame, axis-aligned): the building, the ground and what
        stands in front of it."""
        lo = (self.x0 - self.half_width - 5.0, -9.0, -0.1)
        hi = (self.x0 + self.half_width + 5.0, self.y0 + self.depth + 1.0, self.ridge_z + 0.3)
        return world_box(lo, hi, self.to_world)


def world_box(lo, hi, to_world) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The world's axis-aligned box around the box lo-hi of a frame that `to_world` turns."""
    corners = to_world(np.array([(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]))
    return tuple(map(float, corners.min(0))), tuple(map(float, corners.max(0)))


PLASTERS = ((0.86, 0.76, 0.62), (0.80, 0.80, 0.78), (0.85, 0.68, 0.55), (0.72, 0.74, 0.66), (0.90, 0.84, 0.70))
FORECOURTS = ("paving", "gravel", "lawn")


def building_plan(seed: int, index: int = 0) -> BuildingPlan:
    """The building of a seed (the `index`-th of a street), every dimension drawn. An evaluation
    seed's building is also turned by 4-10 degrees, so none of its walls is parallel to, let alone
    on, a training seed's."""
    rng = np.random.default_rng([seed, 5] if index == 0 else [seed, 5, index])
    half_width = float(rng.uniform(7.0, 12.0))
    storey_height = float(rng.uniform(3.1, 3.8))
    sill_height = float(rng.uniform(0.8, 1.1))
    yaw = float(rng.choice([-1, 1]) * rng.uniform(4.0, 10.0))  # drawn for every seed: same stream
    bays = int(np.clip(round(2 * half_width / rng.uniform(3.2, 4.4)), 3, 7))
    bay_width = 2 * half_width / bays
    door_bay = int(rng.integers(bays))
    side = [k for k in range(bays) if abs(k - door_bay) > 1]
    return BuildingPlan(
        x0=float(rng.uniform(-2.0, 2.0)), y0=float(rng.choice([-1, 1]) * rng.uniform(0.3, 1.5)),
        half_width=half_width, depth=float(rng.uniform(8.0, 12.0)),
        storeys=int(rng.integers(2, 5)), storey_height=storey_height, bays=bays,
        window_width=float(bay_width * rng.uniform(0.32, 0.5)),
        window_height=float(min(storey_height * rng.uniform(0.42, 0.58), storey_height - sill_height - 0.3)),
        sill_height=sill_height, window_recess=float(rng.uniform(0.15, 0.4)),
        door_bay=door_bay, door_width=float(min(bay_width * 0.55, rng.uniform(1.2, 2.0))),
        door_height=float(min(storey_height - 0.45, rng.uniform(2.3, 3.0))),
        door_recess=float(rng.uniform(0.2, 0.45)),
        side_door_bay=int(rng.choice(side)) if side and rng.random() < 0.5 else None,
        roof="gable" if rng.random() < 0.7 else "flat", roof_rise=float(rng.uniform(1.8, 4.0)),
        pilasters=bool(rng.random() < 0.6), string_courses=bool(rng.random() < 0.7),
        plaster_rgb=PLASTERS[int(rng.integers(len(PLASTERS)))],
        forecourt=FORECOURTS[int(rng.integers(len(FORECOURTS)))],
        yaw_deg=0.0 if is_training_seed(seed) else yaw)


LAYOUTS = ("facade", "street")
STREET_BUILDINGS = 8      # buildings along a street, ~200 m: a camera sees one or two of them


@dataclass(frozen=True)
class SceneConfig:
    """What the built-in scene renders. `layout`: "facade", one building seen from an arc in front
    of it (every view sees most of it), or "street", `STREET_BUILDINGS` buildings side by side
    photographed from across the street in no order (each view sees ~1/10 of the street: the
    unordered survey whose overlapping pairs retrieval must find). `geo`: the photos as JPEG with
    GPS in their EXIF and, on the facade, a gcp_list.txt (`scenes.georef`; a street's photos
    share no points that most of them see)."""
    seed: int = 0
    n_views: int = 12
    width: int = 960
    height: int = 720
    layout: str = "facade"
    geo: bool = False


@dataclass(frozen=True)
class Street:
    """The street layout: `plans` side by side along x in the street's frame (facades near y = 0,
    none turned, the street centred on x = 0), the whole street turned by yaw_deg about the origin
    (4-10 degrees for an evaluation seed, as a facade seed's building)."""
    plans: tuple[BuildingPlan, ...]
    yaw_deg: float

    @property
    def camera_scale(self) -> float:
        """The cameras stand 16-18 m x this from the facades, so that the tallest roof fits."""
        return max(1.0, max(plan.ridge_z for plan in self.plans) / 14.0)

    def _turn(self, points: np.ndarray, sign: float) -> np.ndarray:
        c, s = np.cos(np.radians(sign * self.yaw_deg)), np.sin(np.radians(sign * self.yaw_deg))
        points = np.array(points, dtype=np.float64, copy=True)
        x, y = points[..., 0].copy(), points[..., 1].copy()
        points[..., 0], points[..., 1] = c * x - s * y, s * x + c * y
        return points

    def to_world(self, points: np.ndarray) -> np.ndarray:
        return self._turn(points, 1.0)

    def to_street(self, points: np.ndarray) -> np.ndarray:
        return self._turn(points, -1.0)

    @property
    def street_bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """The region of interest in the street's frame: every building's, and the road up to
        behind the cameras (everything the views see nearby, so that all of it has ground truth)."""
        boxes = np.array([plan.bbox for plan in self.plans])
        lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
        lo[1] = min(lo[1], -18.0 * self.camera_scale - 4.0)
        return lo, hi

    @property
    def bbox(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return world_box(*self.street_bbox, self.to_world)


def street(seed: int) -> Street:
    """A seed's street: its buildings (`building_plan(seed, k)`, unturned) with 7.5-10 m between
    them. The trees beside two neighbouring facades may touch there, as street trees do (with
    seven buildings 11-13 m apart, tried once, SfM registered 16 of seed 0's 48 views)."""
    rng = np.random.default_rng([seed, 8])
    plans, cursor = [], 0.0
    for k in range(STREET_BUILDINGS):
        plan = building_plan(seed, k)
        plans.append(dataclasses.replace(plan, x0=cursor + plan.half_width, yaw_deg=0.0))
        cursor += 2 * plan.half_width + rng.uniform(7.5, 10.0)
    shift = (plans[-1].x0 + plans[-1].half_width) / 2
    plans = tuple(dataclasses.replace(plan, x0=plan.x0 - shift) for plan in plans)
    yaw = float(rng.choice([-1, 1]) * rng.uniform(4.0, 10.0))
    return Street(plans, 0.0 if is_training_seed(seed) else yaw)


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------
class _Builder:
    """Triangle soup with per-triangle class, material and 'sample for ground truth' flag."""

    def __init__(self, to_world=None):
        self.to_world = to_world  # applied to every mesh added while set (not to the ground)
        self.verts: list[np.ndarray] = []
        self.tris: list[np.ndarray] = []
        self.cls: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.sample: list[np.ndarray] = []
        self.n = 0

    def mesh(self, verts, tris, cls: int, mat: int, sample: bool = True):
        verts = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
        if self.to_world is not None:
            verts = self.to_world(verts)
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

    def __init__(self, kind: str, plan: BuildingPlan):
        self.kind, self.plan = kind, plan

    def point(self, a, w, z):
        plan = self.plan
        if self.kind == "front":      # plane y = y0, inward +y, a = x
            return (a, plan.y0 + w, z)
        if self.kind == "left":       # plane x = x0 - half_width, inward +x, a = y
            return (plan.x0 - plan.half_width + w, a, z)
        return (plan.x0 + plan.half_width - w, a, z)  # "right": inward -x

    def box(self, b: _Builder, a0, a1, w0, w1, z0, z1, cls, mat):
        p, q = np.array(self.point(a0, w0, z0)), np.array(self.point(a1, w1, z1))
        b.box(np.minimum(p, q), np.maximum(p, q), cls, mat)

    def quad(self, b: _Builder, corners, cls, mat):
        b.quad(*[self.point(*c) for c in corners], cls, mat)


def _wall_with_openings(b: _Builder, frame: _WallFrame, a_range, z_range, openings):
    """The wall plane minus its openings, and each opening's reveals, pane/leaf, frame, sill.

    Classes follow the contract's one definition (../shared/CONTRACT.md, wave 3): a window is the
    opening's glass, frame, mullion and transom; a door is its leaf and frame; reveals, sills,
    lintels and steps are building."""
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
                frame.box(b, box[0], box[1], d - fd, d, box[2], box[3], WINDOW, FRAME)
            am, zt = (a0 + a1) / 2, z0 + 0.68 * (z1 - z0)
            frame.box(b, am - 0.03, am + 0.03, d - fd, d, z0, z1, WINDOW, FRAME)
            frame.box(b, a0, a1, d - fd, d, zt - 0.03, zt + 0.03, WINDOW, FRAME)
            frame.box(b, a0 - 0.08, a1 + 0.08, -0.1, 0.0, z0 - 0.07, z0, BUILDING, STONE)  # sill
            frame.box(b, a0 - 0.15, a1 + 0.15, -0.06, 0.0, z1, z1 + 0.18, BUILDING, STONE)  # lintel
        else:
            fw, fd = 0.1, 0.06
            for box in ((a0, a0 + fw, z0, z1), (a1 - fw, a1, z0, z1), (a0, a1, z1 - fw, z1)):
                frame.box(b, box[0], box[1], d - fd, d, box[2], box[3], DOOR, FRAME)
            frame.box(b, a0 - 0.05, a1 + 0.05, -0.3, d, 0.0, 0.05, BUILDING, STONE)       # step
            frame.box(b, a0 - 0.2, a1 + 0.2, -0.08, 0.0, z1, z1 + 0.25, BUILDING, STONE)   # lintel


def _roof_z(plan: BuildingPlan, y: float) -> float:
    """Height of the gable roof's underside plane (front slope before the ridge, back slope beyond)."""
    eave_y0, eave_y1, eave_z = plan.y0 - 0.55, plan.y0 + plan.depth + 0.55, plan.wall_top - 0.05
    ridge_y = plan.y0 + plan.depth / 2
    if y <= ridge_y:
        return eave_z + (y - eave_y0) * (plan.ridge_z - eave_z) / (ridge_y - eave_y0)
    return eave_z + (eave_y1 - y) * (plan.ridge_z - eave_z) / (eave_y1 - ridge_y)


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


def _storey_windows(plan: BuildingPlan, positions, width: float, skip=()) -> list:
    """(a0, a1, z0, z1, depth, "window") for every storey at each position (a = along the wall)."""
    out = []
    for k in range(plan.storeys):
        z0 = k * plan.storey_height + plan.sill_height
        for i, a in enumerate(positions):
            if (k, i) not in skip:
                out.append((a - width / 2, a + width / 2, z0, z0 + plan.window_height, plan.window_recess, "window"))
    return out


def _front_openings(plan: BuildingPlan) -> list:
    doors = {plan.door_bay: plan.door_width}
    if plan.side_door_bay is not None:
        doors[plan.side_door_bay] = min(plan.door_width, 0.6 * plan.bay_width) * 0.8
    centres = [plan.bay_centre(k) for k in range(plan.bays)]
    openings = _storey_windows(plan, centres, plan.window_width, skip={(0, k) for k in doors})
    for k, width in doors.items():
        height = plan.door_height if k == plan.door_bay else 0.85 * plan.door_height
        openings.append((centres[k] - width / 2, centres[k] + width / 2, 0.0, height, plan.door_recess, "door"))
    return openings


def _building(b: _Builder, plan: BuildingPlan) -> None:
    """The building of a plan: facade with its openings and decoration, side and back walls, roof."""
    H, x0, y0, w = plan.wall_top, plan.x0, plan.y0, plan.half_width
    xl, xr, y1 = x0 - w, x0 + w, y0 + plan.depth
    # Front facade: bays of windows on every storey, a main door (and maybe a side door).
    openings = _front_openings(plan)
    front = _WallFrame("front", plan)
    _wall_with_openings(b, front, (xl, xr), (0.0, H), openings)
    # Plinth (interrupted by the doors), pilasters, string courses, stepped cornice.
    doors = sorted((o[0], o[1]) for o in openings if o[5] == "door")
    edges = [xl - 0.08] + [e for d in doors for e in d] + [xr + 0.08]
    for a0, a1 in zip(edges[0::2], edges[1::2]):
        b.box((a0, y0 - 0.08, 0.0), (a1, y0, 0.5), BUILDING, STONE)
    if plan.pilasters:
        for k in range(plan.bays + 1):
            xc = xl + k * plan.bay_width
            b.box((max(xc - 0.25, xl), y0 - 0.18, 0.5), (min(xc + 0.25, xr), y0, H - 0.6), BUILDING, STONE)
    if plan.string_courses:
        for k in range(1, plan.storeys):
            z0 = k * plan.storey_height
            b.box((xl, y0 - 0.1, z0), (xr, y0, z0 + 0.18), BUILDING, STONE)
    b.box((xl - 0.3, y0 - 0.25, H - 0.6), (xr + 0.3, y0, H - 0.35), BUILDING, STONE)
    b.box((xl - 0.35, y0 - 0.45, H - 0.35), (xr + 0.35, y0, H), BUILDING, STONE)
    # Side walls with windows, back wall, gables or parapet, roof.
    side_width = min(1.2, 0.25 * plan.depth)
    for kind in ("left", "right"):
        side = _WallFrame(kind, plan)
        positions = (y0 + 0.3 * plan.depth, y0 + 0.7 * plan.depth)
        _wall_with_openings(b, side, (y0, y1), (0.0, H), _storey_windows(plan, positions, side_width))
        x = xl if kind == "left" else xr
        if plan.roof == "gable":
            ridge_y = y0 + plan.depth / 2
            gable = [(x, y0, H), (x, y1, H), (x, y1, _roof_z(plan, y1)), (x, ridge_y, plan.ridge_z),
                     (x, y0, _roof_z(plan, y0))]
            b.mesh(gable, [[0, 1, 2], [0, 2, 3], [0, 3, 4]], BUILDING, PLASTER)
    b.quad((xl, y1, 0), (xr, y1, 0), (xr, y1, H), (xl, y1, H), BUILDING, PLASTER)
    if plan.roof == "gable":
        rx0, rx1, ey0, ey1, ez, ry = xl - 0.4, xr + 0.4, y0 - 0.55, y1 + 0.55, H - 0.05, y0 + plan.depth / 2
        b.quad((rx0, ey0, ez), (rx1, ey0, ez), (rx1, ry, plan.ridge_z), (rx0, ry, plan.ridge_z), BUILDING, ROOF)
        b.quad((rx0, ry, plan.ridge_z), (rx1, ry, plan.ridge_z), (rx1, ey1, ez), (rx0, ey1, ez), BUILDING, ROOF)
    else:
        b.quad((xl, y0, H), (xr, y0, H), (xr, y1, H), (xl, y1, H), BUILDING, ROOF)
        for lo, hi in (((xl, y0), (xr, y0 + 0.25)), ((xl, y1 - 0.25), (xr, y1)),
                       ((xl, y0), (xl + 0.25, y1)), ((xr - 0.25, y0), (xr, y1))):
            b.box((lo[0], lo[1], H), (hi[0], hi[1], plan.ridge_z), BUILDING, STONE)


def _ground(b: _Builder, lo, hi, kerb_x) -> None:
    """The ground plane: the region of interest lo-hi (x, y) as one piece (sampled for ground
    truth), the rest to 1 km; the kerb along y = -7 over kerb_x."""
    (gx0, gy0), (gx1, gy1) = lo, hi
    far = 1000.0
    b.quad((gx0, gy0, 0), (gx1, gy0, 0), (gx1, gy1, 0), (gx0, gy1, 0), GROUND, GROUNDMAT)
    for lo, hi in (((-far, -far), (far, gy0)), ((-far, gy1), (far, far)),
                   ((-far, gy0), (gx0, gy1)), ((gx1, gy0), (far, gy1))):
        b.quad((lo[0], lo[1], 0), (hi[0], lo[1], 0), (hi[0], hi[1], 0), (lo[0], hi[1], 0),
               GROUND, GROUNDMAT, sample=False)
    b.box((kerb_x[0], -7.15, 0.0), (kerb_x[1], -7.0, 0.12), GROUND, KERB)


def _furniture(b: _Builder, rng, plan: BuildingPlan) -> None:
    """Street furniture in bands before the facade (bushes, bollards, sign, posts, car, trees), so
    that no two pieces intersect."""
    x0, y0, w = plan.x0, plan.y0, plan.half_width
    xl, xr = x0 - w, x0 + w
    cx, cy = x0 + rng.uniform(-0.6, 0.6) * w, y0 - 4.0 + rng.uniform(-0.2, 0.2)
    b.box((cx - 2.1, cy - 0.9, 0.32), (cx + 2.1, cy + 0.9, 1.05), OBSTACLE, CAR_PAINT)
    b.box((cx - 1.2, cy - 0.8, 1.05), (cx + 0.9, cy + 0.8, 1.5), OBSTACLE, CAR_GLASS)
    b.box((cx - 1.15, cy - 0.75, 1.5), (cx + 0.85, cy + 0.75, 1.55), OBSTACLE, CAR_PAINT)
    wheel = o3d.geometry.TriangleMesh.create_cylinder(radius=0.33, height=0.24, resolution=16)
    wheel.rotate(wheel.get_rotation_matrix_from_xyz((np.pi / 2, 0, 0)), center=(0, 0, 0))
    wv, wt = np.asarray(wheel.vertices), np.asarray(wheel.triangles)
    for dx in (-1.35, 1.35):
        for dy in (-0.8, 0.8):
            b.mesh(wv + (cx + dx, cy + dy, 0.33), wt, OBSTACLE, TYRE)
    for px in (x0 + rng.uniform(0.15, 0.45) * w, x0 - rng.uniform(0.6, 0.9) * w):
        b.box((px - 0.07, y0 - 2.67, 0.0), (px + 0.07, y0 - 2.53, 4.5), OBSTACLE, METAL)
        b.box((px - 0.12, y0 - 2.9, 4.5), (px + 0.12, y0 - 2.3, 4.65), OBSTACLE, METAL)
    sx = x0 + rng.uniform(-0.5, 0.5) * w
    b.box((sx - 0.04, y0 - 2.04, 0.0), (sx + 0.04, y0 - 1.96, 2.6), OBSTACLE, METAL)
    b.box((sx - 0.4, y0 - 2.1, 1.9), (sx + 0.4, y0 - 2.04, 2.5), OBSTACLE, SIGN)
    door_x = plan.bay_centre(plan.door_bay)
    for bx in (door_x - plan.door_width / 2 - 0.7, door_x + plan.door_width / 2 + 0.7):
        b.box((bx - 0.1, y0 - 1.9, 0.0), (bx + 0.1, y0 - 1.7, 0.9), OBSTACLE, METAL)
    # Vegetation: a tree beside each end of the facade, bushes before some ground-floor windows.
    for tx, r, zc in ((xr + rng.uniform(1.2, 2.6), 2.2, 4.6), (xl - rng.uniform(1.2, 2.6), 2.0, 4.8)):
        ty = y0 - rng.uniform(2.6, 3.6)
        b.box((tx - 0.17, ty - 0.17, 0.0), (tx + 0.17, ty + 0.17, zc - 0.6 * r), VEGETATION, BARK)
        _blob(rng, (tx, ty, zc), (r, r, 0.85 * r), 14, VEGETATION, FOLIAGE, b)
    windows = [plan.bay_centre(k) for k in range(plan.bays) if k not in (plan.door_bay, plan.side_door_bay)]
    for bx in rng.permutation(windows)[:3]:
        _blob(rng, (bx + rng.uniform(-0.3, 0.3), y0 - 0.95, 0.4), (0.9, 0.55, 0.65), 8,
              VEGETATION, FOLIAGE, b)


def _soup(b: _Builder, rng, plans, bbox, ground_box, to_local=None, turn=None, detail_reach=0.0) -> dict:
    """The geometry the renderer takes: triangles (turned by `turn`, where given) with class,
    material, ground-truth flag, normal and area; the plans (their plaster), the region of
    interest `bbox` (world), `to_local` (world to the frame the ground is laid out in; None: the
    world itself) and `to_world` (`turn`, that frame to the world), `ground_box` (the region of
    interest in that frame, ((x0, y0), (x1, y1)), where the forecourt lies) and `detail_reach`
    (fine ground detail fades from 40 to 90 m beyond |x| = detail_reach in that frame)."""
    verts, tris, cls, mat, sample = b.arrays()
    if turn is not None:
        verts = turn(verts)
    v0, v1, v2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    cross = np.cross(v1 - v0, v2 - v0)
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > 1e-12
    normals = cross[keep] / area2[keep, None]
    return {"verts": verts, "tris": tris[keep], "cls": cls[keep], "mat": mat[keep], "plans": tuple(plans),
            "bbox": bbox, "to_local": to_local, "to_world": turn, "ground_box": ground_box, "detail_reach": detail_reach,
            "sample": sample[keep], "normals": normals.astype(np.float32), "areas": area2[keep] / 2,
            "car_colour": rng.choice([[0.55, 0.08, 0.07], [0.1, 0.2, 0.5], [0.75, 0.75, 0.72],
                                      [0.15, 0.35, 0.2]])}


def build_geometry(rng, plan: BuildingPlan) -> dict:
    """The facade layout: the building and its furniture built in the plan's local frame and
    turned into the world, the ground in the world."""
    b = _Builder(plan.to_world)
    _building(b, plan)
    b.to_world = None
    (gx0, gy0, _), (gx1, gy1, _) = plan.bbox
    _ground(b, (gx0, gy0), (gx1, gy1), (-60.0, 60.0))
    b.to_world = plan.to_world
    _furniture(b, rng, plan)
    return _soup(b, rng, [plan], plan.bbox, ((gx0, gy0), (gx1, gy1)))


def street_geometry(rng, street: Street) -> dict:
    """The street layout: every building, the ground and the furniture built in the street's
    frame, the whole turned into the world."""
    b = _Builder()
    for plan in street.plans:
        _building(b, plan)
    lo, hi = street.street_bbox
    _ground(b, lo[:2], hi[:2], (lo[0] - 10.0, hi[0] + 10.0))
    for plan in street.plans:
        _furniture(b, rng, plan)
    return _soup(b, rng, street.plans, street.bbox, (tuple(lo[:2]), tuple(hi[:2])), street.to_street,
                 street.to_world, detail_reach=float(max(-lo[0], hi[0])))


def scene_geometry(seed: int, layout: str = "facade") -> dict:
    """The geometry of a seed in a layout (`LAYOUTS`); it depends on nothing else."""
    rng = np.random.default_rng([seed, 2])
    if layout == "street":
        return street_geometry(rng, street(seed))
    if layout == "facade":
        return build_geometry(rng, building_plan(seed))
    raise ValueError(f"unknown scene layout {layout!r}: choose one of {', '.join(LAYOUTS)}")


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


def _intrinsics(config: SceneConfig, rng) -> np.ndarray:
    W, H = config.width, config.height
    f = W * rng.uniform(0.92, 0.96)
    return np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])


def _aim(C: np.ndarray, target: np.ndarray, plan: BuildingPlan, half_vfov: float, rng) -> np.ndarray:
    """World-to-camera rotation (local frame) of a camera at C looking at target (x, y on the
    facade of plan): the ridge (top of the building) a few degrees below the image's top edge, but
    the foot of the facade kept in view where the field of view allows."""
    heading = np.arctan2(target[0] - C[0], target[1] - C[1])
    tops = (np.array([target[0], plan.y0 + plan.depth / 2, plan.ridge_z]),   # ridge or parapet
            np.array([target[0], plan.y0 - 0.45, plan.wall_top + 0.35]))    # front cornice
    ridge_elev = max(np.arctan2(top[2] - C[2], np.linalg.norm(top[:2] - C[:2])) for top in tops)
    base_elev = np.arctan2(-C[2], np.linalg.norm(target - C[:2]))
    pitch = ridge_elev + np.radians(rng.uniform(4.0, 7.0)) - half_vfov
    low = base_elev - np.radians(1.5) + half_vfov        # pitch that keeps the facade foot
    pitch = min(pitch, max(low, ridge_elev + np.radians(2.0) - half_vfov))
    return _look_rotation(heading, pitch, np.radians(rng.uniform(-1.0, 1.0)))


def _turned(R: np.ndarray, C: np.ndarray, yaw_deg: float, to_world) -> tuple[np.ndarray, np.ndarray]:
    """A local-frame camera (R, C) in the world, turned by yaw_deg:
    x_cam = R (X_local - C) = R Rz^T (X_world - C_world)."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return R @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]), to_world(C)


def _cameras(K, Rs, Cs) -> dict:
    Rs = np.array(Rs)
    return {"K": K, "R": Rs, "t": -np.einsum("nij,nj->ni", Rs, np.array(Cs)), "C": np.array(Cs)}


def camera_path(config: SceneConfig, plan: BuildingPlan, rng) -> dict:
    """The facade layout's views: an arc in front of the facade, walked from one end to the
    other. The distance changes slowly along it (near at one end, far at the other) so that
    neighbours move mostly sideways (good for rectified stereo) while the whole set spans ~18-26 m."""
    n = config.n_views
    K = _intrinsics(config, rng)
    half_vfov = np.arctan(config.height / 2 / K[0, 0])
    scale = max(plan.half_width / 10.0, plan.ridge_z / 14.0)
    near, far = scale * rng.uniform(17.5, 19.0), scale * rng.uniform(25.0, 27.0)
    sweep = rng.uniform(55.0, 75.0)
    if rng.random() < 0.5:
        near, far = far, near
    phase_h = rng.uniform(0, 2 * np.pi)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
    Rs, Cs = [], []
    for i in range(n):
        yaw = np.radians(-sweep / 2 + sweep * s[i] + rng.uniform(-0.5, 0.5))
        dist = near + (far - near) * s[i] + rng.uniform(-0.1, 0.1)
        height = 2.75 + 1.15 * np.sin(2 * np.pi * 0.8 * s[i] + phase_h) + rng.uniform(-0.1, 0.1)
        C = np.array([plan.x0 + dist * np.sin(yaw), plan.y0 - dist * np.cos(yaw), height])
        target = np.array([plan.x0 + rng.uniform(-0.8, 0.8), plan.y0])
        R, C = _turned(_aim(C, target, plan, half_vfov, rng), C, plan.yaw_deg, plan.to_world)
        Rs.append(R)
        Cs.append(C)
    return _cameras(K, Rs, Cs)


def street_camera_path(config: SceneConfig, street: Street, rng) -> dict:
    """The street layout's views: from across the street (16-18 m x `Street.camera_scale` from the
    facades), spread evenly along it, each looking
    at the facade before it up to 5 degrees aside (so that neighbours along the street overlap
    well: with 15 degrees, two neighbours may look apart and split the survey even with every
    pair matched), listed in random order: an unordered survey."""
    n = config.n_views
    K = _intrinsics(config, rng)
    half_vfov = np.arctan(config.height / 2 / K[0, 0])
    plans = street.plans
    centres = np.array([plan.x0 for plan in plans])
    dist = street.camera_scale * rng.uniform(16.0, 18.0)
    x_lo, x_hi = plans[0].x0 - plans[0].half_width + 3.0, plans[-1].x0 + plans[-1].half_width - 3.0
    Rs, Cs = [], []
    for x in np.linspace(x_lo, x_hi, n)[rng.permutation(n)]:
        C = np.array([x + rng.uniform(-0.5, 0.5), -dist + rng.uniform(-1.0, 1.0), 2.75 + rng.uniform(-1.0, 1.0)])
        aside = C[0] + dist * np.tan(np.radians(rng.uniform(-5.0, 5.0)))
        plan = plans[int(np.argmin(np.abs(centres - aside)))]
        target = np.array([aside, plan.y0])
        R, C = _turned(_aim(C, target, plan, half_vfov, rng), C, street.yaw_deg, street.to_world)
        Rs.append(R)
        Cs.append(C)
    return _cameras(K, Rs, Cs)


def scene_cameras(config: SceneConfig) -> dict:
    """The views of a scene: K, world-to-camera R and t, centres C."""
    rng = np.random.default_rng([config.seed, 3])
    if config.layout == "street":
        return street_camera_path(config, street(config.seed), rng)
    return camera_path(config, building_plan(config.seed), rng)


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
