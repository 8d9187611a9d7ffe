"""Point clouds and labelled meshes as binary little-endian PLY, with the contract's `label` and
`votes` properties.

Written with numpy structured arrays (one write, no per-point loop); read back for any PLY
whose vertex properties are scalars (ours, Open3D's, CloudCompare's binary output).
"""
from __future__ import annotations

import numpy as np

from data.io import atomic_path

_PLY_TYPES = {
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1",
    "ushort": "u2", "uint16": "u2", "short": "i2", "int16": "i2",
    "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4",
}
_NUMPY_TO_PLY = {"f4": "float", "f8": "double", "u1": "uchar", "i1": "char",
                 "u2": "ushort", "i2": "short", "u4": "uint", "i4": "int"}


def _vertex_element(xyz, rgb=None, normals=None, labels=None, votes=None, **extra) -> tuple[list[str], np.ndarray]:
    """The vertex element's header lines and its records."""
    n = len(xyz)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if labels is not None:
        fields += [("label", "u1")]
    if votes is not None:
        fields += [("votes", "<u2")]
    for name, values in extra.items():
        fields += [(name, np.asarray(values).dtype.newbyteorder("<").str)]
    vertices = np.empty(n, dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = np.asarray(xyz, dtype=np.float64).T
    if normals is not None:
        vertices["nx"], vertices["ny"], vertices["nz"] = np.asarray(normals).T
    if rgb is not None:
        vertices["red"], vertices["green"], vertices["blue"] = np.asarray(rgb).T
    if labels is not None:
        vertices["label"] = labels
    if votes is not None:
        vertices["votes"] = np.minimum(votes, np.iinfo(np.uint16).max)
    for name, values in extra.items():
        vertices[name] = values
    header = [f"element vertex {n}"]
    for name, dtype in fields:
        header.append(f"property {_NUMPY_TO_PLY[np.dtype(dtype).str[1:]]} {name}")
    return header, vertices


def _write(path, header: list[str], *blocks: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(["ply", "format binary_little_endian 1.0", *header, "end_header"]) + "\n").encode("ascii"))
        for block in blocks:
            f.write(block.tobytes())


def write_ply(path, xyz: np.ndarray, rgb: np.ndarray | None = None, normals: np.ndarray | None = None,
              labels: np.ndarray | None = None, votes: np.ndarray | None = None, **extra) -> None:
    """Write points with optional colours, normals, labels (uchar) and votes (uint16)."""
    header, vertices = _vertex_element(xyz, rgb, normals, labels, votes, **extra)
    _write(path, header, vertices)


FACE_DTYPE = np.dtype([("count", "u1"), ("vertex_indices", "<i4", (3,)), ("label", "u1")])


def write_mesh_ply(path, xyz: np.ndarray, rgb: np.ndarray, labels: np.ndarray, triangles: np.ndarray,
                   face_labels: np.ndarray) -> None:
    """A labelled triangle mesh, the contract's `labeled_mesh_ply`: vertex x y z red green blue
    label, face vertex_indices (list uchar int) and label (uchar)."""
    header, vertices = _vertex_element(xyz, rgb, labels=labels)
    faces = np.empty(len(triangles), FACE_DTYPE)
    faces["count"], faces["vertex_indices"], faces["label"] = 3, triangles, face_labels
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "property uchar label"]
    _write(path, header, vertices, faces)


def read_mesh_ply(path) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """`write_mesh_ply`'s file: the vertex properties, the (F, 3) triangles and the face labels.
    Raises ValueError for any other layout (ASCII, other face properties, no faces)."""
    with open(path, "rb") as f:
        vertices, header = _read_vertices(f, path)
        faces_at = next((k for k, line in enumerate(header) if line.startswith("element face")), None)
        if "format binary_little_endian 1.0" not in header or faces_at is None or \
                header[faces_at + 1:faces_at + 3] != ["property list uchar int vertex_indices", "property uchar label"]:
            raise ValueError(f"{path} is not a labelled mesh as write_mesh_ply writes it (binary little-endian, "
                             "face vertex_indices as list uchar int, then a uchar label)")
        n_faces = int(header[faces_at].split()[2])
        faces = np.frombuffer(f.read(FACE_DTYPE.itemsize * n_faces), FACE_DTYPE, count=n_faces)
    if n_faces and not np.all(faces["count"] == 3):
        raise ValueError(f"{path}: faces must be triangles")
    return vertices, faces["vertex_indices"].astype(np.int64), faces["label"].copy()


def read_ply(path) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY as {property name: array}."""
    with open(path, "rb") as f:
        return _read_vertices(f, path)[0]


def _read_vertices(f, path) -> tuple[dict[str, np.ndarray], list[str]]:
    """The vertex element (the first) from an open PLY, and the header's lines; the file is left
    just after the vertices."""
    if f.readline().strip() != b"ply":
        raise ValueError(f"{path} is not a PLY file")
    fmt, n_vertices, fields, in_vertex, header = None, 0, [], False, ["ply"]
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PLY header has no end_header")
        header.append(line.decode("ascii").strip())
        words = header[-1].split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            in_vertex = words[1] == "vertex"
            if in_vertex:
                n_vertices = int(words[2])
            elif not fields:
                raise ValueError(f"{path}: vertex must be the first PLY element")
        elif words[0] == "property" and in_vertex:
            if words[1] == "list":
                raise ValueError(f"{path}: list properties on vertices are not supported")
            fields.append((words[2], _PLY_TYPES[words[1]]))
        elif words[0] == "end_header":
            break
    if fmt == "binary_little_endian":
        dtype = np.dtype([(name, "<" + t) for name, t in fields])
        vertices = np.frombuffer(f.read(dtype.itemsize * n_vertices), dtype=dtype, count=n_vertices)
    elif fmt == "ascii":
        dtype = np.dtype([(name, t) for name, t in fields])
        vertices = np.loadtxt(f, dtype=dtype, max_rows=n_vertices, ndmin=1)
    else:
        raise ValueError(f"{path}: PLY format {fmt} is not supported")
    return {name: np.array(vertices[name]) for name, _ in fields}, header


def ply_xyz(vertices: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float64)


def ply_normals(vertices: dict) -> np.ndarray | None:
    """(N, 3) normals of a vertex dict, or None when it has none."""
    if not {"nx", "ny", "nz"} <= set(vertices):
        return None
    return np.stack([vertices["nx"], vertices["ny"], vertices["nz"]], axis=1)


def ply_rgb(vertices: dict[str, np.ndarray]) -> np.ndarray | None:
    if "red" not in vertices:
        return None
    return np.stack([vertices["red"], vertices["green"], vertices["blue"]], axis=1).astype(np.uint8)
