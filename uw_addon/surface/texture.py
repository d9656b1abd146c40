"""Texture atlases for a reconstructed mesh, from its photos, on the CPU.

1. xatlas unwraps the mesh into charts packed on a few square pages (xatlas
   0.0.11's defaults are pathologically slow on photogrammetry meshes: 441 s for a
   79k-face Poisson mesh; a maximum chart area of total_area / 200 took 3.4 s, and
   1.27M faces took 84 s with total_area / 8000 and 8K pages).
2. Each face takes its colour from one photo: the camera that sees it most
   squarely, among those where it is in view and not hidden (a coarse z-buffer
   per camera, made by splatting points sampled on the faces).
3. Each page is rasterised in UV space (vectorised: texel centres inside each
   triangle's bounding box, kept by their barycentric coordinates); every texel's
   3D point is projected into its face's photo and sampled with ``cv2.remap``.
4. Charts get a few texels of gutter (colour pushed outwards) so mipmaps and
   bilinear filtering do not bleed background into the model.

Output: a Wavefront OBJ + MTL with the pages as images: every 3D tool opens it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2
from ..geometry.camera import Camera
from ..geometry.mesh import face_geometry, sample_faces
from ..geometry.raster import nearest_depth_grid, rasterise_page
from ..io.files import atomic_path, atomic_write_text
from ..io.images import read_image, write_image


@dataclasses.dataclass
class TextureOptions:
    page_size: int = 4096        # texels along a page's side (the paper: four 8K pages)
    max_pages: int = 4           # the atlas' scale is chosen to fill about this many pages
    fill: float = 0.55           # expected fraction of a page that charts cover
    gutter: int = 4              # texels of colour pushed outwards around charts
    # Visibility buffer resolution relative to each photo, and the relative depth difference
    # still counted as visible. On the sample's dense mesh (282k faces after trimming) 2% left
    # 29% of the faces without a photo (black), mostly floor seen at a grazing angle, whose
    # depth changes by more than 2% across a coarse pixel; 5% left 14% (8%: 12.5%). A finer
    # buffer (0.5) lets hidden faces show through the gaps between the splats.
    zbuffer_scale: float = 0.25
    depth_tolerance: float = 0.05
    image_format: str = "png"    # png or jpg for the pages
    photo_cache_bytes: int = 1 << 30  # decoded photos kept between pages (a photo often feeds several)


@dataclasses.dataclass
class TexturedMesh:
    vertices: np.ndarray      # (V', 3) float32, duplicated along chart seams
    faces: np.ndarray         # (F', 3) int32 into vertices
    uvs: np.ndarray           # (V', 2) float32 in 0..1 of the vertex's page
    face_page: np.ndarray     # (F',) page index of each face
    source_vertex: np.ndarray  # (V',) index of the input vertex each came from
    pages: list               # page images (H, W, 3) uint8 BGR
    face_camera: np.ndarray   # (F',) camera chosen for each face, -1 for none


class TexturingError(Exception):
    pass


def unwrap(vertices, faces, options: TextureOptions):
    """xatlas charts packed on pages: (vmapping, faces, uvs, face_page, page_count)."""
    import xatlas
    areas = face_geometry(vertices, faces).areas
    total_area = float(areas.sum())
    chart_options = xatlas.ChartOptions()
    chart_options.max_chart_area = total_area / float(np.clip(len(faces) / 160.0, 200.0, 8000.0))
    pack_options = xatlas.PackOptions()
    pack_options.resolution = options.page_size
    pack_options.padding = max(2, options.gutter // 2)
    usable = options.max_pages * options.page_size ** 2 * options.fill
    pack_options.texels_per_unit = float(np.sqrt(usable / max(total_area, 1e-12)))
    pack_options.bilinear = True
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32))
    atlas.generate(chart_options, pack_options)
    vmapping, new_faces, uvs = atlas[0]
    page_of_vertex, _ = atlas.get_mesh_vertex_assignment(0)
    face_page = page_of_vertex[new_faces[:, 0]].astype(np.int64)
    return (vmapping.astype(np.int64), new_faces.astype(np.int64), uvs.astype(np.float32),
            face_page, int(atlas.atlas_count))


def _centred_pixels(camera: Camera, points):
    """Pixels with (0, 0) at the first pixel's centre, as ``cv2.remap`` samples them, and depths."""
    pixels, depth = camera.project(points)
    return pixels - 0.5, depth


