"""Moving bulk mesh data in and out of Blender with ``foreach_get``/``foreach_set``.

``bpy`` is imported inside the functions (the core stays importable without it).
"""

from __future__ import annotations

import numpy as np


def mesh_from_arrays(name: str, vertices: np.ndarray, faces: np.ndarray | None = None,
                     point_colors: np.ndarray | None = None,
                     point_attributes: dict | None = None,
                     face_attributes: dict | None = None):
    """A new mesh from ``vertices`` (N,3) and triangle/quad ``faces`` (M,k) of indices.

    ``point_colors`` (N,3|4, floats 0..1 or uint8) become a "Col" colour attribute
    (byte colour: 4 bytes a point instead of 16); ``point_attributes`` and
    ``face_attributes`` map names to float arrays of one value a point or face.
    """
    import bpy  # lazy: the core imports without Blender
    vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.ravel())
    if faces is not None and len(faces):
        faces = np.ascontiguousarray(faces, dtype=np.int32)
        corners = faces.shape[1]
        mesh.loops.add(faces.size)
        mesh.polygons.add(len(faces))
        mesh.loops.foreach_set("vertex_index", faces.ravel())
        mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, corners, dtype=np.int32))
        mesh.polygons.foreach_set("loop_total", np.full(len(faces), corners, dtype=np.int32))
    if point_colors is not None:
        colors = np.asarray(point_colors)
        if colors.dtype == np.uint8:
            colors = colors.astype(np.float32) / 255.0
        if colors.shape[1] == 3:
            colors = np.concatenate([colors, np.ones((len(colors), 1), np.float32)], axis=1)
        attribute = mesh.color_attributes.new("Col", "BYTE_COLOR", "POINT")
        # color_srgb: the values are display colours (photos), stored as sRGB bytes.
        attribute.data.foreach_set("color_srgb", np.ascontiguousarray(colors, np.float32).ravel())
        mesh.color_attributes.active_color = attribute
    for domain, attributes in (("POINT", point_attributes), ("FACE", face_attributes)):
        for attr_name, values in (attributes or {}).items():
            attribute = mesh.attributes.new(attr_name, "FLOAT", domain)
            attribute.data.foreach_set("value", np.ascontiguousarray(values, np.float32).ravel())
    mesh.update()
    mesh.validate(clean_customdata=False)
    return mesh


def mesh_vertices(mesh) -> np.ndarray:
    """(N,3) float32 vertex coordinates (object space)."""
    out = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", out)
    return out.reshape(-1, 3)


def mesh_triangles(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated faces: ((T,3) vertex indices, (T,) index of the polygon each came from)."""
    mesh.calc_loop_triangles()
    count = len(mesh.loop_triangles)
    tris = np.empty(count * 3, np.int32)
    mesh.loop_triangles.foreach_get("vertices", tris)
    polys = np.empty(count, np.int32)
    mesh.loop_triangles.foreach_get("polygon_index", polys)
    return tris.reshape(-1, 3), polys


def corner_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertex, edge) index of every face corner. The ``.corner_vert``/``.corner_edge``
    attributes read in a memcpy; ``loops.foreach_get`` (the fallback) is 100x slower."""
    arrays = []
    for attribute_name, loop_name in ((".corner_vert", "vertex_index"), (".corner_edge", "edge_index")):
        values = np.empty(len(mesh.loops), np.int32)
        attribute = mesh.attributes.get(attribute_name)
        if attribute is not None and attribute.data_type == "INT":
            attribute.data.foreach_get("value", values)
        else:
            mesh.loops.foreach_get(loop_name, values)
        arrays.append(values)
    return arrays[0], arrays[1]


def object_matrix(obj) -> np.ndarray:
    """4x4 world matrix of ``obj`` as float64."""
    return np.array(obj.matrix_world, dtype=np.float64)
