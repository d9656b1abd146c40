"""Test data for recolouring: a synthetic underwater texture cut into pages, and a Blender object using them.

The synthetic texture is built in float LAB so its true cast is known: a neutral seabed
(rocks, sand, weed patches; a and b average 0 over the whole texture by
construction) plus a common underwater cast, plus a small tint per page. Texels
outside each page's UV rectangle are OpenMVS-orange background, which biases
any estimate that counts it (see uw_addon/geometry/raster.py). :func:`photo_pages` cuts the same four
pages from a real underwater photo instead (its cast is unknown, its look real).
"""

from __future__ import annotations

import numpy as np

import cv2

CAST = (-11.0, -14.0)                                  # blue-green water
TINTS = ((2.0, -1.0), (-1.5, 1.5), (1.0, 2.0), (-1.5, -2.5))
# UV rectangles (u0, v0, u1, v1), one per page: each covers part of its page.
RECTS = ((0.10, 0.15, 0.80, 0.85), (0.05, 0.30, 0.70, 0.95), (0.20, 0.05, 0.95, 0.60), (0.30, 0.25, 0.90, 0.90))
BACKGROUND_BGR = (0, 128, 255)


def lab_of(bgr: np.ndarray, linear: bool = False) -> np.ndarray:
    """Float LAB (L 0..100, a/b signed) straight from OpenCV: the tests' reference, not our helpers."""
    top = 1.0 if bgr.dtype.kind == "f" else np.iinfo(bgr.dtype).max
    code = cv2.COLOR_LBGR2LAB if linear else cv2.COLOR_BGR2LAB
    return cv2.cvtColor(bgr.astype(np.float32) / np.float32(top), code)


def bgr_of(lab: np.ndarray, dtype=np.uint8, linear: bool = False) -> np.ndarray:
    """Float LAB back to BGR of ``dtype`` with OpenCV (rounded and clipped for integers)."""
    bgr = cv2.cvtColor(lab.astype(np.float32), cv2.COLOR_LAB2LBGR if linear else cv2.COLOR_LAB2BGR)
    if np.dtype(dtype).kind == "f":
        return bgr.astype(dtype)
    top = np.iinfo(dtype).max
    return np.clip(np.rint(bgr * np.float32(top)), 0, top).astype(dtype)


def _noise(rng, size, octaves=(8, 32, 128)):
    out = np.zeros((size, size), np.float32)
    for cells, weight in zip(octaves, (1.0, 0.5, 0.25)):
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        out += weight * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
    return out / np.abs(out).max()


def seabed_lab(size: int, seed: int = 0) -> np.ndarray:
    """A neutral (mean a = b = 0) seabed in float LAB."""
    rng = np.random.default_rng(seed)
    lab = np.empty((size, size, 3), np.float32)
    lab[..., 0] = 52 + 22 * _noise(rng, size) + rng.normal(0, 2, (size, size))
    lab[..., 1] = 9 * _noise(rng, size, (16, 64, 256))
    lab[..., 2] = 12 * _noise(rng, size, (8, 48, 256)) + 3 * _noise(rng, size, (128, 256, 512))
    lab[..., 1:] -= lab[..., 1:].reshape(-1, 2).mean(axis=0)
    return lab


def page_mask(rect, size: int, erode: int = 1) -> np.ndarray:
    """Texels whose centre lies inside the UV rectangle (v up), shrunk by ``erode`` texels."""
    u0, v0, u1, v1 = rect
    centres = (np.arange(size) + 0.5) / size
    columns = (centres >= u0) & (centres <= u1)
    rows = ((1 - centres) >= v0) & ((1 - centres) <= v1)
    mask = (rows[:, None] & columns[None, :]).astype(np.uint8)
    return cv2.erode(mask, np.ones((3, 3), np.uint8), iterations=erode).astype(bool)


def cast_pages(size: int = 256, seed: int = 0, cast=CAST, tints=TINTS):
    """Four 8-bit BGR pages cut from one seabed, each with cast + its tint; orange background outside its rect.

    Also returns the truth: each page's mean (a, b) over its covered texels before any cast.
    """
    whole = seabed_lab(2 * size, seed)
    pages, neutral = [], []
    for k, (tint, rect) in enumerate(zip(tints, RECTS)):
        r, c = divmod(k, 2)
        lab = whole[r * size:(r + 1) * size, c * size:(c + 1) * size].copy()
        neutral.append(lab[..., 1:][page_mask(rect, size)].mean(axis=0))
        lab[..., 1] += cast[0] + tint[0]
        lab[..., 2] += cast[1] + tint[1]
        bgr = bgr_of(lab)
        bgr[~page_mask(rect, size, erode=0)] = BACKGROUND_BGR
        pages.append(bgr)
    return pages, np.array(neutral)


def _smooth(rng, size, low, high, cells):
    grid = rng.uniform(low, high, (cells, cells)).astype(np.float32)
    return cv2.resize(grid, (size, size), interpolation=cv2.INTER_LINEAR)


