"""Data formats: PLY round trip, cameras, dataset folder errors."""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet, Intrinsics, parse_camera_line
from data.classes import CLASS_ID, PALETTE, class_ids, colourise
from data.dataset import Dataset, scaled_size
from data.io import InputError, write_png
from data.ply import ply_xyz, read_ply, write_ply


def test_labelled_ply_round_trip_and_open3d_reads_it(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(100, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(100, 3), dtype=np.uint8)
    labels = rng.integers(0, 8, size=100).astype(np.uint8)
    votes = rng.integers(0, 70000, size=100)
    path = tmp_path / "cloud.ply"
    write_ply(path, xyz, rgb, labels=labels, votes=votes)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    for prop in ("float x", "uchar red", "uchar label", "ushort votes"):
        assert f"property {prop}" in header
    back = read_ply(path)
    np.testing.assert_array_equal(ply_xyz(back), xyz.astype(np.float64))
    np.testing.assert_array_equal(back["label"], labels)
    np.testing.assert_array_equal(back["votes"], np.minimum(votes, 65535))
    import open3d as o3d
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), xyz, atol=1e-6)


def test_camera_line_parsing_and_scaling():
    intr = parse_camera_line("# comment\nPINHOLE 3072 2048 2759.48 2764.16 1520.69 1006.81\n")
    half = intr.scaled(1536, 1024)
    np.testing.assert_allclose(half.K, [[1379.74, 0, 760.345], [0, 1382.08, 503.405], [0, 0, 1]])
    assert parse_camera_line("1 SIMPLE_RADIAL 100 80 90 50 40 0.1").dist[0] == pytest.approx(0.1)
    with pytest.raises(InputError, match="takes 4 params"):
        parse_camera_line("PINHOLE 10 10 1 2 3")
    with pytest.raises(InputError, match="not supported"):
        Intrinsics("FISHEYE", 10, 10, (1.0,))


def test_projection_matches_pinhole_and_distortion():
    K = np.array([[[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]])
    pose = np.concatenate([np.eye(3), [[0], [0], [5]]], axis=1)[None]
    cams = CameraSet(["a"], K, np.zeros((1, 5)), pose, np.array([100]), np.array([80]))
    uv, depth = cams.project(0, np.array([[0.0, 0, 0], [1, 0.5, 0]]))
    np.testing.assert_allclose(uv, [[50, 40], [70, 50]])
    np.testing.assert_allclose(depth, [5, 5])
    np.testing.assert_allclose(cams.centers, [[0, 0, -5]])
    import cv2
    dist = np.array([[0.1, -0.05, 0.001, 0.002, 0.01]])
    cams.dist = dist
    pts = np.array([[1.0, 0.5, 0], [-0.7, 0.3, 1]])
    uv, _ = cams.project(0, pts)
    expected, _ = cv2.projectPoints(pts, np.zeros(3), np.array([0, 0, 5.0]), cams.K_opencv(0), dist[0])
    np.testing.assert_allclose(uv - 0.5, expected[:, 0], atol=1e-9)


def test_class_table():
    assert CLASS_ID["sky"] == 4 and class_ids(["sky", "obstacle"]) == [4, 7]
    with pytest.raises(ValueError, match="valid classes"):
        class_ids(["clouds"])
    assert tuple(PALETTE[CLASS_ID["window"]]) == (0, 255, 0)
    assert colourise(np.array([[9]], dtype=np.uint8))[0, 0].tolist() == [255, 255, 255]


def test_scaled_size_never_upscales():
    assert scaled_size(3072, 2048, 1600) == (1600, 1067)
    assert scaled_size(640, 480, 1600) == (640, 480)


def test_dataset_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        Dataset(tmp_path / "missing").image_paths
    with pytest.raises(InputError, match="no images/ folder"):
        Dataset(tmp_path).image_paths
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="holds no images"):
        Dataset(tmp_path).image_paths
    (tmp_path / "images" / "broken.JPG").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="broken.JPG"):
        Dataset(tmp_path).read_image("broken")
    write_png(tmp_path / "images" / "good.png", np.zeros((20, 30, 3), np.uint8))
    write_png(tmp_path / "labels" / "good.png", np.zeros((10, 10), np.uint8))
    dataset = Dataset(tmp_path)
    assert dataset.image_names == ["broken", "good"]
    with pytest.raises(InputError, match="labels must match the image size"):
        dataset.read_labels("good", (30, 20), (30, 20))
    (tmp_path / "gt" / "sparse").mkdir(parents=True)
    (tmp_path / "gt" / "sparse" / "cameras.txt").write_text("garbage\n")
    with pytest.raises(InputError, match="cannot read the COLMAP model"):
        dataset.gt_cameras()


def _jpeg_with_orientation(image: np.ndarray, orientation: int) -> bytes:
    """A JPEG whose EXIF says how to turn it for display (6: rotate 90 degrees clockwise)."""
    import struct
    import cv2
    ok, buffer = cv2.imencode(".jpg", image)
    tiff = (b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
            + struct.pack("<HHII", 0x0112, 3, 1, orientation) + struct.pack("<I", 0))
    payload = b"Exif\x00\x00" + tiff
    jpeg = buffer.tobytes()
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def test_read_image_honours_exif_orientation_and_downscales(tmp_path):
    image = np.zeros((200, 400, 3), np.uint8)
    image[:, :100] = 255  # a white band on the left, which goes to the top once turned
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "turned.JPG").write_bytes(_jpeg_with_orientation(image, 6))
    rgb, original = Dataset(tmp_path).read_image("turned", max_image_size=100)
    assert original == (200, 400)  # displayed size: portrait
    assert rgb.shape == (100, 50, 3)
    assert rgb[:20].mean() > 200 and rgb[-20:].mean() < 50
