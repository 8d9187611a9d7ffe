"""LabeledMesh stage, pure core: a labelled triangle mesh of the dense surface, and its labels seen
from every camera.

1. Surface (`labelled_mesh`): Open3D's screened Poisson reconstruction of the dense cloud (with
   MVS's normals) at octree depth `depth`, trimmed to where points are: a vertex farther than
   `trim_cells` octree cells from every dense point is surface Poisson invented to close the
   shape (sky, the back of the building), and goes with its faces.
2. Labels, as the Semantic photogrammetry paper puts them on its mesh ("each pixel label is
   projected to the mesh nodes and interpolated to the faces"): each vertex takes the votes of its
   `neighbours` nearest dense points with LabelGeometry's final labels, each weighted by that
   point's agreement (the winner's probability after LabelDiffusion); its label is the class with
   the most weight (a tie leaves it unlabelled, as in LabelTransfer). A face sums its three vertices' votes: the class they give
   together (a vertex's own weights, not just its label, so a face between a sure building vertex
   and two unsure window ones is building).
3. Labels rendered back (`render_labels`): each camera's rays through its pixel centres hit the
   mesh (Open3D's ray casting: the nearest face, a z-buffer by construction); a pixel takes that
   face's label, 0 where no face is hit. The maps agree across views because they come from one
   model.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import luigi
import numpy as np
import open3d as o3d
from luigi.util import inherits

from data.cameras import CameraSet, image_rays
from data.classes import NUM_CLASSES, UNLABELED
from data.io import read_label_map, write_label_map
from data.ply import ply_normals, ply_rgb, ply_xyz, read_mesh_ply, read_ply, write_mesh_ply
from scoring.clouds import neighbour_search
from tasks.base import Stage, log
from tasks.geometry import LabelGeometry
from tasks.label_transfer import LabelledClouds, winning_class
from tasks.mvs import MVS, DenseResult
from tasks.params import between, checked
from tasks.sfm import SfM, SparseModel


@dataclass(frozen=True)
class MeshParams:
    """depth: Poisson octree depth (9: cells of 1/512 of the cloud's extent; 8 halves the time);
    trim_cells: a vertex farther than this many cells from the cloud is removed; neighbours: dense
    points that vote for a vertex's label."""
    depth: int = 9
    trim_cells: float = 1.5
    neighbours: int = 8


MIN_POINTS = 100


@dataclass
class LabelledMesh:
    vertices: np.ndarray        # (V, 3) float64
    rgb: np.ndarray             # (V, 3) uint8
    vertex_labels: np.ndarray   # (V,) uint8
    triangles: np.ndarray       # (F, 3) int64
    face_labels: np.ndarray     # (F,) uint8
    stats: dict


def empty_mesh(reason: str) -> LabelledMesh:
    """No surface (too few points, no normals): an empty mesh, so the run still reports."""
    return LabelledMesh(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8),
                        np.zeros((0, 3), np.int64), np.zeros(0, np.uint8),
                        {"vertices": 0, "faces": 0, "poisson_cell": None, "trimmed_vertices": 0,
                         "labeled_faces_pct": None, "skipped": reason})


def labelled_mesh(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray, labels: np.ndarray,
                  agreement: np.ndarray, params: MeshParams = MeshParams()) -> LabelledMesh:
    """The trimmed Poisson surface of a labelled cloud, its vertices and faces labelled (module
    docstring); an empty mesh, saying why, without normals or with too few points for a surface."""
    if normals is None:
        return empty_mesh("the dense cloud has no normals: Poisson reconstruction needs them")
    if len(xyz) < MIN_POINTS:
        return empty_mesh(f"{len(xyz)} dense points are too few for a surface (at least {MIN_POINTS})")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    cloud.colors = o3d.utility.Vector3dVector(np.asarray(rgb, np.float64) / 255.0)
    # one thread: Poisson's parallel solve sums in an order that depends on timing, and a rerun
    # must give the same mesh (as SfM's bundle adjustment)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=params.depth, n_threads=1)
    vertices = np.asarray(mesh.vertices)
    extent = float(np.max(np.ptp(np.asarray(xyz), axis=0)))
    cell = extent / 2 ** params.depth
    search = neighbour_search(xyz)
    invented = search(vertices, 1)[0][:, 0] > params.trim_cells * cell
    mesh.remove_vertices_by_mask(invented)
    mesh.remove_unreferenced_vertices()
    vertices = np.asarray(mesh.vertices)
    triangles = np.asarray(mesh.triangles).astype(np.int64)
    colours = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)

    nearest = search(vertices, params.neighbours)[1]
    votes = np.zeros((len(vertices), NUM_CLASSES))
    for column in range(nearest.shape[1]):
        point = nearest[:, column]
        np.add.at(votes, (np.arange(len(vertices)), labels[point].astype(np.int64)), agreement[point])
    votes[:, UNLABELED] = 0
    vertex_labels = winning_class(votes)[0]
    face_labels = winning_class(votes[triangles].sum(axis=1))[0] if len(triangles) else np.zeros(0, np.uint8)
    stats = {"vertices": int(len(vertices)), "faces": int(len(triangles)), "poisson_cell": cell,
             "trimmed_vertices": int(invented.sum()),
             "labeled_faces_pct": 100 * float(np.mean(face_labels != UNLABELED)) if len(face_labels) else None}
    return LabelledMesh(vertices, colours, vertex_labels, triangles, face_labels, stats)


