"""LabelGeometry stage, pure core: the dense cloud's own shape corrects the labels the views gave it.

Fusion and diffusion can only choose among what the views say, and a segmenter's systematic
errors repeat in every view: a window drawn too large covers its reveals and the wall around it,
a pole in front of the facade is called building, a ground-floor window is called door. The cloud
knows better: a wall is a plane, a window or a door is an opening set back behind it, and what
stands free in front of the wall is not the wall.

1. Structure (`facade_structure`): the up direction (the cameras', `tasks.georef.model_up`, or
   the CRS's z where the survey is georeferenced), the ground (a plane fitted to the points
   labelled ground whose normals point up), and the walls: vertical planes found by RANSAC over
   the points whose normals are level, kept where most of their inliers are labelled building (a
   plane of window panes set back behind the wall is not a wall), each bounded by the rectangle
   of its inliers. Per point, from the biggest wall whose rectangle holds it (or a smaller one
   nearer to it, turned away from the bigger or where the point stands far in front of it: a
   corner, a wing): `offset`, the signed distance behind the wall along its normal (negative: in
   front, towards the cameras), `facing`, |cos| of the angle between the point's
   normal and the wall's, and `height` above the ground; `verticality`, |cos| of the normal's
   angle to up. Lengths are in metres where the survey is georeferenced, else in units of the
   cloud's median point spacing, so that every threshold here means the same in any survey.
2. What this survey's openings look like, from its own sure points (fused margin at least
   `sure_margin`: no ground truth involved): per wall and class (window, door), the depth range
   of the sure points facing the wall and set back behind it; the facade's relief in front (how
   far the wall's own parts stand out: cornices, sills).
3. Corrections (`correct_labels`), each recorded per point in `geometry_rule`:
   - FREE_STANDING: a connected group of building / window / door points (voxels of
     `component_cells` spacings) that has no point on a wall and stands in front of it beyond
     the facade's relief is not facade: the group is an obstacle, or vegetation where its
     points' fused probabilities summed say vegetation `vegetation_odds` times more than
     obstacle (views that called it facade saw it poorly, and segmenters call poles, signs and
     cars building far more often than trees), and its points on the ground are ground;
   - REVEAL: a window or door point of a wall whose openings are set back, lying shallower than
     the class's openings and in none of them (on the wall around them, on a reveal or sill), is
     building;
   - OPENING: the window and door points facing a wall at its openings' depth, rasterised on the
     wall and grouped into connected openings (with the points set back behind the wall that
     those cover: a door leaf's noisy depth), take one class per opening: window or door by the
     fused probabilities summed over the opening; door only where the opening reaches down to the
     ground (a ground-floor window is a window). Building points there stay building: a portal's
     archivolts step back to its door's depth, and a recessed wall is no opening;
   - ON_GROUND: a building, window or door point on the ground (within the band of its plane,
     facing up) and not on a wall (in front of the wall's band, or on none) is ground: a
     segmenter sure that the strip of pavement at a wall's foot is the wall.
   A survey without walls (no plane holds enough points), or whose windows are not set back,
   keeps its labels. How the rules and their settings were chosen, and what each gave on a
   training seed: docs/ARCHITECTURE.md, "Labels in 3D".
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import luigi
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from luigi.util import inherits

from data.cameras import CameraSet
from data.classes import CLASS_ID, CLASS_NAMES, UNLABELED
from data.ply import ply_normals, ply_rgb, ply_xyz, read_ply
from scoring.clouds import neighbour_search
from tasks.base import Stage, log, stage_record
from tasks.cache import RESULT_LIBRARIES
from tasks.diffusion import LabelDiffusion
from tasks.georef import model_up
from tasks.label_transfer import LabelTransfer, LabelledClouds, labeled_cloud_publishes, summary, write_result
from tasks.mvs import MVS, DenseResult
from tasks.params import checked
from tasks.sfm import SfM, SparseModel, read_georef

BUILDING, WINDOW, DOOR = CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]
VEGETATION, GROUND, OBSTACLE = CLASS_ID["vegetation"], CLASS_ID["ground"], CLASS_ID["obstacle"]
FACADE_CLASSES = (BUILDING, WINDOW, DOOR)
OPENING_CLASSES = (WINDOW, DOOR)
# An opening's raster is closed across gaps this many cells high (a door's transom bar, a window's)
# and one cell wide, so that one door or window is one region, not a stack of them.
OPENING_GAP_CELLS = 7
HYPOTHESES_AT_ONCE = 50  # RANSAC's hypotheses scored together: (sample points, 50) temporaries
# geometry_rule per point: which correction changed its label (0: none).
KEPT, FREE_STANDING, REVEAL, OPENING, ON_GROUND = range(5)
RULE_NAMES = {FREE_STANDING: "free_standing", REVEAL: "reveal", OPENING: "opening", ON_GROUND: "ground"}
# LabelDiffusion's columns that the final table carries on beside the corrected labels.
DIFFUSED_COLUMNS = ("votes", "agreement", "ambiguous", "margin", "entropy", "label_fused", "ambiguous_fused",
                    "label_votes", "ambiguous_votes")


@dataclass(frozen=True)
class GeometryParams:
    """Lengths in point spacings (module docstring). wall_band: a point this close to a wall's
    plane lies on it (RANSAC's inlier band); level_normal: a normal with |cos| to up below this
    is level (the point is on a vertical surface); facing_cos: a normal with |cos| to the wall's
    above this faces the wall; min_wall_share: a wall holds at least this share of the level
    points; wall_building_share: and at least this share of its inliers are labelled building;
    wall_alignment: and their normals' median |cos| to its normal is at least this (a curved
    surface, a bush, has a tangent plane too, but its normals turn across it);
    hypotheses, sample_points, max_walls: RANSAC's; sure_margin: a point whose fused margin is at
    least this is sure (it describes the survey's openings); min_opening_points: sure points a
    class needs on a wall to describe its openings; depth_peak_share: their depth range is the
    histogram's peak and the bins beside it with at least this share of its points;
    component_cells: voxel edge of the free-standing groups; opening_cells:
    raster cell of the openings on the wall; door_reach: an opening may be a door where its
    bottom lies lower above the ground than this share of its top's height; vegetation_odds:
    (FREE_STANDING) how much more vegetation than obstacle a group's views must say; front_reach:
    how far in front of a wall its own relief reaches (a point farther out is measured from a
    smaller wall nearer to it, where one holds it); enabled:
    False keeps every label.
    """
    enabled: bool = True
    wall_band: float = 3.0
    level_normal: float = 0.3
    facing_cos: float = 0.8
    min_wall_share: float = 0.03
    wall_building_share: float = 0.5
    wall_alignment: float = 0.97
    hypotheses: int = 400
    sample_points: int = 60_000
    max_walls: int = 12
    sure_margin: float = 0.2
    min_opening_points: int = 200
    depth_peak_share: float = 0.05
    component_cells: float = 4.0
    opening_cells: float = 3.0
    door_reach: float = 0.3
    front_reach: float = 60.0
    vegetation_odds: float = 3.0


@dataclass
class Wall:
    """A vertical plane: unit `normal` pointing away from the cameras (into the building),
    `centre` on it, `axis` (level, along the wall) and the rectangle [along_range] x
    [up_range] of its inliers in (axis, up) coordinates; `sigma`, the inliers' robust spread;
    `alignment`, the median |cos| between their normals and the wall's."""
    normal: np.ndarray
    centre: np.ndarray
    axis: np.ndarray
    along_range: tuple[float, float]
    up_range: tuple[float, float]
    sigma: float
    inliers: int
    building_share: float
    alignment: float

    def summary(self, unit: float) -> dict:
        return {"normal": [round(float(v), 4) for v in self.normal], "inliers": self.inliers,
                "building_share": round(self.building_share, 3), "alignment": round(self.alignment, 4),
                "sigma": float(self.sigma / unit),
                "width": float((self.along_range[1] - self.along_range[0]) / unit),
                "height": float((self.up_range[1] - self.up_range[0]) / unit)}


@dataclass
class FacadeStructure:
    """Per point: `wall` (index into `walls`, -1 where no wall's rectangle holds it), `offset`
    behind that wall, `facing`, `height` above the ground (NaN without ground), `verticality`; and
    `up`, `ground` ((a, b, c): up.x = a + b e1.x + c e2.x, None without ground points), `unit`
    (model units per reported length: a metre or a spacing), `spacing` (model units)."""
    walls: list[Wall]
    wall: np.ndarray
    offset: np.ndarray
    facing: np.ndarray
    height: np.ndarray
    verticality: np.ndarray
    up: np.ndarray
    spacing: float
    unit: float
    metric: bool
    ground: np.ndarray | None = None

    def columns(self) -> dict:
        """The per-point table's geometry columns, lengths in the reported unit."""
        return {"wall": self.wall.astype(np.int16), "offset": (self.offset / self.unit).astype(np.float32),
                "height": (self.height / self.unit).astype(np.float32), "facing": self.facing.astype(np.float32),
                "verticality": self.verticality.astype(np.float32)}


def point_spacing(xyz: np.ndarray, rng: np.random.Generator, sample: int = 20_000) -> float:
    """The cloud's median nearest-neighbour distance (over a sample of its points)."""
    if len(xyz) < 2:
        return 0.0
    probe = xyz[rng.choice(len(xyz), min(sample, len(xyz)), replace=False)]
    distance, _ = neighbour_search(xyz)(probe, 2)
    return float(np.median(distance[:, 1]))


def _level(vectors: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Vectors with their component along up removed, normalised (rows)."""
    flat = vectors - np.outer(vectors @ up, up) if vectors.ndim == 2 else vectors - (vectors @ up) * up
    return flat / np.linalg.norm(flat, axis=-1, keepdims=True)


def _level_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to up and to each other."""
    first = _level(np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0]), up)
    return first, np.cross(up, first)


