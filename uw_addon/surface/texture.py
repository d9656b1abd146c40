"""Texture atlases for a reconstructed mesh, from its photos, on the CPU.

1. :func:`unwrap`: xatlas charts, packed on at most ``max_pages`` square pages (a hard
   limit: overflowing charts are packed again at a smaller scale), texels no finer than the
   photos hold (``match_photo_resolution``).
2. :mod:`.view_selection` chooses a photo per face (a graph cut: sharp, square-on, unhidden
   views, the same photo on neighbouring faces; views whose colour disagrees with the
   others' dropped first); ``view_selection="best"`` gives each face its most square-on
   camera alone, for comparison.
3. :mod:`.levelling` adjusts the colours per vertex and photo so that both sides of every
   seam agree and gives faces no photo sees their neighbours' colour (never black);
   :mod:`.seams` blends each seam over a strip of texels.
4. Each page is rasterised in UV space (:func:`~uw_addon.geometry.raster.rasterise_page`);
   every texel's 3D point is projected into its face's photo and sampled with
   ``cv2.remap``, in chunks of texels sorted by photo (memory stays bounded on 8K pages,
   each photo is decoded once a page).
5. Charts get a few texels of gutter (colour pushed outwards) so mipmaps and bilinear
   filtering do not bleed background into the model.

Output: a Wavefront OBJ + MTL with the pages as images: every 3D tool opens it.
Why the unwrap is done in pieces: docs/decisions/texture-unwrap.md.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

try:
    import resource  # the process' peak memory, for the benches' figures
except ImportError:  # not on Windows
    resource = None

import numpy as np

from ..deps import cv2 as _cv2
from ..geometry.mesh import face_adjacency, face_geometry, sample_faces
from ..geometry.raster import rasterise_page
from ..io.files import atomic_path, atomic_write_text
from ..io.images import read_image, write_image
from ..options import option
from ..processes import available_memory
from ..progress import null_progress
from . import levelling, seams
from .projection import PhotoCache, centred_pixels, sample_bilinear, visibility_buffer, visible_in_buffer
from .view_selection import select_views

TEXELS_PER_CHUNK = 1 << 21  # texels painted at once: about 150 MiB of temporaries


@dataclasses.dataclass
class TextureOptions:
    page_size: int = option(4096, "texels along a texture page's side (the paper: four 8K pages)", low=64,
                            high=16384, unit="texels", panel="main", label="Texture Size",
                            presets=((2048, "2K", "2048 x 2048 pixels"), (4096, "4K", "4096 x 4096 pixels"),
                                     (8192, "8K", "8192 x 8192 pixels")))
    max_pages: int = option(4, "at most this many pages; the atlas' scale is chosen to fill them", low=1,
                            high=64, flag="--pages", metavar="N")
    fill: float = option(0.55, "expected fraction of a page that charts cover", low=0.05, high=1.0)
    gutter: int = option(4, "texels of colour pushed outwards around charts", low=0, high=64, unit="texels")
    # why: docs/decisions/texture-visibility-buffer.md
    zbuffer_scale: float = option(0.25, "visibility buffer resolution relative to each photo", low=0.01, high=2.0)
    depth_tolerance: float = option(0.05, "relative depth difference still counted as visible", low=0.0, high=1.0)
    image_format: str = option("png", "file format of the pages", choices=("png", "jpg"))
    photo_cache_bytes: int = option(1 << 30, "decoded photos kept between pages (a photo often feeds several)",
                                    low=0, unit="MB", scale=1 << 20, flag="--photo-cache")
    view_selection: str = option("graph_cut", "a photo per face: a graph cut over the faces, or each face's "
                                              "most square-on photo alone", choices=("graph_cut", "best"))
    smoothness: float = option(1.0, "Potts cost of a seam edge against data costs in 0..1", low=0.0)
    # why: docs/decisions/texture-view-selection.md
    max_view_angle: float = option(84.0, "degrees off the face's normal beyond which a photo may not paint it",
                                   low=0.0, high=90.0, unit="degrees")
    photo_consistency: bool = option(True, "drop views whose colour for a face disagrees with the others'")
    level_colours: bool = option(True, "global seam levelling (graph_cut selection only)")
    levelling_regulariser: float = option(1.0, "per-vertex levelling: weight of 'adjustments agree along an "
                                               "edge' (0: per-photo levelling only)", low=0.0)
    levelling_damping: float = option(0.3, "per-vertex levelling: weight of 'adjustments stay near zero'",
                                      low=0.0)
    fill_unseen: bool = option(True, "faces no photo sees take their neighbours' colour (graph_cut only)")
    seam_blend: float = option(8.0, "texels over which each seam is blended with the photo on its other side "
                                    "(0: no blend)", low=0.0, unit="texels")
    # why: docs/decisions/texture-photo-resolution.md
    match_photo_resolution: bool = option(True, "texels no finer than the photos' ground sample distance "
                                                "(fewer or smaller pages; the budget stays the limit)")
    texels_per_photo_pixel: float = option(1.5, "texels per photo pixel with match_photo_resolution", low=0.1,
                                           high=16.0)
    statistics_pixels: float = option(2e6, "size of the scaled-down photos kept for colour statistics",
                                      low=1e4, unit="pixels")
    # why: docs/decisions/texture-unwrap.md
    unwrap_piece_faces: int = option(40_000, "the mesh goes to xatlas in compact pieces of at most this many "
                                             "faces, charted in parallel", low=1000)
    pack_resolution: int = option(2048, "charts are packed on pages of at most this side, then scaled to "
                                        "the page", low=256, high=16384, unit="texels")


@dataclasses.dataclass
class TexturedMesh:
    vertices: np.ndarray      # (V', 3) float32, duplicated along chart seams
    faces: np.ndarray         # (F', 3) int32 into vertices
    uvs: np.ndarray           # (V', 2) float32 in 0..1 of the vertex's page
    face_page: np.ndarray     # (F',) page index of each face
    source_vertex: np.ndarray  # (V',) index of the input vertex each came from
    pages: list               # page images (H, W, 3) uint8 BGR
    face_camera: np.ndarray   # (F',) camera chosen for each face, -1 for none
    faces_filled: int = 0     # faces without a photo that took their neighbours' colour
    figures: dict = dataclasses.field(default_factory=dict)  # what each step did and took
    warnings: list = dataclasses.field(default_factory=list)


class TexturingError(Exception):
    pass


def _atlas_result(atlas, pieces_vertices=None):
    """(vmapping, faces, uvs, page of each vertex, page count) of a generated xatlas atlas, its
    meshes one after another; ``pieces_vertices``: each mesh's vertices in the caller's mesh
    (None: one mesh, the caller's)."""
    parts, offset = [], 0
    for i in range(atlas.mesh_count):
        vmapping, new_faces, uvs = atlas[i]
        page_of_vertex, _ = atlas.get_mesh_vertex_assignment(i)
        vmapping = vmapping.astype(np.int64)
        if pieces_vertices is not None:
            vmapping = pieces_vertices[i][vmapping]
        parts.append((vmapping, new_faces.astype(np.int64) + offset, uvs.astype(np.float32),
                      page_of_vertex.astype(np.int64)))
        offset += len(uvs)
    return (*(np.concatenate([part[k] for part in parts]) for k in range(4)), int(atlas.atlas_count))


def mesh_pieces(centroids, max_faces: int) -> list:
    """Face indices in compact pieces of at most ``max_faces``: halved along the longest side
    of their centroids' box until small enough."""
    pieces, stack = [], [np.arange(len(centroids))]
    while stack:
        index = stack.pop()
        if len(index) <= max_faces:
            pieces.append(index)
            continue
        points = centroids[index]
        axis = int(np.argmax(np.ptp(points, axis=0)))
        order = np.argsort(points[:, axis], kind="stable")
        half = len(index) // 2
        stack += [index[order[half:]], index[order[:half]]]
    return pieces


def photo_texels_per_unit(vertices, faces, cameras, sample: int = 100_000, seed: int = 0) -> float:
    """Texels per world unit that match the photos: one over the median, over the surface (faces
    sampled by area), of the finest ground sample distance any photo has there (depth over
    focal length, for a photo that has the face in front and inside its frame). 0 when no
    photo frames the mesh."""
    geometry = face_geometry(vertices, faces)
    areas = geometry.areas
    if not len(faces) or areas.sum() <= 0:
        return 0.0
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(faces), size=min(sample, len(faces)), p=areas / areas.sum())
    points = geometry.centroids[chosen]
    finest = np.full(len(points), np.inf)
    for camera in cameras:
        pixels, depth = camera.project(points)
        seen = camera.inside(pixels, depth)
        gsd = depth / max(0.5 * (camera.fx + camera.fy), 1e-12)
        finest[seen] = np.minimum(finest[seen], gsd[seen])
    finest = finest[np.isfinite(finest)]
    return float(1.0 / np.median(finest)) if len(finest) else 0.0


