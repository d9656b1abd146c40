"""Reading PLY files (ascii and binary, either byte order) into numpy arrays.

Gives vertex positions, colours, normals, faces and every other vertex
property (Poisson's ``value`` density, COLMAP's ``visibility`` ...) by name.
Fixed-size records are parsed in one ``np.frombuffer``; faces are parsed in one
go when they all have the same corner count (the usual case), else one by one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_POSITION = ("x", "y", "z")
_NORMAL = ("nx", "ny", "nz")
_COLOR = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


class PlyError(Exception):
    """A PLY file that cannot be read; the message names the file."""


@dataclass
class PlyMesh:
    path: Path
    vertices: np.ndarray                 # (N,3) float64
    faces: np.ndarray | None = None      # (M,k) int32, or None for a point cloud
    colors: np.ndarray | None = None     # (N,3|4) uint8
    normals: np.ndarray | None = None    # (N,3) float32
    attributes: dict = field(default_factory=dict)  # other vertex properties, float arrays
    face_lists: list | None = None       # faces of mixed sizes (list of arrays), if any


@dataclass
class _Element:
    name: str
    count: int
    properties: list = field(default_factory=list)  # (name, dtype) or (name, (count dtype, item dtype))


def read_ply(path) -> PlyMesh:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise PlyError(f"{path}: cannot read ({error.strerror or error})") from error
    fmt, elements, body = _header(path, data)
    order = "<" if fmt == "binary_little_endian" else ">"
    if fmt == "ascii":
        tables = _read_ascii(path, data[body:], elements)
    else:
        tables = _read_binary(path, data, body, elements, order)
    if "vertex" not in tables:
        raise PlyError(f"{path}: no vertex element")
    vertex = tables["vertex"]
    names = vertex.dtype.names
    if not all(n in names for n in _POSITION):
        raise PlyError(f"{path}: vertices have no x, y, z properties")
    mesh = PlyMesh(path, np.stack([vertex[n].astype(np.float64) for n in _POSITION], axis=1))
    used = set(_POSITION)
    if all(n in names for n in _NORMAL):
        mesh.normals = np.stack([vertex[n].astype(np.float32) for n in _NORMAL], axis=1)
        used.update(_NORMAL)
    for color in _COLOR:
        if all(n in names for n in color):
            channels = list(color)
            alpha = "alpha" if "alpha" in names else None
            if alpha:
                channels.append(alpha)
            mesh.colors = np.stack([_to_uint8(vertex[n]) for n in channels], axis=1)
            used.update(channels)
            break
    for name in names:
        if name not in used:
            mesh.attributes[name] = vertex[name].astype(np.float32)
    faces = tables.get("face")
    if faces is not None and len(faces):
        mesh.faces, mesh.face_lists = faces if isinstance(faces, tuple) else (faces, None)
        if mesh.faces is not None and mesh.faces.size and (mesh.faces.max() >= len(mesh.vertices)
                                                             or mesh.faces.min() < 0):
            raise PlyError(f"{path}: a face refers to a vertex that does not exist")
    return mesh


def _to_uint8(values: np.ndarray) -> np.ndarray:
    if values.dtype.kind == "f":
        return np.clip(np.round(values * 255.0), 0, 255).astype(np.uint8)
    if values.dtype.itemsize > 1:  # 16-bit colours
        return (values.astype(np.uint32) >> 8).astype(np.uint8)
    return values.astype(np.uint8)


def _header(path, data: bytes):
    if not data.startswith(b"ply"):
        raise PlyError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise PlyError(f"{path}: the header has no end_header line")
    newline = data.find(b"\n", end)
    if newline < 0:
        raise PlyError(f"{path}: truncated after end_header")
    text = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements = []
    for number, line in enumerate(text, start=1):
        tokens = line.split()
        if not tokens or tokens[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if tokens[0] == "format":
                fmt = tokens[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise PlyError(f"{path}: header line {number}: unknown format {fmt!r}")
            elif tokens[0] == "element":
                elements.append(_Element(tokens[1], int(tokens[2])))
            elif tokens[0] == "property":
                if not elements:
                    raise PlyError(f"{path}: header line {number}: a property before any element")
                if tokens[1] == "list":
                    elements[-1].properties.append((tokens[4], (_TYPES[tokens[2]], _TYPES[tokens[3]])))
                else:
                    elements[-1].properties.append((tokens[2], _TYPES[tokens[1]]))
            else:
                raise PlyError(f"{path}: header line {number}: unexpected {tokens[0]!r}")
        except (IndexError, ValueError, KeyError):
            raise PlyError(f"{path}: header line {number}: cannot read {line.strip()!r}") from None
    if fmt is None:
        raise PlyError(f"{path}: the header has no format line")
    return fmt, elements, newline + 1


def _read_binary(path, data, offset, elements, order):
    tables = {}
    for element in elements:
        lists = [p for p in element.properties if isinstance(p[1], tuple)]
        if not lists:
            dtype = np.dtype([(name, order + t) for name, t in element.properties])
            size = dtype.itemsize * element.count
            if offset + size > len(data):
                raise PlyError(f"{path}: truncated in element '{element.name}' (needs {size} bytes "
                               f"from byte {offset}, file is {len(data)} bytes)")
            tables[element.name] = np.frombuffer(data, dtype, element.count, offset)
            offset += size
        elif element.name == "face" and len(element.properties) == 1:
            tables["face"], offset = _binary_faces(path, data, offset, element, order)
        else:
            offset = _skip_binary(path, data, offset, element, order)
    return tables


def _binary_faces(path, data, offset, element, order):
    count_type, index_type = (np.dtype(order + t) for t in element.properties[0][1])
    n = element.count
    if n == 0:
        return None, offset
    if offset + count_type.itemsize > len(data):
        raise PlyError(f"{path}: truncated at the first face (byte {offset})")
    corners = int(np.frombuffer(data, count_type, 1, offset)[0])
    record = np.dtype([("n", count_type), ("v", index_type, (corners,))])
    if offset + record.itemsize * n <= len(data):
        faces = np.frombuffer(data, record, n, offset)
        if np.all(faces["n"] == corners):
            return faces["v"].astype(np.int32), offset + record.itemsize * n
    # Mixed polygon sizes: walk them (rare in photogrammetry output).
    face_lists = []
    for i in range(n):
        if offset + count_type.itemsize > len(data):
            raise PlyError(f"{path}: truncated at face {i} (byte {offset})")
        k = int(np.frombuffer(data, count_type, 1, offset)[0])
        offset += count_type.itemsize
        if offset + k * index_type.itemsize > len(data):
            raise PlyError(f"{path}: truncated at face {i} (byte {offset})")
        face_lists.append(np.frombuffer(data, index_type, k, offset).astype(np.int32))
        offset += k * index_type.itemsize
    return (None, face_lists), offset


def _skip_binary(path, data, offset, element, order):
    for i in range(element.count):
        for _name, t in element.properties:
            if isinstance(t, tuple):
                count_type, item = np.dtype(order + t[0]), np.dtype(order + t[1])
                if offset + count_type.itemsize > len(data):
                    raise PlyError(f"{path}: truncated in element '{element.name}' {i}")
                k = int(np.frombuffer(data, count_type, 1, offset)[0])
                offset += count_type.itemsize + k * item.itemsize
            else:
                offset += np.dtype(t).itemsize
    if offset > len(data):
        raise PlyError(f"{path}: truncated in element '{element.name}'")
    return offset


def _read_ascii(path, body: bytes, elements):
    lines = body.decode("ascii", errors="replace").splitlines()
    tables = {}
    start = 0
    for element in elements:
        chunk = lines[start:start + element.count]
        if len(chunk) < element.count:
            raise PlyError(f"{path}: truncated: element '{element.name}' needs {element.count} lines, "
                           f"found {len(chunk)}")
        first_body_line = start
        start += element.count
        lists = [p for p in element.properties if isinstance(p[1], tuple)]
        if not lists:
            width = len(element.properties)
            try:
                values = np.array(" ".join(chunk).split(), dtype=np.float64)
            except ValueError:
                raise PlyError(f"{path}: element '{element.name}' has a value that is not a number") from None
            if values.size != width * element.count:
                raise PlyError(f"{path}: element '{element.name}' lines should have {width} values each "
                               f"(near line {first_body_line + 1} after the header)")
            values = values.reshape(element.count, width)
            dtype = np.dtype([(name, t) for name, t in element.properties])
            table = np.empty(element.count, dtype)
            for k, (name, _t) in enumerate(element.properties):
                table[name] = values[:, k]
            tables[element.name] = table
        elif element.name == "face" and len(element.properties) == 1 and element.count:
            rows = [line.split() for line in chunk]
            sizes = {len(r) for r in rows}
            try:
                if len(sizes) == 1:
                    tables["face"] = np.array(rows, dtype=np.int64)[:, 1:].astype(np.int32)
                else:
                    tables["face"] = (None, [np.array(r[1:], dtype=np.int32) for r in rows])
            except ValueError:
                raise PlyError(f"{path}: a face has an index that is not an integer") from None
    return tables