def find_walls(xyz: np.ndarray, normals: np.ndarray, labels: np.ndarray, up: np.ndarray, camera_centres: np.ndarray,
               band: float, params: GeometryParams, rng: np.random.Generator) -> list[Wall]:
    """Vertical planes by RANSAC over a sample of the level-normal points (module docstring):
    each hypothesis is the vertical plane through a sampled point across its levelled normal,
    scored by the points within `band` whose normals agree; the best is refitted to its inliers,
    the points within band of it leave the sample, and so on while a plane holds min_wall_share."""
    level = np.flatnonzero(np.abs(normals @ up) < params.level_normal)
    if len(level) < 3:
        return []
    sample = rng.choice(level, min(len(level), params.sample_points), replace=False)
    points, point_normals = xyz[sample], normals[sample]
    alive = np.ones(len(sample), bool)
    need = params.min_wall_share * len(sample)
    walls = []
    for _ in range(params.max_walls):
        candidates = np.flatnonzero(alive)
        if len(candidates) < need:
            break
        seeds = rng.choice(candidates, params.hypotheses)
        hypothesis = _level(point_normals[seeds], up)                        # (H, 3)
        offset = np.einsum("ij,ij->i", hypothesis, points[seeds])
        inside, aligned = points[candidates], point_normals[candidates]
        counts = np.concatenate([_support(inside, aligned, hypothesis[start:start + HYPOTHESES_AT_ONCE],
                                          offset[start:start + HYPOTHESES_AT_ONCE], band).sum(axis=0)
                                 for start in range(0, len(seeds), HYPOTHESES_AT_ONCE)])
        best = int(np.argmax(counts))
        if counts[best] < need:
            break
        chosen = _support(inside, aligned, hypothesis[best:best + 1], offset[best:best + 1], band)[:, 0]
        wall = _fit_wall(inside[chosen], up, camera_centres)
        alive &= np.abs((points - wall[0]) @ wall[1]) >= band
        inliers = np.abs((xyz - wall[0]) @ wall[1]) < band
        inliers &= np.abs(normals @ wall[1]) > params.facing_cos
        along, height = (xyz[inliers] - wall[0]) @ wall[2], xyz[inliers] @ up
        labelled = labels[inliers]
        share = float(np.mean(labelled[labelled != UNLABELED] == BUILDING)) if (labelled != UNLABELED).any() else 0.0
        residual = (xyz[inliers] - wall[0]) @ wall[1]
        walls.append(Wall(wall[1], wall[0], wall[2], tuple(np.percentile(along, (0.5, 99.5))),
                          tuple(np.percentile(height, (0.5, 99.5))),
                          float(1.4826 * np.median(np.abs(residual - np.median(residual)))), int(inliers.sum()), share,
                          float(np.median(np.abs(normals[inliers] @ wall[1])))))
    return [wall for wall in walls
            if wall.building_share >= params.wall_building_share and wall.alignment >= params.wall_alignment]


