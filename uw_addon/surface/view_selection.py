"""Which photo paints each face: a Markov random field over the faces, as in Waechter, Moehrle
and Goesele, "Let There Be Color!" (ECCV 2014), solved by alpha-expansion graph cuts.

Energy: sum over faces of a data cost (how well the photo sees the face) plus, for every pair
of faces sharing an edge, ``smoothness`` when they take different photos (Potts): a seam has a
price, so neighbouring faces keep the same photo unless another is clearly better.

Data term, per (face, photo), only where the photo may paint the face at all
(:func:`gather_candidates`): the face in front of the camera, its corners inside the image,
seen at most ``max_view_angle`` off its normal, its centroid not hidden. Its quality is
Waechter's gradient magnitude integral, approximated (projected area times the mean gradient
magnitude, divided by the photo's mean luminance so that a brighter exposure is not preferred);
cost = 1 - min(1, quality / its 99.5th percentile over all pairs).

Photo-consistency (:func:`consistent`, Waechter's "moving things" test): a (face, photo) pair
whose colour disagrees with the face's other photos beyond their per-photo offsets (a fish, a
diver) is dropped, for faces seen by three photos or more. The offsets are the first step of
the colour levelling.
Why a graph cut, its solver and the view angle: docs/decisions/texture-view-selection.md.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..deps import cv2 as _cv2
from ..geometry.mesh import face_geometry, sample_faces
from ..io.images import ImageError
from .levelling import SRGB_TO_LINEAR, to_log
from .projection import centred_pixels, sample_bilinear, visibility_buffer, visible_in_buffer

SAMPLES_PER_FACE = 4  # the z-buffer's splats: centroid + 3 random points per face
CONSISTENCY_FLOOR = float(np.log(1.5))  # residuals below 50% in light (18% in sRGB) never make an outlier


@dataclasses.dataclass
class Candidates:
    """Every (face, photo) pair where the photo may paint the face, sorted by face."""
    face: np.ndarray      # (K,) int64
    view: np.ndarray      # (K,) int64 camera index
    quality: np.ndarray   # (K,) float64 gradient magnitude integral (approximate)
    colour: np.ndarray    # (K,3) float32 log of the mean linear BGR light over the face


@dataclasses.dataclass
class StatisticsImage:
    """A photo scaled down (area average) for colour statistics: what levelling samples too."""
    image: np.ndarray     # (h, w, 3) float32 linear BGR light
    scale: float          # its pixels per photo pixel


@dataclasses.dataclass
class Selection:
    labels: np.ndarray        # (F,) camera index per face, -1 where no photo sees it
    colour: np.ndarray        # (F,3) float32 log colour of each labelled face in its photo
    offsets: np.ndarray       # (V,3) log colour added to each photo's (exposure, white balance)
    candidates: int           # (face, photo) pairs that passed the visibility tests
    inconsistent: int         # pairs dropped by the photo-consistency test
    energy: tuple             # (data, smoothness) of the labelling
    images: list              # StatisticsImage per camera (None for a photo that could not be read)
    warnings: list


def statistics_scale(camera, max_pixels: float) -> float:
    return float(min(0.25, np.sqrt(max_pixels / max(camera.width * camera.height, 1))))


def statistics_images(photo, scale: float):
    """(linear colour image, contrast-gradient image) at ``scale``, area-averaged (in linear
    light: the mean of a region's light, which an exposure scales as it scales each pixel)."""
    cv2 = _cv2()
    gray = cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gradient = cv2.magnitude(cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3))
    gradient /= max(float(gray.mean()), 1.0)
    size = (max(1, int(round(photo.shape[1] * scale))), max(1, int(round(photo.shape[0] * scale))))
    colour = cv2.resize(SRGB_TO_LINEAR[photo], size, interpolation=cv2.INTER_AREA)
    return colour, cv2.resize(gradient, size, interpolation=cv2.INTER_AREA)


