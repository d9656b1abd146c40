"""Colours that agree across seams, and faces no photo sees.

Global levelling (Waechter, Moehrle and Goesele, "Let There Be Color!", ECCV 2014, section
5): each photo first gets one colour offset (its exposure and white balance relative to the
others, :func:`.view_selection.photo_offsets`, from every face that several photos see), then
every mesh vertex one adjustment per photo that paints a face around it
(:func:`global_adjustment`), which levels what varies across a photo (vignetting, the water's
colour over distance). Painting interpolates the three corner adjustments of a face's own
photo over its texels. Faces no photo sees take the colour diffused from their neighbours
(:func:`fill_unseen`).

Colours are compared in the log of linear light (the photos decoded from sRGB): there an
exposure or white-balance difference between two photos is one additive constant per channel,
for dark and bright texels alike, where an additive one in sRGB would over-correct the dark ones.
Why these weights and seam samples: docs/decisions/texture-levelling.md.
"""

from __future__ import annotations

import numpy as np

from ..deps import cv2 as _cv2
from .projection import sample_bilinear

SEAM_SAMPLES = 3  # points per seam edge where both sides are compared
SEAM_BLUR = 1.5  # Gaussian sigma (statistics-image pixels) before sampling seams: compares local means
OUTLIER_SPREADS = 3.0  # seam points whose difference exceeds this many robust spreads are left out
LOG_FLOOR = 2e-3  # linear light added before the log, so near-black texels (sRGB ~4/255) do not dominate


def srgb_to_linear(values):
    """Linear light 0..1 of sRGB values 0..255 (IEC 61966-2-1)."""
    v = np.asarray(values, np.float32) / np.float32(255.0)
    return np.where(v <= 0.04045, v / np.float32(12.92), ((v + np.float32(0.055)) / np.float32(1.055)) ** 2.4)


def linear_to_srgb(linear):
    """sRGB values 0..255 (float, clipped) of linear light."""
    v = np.clip(np.asarray(linear, np.float32), 0, 1)
    return 255.0 * np.where(v <= 0.0031308, v * np.float32(12.92), 1.055 * np.power(v, 1 / 2.4) - 0.055)


SRGB_TO_LINEAR = srgb_to_linear(np.arange(256)).astype(np.float32)  # a table for uint8 photos


def to_log(linear):
    return np.log(np.asarray(linear, np.float64) + LOG_FLOOR)


LOG_OF_SRGB8 = np.log(SRGB_TO_LINEAR + LOG_FLOOR).astype(np.float32)  # log light of each uint8 value
_LINEAR_STEPS = 65535  # a table from linear light to uint8 sRGB: finer than sRGB's darkest step (3e-4)
_LINEAR_TO_SRGB8 = np.rint(linear_to_srgb(np.arange(_LINEAR_STEPS + 1) / _LINEAR_STEPS)).astype(np.uint8)


def log_to_srgb8(log):
    """uint8 sRGB of log linear light (rounded, clipped), through a table."""
    linear = np.exp(np.asarray(log, np.float32)) - np.float32(LOG_FLOOR)
    index = np.clip(np.rint(linear * _LINEAR_STEPS), 0, _LINEAR_STEPS).astype(np.int32)
    return _LINEAR_TO_SRGB8[index]


def corner_variables(src_faces, labels):
    """((F,3) index of the (vertex, label) adjustment of each corner, -1 on unlabelled faces;
    number of variables)."""
    labelled = labels >= 0
    n_labels = int(labels.max()) + 1 if labelled.any() else 1
    keys = src_faces[labelled].astype(np.int64) * n_labels + labels[labelled, None]
    unique, inverse = np.unique(keys.ravel(), return_inverse=True)
    variables = np.full(src_faces.shape, -1, np.int64)
    variables[labelled] = inverse.reshape(-1, 3)
    return variables, len(unique)


def seam_edges(pairs, edge_vertices, labels):
    """The pairs of faces painted from different photos: (face pairs (S,2), their edge (S,2))."""
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    seam = (la >= 0) & (lb >= 0) & (la != lb)
    return pairs[seam], edge_vertices[seam]