def clipping_pages(size: int = 256, seed: int = 0, glare: float = 0.35, black: float = 0.0):
    """Four 8-bit BGR pages that clip when their blue-green cast is shifted away: saturated water
    (red at 0, the gamut edge), sand, blown-out glare (blue and green at 255, red 225-255: L near
    100, where no shift fits in sRGB) on about ``glare`` of the texels, and pure black texels (faces
    without a photo, as the sample's pages have) on about ``black``; orange background outside each rect."""
    rng = np.random.default_rng(seed)
    pages = []
    for rect in RECTS:
        zero = np.zeros((size, size), np.float32)
        water = np.dstack([_smooth(rng, size, 150, 255, 8), _smooth(rng, size, 60, 200, 8), zero])
        sand = np.dstack([_smooth(rng, size, 120, 200, 16), _smooth(rng, size, 120, 190, 16),
                          _smooth(rng, size, 70, 140, 16)])
        blown = np.dstack([np.full_like(zero, 255), np.full_like(zero, 255), _smooth(rng, size, 225, 255, 8)])
        page = np.where((_smooth(rng, size, 0, 1, 6) < 0.45)[..., None], water, sand)
        page = np.where((_smooth(rng, size, 0, 1, 10) < glare)[..., None], blown, page)
        page = np.clip(np.rint(page + rng.normal(0, 3, page.shape)), 0, 255).astype(np.uint8)
        if black:
            page[_smooth(rng, size, 0, 1, 12) < black] = 0
        page[~page_mask(rect, size, erode=0)] = BACKGROUND_BGR
        pages.append(page)
    return pages


def photo_pages(path, size: int = 256, tints=TINTS):
    """Four 8-bit BGR pages cut from the centre of a real underwater photo (its own cast is the
    common one), each with its tint; orange background outside its rect. Returns the pages."""
    photo = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if photo is None:
        raise FileNotFoundError(path)
    h, w = photo.shape[:2]
    whole = lab_of(photo[(h - 2 * size) // 2:(h + 2 * size) // 2, (w - 2 * size) // 2:(w + 2 * size) // 2])
    pages = []
    for k, (tint, rect) in enumerate(zip(tints, RECTS)):
        r, c = divmod(k, 2)
        lab = whole[r * size:(r + 1) * size, c * size:(c + 1) * size].copy()
        lab[..., 1] += tint[0]
        lab[..., 2] += tint[1]
        bgr = bgr_of(lab)
        bgr[~page_mask(rect, size, erode=0)] = BACKGROUND_BGR
        pages.append(bgr)
    return pages


def _grid(rect, z, n=6):
    """A grid of n x n quads whose UVs fill ``rect``; vertices placed at height z."""
    u0, v0, u1, v1 = rect
    us, vs = np.meshgrid(np.linspace(u0, u1, n + 1), np.linspace(v0, v1, n + 1))
    verts = np.stack([us.ravel(), vs.ravel(), np.full(us.size, z)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], axis=-1).reshape(-1, 4)
    return verts, quads, np.stack([us.ravel(), vs.ravel()], axis=1)


def image_material(bpy, name, image, through_group=False):
    """Principled BSDF with ``image`` on Base Color (optionally via a node group and a Mix node)."""
    material = bpy.data.materials.new(name)
    tree = material.node_tree
    bsdf = tree.nodes["Principled BSDF"]
    tex = tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    if not through_group:
        tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
        return material
    group = bpy.data.node_groups.new(f"{name} colour", "ShaderNodeTree")
    group.interface.new_socket("Colour", in_out="INPUT", socket_type="NodeSocketColor")
    group.interface.new_socket("Colour", in_out="OUTPUT", socket_type="NodeSocketColor")
    inside_in, inside_out = group.nodes.new("NodeGroupInput"), group.nodes.new("NodeGroupOutput")
    mix = group.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.inputs["Factor"].default_value = 0.0
    group.links.new(inside_in.outputs[0], mix.inputs["A"])
    group.links.new(mix.outputs["Result"], inside_out.inputs[0])
    node = tree.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    tree.links.new(tex.outputs["Color"], node.inputs[0])
    tree.links.new(node.outputs[0], bsdf.inputs["Base Color"])
    return material


def textured_object(bpy, name, images, rects=RECTS, through_group=(False, True, False, False)):
    """A mesh object with one material per image; the faces of slot k have UVs filling rects[k]."""
    from uw_addon.blender.mesh import mesh_from_arrays
    verts, quads, uvs, slots = [], [], [], []
    for k, rect in enumerate(rects[:len(images)]):
        v, q, uv = _grid(rect, float(k))
        quads.append(q + sum(len(x) for x in verts))
        verts.append(v)
        uvs.append(uv)
        slots.append(np.full(len(q), k, np.int32))
    verts, quads, uvs = np.concatenate(verts), np.concatenate(quads), np.concatenate(uvs)
    mesh = mesh_from_arrays(name, verts, quads)
    layer = mesh.uv_layers.new(name="UVMap")
    layer.uv.foreach_set("vector", uvs[quads.ravel()].astype(np.float32).ravel())
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    for k, image in enumerate(images):
        mesh.materials.append(image_material(bpy, f"{name} page {k}", image, through_group[k]))
    mesh.polygons.foreach_set("material_index", np.concatenate(slots))
    mesh.update()
    obj["uw_role"] = "mesh"
    return obj