def gather_candidates(vertices, faces, cameras, photos, options, progress):
    """(Candidates, [StatisticsImage or None per camera], warnings): one pass over the photos.

    A pair's quality is its projected area in pixels times the gradient magnitude (Sobel on
    the luminance over the photo's mean luminance, averaged down to the statistics image) at
    ``SAMPLES_PER_FACE`` points of the face, plus a floor of a tenth of the median gradient
    so that the projected area decides on textureless sand. Its colour is the mean colour
    at those points, in the log of linear light."""
    geometry = face_geometry(vertices, faces)
    n_faces = len(faces)
    samples = sample_faces(vertices, faces, SAMPLES_PER_FACE)
    cos_limit = np.cos(np.radians(options.max_view_angle))
    found, images, warnings = [], [], []
    for index, camera in enumerate(cameras):
        progress.update(index / max(len(cameras), 1), f"views of {camera.image_path.name}")
        corners, corner_depth = centred_pixels(camera, vertices)
        corners, corner_depth = corners[faces], corner_depth[faces]  # (F,3,2), (F,3)
        margin = 2.0  # away from the border, where bilinear sampling would clamp
        ok = (corner_depth > 0).all(axis=1)
        ok &= ((corners[..., 0] > margin) & (corners[..., 1] > margin)
               & (corners[..., 0] < camera.width - 1 - margin)
               & (corners[..., 1] < camera.height - 1 - margin)).all(axis=1)
        to_camera = camera.centre[None, :] - geometry.centroids
        with np.errstate(invalid="ignore", divide="ignore"):
            cosine = np.einsum("ij,ij->i", geometry.normals, to_camera) / np.linalg.norm(to_camera, axis=1)
        ok &= cosine >= cos_limit
        if ok.any():
            zimg, _ = visibility_buffer(camera, samples, options.zbuffer_scale)
            centre_pixels, centre_depth = centred_pixels(camera, geometry.centroids[ok])
            seen = np.flatnonzero(ok)
            ok[seen[~visible_in_buffer(zimg, options.zbuffer_scale, centre_pixels, centre_depth,
                                       options.depth_tolerance)]] = False
        seen = np.flatnonzero(ok)
        if not len(seen):
            images.append(None)
            continue
        try:
            photo = photos.get(camera.image_path)
        except ImageError as error:
            warnings.append(f"{error}; the other photos go on")
            images.append(None)
            continue
        scale = statistics_scale(camera, options.statistics_pixels)
        colour_image, gradient_image = statistics_images(photo, scale)
        images.append(StatisticsImage(colour_image, scale))
        at = samples.reshape(SAMPLES_PER_FACE, n_faces, 3)[:, seen].reshape(-1, 3)
        pixels, _ = camera.project(at)
        pixels = pixels * scale - 0.5
        colour = sample_bilinear(colour_image, pixels).reshape(SAMPLES_PER_FACE, len(seen), 3).mean(axis=0)
        gradient = sample_bilinear(gradient_image, pixels).reshape(SAMPLES_PER_FACE, len(seen)).mean(axis=0)
        c = corners[seen]
        area = 0.5 * np.abs((c[:, 1, 0] - c[:, 0, 0]) * (c[:, 2, 1] - c[:, 0, 1])
                            - (c[:, 2, 0] - c[:, 0, 0]) * (c[:, 1, 1] - c[:, 0, 1]))
        found.append((seen, np.full(len(seen), index), area, gradient, to_log(colour).astype(np.float32)))
    if not found:
        empty = np.zeros(0, np.int64)
        return Candidates(empty, empty, np.zeros(0), np.zeros((0, 3), np.float32)), images, warnings
    face, view, area, gradient, colour = (np.concatenate(parts) for parts in zip(*found))
    floor = 0.1 * float(np.median(gradient)) if len(gradient) else 0.0
    order = np.argsort(face, kind="stable")
    return (Candidates(face[order].astype(np.int64), view[order].astype(np.int64),
                       (area * (gradient + floor))[order], colour[order]), images, warnings)


def group_median(values, groups, n_groups):
    """Median of ``values`` per group (NaN for an empty group), by one sort (vectorised): the
    values squeezed into 0..0.5 and added to their group's number sort by group, then value."""
    values = np.asarray(values, np.float64)
    counts = np.bincount(groups, minlength=n_groups)
    median = np.full(n_groups, np.nan)
    if not len(values):
        return median
    low, span = float(values.min()), float(np.ptp(values)) or 1.0
    order = np.argsort(groups + 0.5 * (values - low) / span)
    starts = np.cumsum(counts) - counts
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    ordered = values[order]
    median[has] = 0.5 * (ordered[lo] + ordered[hi])
    return median


