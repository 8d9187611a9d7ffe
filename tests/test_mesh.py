"""LabeledMesh's core on a wall with exact answers: the surface where the points are and nowhere
else, vertex and face labels from the points' votes, labels rendered back into a camera."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from data.cameras import CameraSet
from data.classes import CLASS_ID
from data.ply import read_mesh_ply, write_mesh_ply
from tasks.mesh import MeshParams, labelled_mesh, raycasting_scene, render_labels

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
    seen = render_labels(raycasting_scene(mesh.vertices, mesh.triangles), mesh.face_labels, camera(), 0)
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


def test_rays_leave_a_turned_moved_distorted_camera_through_its_pixel_centres():
    """A hit point of every pixel's ray projects back onto that pixel's centre."""
    xyz, rgb, normals, labels = wall()
    mesh = labelled_mesh(xyz, rgb, normals, labels, np.ones(len(xyz), np.float32), MeshParams(depth=7))
    a = np.radians(12)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    centre = np.array([-0.6, 0.2, 0.3])
    cams = CameraSet(["turned"], camera().K, np.array([[-0.08, 0.01, 0.0, 0.0, 0.0]]),
                     np.hstack([R, (-R @ centre)[:, None]])[None], np.array([80]), np.array([60]))
    scene = raycasting_scene(mesh.vertices, mesh.triangles)
    seen = render_labels(scene, mesh.face_labels, cams, 0)
    assert (seen == BUILDING).sum() > 300 and (seen == WINDOW).sum() > 300
    from data.cameras import image_rays
    directions = image_rays(cams, 0, 60, 80).reshape(-1, 3) @ cams.R[0]
    rays = np.concatenate([np.broadcast_to(cams.centers[0], directions.shape), directions], axis=1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    points = cams.centers[0] + directions[ok] * t[ok, None]
    uv, _ = cams.project(0, points)
    u, v = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], axis=1)[ok], atol=2e-3)


def test_a_tie_between_classes_leaves_the_vertex_and_face_unlabelled():
    from tasks.label_transfer import winning_class
    weights = np.array([[0, 2, 2, 0, 0, 0, 0, 0], [0, 3, 1, 0, 0, 0, 0, 0], [0] * 8], float)
    assert winning_class(weights)[0].tolist() == [0, 1, 0]


def test_too_few_points_give_an_empty_mesh_not_a_failed_run():
    xyz, rgb, normals, labels = wall(n=50)
    mesh = labelled_mesh(xyz, rgb, normals, labels, np.ones(50, np.float32))
    assert mesh.stats["faces"] == 0 and "too few" in mesh.stats["skipped"]
    assert not render_labels(raycasting_scene(mesh.vertices, mesh.triangles), mesh.face_labels, camera(), 0).any()
