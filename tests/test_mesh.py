"""LabeledMesh's core on a wall with exact answers: the surface where the points are and nowhere
else, vertex and face labels from the points' votes, labels rendered back into a camera."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from data.cameras import CameraSet
from data.classes import CLASS_ID
from data.ply import read_mesh_ply, write_mesh_ply
from tasks.mesh import MeshParams, labelled_mesh, render_labels

BUILDING, WINDOW = CLASS_ID["building"], CLASS_ID["window"]


def wall(n=40_000, seed=0):
    """A 4 m x 3 m wall at z = 5 facing -z: building where x < 0, window where x >= 0."""
    rng = np.random.default_rng(seed)
    xyz = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), np.full(n, 5.0)], axis=1)
    normals = np.tile([0.0, 0, -1], (n, 1))
    labels = np.where(xyz[:, 0] < 0, BUILDING, WINDOW).astype(np.uint8)
    rgb = np.full((n, 3), 128, np.uint8)
    return xyz, rgb, normals, labels


def camera(width=80, height=60, focal=60.0) -> CameraSet:
    K = np.array([[[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]]])
    return CameraSet(["front"], K, np.zeros((1, 5)), np.hstack([np.eye(3), np.zeros((3, 1))])[None],
                     np.array([width]), np.array([height]))


def test_the_mesh_covers_the_wall_and_its_faces_carry_the_points_labels():
    xyz, rgb, normals, labels = wall()
    mesh = labelled_mesh(xyz, rgb, normals, labels, np.ones(len(xyz), np.float32), MeshParams(depth=7))
    assert mesh.stats["trimmed_vertices"] > 0, "Poisson closes the surface; the invented part is trimmed"
    # every vertex lies on the wall, within a Poisson cell; and the wall is covered up to its edges
    cell = mesh.stats["poisson_cell"]
    assert np.all(np.abs(mesh.vertices[:, 2] - 5.0) < 2 * cell)
    assert mesh.vertices[:, 0].min() < -1.9 and mesh.vertices[:, 0].max() > 1.9
    centroids = mesh.vertices[mesh.triangles].mean(axis=1)
    away = np.abs(centroids[:, 0]) > 3 * cell                     # faces clear of the class border
    expected = np.where(centroids[:, 0] < 0, BUILDING, WINDOW)
    assert np.array_equal(mesh.face_labels[away], expected[away])
    assert np.array_equal(mesh.vertex_labels[np.abs(mesh.vertices[:, 0]) > 3 * cell],
                          np.where(mesh.vertices[:, 0] < 0, BUILDING, WINDOW)[np.abs(mesh.vertices[:, 0]) > 3 * cell])


def test_a_face_follows_its_vertices_weights_not_just_their_labels():
    xyz, rgb, normals, labels = wall()
    agreement = np.where(labels == BUILDING, 1.0, 0.05).astype(np.float32)  # window points barely sure
    weighted = labelled_mesh(xyz, rgb, normals, labels, agreement, MeshParams(depth=7))
    plain = labelled_mesh(xyz, rgb, normals, labels, np.ones(len(xyz), np.float32), MeshParams(depth=7))
    border = lambda m: np.abs(m.vertices[m.triangles].mean(axis=1)[:, 0]) < 2 * m.stats["poisson_cell"]
    share = lambda m: np.mean(m.face_labels[border(m)] == BUILDING)
    assert share(weighted) > share(plain) + 0.2, "sure building votes win the faces on the border"


def test_labels_rendered_back_follow_the_mesh_and_leave_the_rest_unlabelled(tmp_path):
    xyz, rgb, normals, labels = wall()
    mesh = labelled_mesh(xyz, rgb, normals, labels, np.ones(len(xyz), np.float32), MeshParams(depth=7))
    seen = render_labels(mesh.vertices, mesh.triangles, mesh.face_labels, camera(), 0)
    # the wall spans x in [-2, 2] at z = 5: columns 40 -/+ 24, rows 30 -/+ 18
    assert seen.shape == (60, 80)
    assert np.all(seen[25:35, 20:36] == BUILDING) and np.all(seen[25:35, 44:60] == WINDOW)
    assert np.all(seen[:, :14] == 0) and np.all(seen[:10] == 0), "no surface there"
    # the file: the contract's properties, readable by Open3D, the same faces read back
    path = tmp_path / "mesh.ply"
    write_mesh_ply(path, mesh.vertices, mesh.rgb, mesh.vertex_labels, mesh.triangles, mesh.face_labels)
    vertices, triangles, face_labels = read_mesh_ply(path)
    assert {"x", "y", "z", "red", "green", "blue", "label"} == set(vertices)
    assert np.array_equal(triangles, mesh.triangles) and np.array_equal(face_labels, mesh.face_labels)
    loaded = o3d.io.read_triangle_mesh(str(path))
    assert len(loaded.triangles) == len(mesh.triangles) and len(loaded.vertices) == len(mesh.vertices)
