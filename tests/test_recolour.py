"""Global grey-world recolouring (issue 6), checked against the paper's literal procedure.

Reference everywhere: Adams et al. 3.3 done literally with numpy + cv2 in the
test (concatenate the pages, grey world over the covered texels, split), and the
synthetic texture's known cast.
"""

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from recolour_scene import CAST, RECTS, TINTS, cast_pages, page_mask, textured_object

from uw_addon.color import bgr_to_lab_float, lab_float_to_bgr


def literal_grey_world(pages, masks):
    """Adams 3.3 literally: one concatenated image, grey world on its covered texels, split back."""
    whole = np.concatenate(pages, axis=1)
    mask = np.concatenate(masks, axis=1)
    lab = bgr_to_lab_float(whole)
    mean_a, mean_b = lab[..., 1][mask].mean(), lab[..., 2][mask].mean()
    lab[..., 1] -= mean_a
    lab[..., 2] -= mean_b
    out = lab_float_to_bgr(lab, whole.dtype)
    return np.split(out, len(pages), axis=1), (mean_a, mean_b)


def covered_means(pages, masks):
    """Per page and all together: mean (a, b) in float LAB over the covered texels."""
    per_page, sums, count = [], np.zeros(2), 0
    for page, mask in zip(pages, masks):
        ab = bgr_to_lab_float(page)[..., 1:][mask].astype(np.float64)
        per_page.append(ab.mean(axis=0))
        sums += ab.sum(axis=0)
        count += len(ab)
    return np.array(per_page), sums / count


def sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_pages(folder, pages, names=None, suffix=".png"):
    paths = []
    for k, page in enumerate(pages):
        path = Path(folder) / (names[k] if names else f"texture_{k}{suffix}")
        assert cv2.imwrite(str(path), page)
        paths.append(path)
    return paths


@pytest.fixture
def four_page_scene(empty_blend, tmp_path):
    bpy = empty_blend
    pages, neutral = cast_pages(256)
    paths = write_pages(tmp_path, pages)
    images = [bpy.data.images.load(str(p)) for p in paths]
    obj = textured_object(bpy, "Wreck", images)
    # A data map on the same material must never be touched.
    rough_path = tmp_path / "roughness.png"
    cv2.imwrite(str(rough_path), np.full((64, 64, 3), (10, 200, 30), np.uint8))
    material = obj.material_slots[0].material
    rough = material.node_tree.nodes.new("ShaderNodeTexImage")
    rough.image = bpy.data.images.load(str(rough_path))
    material.node_tree.links.new(rough.outputs["Color"],
                                 material.node_tree.nodes["Principled BSDF"].inputs["Roughness"])
    return bpy, obj, pages, neutral, paths, rough_path


def test_four_pages_one_global_cast_equals_literal_procedure(four_page_scene):
    from uw_addon.blender_textures import recolour_objects, restore_objects
    from uw_addon.recolour import RecolourOptions
    bpy, obj, pages, neutral, paths, rough_path = four_page_scene
    masks = [page_mask(rect, 256) for rect in RECTS]
    originals = {p: p.read_bytes() for p in paths + [rough_path]}
    before_pages, before_all = covered_means(pages, masks)
    # The synthetic truth: each page's mean is the cast plus its tint (up to 8-bit rounding).
    assert np.allclose(before_pages, neutral + np.array(CAST) + np.array(TINTS), atol=0.5)

    result, gathered = recolour_objects([obj], RecolourOptions())

    assert sorted(p.name for p in gathered.pages) == sorted(p.name for p in paths)  # no roughness map
    assert rough_path.read_bytes() == originals[rough_path]
    after = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
    for page, new, path in zip(pages, after, paths):
        assert new.shape == page.shape and new.dtype == page.dtype and path.suffix == ".png"
    after_pages, after_all = covered_means(after, masks)
    assert np.all(np.abs(after_all) <= 0.5), after_all
    assert np.all(np.abs((after_pages - after_pages[0]) - (before_pages - before_pages[0])) <= 0.5)
    assert np.allclose(result.cast_before, before_all, atol=0.15)
    assert np.allclose(result.shift, -np.array(result.cast_before))
    assert np.all(np.abs(result.cast_after) <= 0.5)

    literal, literal_cast = literal_grey_world(pages, masks)
    for new, ref in zip(after, literal):
        assert np.abs(new.astype(int) - ref.astype(int)).max() <= 1
    # Counting the orange background would have measured something else entirely.
    whole_lab = bgr_to_lab_float(np.concatenate(pages, axis=1))
    assert np.abs(whole_lab[..., 1:].reshape(-1, 2).mean(0) - np.array(literal_cast)).max() > 3

    # Blender shows the new pixels (reloaded).
    image = bpy.data.images[paths[0].name]
    blender_pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
    image.pixels.foreach_get(blender_pixels)
    top_row = np.rint(blender_pixels.reshape(256, 256, 4)[-1, :, 2::-1] * 255)
    assert np.abs(top_row - after[0][0]).max() <= 1

    # A second run changes nothing beyond one level.
    second, _ = recolour_objects([obj], RecolourOptions())
    again = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
    assert max(np.abs(a.astype(int) - b.astype(int)).max() for a, b in zip(after, again)) <= 1
    assert np.all(np.abs(second.shift) <= 0.5)

    # Restore: byte-identical originals (the backup kept the first originals, not the first run's output).
    summary = restore_objects([obj])
    assert not summary["failed"] and len(summary["restored"]) == 4
    for path in paths:
        assert path.read_bytes() == originals[path]