def visibility_buffer(camera: Camera, surface_points, scale: float):
    """Nearest depth per (coarse) pixel, from points splatted into the camera."""
    w, h = max(1, int(camera.width * scale)), max(1, int(camera.height * scale))
    pixels, depth = camera.project(surface_points)
    zimg = nearest_depth_grid(pixels, depth, w, h, 1.0 / scale).astype(np.float32)
    # Fill the gaps between splats with the nearest surface in a small neighbourhood.
    cv2 = _cv2()
    finite = np.isfinite(zimg)
    big = np.float32(np.nanmax(zimg[finite]) * 10 if finite.any() else 1e9)
    zimg[~finite] = big
    zimg = -cv2.dilate(-zimg, np.ones((3, 3), np.uint8))  # keeps the nearest (min) depth
    zimg = np.minimum(zimg, cv2.erode(zimg, np.ones((3, 3), np.uint8)))
    return zimg, big


def choose_cameras(vertices, faces, cameras, options: TextureOptions, progress=None):
    """For each face, the index of the camera that sees it most squarely (or -1)."""
    centres, normals, _areas, _edges = face_geometry(vertices, faces)
    surface = sample_faces(vertices, faces)
    best_score = np.full(len(faces), -np.inf)
    best = np.full(len(faces), -1, np.int64)
    for index, camera in enumerate(cameras):
        if progress is not None:
            progress.update(index / max(len(cameras), 1), f"visibility in {camera.image_path.name}")
        zimg, big = visibility_buffer(camera, surface, options.zbuffer_scale)
        pixels, depth = _centred_pixels(camera, centres)
        h, w = zimg.shape
        px = np.floor((pixels[:, 0] + 0.5) * options.zbuffer_scale).astype(np.int64)
        py = np.floor((pixels[:, 1] + 0.5) * options.zbuffer_scale).astype(np.int64)
        in_view = (depth > 0) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
        margin = 2.0  # keep away from the image border where remap would clamp
        in_view &= (pixels[:, 0] > margin) & (pixels[:, 1] > margin)
        in_view &= (pixels[:, 0] < camera.width - 1 - margin) & (pixels[:, 1] < camera.height - 1 - margin)
        visible = np.zeros(len(faces), bool)
        visible[in_view] = depth[in_view] <= zimg[py[in_view], px[in_view]] * (1 + options.depth_tolerance)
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


