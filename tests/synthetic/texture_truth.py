"""A known truth for texturing: a textured scene rendered by Blender from known cameras.

The scene is :mod:`dense_truth`'s dive survey (a seabed with gentle relief, a hull, a box
and two cones, all covered with multi-octave noise), with 1024-texel textures (the finest
octave about 5 pixels wide in the views: fine detail that a texture must keep, not finer
than the photos resolve). Blender's Workbench (TEXTURE colour, FLAT light, no anti-aliasing:
deterministic and fast) renders it from the survey's 24 cameras: those are the photos, each
then given its own exposure and white balance, as a real survey's photos have (up to +-1 EV
and +-10% on each channel, applied in linear light, clipped and encoded as 8-bit sRGB).
Held-out viewpoints between the photos are rendered unchanged: the truth.

:func:`render_textured` renders a :class:`~uw_addon.surface.texture.TexturedMesh` the same
way from the held-out viewpoints (and, with ``mask=True``, which pixels show texels painted
from a photo), :func:`scores` compares such renders with the truth (PSNR on the covered
pixels after a per-channel gain and offset fit, so that the choice of neutral does not
count), :func:`seam_step` measures the colour step across the seams of a textured mesh.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np

from . import dense_truth as dt

TEXTURE_SIZE = 1024
HELD_OUT = (  # (centre, target, up hint): between the survey's strips and stations, and oblique
    ((-1.5, -0.8, 3.7), (-1.1, -0.2, 0.0), (0.0, 1.0, 0.0)),
    ((1.9, 0.8, 3.5), (1.3, 0.1, 0.0), (0.0, 1.0, 0.0)),
    ((0.4, -3.6, 3.1), (0.3, -0.2, 0.0), (0.0, 0.0, 1.0)),
)


@dataclasses.dataclass
class Scene:
    folder: Path
    cameras: list           # uw_addon Camera per photo (image_path set)
    exposures: np.ndarray   # (N,) EV given to each photo
    gains: np.ndarray       # (N,3) BGR linear gains given to each photo (exposure included)
    held_out: list          # uw_addon Camera per held-out viewpoint
    truth: list             # (H,W,3) uint8 BGR true renders from the held-out viewpoints
    vertices: np.ndarray    # (V,3) the scene's mesh in view of a photo
    faces: np.ndarray       # (F,3)
    seconds: dict


def _image(bpy, name, pixels):
    """A Blender image of (H,W,3) float pixels in 0..1 (top row first), not packed."""
    image = bpy.data.images.new(name, pixels.shape[1], pixels.shape[0], alpha=False)
    rgba = np.ones(pixels.shape[:2] + (4,), np.float32)
    rgba[..., :3] = pixels[::-1]
    image.pixels.foreach_set(rgba.ravel())
    return image


def build_scene(bpy):
    """The survey scene with 1024-texel textures, set up for Workbench renders."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    seabed = dt._seabed(bpy)
    seabed.data.materials.append(dt._material(bpy, "seabed", _image(bpy, "seabed", dt.noise_texture(TEXTURE_SIZE, 1))))
    objects = [seabed]
    material = dt._material(bpy, "objects", _image(bpy, "objects", dt.noise_texture(TEXTURE_SIZE, 2)))
    uv_scale = {"hull": (2.0, 1.0), "box": (1.0, 1.0), "cone": (1.5, 0.75)}
    for k, (kind, xy, base, scale, rotation) in enumerate(dt.OBJECTS):
        obj = dt._add_object(bpy, kind, xy, base, scale, rotation)
        dt._scale_uvs(obj.data, np.array(uv_scale[kind]), np.array([0.13 * k, 0.29 * k]))
        obj.data.materials.append(material)
        objects.append(obj)
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = dt.WIDTH, dt.HEIGHT
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "TEXTURE"
    scene.display.render_aa = "OFF"
    scene.world = scene.world or bpy.data.worlds.new("world")
    data = bpy.data.cameras.new("survey camera")
    data.lens, data.sensor_width, data.sensor_fit = dt.LENS_MM, dt.SENSOR_MM, "HORIZONTAL"
    data.clip_start, data.clip_end = 0.05, 100.0
    camera = bpy.data.objects.new("survey camera", data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    return objects


def render(bpy, poses, folder: Path, prefix: str):
    """Render each (centre, target, up) pose to ``folder/prefix_XX.png``: [uw_addon Camera]."""
    from mathutils import Matrix

    from uw_addon.geometry.camera import Camera
    scene = bpy.context.scene
    folder.mkdir(parents=True, exist_ok=True)
    cameras = []
    for k, (centre, target, up) in enumerate(poses):
        matrix = dt.look_at(np.asarray(centre, float), np.asarray(target, float), np.asarray(up, float))
        scene.camera.matrix_world = Matrix(matrix.tolist())
        path = folder / f"{prefix}_{k:02d}.png"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        K, R, t = dt.blender_to_colmap(matrix, dt.LENS_MM, dt.SENSOR_MM, dt.WIDTH, dt.HEIGHT)
        cameras.append(Camera(K, R, t, dt.WIDTH, dt.HEIGHT, path.name, path))
    return cameras


def srgb_to_linear(v):
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(v):
    return np.where(v <= 0.0031308, v * 12.92, 1.055 * np.power(np.maximum(v, 0), 1 / 2.4) - 0.055)


def expose(image, gains):
    """A BGR uint8 photo with linear-light gains (3,), clipped, back to 8-bit sRGB."""
    linear = srgb_to_linear(image.astype(np.float64) / 255.0) * np.asarray(gains)[None, None, :]
    return np.clip(np.rint(linear_to_srgb(np.clip(linear, 0, 1)) * 255), 0, 255).astype(np.uint8)


def subdivide(vertices, faces):
    """Each triangle split in four at its edges' midpoints (shared midpoints: no cracks)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, inverse = np.unique(edges, axis=0, return_inverse=True)
    mid = len(vertices) + inverse.reshape(-1, 3)  # midpoints of edges (0-1, 1-2, 2-0)
    vertices = np.concatenate([vertices, vertices[unique].mean(axis=1)])
    a, b, c = faces.T
    ab, bc, ca = mid.T
    return vertices, np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])


def small_faces(vertices, faces, longest=0.3):
    """An object's mesh subdivided until no edge is longer than ``longest`` (m): a
    photogrammetry mesh has small faces; the primitives' cone sides run base to apex."""
    from uw_addon.geometry.mesh import face_geometry
    while len(faces) and face_geometry(vertices, faces).longest_edges.max() > longest:
        vertices, faces = subdivide(vertices, faces)
    return vertices, faces


def make_scene(folder, seed=0) -> Scene:
    """Render the photos (given their exposures) and the held-out truth under ``folder``."""
    import bpy
    folder = Path(folder)
    seconds = {}
    started = time.perf_counter()
    objects = build_scene(bpy)
    seconds["scene"] = time.perf_counter() - started
    mark = time.perf_counter()
    cameras = render(bpy, dt.survey_poses(), folder / "photos", "view")
    held_out = render(bpy, HELD_OUT, folder / "truth", "held")
    seconds["render"] = time.perf_counter() - mark
    rng = np.random.default_rng(seed)
    exposures = rng.uniform(-1.0, 1.0, len(cameras))
    exposures[:2] = (-1.0, 1.0)  # the full range, for certain
    gains = 2.0 ** exposures[:, None] * rng.uniform(0.9, 1.1, (len(cameras), 3))
    for camera, gain in zip(cameras, gains):
        photo = cv2.imread(str(camera.image_path))
        cv2.imwrite(str(camera.image_path), expose(photo, gain))
    truth = [cv2.imread(str(camera.image_path)) for camera in held_out]
    vertices, faces, offset = [], [], 0
    for obj in objects:
        v, f = dt.world_triangles(obj)
        if obj.name != "seabed":  # the objects' undersides face the seabed: no camera sees them
            a, b, c = (v[f[:, k]] for k in range(3))
            f = f[np.cross(b - a, c - a)[:, 2] > -0.3 * np.linalg.norm(np.cross(b - a, c - a), axis=1)]
        v, f = small_faces(v, f)
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    vertices, faces = np.concatenate(vertices), np.concatenate(faces)
    # Only what some photo frames: the seabed runs far beyond the survey.
    centroids = vertices[faces].mean(axis=1)
    framed = np.zeros(len(faces), bool)
    for camera in cameras:
        pixels, depth = camera.project(centroids)
        framed |= camera.inside(pixels, depth)
    from uw_addon.geometry.mesh import compact
    vertices, faces = compact(vertices, faces[framed])
    seconds["total"] = time.perf_counter() - started
    return Scene(folder, cameras, exposures, gains, held_out, truth, vertices, faces, seconds)


def _page_image(bpy, name, page_bgr):
    return _image(bpy, name, page_bgr[..., ::-1].astype(np.float32) / 255.0)


def render_textured(bpy, textured, held_out, folder: Path, prefix: str, mask: bool = False):
    """Renders (BGR uint8) of ``textured`` from the ``held_out`` cameras, the scene's own objects
    hidden; with ``mask``, white where the texels were painted from a photo instead."""
    from mathutils import Matrix
    scene = bpy.context.scene
    for obj in scene.objects:
        if obj.type == "MESH":
            obj.hide_render = True
    mesh = bpy.data.meshes.new(prefix)
    vertices = np.asarray(textured.vertices, np.float32)
    faces = np.asarray(textured.faces, np.int32)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.ravel())
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.ravel())
    mesh.polygons.add(len(faces))
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    mesh.polygons.foreach_set("material_index", np.asarray(textured.face_page, np.int32))
    mesh.update(calc_edges=True)
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", np.asarray(textured.uvs, np.float32)[faces.ravel()].ravel())
    for page_index, page in enumerate(textured.pages):
        if mask:
            page = painted_mask(textured, page_index, page.shape[0])
        material = dt._material(bpy, f"{prefix}_{page_index}", _page_image(bpy, f"{prefix}_{page_index}", page))
        if mask:
            material.node_tree.nodes.active.interpolation = "Closest"
        mesh.materials.append(material)
    obj = bpy.data.objects.new(prefix, mesh)
    scene.collection.objects.link(obj)
    folder.mkdir(parents=True, exist_ok=True)
    renders = []
    for k, camera in enumerate(held_out):
        matrix = np.eye(4)
        rotation_c2w = camera.R.T
        matrix[:3, :3] = rotation_c2w @ np.diag([1.0, -1.0, -1.0])
        matrix[:3, 3] = camera.centre
        scene.camera.matrix_world = Matrix(matrix.tolist())
        path = folder / f"{prefix}_{k:02d}.png"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        renders.append(cv2.imread(str(path)))
    obj.hide_render = True
    return renders


