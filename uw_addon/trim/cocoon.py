"""Cocoon trimming: find the extrapolated faces that Poisson meshing wraps around a model.

Arrays in, a per-face label and score out; no ``bpy`` here (:mod:`uw_addon.blender.trim`
is the scene side). Measured on a synthetic survey (seabed and dome, 25 cameras, Poisson
closing the surface): spurious faces were 8% of the faces but 35% of the area; the
area-weighted F1 of the removed faces was 0.99 for "distance above 2x the median point
spacing" at 0.2% and 1% depth noise, 0.96 for depth-map support below one view, 0.90 for
a longest edge above 2x the median, and at best 0.97 for a density quantile, whose best
value moved from 0.10 to 0.05 when only the noise changed (not robust). Hence the order
of the criteria:

1. distance from the face to the nearest support point, in units of the local
   point spacing (robust: the main criterion);
2. camera support: the face is inside a camera's image, in front of it, and at
   the depth the camera observed there (a face in front of the observed surface
   is free space the camera saw through; one behind it was never seen);
3. Poisson density below its own distribution (taken over the faces that are
   surely surface, so that a second run sees the same statistics);
4. face size: a longest edge far above the surface faces' median.

Distance decides alone far from the points; in the band just beyond the points,
a face goes when the weaker criteria agree. Then the kept region grows by a
ring of faces (the surface's own border faces stay) and kept pieces much
smaller than the largest one are dropped. Without a point cloud only criteria
3 and 4 apply, and the result says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry.mesh import face_geometry, weld_positions
from ..geometry.raster import nearest_depth_grid

# Reason bits in ``TrimResult.reasons`` (why a face was called cocoon).
FAR = 1           # far from the points (in spacings)
UNSEEN = 2        # no camera sees it on the observed surface
LOW_DENSITY = 4   # Poisson density low for this mesh
LONG = 8          # longest edge long for this mesh
LOOSE = 16        # in a small piece cut off from the model


@dataclass
class TrimOptions:
    """Thresholds of the cocoon test; the defaults are meant to work untuned."""

    near_spacing: float = 2.0       # closer than this (in point spacings): surface
    far_spacing: float = 3.0        # beyond: cocoon unless a camera sees it on the surface
    certain_spacing: float = 8.0    # beyond: cocoon whatever the cameras say
    spacing_neighbours: int = 6     # local spacing = mean distance to this many neighbours
    use_cameras: bool = True
    min_views: int = 1              # cameras that must see a face on the surface to keep it
    use_density: bool = True
    density_mads: float = 4.0       # low density: this many MADs below the surface's median
    long_edge_factor: float = 4.0   # long face: longest edge above this × the surface's median
    grow_rings: int = 1             # rings of faces added back around the kept region
    min_piece_fraction: float = 0.02  # kept pieces below this × largest piece's area go
    min_surface_fraction: float = 0.1  # less surface area than this near the points: wrong pairing
    depth_points: int = 200_000     # support points projected per camera for its depth buffer


@dataclass
class TrimResult:
    cocoon: np.ndarray      # (M,) bool: the face is extrapolated geometry
    score: np.ndarray       # (M,) distance to the points in spacings (geometric mode: edge ratio)
    reasons: np.ndarray     # (M,) uint8 bit set of FAR, UNSEEN, LOW_DENSITY, LONG, LOOSE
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
        return float(self.area[self.cocoon].sum()) / total if total > 0 else 0.0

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
    from scipy.spatial import cKDTree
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


def distance_in_spacings(centroids, points, tree, neighbours, certain):
    """Distance from each centroid to its nearest point, over that point's spacing.

    Far queries are slow in a KD-tree and need no exact answer: the search stops
    at ``certain`` × (a generous spacing), beyond which the score is 1e6.
    Spacing is only measured at the points that are someone's nearest.
    """
    sample = np.random.default_rng(0).choice(len(points), min(len(points), 20_000), replace=False)
    generous = 2.0 * np.quantile(point_spacing(points, tree, neighbours, at=sample), 0.999)
    dist, nearest = tree.query(centroids, k=1, workers=-1, distance_upper_bound=certain * generous)
    found = np.isfinite(dist)
    used, inverse = np.unique(nearest[found], return_inverse=True)
    spacing = np.full(len(centroids), generous)
    spacing[found] = point_spacing(points, tree, neighbours, at=used)[inverse]
    return np.minimum(dist / spacing, 1e6), spacing  # finite, for attributes and averages


def _robust_spread(reference):
    """(median, scaled MAD) of ``reference``."""
    median = np.median(reference)
    return float(median), float(1.4826 * np.median(np.abs(reference - median)))


def _below(values, median, mad, mads):
    """Values below median - mads × mad; none when there is no spread (quantised values)."""
    if not np.isfinite(mad) or mad <= 0:
        return np.zeros(len(values), bool)
    return values < median - mads * mad


def _robust_low(values, reference, mads):
    """Values below median - mads × (scaled MAD) of ``reference``."""
    return _below(values, *_robust_spread(reference), mads)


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
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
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


def grow(triangles, vertex_count, kept, allowed, rings):
    """Add to ``kept`` the ``allowed`` faces within ``rings`` vertex rings of it."""
    kept = kept.copy()
    for _ in range(rings):
        touched = np.zeros(vertex_count, bool)
        touched[triangles[kept].ravel()] = True
        added = touched[triangles].any(axis=1) & allowed & ~kept
        if not added.any():
            break
        kept |= added
    return kept


def classify(vertices, triangles, points=None, cameras: list | None = None,
             density=None, options: TrimOptions | None = None, progress=None,
             reference: dict | None = None) -> TrimResult:
    """Label each triangle as cocoon (True) or surface.

    ``vertices`` (N,3), ``triangles`` (M,3) in the points' coordinates;
    ``points`` (K,3) the supporting cloud (None: geometric criteria only);
    ``cameras`` optional; ``density`` optional (N,) Poisson density per vertex;
    ``reference`` the :attr:`TrimResult.reference` of the run that trimmed this mesh.
    """
    options = options or TrimOptions()
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, np.int64).reshape(-1, 3)
    m = len(triangles)
    warnings = []
    if m == 0:
        empty = np.zeros(0)
        return TrimResult(np.zeros(0, bool), empty, np.zeros(0, np.uint8), empty, "geometric",
                          ["the mesh has no faces: nothing to trim"])
    _progress(progress, 0.02, "measuring faces")
    centroids, _normals, areas, longest = face_geometry(vertices, triangles)
    face_density = None
    if density is not None and options.use_density:
        density = np.asarray(density, np.float64).ravel()
        if len(density) == len(vertices) and np.isfinite(density).all():
            face_density = density[triangles].mean(axis=1)
        else:
            warnings.append("the density attribute does not match the vertices: not used")

    reasons = np.zeros(m, np.uint8)
    views = None
    have_points = points is not None and len(points) >= 4
    if points is not None and not have_points:
        warnings.append("the point cloud has fewer than 4 points: not used")

    if have_points:
        from scipy.spatial import cKDTree
        points = np.asarray(points, np.float64).reshape(-1, 3)
        _progress(progress, 0.05, "indexing the point cloud")
        tree = cKDTree(points)
        _progress(progress, 0.15, "distance from faces to points, in point spacings")
        score, spacing = distance_in_spacings(centroids, points, tree, options.spacing_neighbours,
                                              options.certain_spacing)
        surface = score <= options.near_spacing
        surface_area = areas[surface].sum() / max(areas.sum(), 1e-300)
        if surface_area < options.min_surface_fraction:
            warnings.append(
                f"only {surface_area:.1%} of the mesh's area lies near the point cloud: the mesh "
                "and the points do not belong together (or are in different coordinates); "
                "nothing was marked")
            return TrimResult(np.zeros(m, bool), score, reasons, areas, "points", warnings)
        candidate = ~surface
        reasons[candidate & (score > options.far_spacing)] |= FAR
        weak_votes = np.zeros(m, np.int8)
        supported = np.zeros(m, bool)
        mode = "points"
        if cameras is not None and len(cameras) and options.use_cameras:
            mode = "points+cameras"
            _progress(progress, 0.60, "camera support")
            # Beyond certain_spacing the cameras cannot change the label: skip those.
            idx = np.flatnonzero(candidate & (score <= options.certain_spacing))
            seen, through = camera_support(centroids[idx], spacing[idx], points, cameras,
                                           options.depth_points)
            views = np.full(m, -1, np.int32)
            views[idx] = seen
            supported[idx] = (seen >= options.min_views) & (seen > through)
            unseen = candidate & ~supported
            reasons[unseen] |= UNSEEN
            weak_votes += unseen
        elif cameras is not None and options.use_cameras:
            warnings.append("no cameras found: camera support not used")
        if face_density is not None:
            low = _robust_low(face_density, face_density[surface], options.density_mads)
            reasons[candidate & low] |= LOW_DENSITY
            weak_votes += candidate & low
        long = longest > options.long_edge_factor * np.median(longest[surface])
        reasons[candidate & long] |= LONG
        weak_votes += candidate & long
        # Far: cocoon unless a camera sees it on the surface; certain: cocoon.
        # In the band between near and far, two weak criteria must agree.
        cocoon = ((score > options.certain_spacing)
                  | ((score > options.far_spacing) & ~supported)
                  | (candidate & (weak_votes >= 2)))
        # Growing back only into faces that are not certainly far.
        allowed = score <= options.certain_spacing
    else:
        mode = "geometric"
        warnings.append("no point cloud: geometric criteria only (face size"
                        + (", Poisson density" if face_density is not None else "")
                        + "); distance and camera support were not used")
        reference = dict(reference or {})
        edge = reference.setdefault("median_edge", float(np.median(longest)))
        score = longest / edge
        cocoon = score > options.long_edge_factor
        reasons[cocoon] |= LONG
        if face_density is not None:
            if "density_median" not in reference:
                reference["density_median"], reference["density_mad"] = _robust_spread(face_density)
            low = _below(face_density, reference["density_median"], reference["density_mad"],
                         options.density_mads)
            reasons[low] |= LOW_DENSITY
            cocoon |= low
        allowed = ~cocoon | (score <= 2 * options.long_edge_factor)

    _progress(progress, 0.80, "growing the kept region")
    # Rings and pieces by position: a textured mesh is split at its UV seams, and its
    # charts are not loose pieces.
    welded = weld_positions(vertices)[triangles]
    kept = grow(welded, len(vertices), ~cocoon, allowed, options.grow_rings)
    _progress(progress, 0.88, "dropping loose pieces")
    pieces_kept = drop_small_pieces(welded, len(vertices), areas, kept,
                                    options.min_piece_fraction)
    reasons[kept & ~pieces_kept] |= LOOSE
    cocoon = ~pieces_kept
    reasons[~cocoon] = 0
    _progress(progress, 1.0, f"{cocoon.sum()} of {m} triangles are cocoon")  # a caller with polygons says faces
    return TrimResult(cocoon, score, reasons, areas, mode, warnings, views,
                      reference if mode == "geometric" else {})
