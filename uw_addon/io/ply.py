"""Reading PLY files (ascii and binary, either byte order) into numpy arrays.

Gives vertex positions, colours, normals, faces and every other vertex
property (Poisson's ``value`` density, COLMAP's ``visibility`` ...) by name.
Fixed-size records are parsed in one ``np.frombuffer``; elements with lists
(faces) too when every record has the first one's list lengths (the usual case),
else record by record. Faces may carry other properties beside their vertex index
list (a colour, flags, texture coordinates): they are read and kept by name.

Why our own reader and not plyfile: plyfile reads list properties record by record
unless told their length in advance (docs/decisions/ply-reader.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .files import atomic_path

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_POSITION = ("x", "y", "z")
_NORMAL = ("nx", "ny", "nz")
_COLOR = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_FACE_INDICES = ("vertex_indices", "vertex_index")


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
    face_attributes: dict = field(default_factory=dict)  # other face properties by name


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
    face_element = next((e for e in elements if e.name == "face"), None)
    if face_element is not None and face_element.count:
        _set_faces(path, mesh, face_element, tables["face"])
    return mesh


def _set_faces(path, mesh, element, columns):
    """Faces (or face_lists) from the face element's vertex index list; the other
    properties go to ``face_attributes``."""
    lists = [name for name, t in element.properties if isinstance(t, tuple)]
    named = [name for name in lists if name in _FACE_INDICES]
    if not (named or lists):
        raise PlyError(f"{path}: the face element has no list of vertex indices")
    index_name = (named or lists)[0]
    indices = columns[index_name]
    if isinstance(indices, list):
        sizes = {len(f) for f in indices}
        if len(sizes) == 1:
            indices = np.stack(indices)
        else:
            mesh.face_lists = [f.astype(np.int32) for f in indices]
    if not isinstance(indices, list):
        mesh.faces = indices.astype(np.int32)
    used = np.concatenate(mesh.face_lists) if mesh.faces is None else mesh.faces
    if used.size and (used.max() >= len(mesh.vertices) or used.min() < 0):
        raise PlyError(f"{path}: a face refers to a vertex that does not exist")
    mesh.face_attributes = {name: values for name, values in columns.items() if name != index_name}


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
        if not any(isinstance(t, tuple) for _name, t in element.properties):
            dtype = np.dtype([(name, order + t) for name, t in element.properties])
            size = dtype.itemsize * element.count
            if offset + size > len(data):
                raise PlyError(f"{path}: truncated in element '{element.name}' (needs {size} bytes "
                               f"from byte {offset}, file is {len(data)} bytes)")
            tables[element.name] = np.frombuffer(data, dtype, element.count, offset)
            offset += size
        else:
            tables[element.name], offset = _binary_records(path, data, offset, element, order)
    return tables


def _binary_records(path, data, offset, element, order):
    """(columns, offset after) of an element with list properties: name -> (n,) or (n,k)
    array; a list property whose lengths vary comes as a list of arrays."""
    n = element.count
    if n == 0:
        return {name: np.zeros(0) for name, _t in element.properties}, offset
    # The first record's list lengths give a fixed layout; one frombuffer reads all
    # records if every record has it.
    fields, position = [], offset
    for i, (_name, t) in enumerate(element.properties):
        if isinstance(t, tuple):
            count_type, item = np.dtype(order + t[0]), np.dtype(order + t[1])
            if position + count_type.itemsize > len(data):
                raise PlyError(f"{path}: truncated at the first '{element.name}' (byte {position})")
            k = int(np.frombuffer(data, count_type, 1, position)[0])
            fields += [(f"n{i}", count_type), (f"p{i}", item, (k,))]
            position += count_type.itemsize + k * item.itemsize
        else:
            fields.append((f"p{i}", np.dtype(order + t)))
            position += np.dtype(t).itemsize
    record = np.dtype(fields)
    if offset + record.itemsize * n <= len(data):
        table = np.frombuffer(data, record, n, offset)
        lengths = [(f"n{i}", record[f"p{i}"].shape[0]) for i, (_name, t) in enumerate(element.properties)
                   if isinstance(t, tuple)]
        if all(np.all(table[name] == k) for name, k in lengths):
            columns = {name: table[f"p{i}"] for i, (name, _t) in enumerate(element.properties)}
            return columns, offset + record.itemsize * n
    return _walk_binary(path, data, offset, element, order)


def _walk_binary(path, data, offset, element, order):
    """Record by record, for lists of varying lengths (rare in photogrammetry output)."""
    kinds = [(name, np.dtype(order + t[0]), np.dtype(order + t[1])) if isinstance(t, tuple)
             else (name, None, np.dtype(order + t)) for name, t in element.properties]
    columns = {name: [] for name, _count, _item in kinds}
    size = len(data)
    for i in range(element.count):
        for name, count_type, item in kinds:
            k = 1
            if count_type is not None:
                if offset + count_type.itemsize > size:
                    raise PlyError(f"{path}: truncated at '{element.name}' {i} (byte {offset})")
                k = int(np.frombuffer(data, count_type, 1, offset)[0])
                offset += count_type.itemsize
            if offset + k * item.itemsize > size:
                raise PlyError(f"{path}: truncated at '{element.name}' {i} (byte {offset})")
            values = np.frombuffer(data, item, k, offset)
            columns[name].append(values if count_type is not None else values[0])
            offset += k * item.itemsize
    return {name: (values if count_type is not None else np.array(values, item))
            for (name, count_type, item), values in zip(kinds, columns.values())}, offset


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
        elif element.count:
            tables[element.name] = _ascii_records(path, chunk, element, first_body_line)
    return tables


def _ascii_records(path, chunk, element, first_line):
    """Columns (as :func:`_binary_records` gives them) of an ascii element with lists."""
    rows = [line.split() for line in chunk]
    properties = element.properties
    if len({len(r) for r in rows}) == 1:  # likely one layout for all: parse as one table
        try:
            values = np.array(rows, dtype=np.float64)
        except ValueError:
            raise PlyError(f"{path}: element '{element.name}' has a value that is not a number") from None
        columns, position = {}, 0
        for name, t in properties:
            if isinstance(t, tuple):
                k = int(values[0, position])
                if not np.all(values[:, position] == k):
                    break
                columns[name] = values[:, position + 1:position + 1 + k].astype(t[1])
                position += 1 + k
            else:
                columns[name] = values[:, position].astype(t)
                position += 1
        else:
            if position == values.shape[1]:
                return columns
    columns = {name: [] for name, _t in properties}
    for number, row in enumerate(rows):
        position = 0
        try:
            for name, t in properties:
                if isinstance(t, tuple):
                    k = int(row[position])
                    columns[name].append(np.array(row[position + 1:position + 1 + k], np.float64).astype(t[1]))
                    if len(columns[name][-1]) != k:
                        raise IndexError
                    position += 1 + k
                else:
                    columns[name].append(float(row[position]))
                    position += 1
            if position != len(row):
                raise IndexError
        except (IndexError, ValueError):
            raise PlyError(f"{path}: '{element.name}' {number} (line {first_line + number + 1} after the "
                           f"header) does not match its properties "
                           f"({', '.join(name for name, _t in properties)})") from None
    return {name: (values if isinstance(t, tuple) else np.array(values).astype(t))
            for (name, t), values in zip(properties, columns.values())}


def write_ply(path, vertices, faces=None, normals=None, colors=None) -> Path:
    """Binary little-endian PLY, written atomically: float32 positions, optional normals,
    uint8 colours and triangles (``vertex_indices`` as uchar count + int32 indices, as
    COLMAP and Blender write them)."""
    vertices = np.asarray(vertices, np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(vertices), dtype=fields)
    data["x"], data["y"], data["z"] = vertices.T
    if normals is not None:
        data["nx"], data["ny"], data["nz"] = np.asarray(normals, np.float32).T
    if colors is not None:
        colors = np.asarray(colors, np.uint8)
        data["red"], data["green"], data["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    header += [f"property {types[t]} {name}" for name, t in fields]
    if faces is not None:
        faces = np.asarray(faces)
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        records = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        records["n"], records["v"] = 3, faces[:, :3]
    header.append("end_header")
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(data.tobytes())
            if faces is not None:
                f.write(records.tobytes())
    return path