def unwrap(vertices, faces, options: TextureOptions, texels_per_unit: float = 0.0):
    """xatlas charts packed on at most ``max_pages`` pages: (vmapping, faces, uvs, face_page,
    page_count, page_size).

    ``texels_per_unit`` > 0 (the photos' resolution, :func:`photo_texels_per_unit`) caps the
    scale the page budget allows; when the charts then need less than one page, the page's
    side shrinks to the power of two that holds them (at least 512).

    The mesh goes to xatlas in pieces of at most ``unwrap_piece_faces`` (:func:`mesh_pieces`),
    charted in parallel, and the charts are packed at ``pack_resolution`` at most, then scaled to
    the page: xatlas' charting grows with charts x faces, its packing with the texels it
    rasterises (why: docs/decisions/texture-unwrap.md).

    The first packing's scale aims at ``fill`` of the pages; xatlas packs less densely than
    that on some meshes and opens one more page, so the charts are packed again, each time
    smaller by the square root of the overflow and 3% more, until they fit."""
    import xatlas  # lazy: a native library only unwrapping needs (not loaded by --help)
    # xatlas leaves out (on no page, atlas index 0xFFFFFFFF) every face of area <= FLT_EPSILON
    # in the mesh's own units (many in a dense mesh in COLMAP's units), so it gets the mesh
    # scaled to a median face area of 1; the UVs do not depend on the scale.
    geometry = face_geometry(vertices, faces)
    areas = geometry.areas
    to_unit = 1.0 / np.sqrt(max(float(np.median(areas)), 1e-300))
    vertices, areas = np.asarray(vertices, np.float64) * to_unit, areas * to_unit ** 2
    total_area = float(areas.sum())
    chart_options = xatlas.ChartOptions()
    chart_options.max_chart_area = total_area / float(np.clip(len(faces) / 160.0, 200.0, 8000.0))
    page_size = options.page_size
    usable = options.max_pages * page_size ** 2 * options.fill
    scale = float(np.sqrt(usable / max(total_area, 1e-12)))
    if 0 < texels_per_unit / to_unit < scale:  # texels_per_unit is per unit of the caller's mesh
        scale = texels_per_unit / to_unit
        needed = total_area * scale ** 2 / options.fill
        while page_size > 512 and needed <= (page_size // 2) ** 2:
            page_size //= 2
    coarse = max(1, page_size // max(options.pack_resolution, 1))  # page texels per packing texel
    pack_options = xatlas.PackOptions()
    pack_options.resolution = page_size // coarse
    pack_options.padding = max(1, -(-max(2, options.gutter // 2) // coarse))
    pack_options.texels_per_unit = scale / coarse
    pack_options.bilinear = True
    atlas = xatlas.Atlas()
    pieces = mesh_pieces(geometry.centroids, max(options.unwrap_piece_faces, 1))
    pieces_vertices = []
    for piece in pieces:
        used, local = np.unique(faces[piece], return_inverse=True)
        pieces_vertices.append(used)
        atlas.add_mesh(np.ascontiguousarray(vertices[used], np.float32),
                       np.ascontiguousarray(local.reshape(-1, 3), np.uint32))
    atlas.generate(chart_options, pack_options)
    vmapping, new_faces, uvs, page_of_vertex, page_count = _atlas_result(atlas, pieces_vertices)
    for _attempt in range(8):
        if page_count <= options.max_pages:
            break
        # The charts in world units, each page's beside the last (charts overlapping in UV space
        # would be taken for one): packing them as a UV mesh keeps the charts, only packs again.
        unit = pack_options.resolution / pack_options.texels_per_unit
        charts = uvs.astype(np.float64) * unit
        charts[:, 0] += 1.25 * unit * page_of_vertex
        pack_options.texels_per_unit *= 0.97 * float(np.sqrt(options.max_pages / page_count))
        atlas = xatlas.Atlas()
        atlas.add_uv_mesh(np.ascontiguousarray(charts, np.float32), np.ascontiguousarray(new_faces, np.uint32))
        atlas.generate(xatlas.ChartOptions(), pack_options)
        again, new_faces, uvs, page_of_vertex, page_count = _atlas_result(atlas)
        vmapping = vmapping[again]
    if page_count > options.max_pages:
        raise TexturingError(f"the charts do not fit on {options.max_pages} pages of {options.page_size} texels "
                             "even packed smaller: allow more pages or larger ones")
    # What xatlas still leaves on no page (needles of area <= 1e-7 of the median: 15 of sceaux's
    # 374k dense faces) is left out here, as write_obj would, so that every face has a page.
    face_page = page_of_vertex[new_faces[:, 0]]
    on_a_page = face_page < page_count
    return vmapping, new_faces[on_a_page], uvs, face_page[on_a_page], page_count, page_size


def page_memory(options: TextureOptions) -> int:
    """Bytes the painting needs at its peak: the pages kept (3 bytes a texel), one page's
    rasterisation (face index and barycentrics: 20 bytes a texel) and the photo cache."""
    texels = options.page_size ** 2
    return options.max_pages * texels * 3 + texels * 20 + options.photo_cache_bytes


def choose_cameras(vertices, faces, cameras, options: TextureOptions, progress=None):
    """For each face, the index of the camera that sees it most squarely (or -1), each face
    alone (``view_selection="best"``)."""
    centres, normals, _areas, _edges = face_geometry(vertices, faces)
    surface = sample_faces(vertices, faces)
    best_score = np.full(len(faces), -np.inf)
    best = np.full(len(faces), -1, np.int64)
    for index, camera in enumerate(cameras):
        if progress is not None:
            progress.update(index / max(len(cameras), 1), f"visibility in {camera.image_path.name}")
        zimg, big = visibility_buffer(camera, surface, options.zbuffer_scale)
        pixels, depth = centred_pixels(camera, centres)
        visible = visible_in_buffer(zimg, options.zbuffer_scale, pixels, depth, options.depth_tolerance)
        margin = 2.0  # keep away from the image border where remap would clamp
        visible &= (pixels[:, 0] > margin) & (pixels[:, 1] > margin)
        visible &= (pixels[:, 0] < camera.width - 1 - margin) & (pixels[:, 1] < camera.height - 1 - margin)
        to_camera = camera.centre[None, :] - centres
        distance = np.linalg.norm(to_camera, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cosine = np.einsum("ij,ij->i", normals, to_camera) / distance
        # Square-on and near: cosine over distance favours the sharpest view.
        score = np.where(visible & (cosine > 0.1), cosine / np.maximum(distance, 1e-9), -np.inf)
        better = score > best_score
        best_score[better] = score[better]
        best[better] = index
    return best


def claim_centroid_texels(face_id, bary, uv_pixels, faces, size: int) -> int:
    """Faces too thin to cover a texel centre (slivers: 8-14 of the real surveys' 323k-374k
    dense faces) take the texel under their UV centroid where no face covers it, so that every
    face paints at least one texel and the gutter spreads it (else a sliver alone in its chart
    stays black). ``face_id``/``bary``: one page's rasterisation, changed in place; returns
    how many texels were claimed."""
    covered = np.bincount(face_id[face_id >= 0], minlength=len(faces)) > 0
    lonely = np.flatnonzero(~covered)
    if not len(lonely):
        return 0
    centre = np.clip(np.floor(uv_pixels[faces[lonely]].mean(axis=1)).astype(np.int64), 0, size - 1)
    flat = centre[:, 1] * size + centre[:, 0]
    free = face_id[flat] < 0
    face_id[flat[free]] = lonely[free]
    bary[flat[free]] = np.float32(1.0 / 3.0)
    return int(free.sum())


def texel_size(vertices, faces, uvs, page_size: int) -> float:
    """The atlas' median texel size in world units (its side in 3D of one texel)."""
    world = face_geometry(vertices, faces).areas
    uv = uvs[faces] * page_size
    texels = 0.5 * np.abs((uv[:, 1, 0] - uv[:, 0, 0]) * (uv[:, 2, 1] - uv[:, 0, 1])
                          - (uv[:, 2, 0] - uv[:, 0, 0]) * (uv[:, 1, 1] - uv[:, 0, 1]))
    ok = texels > 0
    return float(np.sqrt(np.median(world[ok] / texels[ok]))) if ok.any() else 0.0


def fill_gutters(page, covered, width: int):
    """Push chart colours ``width`` texels outwards into the background: each background texel
    within ``width`` of a chart takes the colour of its nearest chart texel (one distance
    transform, see docs/decisions/texture-unwrap.md)."""
    cv2 = _cv2()
    page = page.copy()
    if width <= 0 or covered.all() or not covered.any():
        return page
    background = (~covered).astype(np.uint8)
    distance, label = cv2.distanceTransformWithLabels(background, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    ring = np.flatnonzero((background.astype(bool) & (distance <= width)).ravel())
    sources = np.flatnonzero(covered.ravel())  # the labels number the chart texels in raster order, from 1
    flat = page.reshape(-1, page.shape[-1])
    flat[ring] = flat[sources[label.ravel()[ring] - 1]]
    return page


class _PhotoCache(PhotoCache):
    """The photo cache, decoding through this module's ``read_image``."""

    def __init__(self, budget: int):
        super().__init__(budget, lambda path: read_image(path, _cv2().IMREAD_COLOR))


@dataclasses.dataclass
class _Colouring:
    """What painting needs beyond the photo of each face: per face and corner, a log colour
    (:mod:`.levelling`: the log of linear light) interpolated over its texels and added to the
    photo's (the photo's offset plus the corner's adjustment), or, on a face no photo paints,
    its colour outright (the colours filled in around its corners)."""
    corner_terms: np.ndarray | None = None  # (F,3,3) float32; None: the photos' colours unchanged
    seams: "seams.Seams | None" = None       # where texels blend with the photo across a seam


def _paint_chunk(page, texels, faces_of_texels, bary, cams, cameras, photos, new_vertices, new_faces,
                 colouring: _Colouring):
    """Paint ``texels`` (flat page indices) of ``faces_of_texels``, sorted by camera ``cams``;
    returns the texels painted."""
    corners = new_vertices[new_faces[faces_of_texels]]           # (N,3,3)
    points = np.einsum("nk,nkd->nd", bary.astype(np.float64), corners)
    colour = np.zeros((len(texels), 3), np.uint8)
    bounds = np.r_[0, np.flatnonzero(np.diff(cams)) + 1, len(cams)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if cams[a] < 0:
            continue
        camera = cameras[cams[a]]
        pixels, _ = centred_pixels(camera, points[a:b])
        colour[a:b] = sample_bilinear(photos.get(camera.image_path), pixels)
    if colouring.corner_terms is None:
        painted = cams >= 0
        page[texels[painted]] = colour[painted]
        return texels[painted]
    log = np.einsum("nk,nkc->nc", bary, colouring.corner_terms[faces_of_texels])
    seen = cams >= 0
    log[seen] += levelling.LOG_OF_SRGB8[colour[seen]]
    page[texels] = levelling.log_to_srgb8(log)
    return texels


class _Steps:
    """Seconds and the process' peak memory so far after each step (figures for the benches)."""

    def __init__(self):
        self.clock, self.mark, self.seconds, self.peak = time.perf_counter, time.perf_counter(), {}, {}

    def done(self, name: str) -> None:
        now = self.clock()
        self.seconds[name] = round(now - self.mark, 3)
        self.mark = now
        if resource is not None:
            self.peak[name] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _colouring(new_vertices, new_faces, vmapping, cameras, photos, options, vertex_colours, progress, steps,
               seam_strip: float = 0.0):
    """(face_camera, _Colouring, faces filled, figures, warnings) for the graph-cut selection;
    ``seam_strip``: the seams' blend width in world units (0: none)."""
    src_faces = vmapping[new_faces]
    pairs, edge_vertices = face_adjacency(src_faces)
    selection = select_views(new_vertices, new_faces, pairs, cameras, photos, options, progress.sub(0.0, 0.8))
    steps.done("selection")
    labels = selection.labels
    figures = {"candidate_views": selection.candidates, "inconsistent_views": selection.inconsistent,
               "energy_data": selection.energy[0], "energy_smoothness": selection.energy[1]}
    if not (labels >= 0).any():
        raise TexturingError("no photo sees any face of the mesh (all faces are outside the photos, behind "
                             "the cameras or hidden): check that the mesh and the cameras are in the same frame")
    face_colour = selection.colour.astype(np.float64)
    labelled = labels >= 0
    terms = np.zeros((len(new_faces), 3, 3), np.float32)
    if options.level_colours:
        progress.update(0.8, "levelling the colours across seams")
        terms[labelled] = selection.offsets[labels[labelled]][:, None, :]
        face_colour[labelled] += selection.offsets[labels[labelled]]
        if options.levelling_regulariser > 0:
            src_vertices = np.zeros((int(vmapping.max()) + 1, 3))
            src_vertices[vmapping] = new_vertices  # seams are found on the input vertices
            variables, adjustment, levelled = levelling.global_adjustment(
                src_vertices, src_faces, pairs, edge_vertices, labels, cameras, selection.images, selection.offsets,
                options.levelling_regulariser, options.levelling_damping)
            figures.update(levelled)
            if len(adjustment):
                terms[labelled] += adjustment[variables[labelled]]
            face_colour += levelling.face_mean_adjustment(variables, adjustment)
        steps.done("levelling")
    filled = 0
    if options.fill_unseen and (~labelled).any():
        progress.update(0.95, "colouring the faces no photo sees from their neighbours")
        fallback = None
        if vertex_colours is not None:
            bgr = np.asarray(vertex_colours, np.float64)[:, 2::-1]
            fallback = levelling.to_log(levelling.srgb_to_linear(bgr[src_faces].mean(axis=1)))
        face_colour, stranded = levelling.fill_unseen(face_colour, labelled, pairs, fallback)
        figures["faces_without_neighbouring_photo"] = stranded
        around = levelling.vertex_colours(src_faces, face_colour, int(vmapping.max()) + 1)
        terms[~labelled] = around[src_faces[~labelled]]
        filled = int((~labelled).sum())
        steps.done("filling")
    colouring = _Colouring(terms if options.level_colours or filled else None)
    if seam_strip > 0:
        colouring.seams = seams.find_seams(new_vertices, new_faces, src_faces, pairs, edge_vertices, labels,
                                           colouring.corner_terms, seam_strip)
        steps.done("seams")
    return labels, colouring, filled, figures, selection.warnings


def texture_mesh(vertices, faces, cameras, options: TextureOptions | None = None, progress=None,
                 vertex_colours=None) -> TexturedMesh:
    """Unwrap ``vertices``/``faces`` and paint the pages from the ``cameras``' photos.

    ``vertex_colours`` (V,3) RGB 0..255, optional (a Poisson mesh's, from the fused points):
    the colour of a piece of the mesh that no photo sees and no seen face touches."""
    options = options or TextureOptions()
    progress = progress or null_progress()
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    faces = faces[face_geometry(vertices, faces).areas > 0]  # xatlas drops degenerate faces (atlas index 0xFFFFFFFF)
    if not len(faces) or not cameras:
        raise TexturingError("nothing to texture: the mesh has no faces or there are no cameras")
    needed, free = page_memory(options), available_memory()
    if free is not None and needed > free:
        raise TexturingError(f"{options.max_pages} pages of {options.page_size} texels need about "
                             f"{needed / 2**30:.1f} GiB, {free / 2**30:.1f} GiB are free: use smaller or fewer pages")
    figures, steps = {}, _Steps()
    progress.update(0.02, f"unwrapping {len(faces):,} faces")
    texels_per_unit = (options.texels_per_photo_pixel * photo_texels_per_unit(vertices, faces, cameras)
                       if options.match_photo_resolution else 0.0)
    vmapping, new_faces, uvs, face_page, page_count, size = unwrap(vertices, faces, options, texels_per_unit)
    new_vertices = vertices[vmapping]
    steps.done("unwrap")
    photos = _PhotoCache(options.photo_cache_bytes)
    warnings, filled = [], 0
    colouring = _Colouring()
    if options.view_selection == "best":
        progress.update(0.15, "choosing a photo per face")
        face_camera = choose_cameras(new_vertices, new_faces, cameras, options, progress.sub(0.15, 0.45))
        steps.done("selection")
    elif options.view_selection == "graph_cut":
        progress.update(0.15, "choosing the photos: visibility, consistency, graph cut, levelling")
        strip = options.seam_blend * texel_size(new_vertices, new_faces, uvs, size)
        face_camera, colouring, filled, figures, warnings = _colouring(
            new_vertices, new_faces, vmapping, cameras, photos, options, vertex_colours, progress.sub(0.15, 0.45),
            steps, strip)
    else:
        raise TexturingError(f"unknown view selection {options.view_selection!r} (graph_cut or best)")
    pages = []
    uv_pixels = np.empty_like(uvs, dtype=np.float64)
    uv_pixels[:, 0] = uvs[:, 0] * size
    uv_pixels[:, 1] = (1.0 - uvs[:, 1]) * size  # image rows run down, V runs up
    for page_index in range(page_count):
        page_progress = progress.sub(0.45 + 0.55 * page_index / page_count,
                                     0.45 + 0.55 * (page_index + 1) / page_count)
        page_progress.update(0.0, f"rasterising page {page_index + 1}/{page_count}")
        on_page = np.flatnonzero(face_page == page_index)
        face_id, bary = rasterise_page(uv_pixels, new_faces[on_page], size)
        claim_centroid_texels(face_id, bary, uv_pixels, new_faces[on_page], size)
        texels = np.flatnonzero(face_id >= 0)
        faces_of_texels = on_page[face_id[texels]]
        del face_id
        cams_of_texels = face_camera[faces_of_texels]
        # Texels sorted by camera (one sort, not one comparison per camera), painted in chunks.
        by_camera = np.argsort(cams_of_texels, kind="stable")
        if page_index % 2:  # start where the last page ended: those photos are still cached
            by_camera = by_camera[::-1]
        page = np.zeros((size * size, 3), np.uint8)
        painted = np.zeros(size * size, bool)
        for start in range(0, len(by_camera), TEXELS_PER_CHUNK):
            page_progress.update(0.1 + 0.8 * start / len(by_camera), f"page {page_index + 1}: sampling the photos")
            chunk = by_camera[start:start + TEXELS_PER_CHUNK]
            painted[_paint_chunk(page, texels[chunk], faces_of_texels[chunk], bary[texels[chunk]],
                                 cams_of_texels[chunk], cameras, photos, new_vertices, new_faces, colouring)] = True
        if colouring.seams is not None:
            page_progress.update(0.9, f"page {page_index + 1}: blending across seams")
            figures["seam_texels_blended"] = figures.get("seam_texels_blended", 0) + seams.blend_page(
                page, texels, faces_of_texels, bary, face_camera, colouring.seams, new_vertices, new_faces,
                cameras, photos)
        del bary
        image = fill_gutters(page.reshape(size, size, 3), painted.reshape(size, size), options.gutter)
        pages.append(image)
        page_progress.update(1.0, f"page {page_index + 1} done")
    steps.done("painting")
    figures["seconds"], figures["peak_bytes"] = steps.seconds, steps.peak
    return TexturedMesh(new_vertices.astype(np.float32), new_faces.astype(np.int32), uvs, face_page,
                        vmapping, pages, face_camera, filled, figures, warnings)


def _write_rows(stream, template: str, rows: np.ndarray, chunk: int = 200_000) -> None:
    """``template`` (one row's %-format with its newline) for every row: one format call per
    chunk is faster than a per-line f-string and keeps memory bounded."""
    for start in range(0, len(rows), chunk):
        block = rows[start:start + chunk]
        stream.write((template * len(block)) % tuple(block.ravel().tolist()))


def page_file_name(name: str, page: int, image_format: str = "png") -> str:
    """Page ``page`` (from 0) as a UDIM tile's file: ``name.1001.png``, ``name.1002.png``... The
    OBJ gives each page its own material; Blender reads the same files as the tiles of one image
    (one material for all pages, :func:`uw_addon.blender.scene.join_pages`), and the .glb has a
    material per page again, named in order (:func:`uw_addon.blender.scene.export_glb`)."""
    return f"{name}.{1001 + page}.{image_format}"


def write_obj(textured: TexturedMesh, folder, name: str = "textured", image_format: str = "png") -> Path:
    """``folder/name.obj`` + ``name.mtl`` + one image per page (:func:`page_file_name`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    material_names = [f"{name}_{i}" for i in range(len(textured.pages))]
    page_names = [page_file_name(name, i, image_format) for i in range(len(textured.pages))]
    for page_name, page in zip(page_names, textured.pages):
        write_image(folder / page_name, page)
    mtl = []
    for material, page_name in zip(material_names, page_names):
        mtl += [f"newmtl {material}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1",
                f"map_Kd {page_name}", ""]
    atomic_write_text(folder / f"{name}.mtl", "\n".join(mtl))
    path = folder / f"{name}.obj"
    faces = textured.faces.astype(np.int64) + 1
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as stream:
        stream.write(f"mtllib {name}.mtl\n")
        _write_rows(stream, "v %.7g %.7g %.7g\n", textured.vertices)
        _write_rows(stream, "vt %.7g %.7g\n", textured.uvs)
        for page, material in enumerate(material_names):
            stream.write(f"usemtl {material}\n")
            chosen = faces[textured.face_page == page]
            _write_rows(stream, "f %d/%d %d/%d %d/%d\n", np.repeat(chosen, 2, axis=1))
    return path