def photo_offsets(candidates: Candidates, n_faces: int, n_views: int, keep=None, rounds: int = 3):
    """(offsets (V,3), consensus (F,3)): the log colour to add to each photo's so that the faces
    several photos see agree (the median photo's offset is 0), and each face's colour. Medians
    alternate between faces and photos (robust to the outliers that the consistency test drops)."""
    keep = np.ones(len(candidates.face), bool) if keep is None else keep
    face, view = candidates.face[keep], candidates.view[keep]
    colour = candidates.colour[keep].astype(np.float64)
    shared = np.bincount(face, minlength=n_faces)[face] >= 2
    offset = np.zeros((n_views, 3))
    consensus = np.zeros((n_faces, 3))
    for _ in range(rounds):
        for channel in range(3):
            consensus[:, channel] = group_median(colour[:, channel] + offset[view, channel], face, n_faces)
            per_view = group_median((consensus[face, channel] - colour[:, channel])[shared], view[shared], n_views)
            offset[:, channel] = np.nan_to_num(per_view - np.nanmedian(per_view) if np.isfinite(per_view).any()
                                               else per_view)
    return offset, consensus


def consistent(candidates: Candidates, n_faces: int, n_views: int, threshold: float = 3.0):
    """(which pairs agree with the other photos of their face, the photos' offsets). Each
    pair's colour is explained as a per-face colour plus a per-photo offset
    (:func:`photo_offsets`: an exposure difference is an offset, not an outlier); a pair
    whose residual is more than ``threshold`` robust spreads of all residuals (and above
    ``CONSISTENCY_FLOOR``) is dropped, for faces seen by three photos or more (with two
    there is no majority). The offsets are estimated again without the dropped pairs."""
    offset, consensus = photo_offsets(candidates, n_faces, n_views)
    face, view = candidates.face, candidates.view
    keep = np.ones(len(face), bool)
    tested = np.bincount(face, minlength=n_faces)[face] >= 3
    if tested.any():
        residual = np.abs(candidates.colour + offset[view] - consensus[face]).max(axis=1)
        spread = 1.4826 * float(np.median(residual[tested]))
        keep[tested] = residual[tested] <= max(threshold * spread, CONSISTENCY_FLOOR)
        if not keep.all():
            offset, _ = photo_offsets(candidates, n_faces, n_views, keep)
    return keep, offset


def data_costs(quality):
    """Waechter's normalisation: 1 - quality / its 99.5th percentile, clamped to 0..1."""
    if not len(quality):
        return np.zeros(0)
    top = float(np.percentile(quality, 99.5))
    return 1.0 - np.minimum(1.0, quality / top) if top > 0 else np.ones(len(quality))


def energy(labels, cost_of_label, pairs, weight):
    """(data, smoothness) energy of a labelling; ``cost_of_label`` per face for its label."""
    both = (labels[pairs[:, 0]] >= 0) & (labels[pairs[:, 1]] >= 0)
    cut = both & (labels[pairs[:, 0]] != labels[pairs[:, 1]])
    return float(cost_of_label[labels >= 0].sum()), float(weight * cut.sum())


def _add(target, index, values) -> None:
    """``target[index] += values`` with repeated indices summed (bincount: np.add.at is slow)."""
    if len(index):
        target += np.bincount(index, np.broadcast_to(values, index.shape), minlength=len(target))


