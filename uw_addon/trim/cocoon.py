"""Cocoon trimming: find the extrapolated faces that Poisson meshing wraps around a model.

Arrays in, a per-face label and score out; no ``bpy`` here (:mod:`uw_addon.blender.trim`
is the scene side).

With a point cloud, distance decides, measured over each face's whole area: the
distance to the nearest point at the face's vertices, edge midpoints and centroid,
in units of the local point spacing (smoothed over about a hundred neighbouring points:
a point's own spacing is inflated at the cloud's rim, where the cocoon starts), and the
face goes when more than half of its area lies beyond ``far_spacing``. Cameras can keep
a face up to ``certain_spacing`` if they saw it on the observed surface.

Without a point cloud (geometric mode): Poisson density below the mesh's own
distribution, and long faces only as a region that reaches the mesh's open border or
the low-density cocoon (a steep wall meshed with long faces is real surface).

Then, in every mode: the cut's teeth (kept faces whose three corners are all on the
cocoon) go with it; kept pieces much smaller than the largest one go; and small holes
stay: a cocoon region enclosed by kept faces, small and (with points) nowhere far, is a
gap in the cloud over real surface, not the cocoon, which wraps the model.
Why these rules: docs/decisions/trim-cocoon-rule.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.mesh import face_geometry, weld_positions
from ..geometry.raster import nearest_depth_grid
from ..options import option

# Reason bits in ``TrimResult.reasons`` (why a face was called cocoon).
FAR = 1           # most of its area far from the points (in spacings)
UNSEEN = 2        # just beyond far, and no camera saw it on the observed surface
LOW_DENSITY = 4   # Poisson density low for this mesh (geometric mode)
LONG = 8          # in a region of long faces that reaches the border (geometric mode)
LOOSE = 16        # in a small piece cut off from the model
TOOTH = 32        # all three corners on the cocoon: a tooth of the cut

# Where a face's distance is measured, and the weight of each place in its area
# (the degree-3 quadrature on a triangle): 3 vertices, 3 edge midpoints, the centroid.
_SAMPLE_WEIGHTS = np.array([1 / 20] * 3 + [2 / 15] * 3 + [9 / 20])


@dataclass
class TrimOptions:
    """Thresholds of the cocoon test; the defaults are meant to work untuned. Distances are in
    point spacings (a point's mean distance to its ``spacing_neighbours`` nearest points)."""

    near_spacing: float = option(2.0, "closer than this to the points: surely surface", low=0.0, unit="spacings")
    far_spacing: float = option(4.5, "more than half of a face's area beyond this: cocoon, unless a camera sees "
                                     "it", low=0.0, unit="spacings", panel="main", label="Far (spacings)")
    certain_spacing: float = option(5.25, "beyond this: cocoon whatever the cameras say", low=0.0,
                                    unit="spacings")
    spacing_neighbours: int = option(6, "neighbours whose mean distance is a point's spacing", low=1)
    use_cameras: bool = option(True, "keep faces that cameras see on the surface", flag="--no-cameras", panel="main",
                               label="Use Cameras")
    min_views: int = option(1, "cameras that must see a face on the surface to keep it", low=1)
    use_density: bool = option(True, "also mark faces of low Poisson density")
    density_mads: float = option(4.0, "low density: this many MADs below the surface's median", low=0.0)
    long_edge_factor: float = option(4.0, "long face: longest edge above this times the median", low=1.0)
    min_piece_fraction: float = option(0.02, "kept pieces smaller than this fraction of the largest piece's "
                                             "area go", low=0.0, high=1.0)
    min_hole_fraction: float = option(0.02, "holes (enclosed, near) smaller than this fraction of the kept "
                                            "area stay", low=0.0, high=1.0)
    min_surface_fraction: float = option(0.1, "less surface area than this fraction near the points: the "
                                              "points do not belong to this mesh", low=0.0, high=1.0)
    depth_points: int = option(200_000, "support points projected per camera for its depth buffer", low=1)

@dataclass
class TrimResult:
    cocoon: np.ndarray      # (M,) bool: the face is extrapolated geometry
    score: np.ndarray       # (M,) distance to the points in spacings, over the face's area
    #                         (its weighted median); geometric mode: longest edge / median
    reasons: np.ndarray     # (M,) uint8 bit set of FAR, UNSEEN, LOW_DENSITY, LONG, LOOSE, TOOTH
    area: np.ndarray        # (M,) face areas
    mode: str               # "points+cameras", "points" or "geometric"
    warnings: list = field(default_factory=list)
    views: np.ndarray | None = None  # (M,) cameras seeing the face on the surface (-1: not tested)
    # Geometric mode: the scale the thresholds were measured on (median edge, density
    # median and spread). Passed back in for the trimmed mesh, a second run marks nothing:
    # measured again, the scale itself would move with the faces removed.
    reference: dict = field(default_factory=dict)

    @property
    def faces_removed(self) -> int:
        return int(self.cocoon.sum())

    @property
    def area_removed_fraction(self) -> float:
        total = float(self.area.sum())
        return self.area_removed / total if total > 0 else 0.0

    @property
    def area_removed(self) -> float:
        return float(self.area[self.cocoon].sum())

    def summary(self) -> dict:
        return {"faces_before": int(len(self.cocoon)), "faces_removed": self.faces_removed,
                "area_removed_fraction": round(self.area_removed_fraction, 6),
                "mode": self.mode, "warnings": list(self.warnings)}


def _progress(progress, fraction, message):
    if progress is not None:
        progress.update(fraction, message)


def point_spacing(points, tree=None, neighbours: int = 6, at=None) -> np.ndarray:
    """Local spacing: mean distance to the ``neighbours`` nearest other points, at each
    point (or only at the points indexed by ``at``)."""
    from scipy.spatial import cKDTree  # lazy: heavy (scipy), not needed by --help
    points = np.asarray(points, np.float64)
    if tree is None:
        tree = cKDTree(points)
    query = points if at is None else points[at]
    k = min(neighbours + 1, len(points))
    if k < 2 or len(query) == 0:
        return np.ones(len(query))
    dist, _ = tree.query(query, k=k, workers=-1)
    spacing = dist[:, 1:].mean(axis=1)
    # Duplicated points give zero spacing; fall back on the median.
    median = np.median(spacing[spacing > 0]) if np.any(spacing > 0) else 1.0
    return np.where(spacing > 0, spacing, median)


def smoothed_spacing(points, tree, neighbours: int = 6, every: int = 8, smooth: int = 16) -> np.ndarray:
    """The local spacing as a smooth field: a value for each point.

    One point in ``every`` along the tree's own order (``tree.indices``, which keeps
    neighbours together) is a sample; its value is the median point spacing over its
    ``smooth`` nearest samples, about ``every`` × ``smooth`` points around it, and the
    points between two samples in that order take the earlier one's. Unsmoothed, the
    spacing varies by some 10% from point to point and a rim point's is inflated (half
    its neighbourhood is empty), which moved the far threshold by a face or two exactly
    where the cocoon starts. Queries in the tree's order run three times faster than in
    random order.
    """
    from scipy.spatial import cKDTree  # lazy: heavy (scipy), not needed by --help
    step = int(max(1, min(every, len(points) // 1000)))
    sample = tree.indices[::step]
    spacing = point_spacing(points, tree, neighbours, at=sample)
    _, near = cKDTree(points[sample]).query(points[sample], k=min(smooth, len(sample)), workers=-1)
    smoothed = np.median(spacing[near.reshape(len(sample), -1)], axis=1)
    field = np.empty(len(points))
    field[tree.indices] = np.repeat(smoothed, step)[:len(points)]
    return field


def _edges(triangles, vertex_count):
    """Unique undirected edges: (their vertex pairs (E,2), each face's three edge ids (M,3),
    the number of faces on each edge (E,))."""
    ends = np.stack([triangles, np.roll(triangles, -1, axis=1)], -1).reshape(-1, 2)  # 01, 12, 20
    ends.sort(axis=1)
    unique, inverse = np.unique(ends[:, 0] * vertex_count + ends[:, 1], return_inverse=True)
    pairs = np.stack([unique // vertex_count, unique % vertex_count], 1)
    return pairs, inverse.reshape(len(triangles), 3), np.bincount(inverse, minlength=len(unique))


def face_distances(vertices, triangles, points, tree, options: TrimOptions, edges=None):
    """Distance to the points, in local spacings, at each face's vertices, edge midpoints
    and centroid: ``(M,7)``; and the spacing at each centroid ``(M,)``. ``edges``: the
    mesh's ``(vertex pairs, each face's edge ids)`` if already known.

    Vertices and midpoints are shared by neighbouring faces, so 1M faces cost about
    3M queries, not 7M. Far queries are slow in a KD-tree and need no exact answer:
    the search stops at ``certain_spacing`` × a generous spacing (score 1e6 beyond).
    """
    n = len(vertices)
    edges, face_edges = edges if edges is not None else _edges(triangles, n)[:2]
    queries = np.concatenate([vertices, 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]]),
                              vertices[triangles].mean(axis=1)])
    field = smoothed_spacing(points, tree, options.spacing_neighbours)
    generous = 2.0 * np.quantile(field, 0.999)
    dist, nearest = tree.query(queries, k=1, workers=-1,
                               distance_upper_bound=options.certain_spacing * generous)
    found = np.isfinite(dist)
    spacing = np.full(len(queries), generous)
    spacing[found] = field[nearest[found]]
    r = np.minimum(dist / spacing, 1e6)  # finite, for attributes and averages
    at_vertex, at_edge, at_centroid = r[:n], r[n:n + len(edges)], r[n + len(edges):]
    per_face = np.concatenate([at_vertex[triangles], at_edge[face_edges], at_centroid[:, None]], axis=1)
    return per_face, spacing[n + len(edges):]


def area_median(values, weights=_SAMPLE_WEIGHTS):
    """Per row of ``values`` (M,K): the value below which half the weight lies."""
    order = np.argsort(values, axis=1)
    ranked = np.take_along_axis(values, order, axis=1)
    below = np.cumsum(weights[order], axis=1)
    pick = np.minimum((below < 0.5 - 1e-9).sum(axis=1), values.shape[1] - 1)
    return ranked[np.arange(len(values)), pick]


def _robust_spread(reference):
    """(median, scaled MAD) of ``reference``."""
    median = np.median(reference)
    return float(median), float(1.4826 * np.median(np.abs(reference - median)))


def _below(values, median, mad, mads):
    """Values below median - mads × mad; none when there is no spread (quantised values)."""
    if not np.isfinite(mad) or mad <= 0:
        return np.zeros(len(values), bool)
    return values < median - mads * mad


def _depth_buffers(points, cameras: list, max_points: int, seed: int = 0):
    """Per camera, the nearest observed depth on a coarse image grid.

    Cells hold about four points each, so the buffer is dense where the cloud
    is and empty (no information) where it is not. Returns one
    (depth grid, cell size in pixels) per camera.
    """
    if len(points) > max_points:
        points = points[np.random.default_rng(seed).choice(len(points), max_points, replace=False)]
    buffers = []
    for camera in cameras:
        pixels, z = camera.project(points)
        seen = camera.inside(pixels, z) & (z > 1e-9)
        pixels, z = pixels[seen], z[seen]
        w, h = float(camera.width), float(camera.height)
        cells = max(len(z) / 4.0, 1.0)
        cell = max(np.sqrt(w * h / cells), 4.0)  # pixels per cell side
        gw, gh = int(np.ceil(w / cell)), int(np.ceil(h / cell))
        grid = nearest_depth_grid(pixels, z, gw, gh, cell)
        # A few cells inside a dense cloud are empty by chance: fill those that are
        # mostly surrounded (not the cloud's rim, beyond which the cocoon hangs).
        padded = np.pad(grid, 1, constant_values=np.inf)
        around = np.stack([padded[i:i + gh, j:j + gw] for i in range(3) for j in range(3)
                           if (i, j) != (1, 1)])
        surrounded = np.isfinite(around).sum(axis=0) >= 6
        fill = ~np.isfinite(grid) & surrounded
        grid[fill] = around.min(axis=0)[fill]
        buffers.append((grid, cell))
    return buffers


def camera_support(centroids, spacing, points, cameras: list, max_points: int = 200_000):
    """For each centroid: (cameras that see it on the observed surface, cameras that saw
    through it to a surface behind). Faces behind the observed surface count in neither."""
    buffers = _depth_buffers(np.asarray(points, np.float64), cameras, max_points)
    seen = np.zeros(len(centroids), np.int32)
    through = np.zeros(len(centroids), np.int32)
    for camera, (grid, cell) in zip(cameras, buffers):
        pixels, z = camera.project(centroids)
        ok = z > 1e-9
        zs = np.where(ok, z, 1.0)
        u, v = np.where(ok, pixels[:, 0], 0.0), np.where(ok, pixels[:, 1], 0.0)
        ok &= (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        gi = np.clip((v // cell).astype(np.int64), 0, grid.shape[0] - 1)
        gj = np.clip((u // cell).astype(np.int64), 0, grid.shape[1] - 1)
        observed = grid[gi, gj]
        ok &= np.isfinite(observed)
        # Depth tolerance: the cell's footprint (a sloped surface spans it) plus noise.
        f = 0.5 * (camera.fx + camera.fy)
        tol = 2.0 * cell * zs / f + 3.0 * spacing
        seen += ok & (np.abs(z - observed) <= tol)
        through += ok & (z < observed - tol)
    return seen, through


def _vertex_components(triangles, vertex_count, faces_mask):
    """Component label per face (faces sharing a vertex are connected) among ``faces_mask``."""
    from scipy.sparse import coo_matrix  # lazy: heavy (scipy), not needed by --help
    from scipy.sparse.csgraph import connected_components  # lazy: heavy (scipy), not needed by --help
    tris = triangles[faces_mask]
    rows = np.concatenate([tris[:, 0], tris[:, 1]])
    cols = np.concatenate([tris[:, 1], tris[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)),
                       shape=(vertex_count, vertex_count))
    _, labels = connected_components(graph, directed=False)
    out = np.full(len(triangles), -1, np.int64)
    out[faces_mask] = labels[tris[:, 0]]
    return out


def drop_small_pieces(triangles, vertex_count, areas, kept, min_fraction):
    """``kept`` without its pieces smaller than ``min_fraction`` × the largest piece's area."""
    if not kept.any():
        return kept.copy()
    labels = _vertex_components(triangles, vertex_count, kept)
    piece_area = np.bincount(labels[kept], weights=areas[kept])
    big = piece_area >= min_fraction * piece_area.max()
    return kept & big[np.maximum(labels, 0)]


def largest_piece(vertices, triangles, faces_mask=None) -> np.ndarray:
    """Mask of the faces in the largest (by area) connected piece; faces are connected
    where they touch in space (:func:`weld_positions`), whatever their vertex indices."""
    triangles = np.asarray(triangles, np.int64)
    mask = np.ones(len(triangles), bool) if faces_mask is None else np.asarray(faces_mask, bool)
    if not mask.any():
        return mask.copy()
    areas = face_geometry(vertices, triangles).areas
    labels = _vertex_components(weld_positions(vertices)[triangles], len(vertices), mask)
    piece_area = np.bincount(labels[mask], weights=areas[mask])
    return mask & (labels == int(np.argmax(piece_area)))


def long_faces(vertices, triangles, max_length: float) -> np.ndarray:
    """Mask of the faces with an edge longer than ``max_length``."""
    triangles = np.asarray(triangles, np.int64)
    if len(triangles) == 0:
        return np.zeros(0, bool)
    return face_geometry(vertices, triangles).longest_edges > max_length


class EdgeRegions:
    """Faces joined across shared edges, for regions of faces and the mesh's open border."""

    def __init__(self, triangles):
        m = len(triangles)
        self.pairs, self.face_edges, count = _edges(triangles, int(triangles.max()) + 1)
        face_edges = self.face_edges
        self.on_border = (count[face_edges] == 1).any(axis=1)  # an edge of this face only
        # Faces on the same edge, one pair per consecutive two (a non-manifold edge chains them).
        edge_of = face_edges.ravel()
        face_of = np.repeat(np.arange(m), 3)
        order = np.argsort(edge_of, kind="stable")
        edge_of, face_of = edge_of[order], face_of[order]
        same = edge_of[1:] == edge_of[:-1]
        self.a, self.b = face_of[:-1][same], face_of[1:][same]
        self.count = m

    def label(self, mask):
        """Region label of each face among ``mask`` (faces outside get labels of their own)."""
        from scipy.sparse import coo_matrix  # lazy: heavy (scipy), not needed by --help
        from scipy.sparse.csgraph import connected_components  # lazy: heavy (scipy), not needed by --help
        inside = mask[self.a] & mask[self.b]
        graph = coo_matrix((np.ones(int(inside.sum()), np.int8), (self.a[inside], self.b[inside])),
                           shape=(self.count, self.count))
        return connected_components(graph, directed=False)[1]

    def touching(self, region, mask, other):
        """Per region label: a face of ``mask`` shares an edge with a face of ``other``."""
        touches = np.zeros(self.count, bool)
        for p, q in ((self.a, self.b), (self.b, self.a)):
            hit = mask[p] & other[q]
            touches[region[p[hit]]] = True
        return touches


def stretched_regions_at_border(regions: EdgeRegions, long, removed):
    """The ``long`` faces whose region (long faces sharing edges) reaches the mesh's open
    border or a ``removed`` face: taking such a region off moves the border; taking off
    a region enclosed by other faces would open a hole."""
    if not long.any():
        return long.copy()
    region = regions.label(long)
    reaches = regions.touching(region, long, removed)
    reaches[region[long & regions.on_border]] = True
    return long & reaches[region]


def small_holes(regions: EdgeRegions, cocoon, areas, fraction, near=None):
    """The ``cocoon`` faces whose region (sharing edges) is a hole in the kept surface: it
    borders kept faces, does not reach the open border, holds less than ``fraction`` of the
    kept area, and (if ``near`` is given) lies all within it. That is a gap in the points
    over real surface, not a cocoon, which wraps the model and strays far from it."""
    if not cocoon.any():
        return cocoon.copy()
    region = regions.label(cocoon)
    area = np.bincount(region[cocoon], weights=areas[cocoon], minlength=regions.count)
    hole = regions.touching(region, cocoon, ~cocoon) & (area < fraction * areas[~cocoon].sum())
    hole[region[cocoon & regions.on_border]] = False
    if near is not None:
        hole[region[cocoon & ~near]] = False
    return cocoon & hole[region]


def teeth_of_the_cut(triangles, vertex_count, cocoon, rounds: int = 10):
    """Kept faces whose three corners all lie on cocoon faces (repeated until none is
    left). They are the ragged cut's teeth, and Blender's Edit mode, which selects a face
    when all its vertices are, would show them selected in the preview while Apply kept
    them."""
    cocoon = cocoon.copy()
    teeth = np.zeros(len(triangles), bool)
    for _ in range(rounds):
        corner = np.zeros(vertex_count, bool)
        corner[triangles[cocoon].ravel()] = True
        new = ~cocoon & corner[triangles].all(axis=1)
        if not new.any():
            break
        cocoon |= new
        teeth |= new
    return teeth


def classify(vertices, triangles, points=None, cameras: list | None = None,
             density=None, options: TrimOptions | None = None, progress=None,
             reference: dict | None = None) -> TrimResult:
    """Label each triangle as cocoon (True) or surface.

    ``vertices`` (N,3), ``triangles`` (M,3) in the points' coordinates;
    ``points`` (K,3) the supporting cloud (None: geometric criteria only);
    ``cameras`` optional; ``density`` optional (N,) Poisson density per vertex (used in
    geometric mode); ``reference`` the :attr:`TrimResult.reference` of the run that
    trimmed this mesh (geometric mode).
    """
    options = options or TrimOptions()
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    # Topology by position: a textured mesh is split at its UV seams (one vertex copy per
    # chart), and its charts are neither loose pieces nor the borders of regions. Faces keep
    # their order and their geometry (a welded index points at a vertex in the same place).
    triangles = weld_positions(vertices)[np.asarray(triangles, np.int64).reshape(-1, 3)]
    m = len(triangles)
    warnings = []
    if m == 0:
        empty = np.zeros(0)
        return TrimResult(np.zeros(0, bool), empty, np.zeros(0, np.uint8), empty, "geometric",
                          ["the mesh has no faces: nothing to trim"])
    _progress(progress, 0.02, "measuring faces")
    centroids, _normals, areas, longest = face_geometry(vertices, triangles)
    regions = EdgeRegions(triangles)
    reasons = np.zeros(m, np.uint8)
    views = None
    have_points = points is not None and len(points) >= 4
    if points is not None and not have_points:
        warnings.append("the point cloud has fewer than 4 points: not used")

    if have_points:
        from scipy.spatial import cKDTree  # lazy: heavy (scipy), not needed by --help
        points = np.asarray(points, np.float64).reshape(-1, 3)
        _progress(progress, 0.05, "indexing the point cloud")
        tree = cKDTree(points)
        _progress(progress, 0.15, "distance from faces to points, over their area, in point spacings")
        distances, spacing = face_distances(vertices, triangles, points, tree, options,
                                            (regions.pairs, regions.face_edges))
        score = area_median(distances)
        surface = score <= options.near_spacing
        surface_area = areas[surface].sum() / max(areas.sum(), 1e-300)
        if surface_area < options.min_surface_fraction:
            warnings.append(
                f"only {surface_area:.1%} of the mesh's area lies near the point cloud: the mesh "
                "and the points do not belong together (or are in different coordinates); "
                "nothing was marked")
            return TrimResult(np.zeros(m, bool), score, reasons, areas, "points", warnings)
        cocoon = score > options.far_spacing
        reasons[cocoon] |= FAR
        mode = "points"
        if cameras is not None and len(cameras) and options.use_cameras:
            mode = "points+cameras"
            _progress(progress, 0.60, "camera support")
            # Only just beyond far can the cameras change the label.
            idx = np.flatnonzero(cocoon & (score <= options.certain_spacing))
            seen, through = camera_support(centroids[idx], spacing[idx], points, cameras,
                                           options.depth_points)
            views = np.full(m, -1, np.int32)
            views[idx] = seen
            supported = (seen >= options.min_views) & (seen > through)
            cocoon[idx[supported]] = False
            reasons[idx[~supported]] |= UNSEEN
        elif cameras is not None and options.use_cameras:
            warnings.append("no cameras found: camera support not used")
    else:
        mode = "geometric"
        face_density = None
        if density is not None and options.use_density:
            density = np.asarray(density, np.float64).ravel()
            if len(density) == len(vertices) and np.isfinite(density).all():
                face_density = density[triangles].mean(axis=1)
            else:
                warnings.append("the density attribute does not match the vertices: not used")
        warnings.append("no point cloud: geometric criteria only (face size"
                        + (", Poisson density" if face_density is not None else "")
                        + "); distance and camera support were not used")
        reference = dict(reference or {})
        edge = reference.setdefault("median_edge", float(np.median(longest)))
        score = longest / edge
        low = np.zeros(m, bool)
        if face_density is not None:
            if "density_median" not in reference:
                reference["density_median"], reference["density_mad"] = _robust_spread(face_density)
            low = _below(face_density, reference["density_median"], reference["density_mad"],
                         options.density_mads)
        long = score > options.long_edge_factor
        # A suspect face beside ordinary ones, and not very long, is the surface's own border face.
        ordinary = np.zeros(len(vertices), bool)
        ordinary[triangles[~low & ~long].ravel()] = True
        border = ordinary[triangles].any(axis=1) & (score <= 2 * options.long_edge_factor)
        low &= ~border
        reasons[low] |= LOW_DENSITY
        _progress(progress, 0.50, "regions of long faces")
        long = stretched_regions_at_border(regions, long & ~border & ~low, low)
        reasons[long] |= LONG
        cocoon = low | long

    _progress(progress, 0.80, "the cut's teeth go")
    teeth = teeth_of_the_cut(triangles, len(vertices), cocoon)
    reasons[teeth] |= TOOTH
    cocoon |= teeth
    _progress(progress, 0.88, "dropping loose pieces")
    kept = drop_small_pieces(triangles, len(vertices), areas, ~cocoon, options.min_piece_fraction)
    reasons[~cocoon & ~kept] |= LOOSE
    cocoon = ~kept
    _progress(progress, 0.94, "small holes stay")
    cocoon &= ~small_holes(regions, cocoon, areas, options.min_hole_fraction,
                           score <= options.certain_spacing if have_points else None)
    reasons[~cocoon] = 0
    _progress(progress, 1.0, f"{cocoon.sum()} of {m} triangles are cocoon")  # a caller with polygons says faces
    return TrimResult(cocoon, score, reasons, areas, mode, warnings, views,
                      reference if mode == "geometric" else {})
