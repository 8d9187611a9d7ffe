"""Features: shapes, dtypes and COLMAP's pixel convention for both SIFTs and ORB."""
import cv2
import numpy as np
import pytest

from data.io import write_png
from tasks.features import (OPENCV_SIFT_CONTRAST, affine_to_keypoints, extract_features, extract_folder, extract_many,
                            opencv_sift_rows)


def _blob_image(h=200, w=300, centre=(100, 60), sigma=4.0):
    """A dark Gaussian blob whose centre is the pixel (row 60, col 100): COLMAP (100.5, 60.5)."""
    yy, xx = np.mgrid[0:h, 0:w]
    blob = np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma ** 2))
    grey = (255 * (1 - blob)).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def _texture(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8), dtype=np.uint8)
    image = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    return np.dstack([image, np.roll(image, 3, axis=1), image])


def test_sift_shapes_and_pixel_convention():
    kp, desc = extract_features(_blob_image(), "sift")
    assert kp.dtype == np.float32 and kp.shape[1] == 4
    assert desc.dtype == np.uint8 and desc.shape == (len(kp), 128)
    assert len(kp) >= 1
    # the blob's centre pixel (col 100, row 60) is at (100.5, 60.5) in COLMAP's convention
    np.testing.assert_allclose(kp[0, :2], [100.5, 60.5], atol=0.05)
    assert kp[0, 2] > 1.0  # scale in pixels
    assert np.all(np.abs(kp[:, 3]) <= np.pi + 1e-5)  # orientation in radians


def test_sift_on_texture_respects_max_features_and_bounds():
    image = _texture()
    kp, desc = extract_features(image, "sift", max_features=100)
    # COLMAP's budget counts detections per scale-space pass, before up to two orientations each:
    # it bounds the rows loosely (here 250 rows for 100), as in pycolmap.extract_features
    assert 0 < len(kp) <= 3 * 100 and desc.shape == (len(kp), 128)
    assert np.all((kp[:, 0] >= 0) & (kp[:, 0] <= image.shape[1]))
    assert np.all((kp[:, 1] >= 0) & (kp[:, 1] <= image.shape[0]))
    more, _ = extract_features(image, "sift", max_features=8192)
    assert len(more) > len(kp)
    # grey and RGB input give the same features for a grey image
    grey = image[:, :, 0]
    kp_grey, _ = extract_features(np.dstack([grey] * 3), "sift")
    kp_grey2, _ = extract_features(grey, "sift")
    np.testing.assert_array_equal(kp_grey, kp_grey2)


def test_orb_shift_and_shapes():
    image = _texture()
    kp, desc = extract_features(image, "orb", max_features=300)
    assert kp.dtype == np.float32 and kp.shape[1] == 4 and 0 < len(kp) <= 300
    assert desc.dtype == np.uint8 and desc.shape == (len(kp), 32)
    orb = cv2.ORB_create(nfeatures=300)
    ref, ref_desc = orb.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    np.testing.assert_allclose(kp[:, :2], np.array([k.pt for k in ref]) + 0.5, atol=1e-4)
    np.testing.assert_array_equal(desc, ref_desc)
    np.testing.assert_allclose(kp[:, 3], np.deg2rad([k.angle for k in ref]), atol=1e-5)


def test_empty_image_and_bad_method():
    kp, desc = extract_features(np.full((64, 64, 3), 128, np.uint8), "sift")
    assert kp.shape == (0, 4) and desc.shape == (0, 128)
    kp, desc = extract_features(np.full((64, 64, 3), 128, np.uint8), "orb")
    assert kp.shape == (0, 4) and desc.shape == (0, 32)
    with pytest.raises(ValueError, match="unknown feature method"):
        extract_features(_texture(), "surf")


def test_extract_many_matches_single_calls():
    images = {"a": _texture(seed=1), "b": _texture(seed=2)}
    out = extract_many(images.__getitem__, ["a", "b"], max_features=200, num_threads=2)
    for name, image in images.items():
        kp, desc = extract_features(image, max_features=200)
        np.testing.assert_array_equal(out[name][0], kp)
        np.testing.assert_array_equal(out[name][1], desc)


