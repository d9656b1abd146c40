"""Per-face geometry of triangle meshes, shared by texturing and trimming (numpy only)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class FaceGeometry(NamedTuple):
    centroids: np.ndarray      # (F,3)
    normals: np.ndarray        # (F,3) unit (NaN for a degenerate face)
    areas: np.ndarray          # (F,)
    longest_edges: np.ndarray  # (F,)


def face_geometry(vertices, faces) -> FaceGeometry:
    """Centroids, unit normals (right-handed winding), areas and longest edge lengths of triangles."""
    v = np.asarray(vertices, np.float64)
    a, b, c = (v[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = cross / double_area[:, None]
    edges = np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                      np.linalg.norm(a - c, axis=1)], axis=1)
    return FaceGeometry((a + b + c) / 3.0, normals, 0.5 * double_area, edges.max(axis=1))


def sample_faces(vertices, faces, samples_per_face: int = 4, seed: int = 0) -> np.ndarray:
    """Points spread over each face: its centroid and ``samples_per_face - 1`` uniform random
    points (area-uniform barycentrics), face by face in blocks of one sample each."""
    rng = np.random.default_rng(seed)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    out = [(a + b + c) / 3.0]
    for _ in range(samples_per_face - 1):
        u, v = rng.random(len(faces)), rng.random(len(faces))
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        out.append(a + (b - a) * u[:, None] + (c - a) * v[:, None])
    return np.concatenate(out)


def compact(vertices, faces):
    """Drop the vertices no face uses; renumber the faces."""
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    return vertices[used], inverse.reshape(faces.shape)


def weld_positions(vertices, tolerance: float = 1e-6) -> np.ndarray:
    """One index per position: vertices that coincide share the index of the first of them.

    A textured mesh duplicates its vertices along the UV seams (one copy per chart), so
    faces that touch in space need not share a vertex index; connectivity by this index
    is connectivity by position. Positions are snapped to a grid of ``tolerance`` × the
    bounding box's largest side: copies of one float coordinate are equal and always weld;
    two positions closer than a grid step weld unless they fall on either side of a step
    (a step is far above float round-off, so for copies that is a negligible chance)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if len(v) == 0:
        return np.zeros(0, np.int64)
    low = v.min(axis=0)
    step = tolerance * float((v.max(axis=0) - low).max())
    if not step > 0:  # every vertex in one place
        return np.zeros(len(v), np.int64)
    cells = np.floor((v - low) / step).astype(np.int64)
    side = int(cells.max()) + 1
    if side ** 3 < 2 ** 63:  # one integer per cell: np.unique over rows is 6x slower
        _, first, inverse = np.unique((cells[:, 0] * side + cells[:, 1]) * side + cells[:, 2],
                                      return_index=True, return_inverse=True)
    else:
        _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    return first[inverse.ravel()]


def face_adjacency(faces):
    """Pairs of faces that share an edge, and that edge's two vertices: ((E,2), (E,2)) int64.

    An edge of k > 2 faces (non-manifold) links them in a chain of k - 1 pairs; a boundary
    edge gives none. One sort of the 3F edges by their vertex pair (vectorised)."""
    faces = np.asarray(faces, np.int64)
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    order = np.lexsort((hi, lo))
    lo, hi = lo[order], hi[order]
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])
    first = np.flatnonzero(same)
    owner = order // 3
    pairs = np.stack([owner[first], owner[first + 1]], axis=1)
    return pairs, np.stack([lo[first], hi[first]], axis=1)
