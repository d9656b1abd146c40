"""The local step of seam levelling: a blend across every seam, after the global levelling.

The global adjustment is smooth, so the two photos of a seam still differ in what it cannot fit
(detail seen at two resolutions, a residual cast, a slight misregistration). Every texel closer
than ``strip`` (in 3D) to a seam of its own photo mixes in the photo on that seam's other side,
levelled with that side's adjustment, at the weight ``0.5 * (1 - distance / strip)``: at the
seam both sides show the same mean, over the strip the mix fades to the face's own photo. The
distance is to the nearest seam point in 3D, so the weight is continuous across the edges
inside a patch. The seam points (``SAMPLES`` per seam edge) are kept in one KD-tree per photo,
so where three photos meet a texel blends with the nearest other side it actually borders.
Why a feathered cross-blend and not Waechter's Poisson editing of the strip:
docs/decisions/texture-levelling.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import levelling
from .projection import centred_pixels, sample_bilinear

SAMPLES = 5          # points per seam edge, ends included
CHUNK = 1 << 21      # texels blended at once


@dataclasses.dataclass
class SeamSide:
    tree: object          # scipy.spatial.cKDTree of the seam points this photo's patches touch
    partner: np.ndarray   # (n,) camera on the seam's other side
    term: np.ndarray      # (n,3) float32 log adjustment of the other side's photo at the point


@dataclasses.dataclass
class Seams:
    sides: dict           # camera index -> SeamSide
    strip: float          # world units
    near: np.ndarray      # (F,) bool: faces with a texel that may be within the strip


def find_seams(vertices, faces, src_faces, pairs, edge_vertices, labels, corner_terms, strip: float):
    """The seam points of a labelling, or None where there is no seam.

    ``vertices``/``faces``: the unwrapped mesh (corner k of a face is ``src_faces[f, k]``);
    ``pairs``/``edge_vertices``: the face adjacency over ``src_faces``; ``corner_terms`` (F,3,3)
    log adjustment per face corner (None: the photos unlevelled)."""
    from scipy.spatial import cKDTree  # lazy: heavy (scipy), not needed by --help
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    seam = (la >= 0) & (lb >= 0) & (la != lb)
    if not seam.any() or strip <= 0:
        return None
    seam_pairs, seam_vertices = pairs[seam], edge_vertices[seam]
    t = np.linspace(0.0, 1.0, SAMPLES)
    sides = {}
    own_label, partner_label, points, terms = [], [], [], []
    for own, other in ((0, 1), (1, 0)):
        partner_face = seam_pairs[:, other]
        # The partner face's corners at the edge's two ends: their adjustments, interpolated.
        corner = [np.argmax(src_faces[partner_face] == seam_vertices[:, end, None], axis=1) for end in (0, 1)]
        ends = vertices[faces[partner_face[:, None], np.stack(corner, axis=1)]]           # (S,2,3)
        points.append(ends[:, None, 0] * (1 - t)[None, :, None] + ends[:, None, 1] * t[None, :, None])
        if corner_terms is None:
            terms.append(np.zeros((len(partner_face), SAMPLES, 3), np.float32))
        else:
            at = corner_terms[partner_face[:, None], np.stack(corner, axis=1)]            # (S,2,3)
            terms.append(at[:, None, 0] * (1 - t)[None, :, None] + at[:, None, 1] * t[None, :, None])
        own_label.append(np.repeat(labels[seam_pairs[:, own]], SAMPLES))
        partner_label.append(np.repeat(labels[partner_face], SAMPLES))
    own_label, partner_label = np.concatenate(own_label), np.concatenate(partner_label)
    points = np.concatenate([p.reshape(-1, 3) for p in points])
    terms = np.concatenate([p.reshape(-1, 3) for p in terms]).astype(np.float32)
    order = np.argsort(own_label, kind="stable")
    own_label, partner_label, points, terms = own_label[order], partner_label[order], points[order], terms[order]
    bounds = np.r_[0, np.flatnonzero(np.diff(own_label)) + 1, len(own_label)]
    centroids = vertices[faces].mean(axis=1)
    reach = np.linalg.norm(vertices[faces] - centroids[:, None], axis=2).max(axis=1)
    near = np.zeros(len(faces), bool)
    for a, b in zip(bounds[:-1], bounds[1:]):
        label = int(own_label[a])
        tree = cKDTree(points[a:b])
        sides[label] = SeamSide(tree, partner_label[a:b], terms[a:b])
        mine = np.flatnonzero(labels == label)
        distance, _ = tree.query(centroids[mine], distance_upper_bound=strip + float(reach[mine].max()))
        near[mine] = distance < strip + reach[mine]
    return Seams(sides, float(strip), near)


def blend_page(page, texels, faces_of_texels, bary, labels, seams: Seams, vertices, faces, cameras, photos) -> int:
    """Blend the texels of ``page`` (flat (N,3) uint8, painted) near seams; returns how many
    changed. ``texels``, ``faces_of_texels``: the page's painted texels; ``bary``: the
    barycentric coordinates of every texel of the page."""
    pick = np.flatnonzero(seams.near[faces_of_texels])
    blended = 0
    for start in range(0, len(pick), CHUNK):
        chunk = pick[start:start + CHUNK]
        texel, face = texels[chunk], faces_of_texels[chunk]
        points = np.einsum("nk,nkd->nd", bary[texel].astype(np.float64), vertices[faces[face]])
        weight = np.zeros(len(chunk), np.float32)
        partner = np.full(len(chunk), -1, np.int64)
        term = np.zeros((len(chunk), 3), np.float32)
        label = labels[face]
        for camera_index in np.unique(label):
            side = seams.sides.get(int(camera_index))
            if side is None:
                continue
            here = np.flatnonzero(label == camera_index)
            distance, nearest = side.tree.query(points[here], distance_upper_bound=seams.strip)
            found = np.isfinite(distance)
            here, distance, nearest = here[found], distance[found], nearest[found]
            weight[here] = 0.5 * (1.0 - distance / seams.strip)
            partner[here] = side.partner[nearest]
            term[here] = side.term[nearest]
        use = np.flatnonzero((weight > 0) & (partner >= 0))
        use = use[np.argsort(partner[use], kind="stable")]  # one photo at a time (the cache)
        bounds = np.r_[0, np.flatnonzero(np.diff(partner[use])) + 1, len(use)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a == b:
                continue
            rows = use[a:b]
            camera = cameras[partner[rows[0]]]
            pixels, depth = centred_pixels(camera, points[rows])
            inside = ((depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 1] >= 0)
                      & (pixels[:, 0] <= camera.width - 1) & (pixels[:, 1] <= camera.height - 1))
            rows, pixels = rows[inside], pixels[inside]
            if not len(rows):
                continue
            other = levelling.LOG_OF_SRGB8[sample_bilinear(photos.get(camera.image_path), pixels)] + term[rows]
            own = levelling.LOG_OF_SRGB8[page[texel[rows]]]
            page[texel[rows]] = levelling.log_to_srgb8(own + weight[rows, None] * (other - own))
            blended += len(rows)
    return blended
