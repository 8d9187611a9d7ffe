"""tasks.gemm: exact squared distances between uint8 descriptors, whichever backend the CPU allows."""
import numpy as np
import pytest

from tasks.gemm import RowDistances


def _reference(a, b):
    return ((a[:, None, :].astype(np.int64) - b[None, :, :].astype(np.int64)) ** 2).sum(2)


@pytest.mark.parametrize("backend", ["auto", "numpy"])
def test_row_distances_are_exact_at_the_extremes(backend):
    """Rows of 255s (|a|^2 + |b|^2 = 2 x 128 x 255^2, just inside float32's exact integers) and of
    SIFT's size (|d|^2 ~ 512^2), exact with either backend; numpy's GEMM is float32 for both."""
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (70, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (50, 128)).astype(np.uint8)
    a[0], b[0], b[1] = 255, 255, 0
    sift_like = (rng.dirichlet(np.full(128, 0.3), 40) ** 0.5 * 512).clip(0, 255).astype(np.uint8)
    for a, b, numpy_dtype in ((a, b, "float32"), (sift_like, sift_like[::-1], "float32")):
        check_exact(a, b, RowDistances(b, **({"session": None} if backend == "numpy" else {})), numpy_dtype)


def check_exact(a, b, distances, numpy_dtype):
    assert distances.backend in ("onnxruntime-int8", numpy_dtype)
    y, offset = distances(a)
    assert y.shape == (len(a), len(b)) and offset.shape == (len(a),)
    np.testing.assert_array_equal(y + offset[:, None], _reference(a, b))
    # the row minima of y are the nearest neighbours
    np.testing.assert_array_equal(y.argmin(axis=1), _reference(a, b).argmin(axis=1))


def test_row_distances_other_lengths_and_bad_input():
    rng = np.random.default_rng(1)
    for k in (1, 256, 300):  # 300 bytes of 255s leave float32's exact range: float64 then
        a = rng.integers(0, 2, (9, k)).astype(np.uint8) * (255 if k == 300 else 1)
        a[0] = 255 if k == 300 else 1
        distances = RowDistances(a, session=None)
        assert distances.backend == ("float64" if k == 300 else "float32")
        y, offset = distances(a)
        np.testing.assert_array_equal(y + offset[:, None], _reference(a, a))
    with pytest.raises(ValueError, match="descriptors"):
        RowDistances(np.zeros((3, 0), np.uint8))