def _support(points: np.ndarray, normals: np.ndarray, planes: np.ndarray, offsets: np.ndarray, band: float
             ) -> np.ndarray:
    """(points, planes) bool: the point lies within band of the plane n.x = offset, its normal
    within 25 degrees of the plane's."""
    return (np.abs(points @ planes.T - offsets) < band) & (np.abs(normals @ planes.T) > 0.9)


def _fit_wall(points: np.ndarray, up: np.ndarray, camera_centres: np.ndarray):
    """(centre, normal, axis) of the vertical plane through points (least squares across it)."""
    centre = points.mean(axis=0)
    axis_a, axis_b = _level_axes(up)
    flat = np.stack([(points - centre) @ axis_a, (points - centre) @ axis_b], axis=1)
    _, vectors = np.linalg.eigh(flat.T @ flat)
    normal = vectors[0, 0] * axis_a + vectors[1, 0] * axis_b                # least spread: across the wall
    normal /= np.linalg.norm(normal)
    residual = (points - centre) @ normal
    centre = centre + np.median(residual) * normal
    if np.median((camera_centres - centre) @ normal) > 0:                    # cameras in front: offset < 0
        normal = -normal
    return centre, normal, np.cross(up, normal)


def fit_ground(xyz: np.ndarray, normals: np.ndarray, labels: np.ndarray, up: np.ndarray,
               params: GeometryParams) -> np.ndarray | None:
    """(a, b, c) of the ground plane up.x = a + b e1.x + c e2.x (e1, e2 level axes), fitted to
    the points labelled ground whose normals point up, twice with the farthest quarter dropped;
    None where fewer than 100 such points."""
    chosen = (labels == GROUND) & (np.abs(normals @ up) > 1 - params.level_normal)
    if chosen.sum() < 100:
        return None
    e1, e2 = _level_axes(up)
    points = xyz[chosen]
    design = np.stack([np.ones(len(points)), points @ e1, points @ e2], axis=1)
    target = points @ up
    keep = np.ones(len(points), bool)
    for _ in range(3):
        coefficients, *_ = np.linalg.lstsq(design[keep], target[keep], rcond=None)
        residual = np.abs(design @ coefficients - target)
        keep = residual <= np.percentile(residual, 75)
    return np.concatenate([coefficients, e1, e2])