def sample_seams(vertices, seam_pairs, seam_vertices, labels, cameras, images):
    """Log colours of both sides at SEAM_SAMPLES points along each seam edge, each side in its
    own photo's statistics image: ((S,k,3), (S,k,3), valid (S,k), fractions (k,))."""
    fractions = (np.arange(SEAM_SAMPLES) + 0.5) / SEAM_SAMPLES
    ends = vertices[seam_vertices]  # (S,2,3)
    points = ends[:, None, 0] * (1 - fractions)[None, :, None] + ends[:, None, 1] * fractions[None, :, None]
    points = points.reshape(-1, 3)
    colours, valid = [], np.ones(len(points), bool)
    blurred = {}  # a photo on both sides of seams is blurred once
    for side in (0, 1):
        label = np.repeat(labels[seam_pairs[:, side]], SEAM_SAMPLES)
        colour = np.zeros((len(points), 3), np.float32)
        for camera_index in np.unique(label):
            stats = images[camera_index]
            here = np.flatnonzero(label == camera_index)
            if stats is None:
                valid[here] = False
                continue
            pixels, depth = cameras[camera_index].project(points[here])
            pixels = pixels * stats.scale - 0.5
            h, w = stats.image.shape[:2]
            valid[here] &= (depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] <= w - 1) & (
                pixels[:, 1] <= h - 1)
            if camera_index not in blurred:
                blurred[camera_index] = _cv2().GaussianBlur(stats.image, (0, 0), SEAM_BLUR)
            colour[here] = to_log(sample_bilinear(blurred[camera_index], pixels))
        colours.append(colour.reshape(-1, SEAM_SAMPLES, 3))
    return colours[0], colours[1], valid.reshape(-1, SEAM_SAMPLES), fractions


def _corner_of(src_faces, face, vertex):
    """Which corner (0..2) of ``face`` is ``vertex``, per row."""
    return np.argmax(src_faces[face] == vertex[:, None], axis=1)


def global_adjustment(vertices, src_faces, pairs, edge_vertices, labels, cameras, images, offsets,
                      regulariser: float = 1.0, damping: float = 0.3, iterations: int = 1000):
    """Per-corner adjustment variables and their solved values: ((F,3) variable index, (n,3) log
    adjustments, figures), on top of the photos' ``offsets`` (V,3).

    Sparse least squares (``scipy.sparse.linalg.lsqr``) of three kinds of rows:

    * along every seam edge (two faces painted from different photos), at ``SEAM_SAMPLES``
      points, both photos' colours plus their adjustments (interpolated along the edge) agree;
      the colours are local means (the statistics images blurred by ``SEAM_BLUR`` pixels), and
      seam points whose two colours differ far more than the others' are left out;
    * along every edge inside one photo's patch, the adjustments at its two ends agree, with
      weight ``regulariser``, so a patch's adjustment varies slowly;
    * every adjustment is pulled towards zero with weight ``damping`` (LSQR's ``damp``): where
      the seams give no clear evidence the photo's own colours stay (Waechter has no such term:
      without the per-photo offsets, the per-vertex adjustment carries the exposure too).
    """
    import scipy.sparse as sparse  # lazy: heavy (scipy), not needed by --help
    from scipy.sparse.linalg import lsqr  # lazy: heavy (scipy), not needed by --help
    variables, n = corner_variables(src_faces, labels)
    seam_pairs, seam_vertices = seam_edges(pairs, edge_vertices, labels)
    figures = {"seam_edges": int(len(seam_pairs)), "adjustment_variables": int(n)}
    if not len(seam_pairs) or not n:
        return variables, np.zeros((n, 3)), figures
    side_a, side_b, valid, fractions = sample_seams(vertices, seam_pairs, seam_vertices, labels, cameras, images)
    raw_step = float(np.abs(side_b - side_a)[valid].mean()) if valid.any() else 0.0
    side_a = side_a + offsets[labels[seam_pairs[:, 0]]][:, None, :]
    side_b = side_b + offsets[labels[seam_pairs[:, 1]]][:, None, :]
    # Points where the two photos disagree far beyond the usual (fine texture seen at different
    # resolutions, an edge half hidden in one photo) would drag whole patches: left out.
    difference = np.abs(side_b - side_a).max(axis=2)
    if valid.any():
        spread = 1.4826 * float(np.median(difference[valid]))
        valid &= difference <= max(OUTLIER_SPREADS * spread, 0.1)
    rows, cols, vals = [], [], []
    # Seam rows: (1-t) g[v1,a] + t g[v2,a] - (1-t) g[v1,b] - t g[v2,b] = c_b(t) - c_a(t).
    edge, sample = np.nonzero(valid)
    t = fractions[sample]
    weight = 1.0 / np.sqrt(SEAM_SAMPLES)  # each seam edge counts as one equation
    row = np.arange(len(edge))
    for side, sign in ((0, 1.0), (1, -1.0)):
        face = seam_pairs[edge, side]
        for end, share in ((0, 1 - t), (1, t)):
            corner = _corner_of(src_faces, face, seam_vertices[edge, end])
            rows.append(row)
            cols.append(variables[face, corner])
            vals.append(sign * weight * share)
    rhs = weight * (side_b[edge, sample] - side_a[edge, sample]).astype(np.float64)
    # Regulariser rows: g[u,l] - g[v,l] = 0 along every edge of a labelled face.
    corners = variables[labels >= 0]
    links = np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]])
    links = np.unique(np.sort(links, axis=1), axis=0)
    links = links[links[:, 0] != links[:, 1]]
    first = len(edge)
    link_rows = first + np.arange(len(links))
    rows += [link_rows, link_rows]
    cols += [links[:, 0], links[:, 1]]
    vals += [np.full(len(links), regulariser), np.full(len(links), -regulariser)]
    matrix = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                               shape=(first + len(links), n))
    adjustment = np.zeros((n, 3))
    steps = []
    for channel in range(3):
        b = np.zeros(matrix.shape[0])
        b[:first] = rhs[:, channel]
        solution = lsqr(matrix, b, atol=1e-6, btol=1e-6, iter_lim=iterations, damp=damping)
        adjustment[:, channel] = solution[0]
        steps.append(int(solution[2]))
    figures.update({"seam_step_log": raw_step,
                    "seam_step_log_photo_levelled": float(np.abs(side_b - side_a)[valid].mean()),
                    "lsqr_iterations": steps})
    return variables, adjustment, figures