def raycasting_scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    if len(triangles):
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def render_labels(scene: o3d.t.geometry.RaycastingScene, face_labels: np.ndarray, cameras: CameraSet,
                  i: int) -> np.ndarray:
    """Camera i's label map of the mesh in `scene` (`raycasting_scene`): the label of the nearest
    face each pixel's ray hits, 0 where none is hit (pixel centres, COLMAP's convention, through
    the camera's distortion)."""
    height, width = int(cameras.heights[i]), int(cameras.widths[i])
    directions = image_rays(cameras, i, height, width).reshape(-1, 3) @ cameras.R[i]   # camera -> world
    origins = np.broadcast_to(cameras.centers[i], directions.shape)
    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
    missed = hit == o3d.t.geometry.RaycastingScene.INVALID_ID
    labels = np.zeros(len(hit), np.uint8)
    labels[~missed] = face_labels[hit[~missed]]
    return labels.reshape(height, width)


# --- the Luigi task -------------------------------------------------------------------------
MESH_PLY, RENDERED_DIR = "labeled_mesh.ply", "rendered_labels"


class MeshResult:
    """Read access to a LabeledMesh folder: the mesh, and its labels seen from every camera."""

    def __init__(self, mesh_dir: Path):
        self.dir = Path(mesh_dir)

    @property
    def ply_path(self) -> Path:
        return self.dir / MESH_PLY

    def mesh(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """Vertex properties, (F, 3) triangles, face labels."""
        return read_mesh_ply(self.ply_path)

    def rendered_labels(self, name: str) -> np.ndarray | None:
        """Camera `name`'s rendered label map; None for an image SfM did not register."""
        path = self.dir / RENDERED_DIR / f"{name}.png"
        return read_label_map(path) if path.is_file() else None


@inherits(LabelGeometry)
class LabeledMesh(Stage):
    """A triangle mesh of the dense surface, its vertices and faces labelled; its labels rendered
    back into every view."""
    stage = "mesh"
    publishes = {"labeled_mesh_ply": MESH_PLY, "rendered_labels_dir": RENDERED_DIR}
    mesh_depth = checked(luigi.IntParameter, "mesh_depth", MeshParams.depth,
                         between(5, 12, " (each step 4 x the faces and memory: 12 is 4096 x those of 6)"), "9",
                         description="Poisson octree depth of the labelled mesh (one more: 4 x the faces)")

    def requires(self):
        return {"mvs": self.clone(MVS), "geometry": self.clone(LabelGeometry), "sfm": self.clone(SfM)}

    def settings(self) -> MeshParams:
        return MeshParams(depth=self.mesh_depth)

    def build(self, out_dir: Path) -> dict:
        dense = read_ply(DenseResult(self.input_dir("mvs")).ply_path)
        final = LabelledClouds(self.input_dir("geometry"))
        mesh = labelled_mesh(ply_xyz(dense), ply_rgb(dense), ply_normals(dense), final.labels("dense"),
                             final.column("dense", "agreement"), self.settings())
        if "skipped" in mesh.stats:
            log.warning("%s: no mesh: %s", self.stage, mesh.stats["skipped"])
        write_mesh_ply(out_dir / MESH_PLY, mesh.vertices, mesh.rgb, mesh.vertex_labels, mesh.triangles,
                       mesh.face_labels)
        log.info("%s: %d vertices, %d faces (%d invented vertices trimmed)", self.stage, mesh.stats["vertices"],
                 mesh.stats["faces"], mesh.stats["trimmed_vertices"])
        cameras = SparseModel(self.input_dir("sfm")).cameras
        scene = raycasting_scene(mesh.vertices, mesh.triangles)
        with self.step("views rendered") as progress:
            for i, name in enumerate(cameras.names):
                write_label_map(out_dir / RENDERED_DIR / f"{name}.png", render_labels(scene, mesh.face_labels, cameras, i))
                progress(i + 1, len(cameras), name)
        return mesh.stats