def painted_mask(textured, page_index: int, size: int):
    """A page white on the texels of faces painted from a photo, eroded by one texel."""
    from uw_addon.geometry.raster import rasterise_page
    on_page = np.flatnonzero((textured.face_page == page_index) & (textured.face_camera >= 0))
    uv_pixels = np.stack([textured.uvs[:, 0] * size, (1 - textured.uvs[:, 1]) * size], 1).astype(np.float64)
    face_id, _ = rasterise_page(uv_pixels, textured.faces[on_page], size)
    mask = (face_id >= 0).reshape(size, size).astype(np.uint8)
    mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
    return np.repeat(mask[..., None] * 255, 3, axis=2).astype(np.uint8)


def covered(mask_render):
    """Pixels of a mask render that show painted texels, away from the mask's edges."""
    white = (mask_render.min(axis=2) > 200).astype(np.uint8)
    return cv2.erode(white, np.ones((5, 5), np.uint8)).astype(bool)


def fitted_psnr(render, truth, mask) -> float:
    """PSNR (dB) of ``render`` against ``truth`` on ``mask`` after a per-channel gain and offset
    (least squares) maps the render's colours onto the truth's."""
    errors = []
    for c in range(3):
        x = render[..., c][mask].astype(np.float64)
        y = truth[..., c][mask].astype(np.float64)
        design = np.stack([x, np.ones_like(x)], axis=1)
        coefficients, *_ = np.linalg.lstsq(design, y, rcond=None)
        errors.append(y - design @ coefficients)
    mse = float(np.mean(np.concatenate(errors) ** 2))
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