def face_mean_adjustment(variables, adjustment):
    """(F,3) mean of each face's three corner adjustments (0 on unlabelled faces)."""
    out = np.zeros((len(variables), 3))
    labelled = variables[:, 0] >= 0
    out[labelled] = adjustment[variables[labelled]].mean(axis=1)
    return out


def fill_unseen(face_colour, known, pairs, fallback=None):
    """(colours (F,3) for every face, faces that took the fallback): the known ones kept, the others the
    harmonic interpolation over the face adjacency graph (Laplace's equation with the known
    faces fixed, ``scipy.sparse.linalg.spsolve``). A piece of the mesh that no known face
    touches takes ``fallback`` (F,3; the mesh's vertex colours, where there are any), else
    the known faces' mean."""
    import scipy.sparse as sparse  # lazy: heavy (scipy), not needed by --help
    from scipy.sparse.csgraph import connected_components  # lazy: heavy (scipy), not needed by --help
    from scipy.sparse.linalg import spsolve  # lazy: heavy (scipy), not needed by --help
    colour = np.array(face_colour, np.float64)
    unknown = np.flatnonzero(~known)
    if not len(unknown):
        return colour, 0
    n = len(known)
    links = np.concatenate([pairs, pairs[:, ::-1]])
    adjacency = sparse.csr_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(n, n))
    among = adjacency[unknown][:, unknown]
    to_known = adjacency[unknown][:, np.flatnonzero(known)]
    pieces, piece = connected_components(among, directed=False)
    anchored = np.zeros(pieces, bool)
    anchored[piece[np.asarray(to_known.sum(axis=1)).ravel() > 0]] = True
    stranded = ~anchored[piece]
    if stranded.any():  # no seen face to diffuse from: the mesh's own colours, else the mean
        if fallback is not None:
            colour[unknown[stranded]] = fallback[unknown[stranded]]
        else:
            colour[unknown[stranded]] = colour[known].mean(axis=0) if known.any() else to_log(0.2)
    solve = unknown[~stranded]
    if len(solve):
        fixed = np.ones(n, bool)
        fixed[solve] = False
        degree = np.asarray(adjacency[solve].sum(axis=1)).ravel()
        system = (sparse.diags(degree) - adjacency[solve][:, solve]).tocsc()
        right = adjacency[solve][:, np.flatnonzero(fixed)] @ colour[fixed]
        colour[solve] = np.asarray(spsolve(system, right)).reshape(len(solve), 3)
    return colour, int(stranded.sum())


def vertex_colours(src_faces, face_colour, n_vertices):
    """(V,3) mean colour of the faces around each vertex."""
    corners = src_faces.ravel()
    sums = np.stack([np.bincount(corners, np.repeat(face_colour[:, c], 3), minlength=n_vertices)
                     for c in range(3)], axis=1)
    counts = np.bincount(src_faces.ravel(), minlength=n_vertices)[:, None]
    return sums / np.maximum(counts, 1)