def facade_structure(xyz: np.ndarray, normals: np.ndarray, labels: np.ndarray, cameras: CameraSet,
                     params: GeometryParams = GeometryParams(), up: np.ndarray | None = None,
                     metric: bool = False, seed: int = 0) -> FacadeStructure:
    """Walls, ground and the per-point cues of a labelled cloud (module docstring, step 1); `up`
    and `metric` as the survey's frame gives them (None: the cameras' up)."""
    rng = np.random.default_rng(seed)
    xyz = np.asarray(xyz, np.float64)
    normals = np.asarray(normals, np.float64)
    up = model_up(cameras) if up is None else np.asarray(up, np.float64) / np.linalg.norm(up)
    spacing = point_spacing(xyz, rng)
    n = len(xyz)
    wall_of = np.full(n, -1, np.int64)
    offset, facing = np.full(n, np.nan), np.full(n, np.nan)
    walls = find_walls(xyz, normals, labels, up, cameras.centers, params.wall_band * spacing, params, rng) \
        if spacing > 0 else []
    # A point belongs to the wall with the most inliers whose rectangle (grown by a tenth) holds
    # it, unless a smaller wall that holds it is nearer and either turned away from the bigger one
    # (a corner's other wall) or the point stands farther in front of the bigger one than a
    # facade's relief reaches (a wing standing forward of the main front); what lies behind a
    # wall stays with the bigger wall parallel to it (a portal's door behind its steps).
    reach = params.front_reach * spacing
    for index in np.argsort([-wall.inliers for wall in walls], kind="stable"):
        wall = walls[index]
        along, height = (xyz - wall.centre) @ wall.axis, xyz @ up
        grow_along = 0.1 * (wall.along_range[1] - wall.along_range[0])
        grow_up = 0.1 * (wall.up_range[1] - wall.up_range[0])
        distance = (xyz - wall.centre) @ wall.normal
        turned = np.array([abs(float(other.normal @ wall.normal)) < np.cos(np.radians(10)) for other in walls] + [True])
        free = (wall_of < 0) | (((offset < -reach) | turned[wall_of]) & (np.abs(distance) < np.abs(offset)))
        inside = (free & (along >= wall.along_range[0] - grow_along) & (along <= wall.along_range[1] + grow_along)
                  & (height >= wall.up_range[0] - grow_up) & (height <= wall.up_range[1] + grow_up))
        wall_of[inside] = index
        offset[inside] = distance[inside]
        facing[inside] = np.abs(normals[inside] @ wall.normal)
    ground = fit_ground(xyz, normals, labels, up, params)
    height = (xyz @ up - (ground[0] + xyz @ ground[3:6] * ground[1] + xyz @ ground[6:9] * ground[2])
              if ground is not None else np.full(n, np.nan))
    return FacadeStructure(walls, wall_of, offset, facing, height, np.abs(normals @ up), up, spacing,
                           1.0 if metric else spacing, metric, ground)