def test_extract_folder_equals_per_image_extraction(tmp_path):
    images = {"a": _texture(seed=3), "b": _blob_image()}
    for name, image in images.items():
        write_png(tmp_path / f"{name}.png", image)
    out = extract_folder(tmp_path, ["a.png", "b.png"], max_features=150)
    assert sorted(out) == ["a", "b"]
    for name, image in images.items():
        kp, desc = extract_features(image, max_features=150)
        np.testing.assert_allclose(out[name][0], kp, atol=1e-4)
        np.testing.assert_array_equal(out[name][1], desc)
    orb = extract_folder(tmp_path, ["a.png"], method="orb", max_features=100)
    np.testing.assert_array_equal(orb["a"][1], extract_features(images["a"], "orb", 100)[1])


def test_affine_to_keypoints():
    angle, scale = 0.3, 2.5
    a = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    affine = np.array([[10.5, 20.5, a[0, 0], a[0, 1], a[1, 0], a[1, 1]]])
    np.testing.assert_allclose(affine_to_keypoints(affine), [[10.5, 20.5, scale, angle]], rtol=1e-6)


def test_opencv_sift_pixel_convention_and_root_sift_rows():
    kp, desc = extract_features(_blob_image(), "opencv-sift")
    assert kp.dtype == np.float32 and kp.shape[1] == 4 and desc.dtype == np.uint8 and desc.shape == (len(kp), 128)
    # the precise upscale: the blob's centre pixel at (100.5, 60.5), as COLMAP's SIFT puts it
    nearest = np.argmin(np.hypot(kp[:, 0] - 100.5, kp[:, 1] - 60.5))
    np.testing.assert_allclose(kp[nearest, :2], [100.5, 60.5], atol=0.05)
    assert kp[nearest, 2] > 1.0
    # OpenCV's rows made RootSIFT as COLMAP stores it: unit vectors x 512, as its matcher assumes
    image = _texture()
    kp, desc = extract_features(image, "opencv-sift")
    norms = np.linalg.norm(desc.astype(np.float64), axis=1)
    assert len(kp) > 50 and np.all(np.abs(norms - 512) < 6)
    sift = cv2.SIFT_create(nfeatures=opencv_sift_rows(8192), contrastThreshold=OPENCV_SIFT_CONTRAST,
                           enable_precise_upscale=True)
    ref, ref_desc = sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    np.testing.assert_allclose(kp[:, :2], np.array([k.pt for k in ref]) + 0.5, atol=1e-4)
    root = 512 * np.sqrt(ref_desc / ref_desc.sum(axis=1, keepdims=True))
    assert np.abs(desc - root).max() <= 0.5 + 1e-3


def test_opencv_sift_keeps_its_budget_of_rows():
    image = _texture()
    every, _ = extract_features(image, "opencv-sift", max_features=100000)
    kept, _ = extract_features(image, "opencv-sift", max_features=40)
    budget = opencv_sift_rows(40)
    # OpenCV keeps the rows that tie with the last one kept: a second orientation has its response
    assert 40 < budget < len(every) and budget <= len(kept) <= budget + 3
    # the kept rows are rows of the unlimited extraction
    distance = np.hypot(*(kept[:, None, :2] - every[None, :, :2]).transpose(2, 0, 1)).min(axis=1)
    assert np.all(distance < 1e-3)


def test_opencv_sift_matches_with_colmaps_matcher():
    from tasks.match import match_all
    image = _texture(h=320, w=400, seed=4)
    shifted = np.roll(image, (7, 11), axis=(0, 1))
    (kp1, d1), (kp2, d2) = extract_features(image, "opencv-sift"), extract_features(shifted, "opencv-sift")
    matches = match_all({"a": d1, "b": d2}, [("a", "b")], 0.8, matcher="colmap")["unconstrained"][("a", "b")]
    assert len(matches) > 50
    offset = kp2[matches[:, 1], :2] - kp1[matches[:, 0], :2]
    assert np.mean(np.all(np.abs(offset - [11, 7]) < 0.5, axis=1)) > 0.9
