"""Squared distances between descriptors; exact for uint8 ones, with onnxruntime's integer GEMM.

Brute-force SIFT matching is one big GEMM per image pair. onnxruntime's `MatMulIntegerToFloat`
(uint8 x int8, int32 sums, then scale and bias in the GEMM's own epilogue) runs on AVX-512 VNNI /
AVX-VNNI where the CPU has them, more than twice as fast as numpy's float32 GEMM here (one
Herz-Jesu pair: 0.66 s against 1.58 s), needs no extra pass to turn dot products into distances,
and is exact: every value is an integer below 2**24.
The int8 side is b - 128 (shift undone below); the output is the part of the squared distance
that varies along a row,

    Y[i, j] = |b_j|^2 - 2 a_i.(b_j - 128),    |a_i - b_j|^2 = Y[i, j] + |a_i|^2 - 256 sum(a_i),

so nearest neighbours are row minima of Y, and a row's distances are Y plus one number per row.

CPUs without VNNI compute uint8 x int8 products through saturating 16-bit sums, which is not
exact; a self-test with the worst case finds that out once per process, and `RowDistances` then
computes the same Y with a float32 GEMM where that is exact too (every partial dot product and
every Y is an integer below 2**24 when |a|^2 + |b|^2 is: COLMAP's SIFT rows have |d|^2 ~ 512^2),
which is four times faster than float64 on such a CPU (AVX2, one 10k x 10k SIFT pair: 0.57 s
against 2.2 s), and with a float64 GEMM otherwise.

The one-node ONNX graph is written by `tasks.onnx_proto` (the `onnx` package is only a training
extra).
"""
from __future__ import annotations

import functools
import os

import numpy as np

from tasks import onnx_proto

_EXACT = 2 ** 24  # float32 holds every integer below this


def descriptor_metric(desc: np.ndarray) -> str:
    """"hamming" for binary descriptors (uint8 rows that are not 128-wide SIFT), else "l2"."""
    desc = np.asarray(desc)
    if desc.dtype == np.uint8 and desc.ndim == 2 and desc.shape[1] != 128:
        return "hamming"
    return "l2"


def row_distance_model(k: int) -> bytes:
    """Serialized ONNX model: Y[n, m] float32 = MatMulIntegerToFloat(A[n, k] uint8, B[k, m] int8)
    x a_scale x b_scale + bias[m] (com.microsoft domain, onnxruntime's CPU kernels)."""
    kernel = onnx_proto.node("MatMulIntegerToFloat", ["A", "B", "a_scale", "b_scale", "", "", "bias"], ["Y"],
                             domain="com.microsoft")
    inputs = [onnx_proto.value_info("A", onnx_proto.UINT8, ("n", k)),
              onnx_proto.value_info("B", onnx_proto.INT8, (k, "m")),
              onnx_proto.value_info("a_scale", onnx_proto.FLOAT, ()),
              onnx_proto.value_info("b_scale", onnx_proto.FLOAT, ()),
              onnx_proto.value_info("bias", onnx_proto.FLOAT, ("m",))]
    output = onnx_proto.value_info("Y", onnx_proto.FLOAT, ("n", "m"))
    return onnx_proto.model("row_distances", [kernel], inputs, [output], opsets=(("", 17), ("com.microsoft", 1)))


@functools.lru_cache(maxsize=4)
def _session(k: int):
    """The onnxruntime session for k-byte descriptors, or None where its integer GEMM is not
    exact on this CPU (checked once with the worst case for saturating 16-bit sums)."""
    import onnxruntime as ort
    options = ort.SessionOptions()
    options.intra_op_num_threads = os.cpu_count() or 1
    options.log_severity_level = 3
    session = ort.InferenceSession(row_distance_model(k), options, providers=["CPUExecutionProvider"])
    a = np.full((2, k), 255, np.uint8)
    b = np.zeros((2, k), np.uint8)  # b - 128 = -128 everywhere
    y, offset = RowDistances(b, session=session)(a)
    return session if np.array_equal(y + offset[:, None], np.full((2, 2), k * 255 * 255)) else None


_SCALE = {"a_scale": np.array(-2.0, np.float32), "b_scale": np.array(1.0, np.float32)}


class RowDistances:
    """Squared L2 distances from blocks of rows a to all rows of b ((m, k) descriptors), as
    (Y (n, m) float32 or float64, offset (n,) float64) with distance = Y + offset[:, None].

    uint8 descriptors: exact, with onnxruntime's integer GEMM where it is exact on this CPU, else
    a float32 GEMM where that is exact, else a float64 one. Other descriptors: a float32 GEMM
    (`exact` is False).
    """

    def __init__(self, b: np.ndarray, session=False):
        b = np.asarray(b)
        if b.ndim != 2 or b.shape[1] == 0:
            raise ValueError(f"descriptors must be (m, k) with k > 0, got {b.shape}")
        self.k = b.shape[1]
        self.exact = b.dtype == np.uint8
        if not self.exact:
            b = b.astype(np.float32, copy=False)
        self.sq_b = np.einsum("ij,ij->i", b, b, dtype=np.int64 if self.exact else None)
        self.b = b
        self._bt = {}  # b.T in a fallback GEMM's dtype, made on its first use
        self.session = None
        if self.exact:
            self.max_sq_b = int(self.sq_b.max(initial=0))
            self.session = _session(self.k) if session is False else session
        if self.session is not None:
            self.b_shifted = np.ascontiguousarray((b.T.astype(np.int16) - 128).astype(np.int8))
            self.bias = self.sq_b.astype(np.float32)

    @property
    def backend(self) -> str:
        """The GEMM for rows like b's own: onnxruntime's integer one, or numpy's in this dtype."""
        if self.session is not None:
            return "onnxruntime-int8"
        return np.dtype(self._gemm_dtype(self.max_sq_b) if self.exact else np.float32).name

    def _gemm_dtype(self, max_sq_a: int):
        """float32 where every partial sum and every Y stay integers below 2**24, else float64."""
        return np.float32 if max_sq_a + self.max_sq_b < _EXACT else np.float64

    def __call__(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.exact:
            a = np.ascontiguousarray(a, np.uint8)
            sum_a = a.sum(axis=1, dtype=np.int64)
            sq_a = np.einsum("ij,ij->i", a, a, dtype=np.int64)
            # |Y| <= 256 sum(a) + |b|^2 must stay exact in float32
            if self.session is not None and 256 * int(sum_a.max(initial=0)) + self.max_sq_b < _EXACT:
                y = self.session.run(None, {"A": a, "B": self.b_shifted, "bias": self.bias, **_SCALE})[0]
                return y, (sq_a - 256 * sum_a).astype(np.float64)
            dtype = self._gemm_dtype(int(sq_a.max(initial=0)))
        else:
            a = np.asarray(a, np.float32)
            sq_a = np.einsum("ij,ij->i", a, a)
            dtype = np.float32
        if dtype not in self._bt:
            self._bt[dtype] = np.ascontiguousarray(self.b.T, dtype=dtype)
        y = a.astype(dtype, copy=False) @ self._bt[dtype]
        y *= -2
        y += self.sq_b.astype(dtype)
        return y, sq_a.astype(np.float64)