def sample_bilinear(image, pixels, row: int = 4096):
    """Bilinear samples of ``image`` at (N,2) pixel positions (``cv2.remap`` in rows:
    it refuses maps of 32,767 or more rows)."""
    cv2 = _cv2()
    n = len(pixels)
    padded = np.zeros((-(-n // row) * row, 2), np.float32)
    padded[:n] = pixels
    sampled = cv2.remap(image, padded.reshape(-1, row, 2), None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(len(padded), -1)[:n]


def fill_gutters(page, covered, width: int):
    """Push chart colours ``width`` texels outwards into the background."""
    cv2 = _cv2()
    page = page.copy()
    mask = covered.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(width):
        grown = cv2.dilate(mask, kernel)
        ring = (grown > 0) & (mask == 0)
        if not ring.any():
            break
        weights = cv2.blur(mask.astype(np.float32), (3, 3))
        colour = cv2.blur(page.astype(np.float32) * mask[..., None], (3, 3))
        with np.errstate(invalid="ignore", divide="ignore"):
            colour = colour / weights[..., None]
        page[ring] = np.clip(np.rint(colour[ring]), 0, 255).astype(np.uint8)
        mask = grown
    return page


class _PhotoCache:
    """Decoded photos, least recently used dropped first once over ``budget`` bytes."""

    def __init__(self, budget: int):
        self.budget, self.photos, self.bytes = budget, {}, 0

    def get(self, path: Path) -> np.ndarray:
        photo = self.photos.pop(path, None)
        if photo is None:
            photo = read_image(path, _cv2().IMREAD_COLOR)
            self.bytes += photo.nbytes
        self.photos[path] = photo  # now the most recent
        while len(self.photos) > 1 and self.bytes > self.budget:
            self.bytes -= self.photos.pop(next(iter(self.photos))).nbytes
        return photo


def texture_mesh(vertices, faces, cameras, options: TextureOptions | None = None, progress=None) -> TexturedMesh:
    """Unwrap ``vertices``/``faces`` and paint the pages from the ``cameras``' photos."""
    from ..progress import null_progress
    options = options or TextureOptions()
    progress = progress or null_progress()
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    faces = faces[face_geometry(vertices, faces).areas > 0]  # xatlas drops degenerate faces (atlas index 0xFFFFFFFF)
    if not len(faces) or not cameras:
        raise TexturingError("nothing to texture: the mesh has no faces or there are no cameras")

    progress.update(0.02, f"unwrapping {len(faces):,} faces")
    vmapping, new_faces, uvs, face_page, page_count = unwrap(vertices, faces, options)
    new_vertices = vertices[vmapping]
    progress.update(0.15, "choosing a photo per face")
    face_camera = choose_cameras(new_vertices, new_faces, cameras, options, progress.sub(0.15, 0.45))

    size = options.page_size
    pages = []
    photos = _PhotoCache(options.photo_cache_bytes)
    for page_index in range(page_count):
        page_progress = progress.sub(0.45 + 0.55 * page_index / page_count,
                                     0.45 + 0.55 * (page_index + 1) / page_count)
        page_progress.update(0.0, f"rasterising page {page_index + 1}/{page_count}")
        on_page = np.flatnonzero(face_page == page_index)
        uv_pixels = np.empty_like(uvs, dtype=np.float64)
        uv_pixels[:, 0] = uvs[:, 0] * size
        uv_pixels[:, 1] = (1.0 - uvs[:, 1]) * size  # image rows run down, V runs up
        face_id, bary = rasterise_page(uv_pixels, new_faces[on_page], size)
        covered = face_id >= 0
        texels = np.flatnonzero(covered)
        faces_of_texels = on_page[face_id[texels]]
        corners = new_vertices[new_faces[faces_of_texels]]           # (N,3,3)
        points = np.einsum("nk,nkd->nd", bary[texels].astype(np.float64), corners)
        page = np.zeros((size * size, 3), np.uint8)
        cams_of_texels = face_camera[faces_of_texels]
        # Texels grouped by camera with one sort (not one full comparison per camera).
        by_camera = np.argsort(cams_of_texels, kind="stable")
        ordered = cams_of_texels[by_camera]
        bounds = np.r_[0, np.flatnonzero(np.diff(ordered)) + 1, len(ordered)] if len(ordered) else [0]
        groups = [(ordered[a], by_camera[a:b]) for a, b in zip(bounds[:-1], bounds[1:]) if ordered[a] >= 0]
        if page_index % 2:  # start where the last page ended: those photos are still cached
            groups.reverse()
        for done, (camera_index, select) in enumerate(groups):
            camera = cameras[camera_index]
            page_progress.update(0.1 + 0.8 * done / len(groups),
                                 f"page {page_index + 1}: sampling {camera.image_path.name}")
            pixels, _ = _centred_pixels(camera, points[select])
            page[texels[select]] = sample_bilinear(photos.get(camera.image_path), pixels)
        painted = np.zeros(size * size, bool)
        painted[texels[cams_of_texels >= 0]] = True
        image = fill_gutters(page.reshape(size, size, 3), painted.reshape(size, size), options.gutter)
        pages.append(image)
        page_progress.update(1.0, f"page {page_index + 1} done")
    return TexturedMesh(new_vertices.astype(np.float32), new_faces.astype(np.int32), uvs, face_page,
                        vmapping, pages, face_camera)


def _write_rows(stream, template: str, rows: np.ndarray, chunk: int = 200_000) -> None:
    """``template`` (one row's %-format with its newline) for every row: one format call per
    chunk is 2-4x faster than a per-line f-string and keeps memory bounded."""
    for start in range(0, len(rows), chunk):
        block = rows[start:start + chunk]
        stream.write((template * len(block)) % tuple(block.ravel().tolist()))


def write_obj(textured: TexturedMesh, folder, name: str = "textured", image_format: str = "png") -> Path:
    """``folder/name.obj`` + ``name.mtl`` + one image per page (``name_<page>.png``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    material_names = [f"{name}_{i}" for i in range(len(textured.pages))]
    for material, page in zip(material_names, textured.pages):
        write_image(folder / f"{material}.{image_format}", page)
    mtl = []
    for material in material_names:
        mtl += [f"newmtl {material}", "Ka 1 1 1", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1",
                f"map_Kd {material}.{image_format}", ""]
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