def alpha_expansion(face, view, cost, n_faces, pairs, weight: float, cycles: int = 4, progress=None):
    """Labels (camera per face, -1 without a candidate) minimising data + Potts energy.

    ``face``, ``view``, ``cost``: the candidate pairs (any order). Starts from each face's
    cheapest view; each move offers one label to every face that may take it."""
    import maxflow  # lazy: a native library only view selection needs (not loaded by --help)
    labels = np.full(n_faces, -1, np.int64)
    current = np.full(n_faces, np.inf)
    by_cost = np.lexsort((cost, face))
    first = by_cost[np.r_[True, face[by_cost][1:] != face[by_cost][:-1]]] if len(face) else by_cost
    labels[face[first]], current[face[first]] = view[first], cost[first]
    by_view = np.argsort(view, kind="stable")
    views = np.unique(view)
    bounds = np.searchsorted(view[by_view], views), np.searchsorted(view[by_view], views, side="right")
    p, q = pairs[:, 0], pairs[:, 1]
    local = np.full(n_faces, -1, np.int64)
    for cycle in range(cycles):
        changed = 0
        for k, alpha in enumerate(views):
            if progress is not None:
                progress.update((cycle + k / len(views)) / cycles,
                                f"graph cuts: cycle {cycle + 1}, label {k + 1}/{len(views)}")
            chosen = by_view[bounds[0][k]:bounds[1][k]]
            active = labels[face[chosen]] != alpha
            nodes, alpha_cost = face[chosen][active], cost[chosen][active]
            if not len(nodes):
                continue
            local[nodes] = np.arange(len(nodes))
            to_alpha = alpha_cost.copy()          # paid when the face switches to alpha (sink side)
            to_stay = current[nodes].copy()       # paid when it keeps its label (source side)
            lp, lq = local[p], local[q]
            ap, aq = lp >= 0, lq >= 0
            both = ap & aq
            differ = (labels[p] != labels[q]).astype(np.float64) * weight
            # Both faces may switch: Kolmogorov-Zabih for E00 = w[lp != lq], E01 = E10 = w, E11 = 0.
            _add(to_alpha, lp[both], weight - differ[both])
            _add(to_stay, lq[both], weight)
            # One free, the other fixed: at alpha already costs w to stay; at another label,
            # w to switch and w[lp != lq] to stay; a neighbour without a photo costs nothing.
            for mine, other, free in ((lp, q, ap & ~aq), (lq, p, aq & ~ap)):
                other_label = labels[other[free]]
                at_alpha = other_label == alpha
                _add(to_stay, mine[free][at_alpha], weight)
                labelled = ~at_alpha & (other_label >= 0)
                _add(to_alpha, mine[free][labelled], weight)
                _add(to_stay, mine[free][labelled], differ[free][labelled])
            graph = maxflow.Graph[float](len(nodes), int(both.sum()))
            ids = graph.add_nodes(len(nodes))
            graph.add_grid_tedges(ids, to_alpha, to_stay)
            if both.any():
                graph.add_edges(lp[both], lq[both], 2 * weight - differ[both], np.zeros(int(both.sum())))
            graph.maxflow()
            switch = graph.get_grid_segments(ids)
            labels[nodes[switch]] = alpha
            current[nodes[switch]] = alpha_cost[switch]
            changed += int(switch.sum())
            local[nodes] = -1
        if not changed:
            break
    return labels, current


def select_views(vertices, faces, pairs, cameras, photos, options, progress) -> Selection:
    """Candidates, photo-consistency, data costs and the graph cut: a photo per face."""
    candidates, images, warnings = gather_candidates(vertices, faces, cameras, photos, options,
                                                     progress.sub(0.0, 0.7))
    n_faces = len(faces)
    if options.photo_consistency:
        keep, offsets = consistent(candidates, n_faces, len(cameras))
    else:
        keep = np.ones(len(candidates.face), bool)
        offsets, _ = photo_offsets(candidates, n_faces, len(cameras))
    face, view, colour = candidates.face[keep], candidates.view[keep], candidates.colour[keep]
    cost = data_costs(candidates.quality[keep])
    progress.update(0.75, "graph cuts over the faces")
    labels, current = alpha_expansion(face, view, cost, n_faces, pairs, options.smoothness,
                                      progress=progress.sub(0.75, 1.0))
    chosen = np.zeros((n_faces, 3), np.float32)
    mine = labels[face] == view
    chosen[face[mine]] = colour[mine]
    return Selection(labels, chosen, offsets, int(len(candidates.face)), int((~keep).sum()),
                     energy(labels, current, pairs, options.smoothness), images, warnings)