def seam_step(textured, samples=tuple((np.arange(8) + 0.5) / 8), inset_texels=0.5) -> dict:
    """The colour step across seams, from the output alone (pages, UVs, faces), not with the
    texturing's own code. For every edge shared by two faces painted from different photos,
    both faces' texels at points along it (each looked up in its own page, half a texel inside
    its face):

    * ``seam_step``: the mean absolute difference of the two sides' mean colours along the
      edge, over channels, then edges (0..255): the colour step, which the texture's own
      detail, seen at two resolutions, does not dominate;
    * ``seam_texel_step``: the mean absolute difference texel by texel (detail included)."""
    from uw_addon.surface.projection import sample_bilinear
    src = textured.source_vertex[textured.faces]
    edges = src[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(edges, axis=1)
    corner = np.tile(np.array([[0, 1], [1, 2], [2, 0]]), (len(src), 1))
    owner = np.repeat(np.arange(len(src)), 3)
    order = np.lexsort((key[:, 1], key[:, 0]))
    same = np.flatnonzero((key[order][1:] == key[order][:-1]).all(axis=1))
    a_edge, b_edge = order[same], order[same + 1]
    fa, fb = owner[a_edge], owner[b_edge]
    cam = textured.face_camera
    seam = (cam[fa] >= 0) & (cam[fb] >= 0) & (cam[fa] != cam[fb])
    a_edge, b_edge, fa, fb = a_edge[seam], b_edge[seam], fa[seam], fb[seam]
    if not len(fa):
        return {"seam_edges": 0, "seam_step": float("nan"), "seam_texel_step": float("nan")}
    size = textured.pages[0].shape[0]

    def texels(edge, face):
        """Colours (E,k,3) of the face's texels along the edge, from its lower-numbered input
        vertex to the other (so both faces sample the same points)."""
        ends = textured.faces[face[:, None], corner[edge]]                  # (E,2) corner vertices
        flip = key[edge, 0] != src[face[:, None], corner[edge]][:, 0]
        ends = np.where(flip[:, None], ends[:, ::-1], ends)
        uv = textured.uvs[ends] * [size, -size] + [0, size]                   # (E,2,2) texel units, y down
        centre = (textured.uvs[textured.faces[face]] * [size, -size] + [0, size]).mean(axis=1)
        colours = []
        for t in samples:
            point = uv[:, 0] * (1 - t) + uv[:, 1] * t
            towards = centre - point
            length = np.linalg.norm(towards, axis=1, keepdims=True)
            point = point + towards / np.maximum(length, 1e-9) * np.minimum(inset_texels, 0.3 * length)
            out = np.zeros((len(face), 3))
            for page in np.unique(textured.face_page[face]):
                here = textured.face_page[face] == page
                out[here] = sample_bilinear(textured.pages[page].astype(np.float32), point[here] - 0.5)
            colours.append(out)
        return np.stack(colours, axis=1)

    side_a, side_b = texels(a_edge, fa), texels(b_edge, fb)
    per_edge = np.abs(side_a.mean(axis=1) - side_b.mean(axis=1)).mean(axis=1)
    return {"seam_edges": int(len(fa)), "seam_step": float(per_edge.mean()),
            "seam_step_median": float(np.median(per_edge)),
            "seam_texel_step": float(np.abs(side_a - side_b).mean())}


def scores(renders, truth, masks) -> dict:
    """Fitted PSNR per held-out view and overall (all views' covered pixels together)."""
    per_view = [fitted_psnr(r, t, m) for r, t, m in zip(renders, truth, masks)]
    stacked = fitted_psnr(np.concatenate([r[m] for r, m in zip(renders, masks)])[:, None],
                          np.concatenate([t[m] for t, m in zip(truth, masks)])[:, None],
                          np.ones((sum(int(m.sum()) for m in masks), 1), bool))
    return {"psnr": stacked, "psnr_per_view": per_view}


def compare(bpy, scene: Scene, variants: dict) -> dict:
    """Texture ``scene`` with each of ``variants`` ({name: TextureOptions}), render every result from
    the held-out viewpoints and score it on the pixels that show photo-painted texels in all of
    them: {name: {textured, seconds, psnr, psnr_per_view, seam_step, ...}}."""
    from uw_addon.surface.texture import texture_mesh
    results = {}
    for name, options in variants.items():
        mark = time.perf_counter()
        textured = texture_mesh(scene.vertices, scene.faces, scene.cameras, options)
        results[name] = {"textured": textured, "seconds": time.perf_counter() - mark, **seam_step(textured)}
    masks = None
    for name, result in results.items():
        mask = [covered(m) for m in render_textured(bpy, result["textured"], scene.held_out,
                                                    scene.folder / "renders", f"mask_{name}", mask=True)]
        masks = mask if masks is None else [a & b for a, b in zip(masks, mask)]
    for name, result in results.items():
        result["renders"] = render_textured(bpy, result["textured"], scene.held_out, scene.folder / "renders", name)
        result.update(scores(result["renders"], scene.truth, masks))
        result["covered_pixels"] = [int(m.sum()) for m in masks]
    return results


def describe(name: str, result: dict) -> str:
    textured = result["textured"]
    return (f"{name}: PSNR {result['psnr']:.2f} dB (per view {[round(p, 2) for p in result['psnr_per_view']]}), "
            f"seam step {result['seam_step']:.2f} (median {result['seam_step_median']:.2f}, texel by texel "
            f"{result['seam_texel_step']:.2f}) over {result['seam_edges']} seam edges, faces without a photo "
            f"{int((textured.face_camera < 0).sum())} of {len(textured.faces)} (filled {textured.faces_filled}), "
            f"texturing {result['seconds']:.1f} s")
