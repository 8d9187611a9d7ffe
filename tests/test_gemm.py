"""tasks.gemm: exact squared distances between uint8 descriptors, whichever backend the CPU allows."""
import numpy as np
import pytest

from tasks.gemm import RowDistances


def _reference(a, b):
    return ((a[:, None, :].astype(np.int64) - b[None, :, :].astype(np.int64)) ** 2).sum(2)


@pytest.mark.parametrize("backend", ["auto", "float64"])
def test_row_distances_are_exact_at_the_extremes(backend):
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (70, 128)).astype(np.uint8)
    b = rng.integers(0, 256, (50, 128)).astype(np.uint8)
    a[0], b[0], b[1] = 255, 255, 0
    distances = RowDistances(b, **({"session": None} if backend == "float64" else {}))
    assert distances.backend in ("onnxruntime-int8", "float64")
    y, offset = distances(a)
    assert y.shape == (70, 50) and offset.shape == (70,)
    np.testing.assert_array_equal(y + offset[:, None], _reference(a, b))
    # the row minima of y are the nearest neighbours
    np.testing.assert_array_equal(y.argmin(axis=1), _reference(a, b).argmin(axis=1))


def test_row_distances_other_lengths_and_bad_input():
    rng = np.random.default_rng(1)
    for k in (1, 256, 300):  # 300 bytes of 255s leave float32's exact range: float64 then
        a = rng.integers(0, 2, (9, k)).astype(np.uint8) * (255 if k == 300 else 1)
        y, offset = RowDistances(a)(a)
        np.testing.assert_array_equal(y + offset[:, None], _reference(a, a))
    with pytest.raises(ValueError, match="descriptors"):
        RowDistances(np.zeros((3, 0), np.uint8))
