"""A minimal ONNX writer (protobuf wire format: varints and length-delimited fields).

For the small graphs the project builds itself (`tasks.gemm`'s matching kernel, the tests' tiny
segmentation models): the `onnx` package is only a training extra.
"""
from __future__ import annotations

import numpy as np

# TensorProto element types
FLOAT, UINT8, INT8 = 1, 2, 3


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        out.append(low | (0x80 if value else 0))
        if not value:
            return bytes(out)


def field(number: int, payload) -> bytes:
    """A protobuf field: an int (varint) or bytes/str (length-delimited)."""
    if isinstance(payload, int):
        return varint(number << 3) + varint(payload)
    if isinstance(payload, str):
        payload = payload.encode()
    return varint(number << 3 | 2) + varint(len(payload)) + payload


def value_info(name: str, elem_type: int, dims) -> bytes:
    """ValueInfoProto of a tensor; a str dimension is symbolic."""
    shape = b"".join(field(1, field(2, d) if isinstance(d, str) else field(1, d)) for d in dims)
    return field(1, name) + field(2, field(1, field(1, elem_type) + field(2, shape)))


def ints_attribute(name: str, values) -> bytes:
    """AttributeProto of type INTS."""
    return field(1, name) + field(20, 7) + b"".join(field(8, v) for v in values)


def node(op_type: str, inputs, outputs, domain: str = "", attributes=()) -> bytes:
    """NodeProto; an empty input name skips an optional input."""
    body = b"".join(field(1, i) for i in inputs) + b"".join(field(2, o) for o in outputs) + field(4, op_type)
    body += b"".join(field(5, a) for a in attributes)
    return body + (field(7, domain) if domain else b"")


def float_tensor(name: str, array) -> bytes:
    """TensorProto (float32 initializer): dims, data_type, name, raw_data."""
    a = np.ascontiguousarray(array, np.float32)
    return b"".join(field(1, d) for d in a.shape) + field(2, FLOAT) + field(8, name) + field(9, a.tobytes())


def model(name: str, nodes, inputs, outputs, initializers=(), opsets=(("", 17),)) -> bytes:
    """Serialized ModelProto (IR version 8) of one graph."""
    graph = (b"".join(field(1, n) for n in nodes) + field(2, name)
             + b"".join(field(5, t) for t in initializers)
             + b"".join(field(11, v) for v in inputs) + b"".join(field(12, v) for v in outputs))
    opset_ids = b"".join(field(8, (field(1, domain) if domain else b"") + field(2, version))
                         for domain, version in opsets)
    return field(1, 8) + opset_ids + field(7, graph)