@dataclass
class Corrected:
    """The corrected labels, which rule changed each (`geometry_rule`), and the survey's figures."""
    labels: np.ndarray
    rule: np.ndarray
    stats: dict = field(default_factory=dict)


def opening_depths(structure: FacadeStructure, labels: np.ndarray, margin: np.ndarray, params: GeometryParams
                   ) -> dict[tuple[int, int], tuple[float, float]]:
    """Per (wall, class) of window and door: the depth range (model units) of the class's sure
    points that face the wall and lie behind it, where enough of them do, their peak is set back
    more than twice the wall band (openings flush with the wall say nothing geometry can use) and
    their range starts behind the band.
    The range is the histogram's peak (bins of a spacing) and the bins on either side of it that
    hold at least `depth_peak_share` of the peak's points: a segmenter that draws windows too
    large, and is sure of it, puts points of the wall's noisy edge among them, which percentiles
    would take for the openings' depth."""
    band = params.wall_band * structure.spacing
    sure = margin >= params.sure_margin
    depths = {}
    for index in range(len(structure.walls)):
        on_wall = (structure.wall == index) & sure & (structure.facing > params.facing_cos) & (structure.offset > band)
        for cls in OPENING_CLASSES:
            offsets = structure.offset[on_wall & (labels == cls)]
            if len(offsets) < params.min_opening_points:
                continue
            edges = np.arange(band, offsets.max() + 2 * structure.spacing, structure.spacing)
            counts, _ = np.histogram(offsets, edges)
            peak = int(np.argmax(counts))
            full = counts >= params.depth_peak_share * counts[peak]
            low = peak - int(np.argmin(full[peak::-1])) + 1 if not full[:peak + 1].all() else 0
            high = peak + int(np.argmin(full[peak:])) - 1 if not full[peak:].all() else len(counts) - 1
            if edges[peak] > 2 * band and edges[low] > band:
                depths[(index, cls)] = (float(edges[low]), float(edges[high + 1]))
    return depths


def voxel_components(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Connected-component id per point of the occupied voxels (edge `cell`, 26-neighbourhood)."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor((xyz - xyz.min(axis=0)) / cell).astype(np.int64)
    span = keys.max(axis=0) + 3
    codes = ((keys[:, 0] + 1) * span[1] + keys[:, 1] + 1) * span[2] + keys[:, 2] + 1
    voxels, voxel_of = np.unique(codes, return_inverse=True)
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if (dx, dy, dz) <= (0, 0, 0):
                    continue
                neighbour = voxels + (dx * span[1] + dy) * span[2] + dz
                at = np.minimum(np.searchsorted(voxels, neighbour), len(voxels) - 1)
                hit = np.flatnonzero(voxels[at] == neighbour)
                rows.append(hit)
                cols.append(at[hit])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = scipy.sparse.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(len(voxels),) * 2)
    _, component = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return component[voxel_of.reshape(-1)]


def correct_labels(labels: np.ndarray, probabilities: np.ndarray, margin: np.ndarray, structure: FacadeStructure,
                   xyz: np.ndarray, params: GeometryParams = GeometryParams()) -> Corrected:
    """The labels corrected by the facade's geometry (module docstring, steps 2 and 3)."""
    labels = np.asarray(labels, np.uint8).copy()
    rule = np.zeros(len(labels), np.uint8)
    stats = {"walls": len(structure.walls), "changed": {name: 0 for name in RULE_NAMES.values()}}
    if not params.enabled or not structure.walls:
        return Corrected(labels, rule, stats)
    band = params.wall_band * structure.spacing
    depths = opening_depths(structure, labels, margin, params)
    stats["opening_depths"] = {f"wall {index} {CLASS_NAMES[cls]}":
                               [float(low / structure.unit), float(high / structure.unit)]
                               for (index, cls), (low, high) in depths.items()}
    _free_standing(labels, rule, probabilities, structure, xyz, band, params, stats)
    region_of = opening_regions(labels, structure, xyz, depths, params)
    _reveals(labels, rule, structure, depths, region_of)
    _openings(labels, rule, probabilities, structure, region_of, params)
    _ground(labels, rule, structure, band, params)
    for code, name in RULE_NAMES.items():
        stats["changed"][name] = int(np.sum(rule == code))
    return Corrected(labels, rule, stats)


def _free_standing(labels, rule, probabilities, structure: FacadeStructure, xyz, band: float,
                   params: GeometryParams, stats: dict) -> None:
    """FREE_STANDING (module docstring): facade-labelled groups off every wall, in front of it
    beyond the facade's relief (the 0.5th percentile offset of the groups that touch a wall)."""
    facade = np.flatnonzero(np.isin(labels, FACADE_CLASSES))
    if len(facade) == 0:
        return
    component = voxel_components(xyz[facade], params.component_cells * structure.spacing)
    offset = structure.offset[facade]
    on_wall = np.abs(offset) < band  # NaN (no wall) is False
    touches = np.bincount(component, weights=on_wall) > 0
    attached = touches[component] & np.isfinite(offset)
    if not attached.any():
        return
    relief = float(np.percentile(offset[attached], 0.5))
    stats["relief_front"] = float(relief / structure.unit)
    # each group's median offset (of its points that a wall's rectangle holds): sorted by group, then offset
    known = np.isfinite(offset)
    order = np.lexsort((offset[known], component[known]))
    groups = component[known][order]
    starts = np.searchsorted(groups, np.arange(len(touches)))
    sizes = np.bincount(groups, minlength=len(touches))
    median_offset = np.full(len(touches), np.nan)
    has = sizes > 0
    median_offset[has] = offset[known][order][starts[has] + sizes[has] // 2]
    free = ~touches & (median_offset < relief - band)
    chosen = np.flatnonzero(free[component])
    if len(chosen) == 0:
        return
    # One class per group (a pole is one thing): obstacle, unless the group's summed vegetation
    # probability is vegetation_odds times its obstacle's; its points on the ground, level and
    # within the band, are ground.
    group = component[chosen]
    chosen_points = facade[chosen]
    summed = [np.bincount(group, weights=probabilities[chosen_points, cls], minlength=len(touches))
              for cls in (OBSTACLE, VEGETATION)]
    labels[chosen_points] = np.where(summed[1] > params.vegetation_odds * summed[0], VEGETATION, OBSTACLE)[group]
    labels[chosen_points[on_ground(structure, band, params)[chosen_points]]] = GROUND
    rule[chosen_points] = FREE_STANDING


def opening_regions(labels: np.ndarray, structure: FacadeStructure, xyz: np.ndarray, depths: dict,
                    params: GeometryParams) -> np.ndarray:
    """Per point, the opening it lies in on its wall (0: none; ids distinct across walls): the
    points facing a wall at its openings' depth (within the wall band of its range) that are
    labelled window or door, rasterised on the wall (cells of `opening_cells` spacings, closed
    across `OPENING_GAP_CELLS` up and one across) and grouped into connected regions; then every
    facing window or door point set back behind the wall (by twice the band) whose cell a region
    covers, whatever its depth (a door leaf's noisy depth, a window's frame)."""
    cell = params.opening_cells * structure.spacing
    band = params.wall_band * structure.spacing
    region_of = np.zeros(len(labels), np.int64)
    first = 1
    for index, wall in enumerate(structure.walls):
        ranges = [depths[(index, cls)] for cls in OPENING_CLASSES if (index, cls) in depths]
        if not ranges:
            continue
        low, high = min(r[0] for r in ranges) - band, max(r[1] for r in ranges) + band
        candidates = np.flatnonzero((structure.wall == index) & (structure.facing > params.facing_cos)
                                    & (structure.offset > 2 * band) & np.isin(labels, OPENING_CLASSES))
        at_depth = (structure.offset[candidates] >= low) & (structure.offset[candidates] <= high)
        if not at_depth.any():
            continue
        along = (xyz[candidates] - wall.centre) @ wall.axis
        upward = xyz[candidates] @ structure.up
        col = np.floor((along - along.min()) / cell).astype(np.int64)
        row = np.floor((upward.max() - upward) / cell).astype(np.int64)
        raster = np.zeros((row.max() + 1, col.max() + 1), np.uint8)
        raster[row[at_depth], col[at_depth]] = 1
        raster = cv2.morphologyEx(raster, cv2.MORPH_CLOSE, np.ones((OPENING_GAP_CELLS, 3), np.uint8))
        count, regions = cv2.connectedComponents(raster, connectivity=8)
        region = regions[row, col]
        region_of[candidates[region > 0]] = region[region > 0] + first - 1
        first += count - 1
    return region_of


def _reveals(labels, rule, structure: FacadeStructure, depths: dict, region_of: np.ndarray) -> None:
    """REVEAL (module docstring): a window or door point of a wall, shallower than that class's
    openings there and in none of them, is building."""
    for (index, cls), (low, _) in depths.items():
        chosen = (structure.wall == index) & (labels == cls) & (structure.offset < low) & (region_of == 0)
        labels[chosen] = BUILDING
        rule[chosen] = REVEAL


def _openings(labels, rule, probabilities, structure: FacadeStructure, region_of: np.ndarray,
              params: GeometryParams) -> None:
    """OPENING (module docstring): each opening's points (`opening_regions`) take one class."""
    chosen = np.flatnonzero(region_of)
    if len(chosen) == 0:
        return
    region, count = region_of[chosen], int(region_of.max()) + 1
    votes = [np.bincount(region, weights=probabilities[chosen, cls], minlength=count) for cls in OPENING_CLASSES]
    door = votes[1] > votes[0]
    if structure.ground is not None:
        height = structure.height[chosen]
        bottom, top = np.full(count, np.inf), np.full(count, -np.inf)
        np.minimum.at(bottom, region, height)
        np.maximum.at(top, region, height)
        door &= bottom <= params.door_reach * top
    new = np.where(door, DOOR, WINDOW)[region]
    change = labels[chosen] != new
    labels[chosen[change]] = new[change]
    rule[chosen[change]] = OPENING


def on_ground(structure: FacadeStructure, band: float, params: GeometryParams) -> np.ndarray:
    """Per point: on the ground, within the band of its plane and facing up (False where no
    ground was found)."""
    with np.errstate(invalid="ignore"):  # height is NaN without ground
        return (np.abs(structure.height) < band) & (structure.verticality > 1 - params.level_normal)


def _ground(labels, rule, structure: FacadeStructure, band: float, params: GeometryParams) -> None:
    """ON_GROUND (module docstring): a facade point on the ground, not on a wall, is ground."""
    with np.errstate(invalid="ignore"):  # offset is NaN off every wall
        off_wall = ~(structure.offset >= -band)
    chosen = on_ground(structure, band, params) & off_wall & np.isin(labels, FACADE_CLASSES)
    labels[chosen] = GROUND
    rule[chosen] = ON_GROUND


# --- the Luigi task -------------------------------------------------------------------------

def refine_with_geometry(xyz: np.ndarray, normals: np.ndarray | None, labels: np.ndarray, margin: np.ndarray,
                         probabilities: np.ndarray, cameras: CameraSet, georef: dict | None,
                         params: GeometryParams, progress=None) -> tuple[Corrected, FacadeStructure | None]:
    """LabelGeometry's work on one cloud (the diffused labels and their fused margin): the
    structure and the corrected labels (the labels as they are where the cloud has no normals or
    geometry is off); `progress(done, 2, message)` after each."""
    if normals is None or not params.enabled or len(xyz) == 0:
        return Corrected(labels.copy(), np.zeros(len(labels), np.uint8), {"walls": 0}), None
    up = np.array([0.0, 0.0, 1.0]) if georef else None  # a georeferenced frame is the CRS's: z is up
    structure = facade_structure(xyz, normals, labels, cameras, params, up=up, metric=georef is not None)
    if progress:
        progress(1, 2, f"{len(structure.walls)} walls")
    corrected = correct_labels(labels, probabilities, margin, structure, xyz, params)
    if progress:
        progress(2, 2, "labels corrected")
    return corrected, structure


@inherits(LabelDiffusion)
class LabelGeometry(Stage):
    """The diffused dense labels corrected by the facade's geometry (module docstring): the final
    labelled dense cloud, as PLY, table (with the labels before geometry and the per-point cues)
    and LAS.

    The LAZ written beside the LAS where a LAZ backend is installed is not published, since every
    published artefact must exist."""
    stage = "geometry"
    libraries = RESULT_LIBRARIES + ("scipy", "laspy", "lazrs")  # the components, the LAS, whether a LAZ is written
    publishes = labeled_cloud_publishes("dense", las=True)
    label_geometry = checked(luigi.BoolParameter, "label_geometry", GeometryParams.enabled, example="false",
                             parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                             description="correct the dense labels by the walls, openings and ground of the cloud "
                                         "(false: the diffused labels are final)")

    def requires(self):
        return {"mvs": self.clone(MVS), "transfer": self.clone(LabelTransfer), "diffusion": self.clone(LabelDiffusion),
                "sfm": self.clone(SfM)}

    def settings(self) -> GeometryParams:
        return GeometryParams(enabled=self.label_geometry)

    def build(self, out_dir: Path) -> dict:
        dense = read_ply(DenseResult(self.input_dir("mvs")).ply_path)
        diffused = LabelledClouds(self.input_dir("diffusion")).columns("dense", ("label",) + DIFFUSED_COLUMNS)
        georef = read_georef(self.input_dir("sfm"))
        xyz = ply_xyz(dense)
        with self.step("steps: walls, then labels") as progress:
            corrected, structure = refine_with_geometry(
                xyz, ply_normals(dense), diffused["label"], diffused["margin"],
                LabelledClouds(self.input_dir("transfer")).probabilities("dense"),
                SparseModel(self.input_dir("sfm")).cameras, georef, self.settings(), progress)
        columns = {"label": corrected.labels, **{name: diffused[name] for name in DIFFUSED_COLUMNS},
                   "label_diffused": diffused["label"], "geometry_rule": corrected.rule,
                   **(structure.columns() if structure else {})}
        columns["ambiguous"] = columns["ambiguous"] & (corrected.rule == KEPT)
        write_result(out_dir, "dense", xyz, ply_rgb(dense), columns, las=True, georef=georef)
        stats = corrected.stats
        if structure is not None:
            stats.update({"unit": "m" if structure.metric else "spacing", "spacing": structure.spacing,
                          "walls_found": [wall.summary(structure.unit) for wall in structure.walls],
                          "ground": structure.ground is not None})
        changed = int(np.sum(corrected.rule != KEPT))
        log.info("%s: %d walls, %d of %d points relabelled (%s)", self.stage, stats.get("walls", 0), changed, len(xyz),
                 ", ".join(f"{name} {count}" for name, count in stats.get("changed", {}).items()))
        return {"dense": {**summary(corrected.labels, columns["ambiguous"]), "changed_pct":
                          100 * changed / len(xyz) if len(xyz) else 0.0}, "geometry": stats}


def recess_table(clouds: LabelledClouds) -> dict:
    """Per facade class of a LabelGeometry folder's final labels: the points on a wall and how far
    behind it they lie (median, 10th and 90th percentile, in the folder's unit): the recess of
    windows and doors that the corrections rest on, for any reader to check; {} where geometry
    was off or the cloud had no normals (no cues were written)."""
    if "unit" not in geometry_summary(clouds):
        return {}
    labels, wall, offset = (clouds.column("dense", name) for name in ("label", "wall", "offset"))
    table = {}
    for cls in FACADE_CLASSES:
        on_wall = (labels == cls) & (wall >= 0)
        values = offset[on_wall]
        table[CLASS_NAMES[cls]] = {"points": int(on_wall.sum()), **(
            dict(zip(("offset_p10", "offset_median", "offset_p90"), map(float, np.percentile(values, (10, 50, 90)))))
            if len(values) else {"offset_p10": None, "offset_median": None, "offset_p90": None})}
    return table


def offset_colours(clouds: LabelledClouds) -> tuple[np.ndarray, np.ndarray]:
    """Per point of a LabelGeometry folder: RGB of its offset behind its wall (blue in front,
    white on the wall, red behind, full at the deepest opening's depth or the 95th percentile of
    |offset|; grey off every wall), and RGB of its wall (a colour per wall, grey off them)."""
    wall, offset = clouds.column("dense", "wall"), clouds.column("dense", "offset")
    on_wall = wall >= 0
    depths = geometry_summary(clouds).get("opening_depths") or {}
    reach = max([high for _, high in depths.values()], default=0.0) or (
        float(np.percentile(np.abs(offset[on_wall]), 95)) if on_wall.any() else 1.0)
    t = np.clip(np.nan_to_num(offset) / (reach or 1.0), -1, 1)[:, None]
    white, blue, red = np.array([245.0, 245, 245]), np.array([40.0, 90, 220]), np.array([215.0, 40, 40])
    by_offset = np.where(t < 0, white + (blue - white) * -t, white + (red - white) * t)
    grey = np.array([110, 110, 110], np.uint8)
    by_offset = np.where(on_wall[:, None], by_offset, grey).astype(np.uint8)
    palette = np.array([[230, 159, 0], [86, 180, 233], [0, 158, 115], [240, 228, 66], [0, 114, 178],
                        [213, 94, 0], [204, 121, 167], [255, 255, 255]], np.uint8)
    by_wall = np.where(on_wall[:, None], palette[np.maximum(wall, 0) % len(palette)], grey)
    return by_offset, by_wall


def geometry_summary(clouds: LabelledClouds) -> dict:
    """The `geometry` block of a LabelGeometry folder's stage.json."""
    return stage_record(clouds.dir)["summary"].get("geometry") or {}
