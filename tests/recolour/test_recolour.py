"""Global grey-world recolouring (issue 6), checked against the paper's literal procedure.

Reference everywhere: Adams et al. 3.3 done literally with numpy + cv2 in the
test (concatenate the pages, grey world over the covered texels, split), and the
synthetic texture's known cast.
"""

import hashlib
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.synthetic.recolour_scene import (CAST, RECTS, TINTS, bgr_of, cast_pages, clipping_pages, lab_of, page_mask,
                                            photo_pages, textured_object)

REAL_PHOTO = "underwater/single/uieb_waternet_616.png"  # 1280x720 reef, strong blue cast (b about -17)


def literal_grey_world(pages, masks):
    """Adams 3.3 literally, with numpy and cv2.cvtColor only: one concatenated image, grey world
    on its covered texels, split back."""
    whole = np.concatenate(pages, axis=1)
    mask = np.concatenate(masks, axis=1)
    lab = cv2.cvtColor(whole.astype(np.float32) / np.float32(255), cv2.COLOR_BGR2LAB)
    mean_a, mean_b = lab[..., 1][mask].mean(dtype=np.float64), lab[..., 2][mask].mean(dtype=np.float64)
    lab[..., 1] -= np.float32(mean_a)
    lab[..., 2] -= np.float32(mean_b)
    bgr = cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)
    out = np.clip(np.rint(bgr * np.float32(255)), 0, 255).astype(np.uint8)
    return np.split(out, len(pages), axis=1), (mean_a, mean_b)


def covered_means(pages, masks):
    """Per page and all together: mean (a, b) in float LAB over the covered texels."""
    per_page, sums, count = [], np.zeros(2), 0
    for page, mask in zip(pages, masks):
        ab = lab_of(page)[..., 1:][mask].astype(np.float64)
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


@pytest.fixture(params=["synthetic", "real"])
def four_page_scene(request, empty_blend, tmp_path):
    """Four textures on one object; "real": cut from a real underwater photo (truth unknown: None)."""
    bpy = empty_blend
    if request.param == "real":
        pages, neutral = photo_pages(request.getfixturevalue("datasets") / REAL_PHOTO), None
    else:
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
    from uw_addon.blender.textures import recolour_objects, restore_objects
    from uw_addon.recolour.options import RecolourOptions
    bpy, obj, pages, neutral, paths, rough_path = four_page_scene
    masks = [page_mask(rect, 256) for rect in RECTS]
    originals = {p: p.read_bytes() for p in paths + [rough_path]}
    before_pages, before_all = covered_means(pages, masks)
    if neutral is not None:  # the synthetic truth: each page's mean is the cast plus its tint (8-bit rounding)
        assert np.allclose(before_pages, neutral + np.array(CAST) + np.array(TINTS), atol=0.5)
    assert np.abs(before_all).max() > 5  # a cast worth removing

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
    # Minus the cast, but for what the texels that clip cannot follow (a real photo's: 0.1 here).
    assert np.allclose(result.shift, -np.array(result.cast_before), atol=0.2)
    assert np.all(np.abs(result.cast_after) <= 0.5)

    literal, literal_cast = literal_grey_world(pages, masks)
    for new, ref in zip(after, literal):
        assert np.abs(new.astype(int) - ref.astype(int)).max() <= 1
    # Counting the orange background would have measured something else entirely.
    whole_lab = lab_of(np.concatenate(pages, axis=1))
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


def _array_pages(seed=3, size=128):
    rng = np.random.default_rng(seed)
    pages, masks = [], []
    for k in range(3):
        base = cv2.resize(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8), (size, size),
                          interpolation=cv2.INTER_CUBIC)
        page = cv2.add(base, (40, 25 + 5 * k, 0, 0))
        if k == 1:  # an RGBA page: alpha must come back untouched
            page = cv2.cvtColor(page, cv2.COLOR_BGR2BGRA)
            page[..., 3] = rng.integers(0, 256, (size, size))
        mask = np.zeros((size, size), bool)
        mask[10 + 5 * k:100, 20:110 - 10 * k] = True
        pages.append(page)
        masks.append(mask)
    return pages, masks


def test_colour_table_path_equals_per_texel_path_and_literal():
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, masks = _array_pages(size=131)  # not a multiple of the lookup's strip of rows
    outputs = []
    for table_min in (0, 1 << 40):  # force the colour table / force the per-texel float path
        items = [TexturePage(f"p{k}", array=p, coverage=m) for k, (p, m) in enumerate(zip(pages, masks))]
        result = recolour(items, RecolourOptions(table_min_texels=table_min))
        outputs.append([item.new_array for item in items])
    for a, b in zip(*outputs):
        assert np.array_equal(a, b)
    literal, cast = literal_grey_world([p[..., :3] for p in pages], masks)
    assert np.allclose(result.cast_before, cast, atol=1e-3)
    for new, ref, page in zip(outputs[0], literal, pages):
        assert new.shape == page.shape
        assert np.abs(new[..., :3].astype(int) - ref.astype(int)).max() <= 1
    assert np.array_equal(outputs[0][1][..., 3], pages[1][..., 3])


@pytest.mark.parametrize("black, table_min", [(0.0, 1 << 40), (0.15, 0)], ids=["glare", "glare+black-table"])
def test_the_cast_reaches_its_target_after_clipping(tmp_path, black, table_min):
    """Minus the cast stops short where texels clip (blown-out glare cannot move at L near 100, black
    at L 0): the paper's literal procedure leaves (-1.12, -0.40) on the glare pages and (-1.34, -0.89)
    with black texels too. The shift is solved for the mean after clipping: measured here in the
    written files with cv2 alone, within 0.5 of neutral at strength 1, and within 0.5 of half the
    cast at strength 0.5 (strength keeps its meaning: the fraction of the cast removed)."""
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    pages, masks = clipping_pages(black=black), [page_mask(rect, 256) for rect in RECTS]
    literal, cast = literal_grey_world(pages, masks)
    assert np.hypot(*covered_means(literal, masks)[1]) > 1  # what today's shift left (the figures above)
    for strength in (1.0, 0.5):
        folder = tmp_path / f"strength_{strength}"
        folder.mkdir()
        paths = write_pages(folder, pages)
        items = [TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)]
        dry = recolour(items, RecolourOptions(strength=strength, table_min_texels=table_min, dry_run=True))
        result = recolour(items, RecolourOptions(strength=strength, table_min_texels=table_min))
        assert result.shift == dry.shift
        after = covered_means([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths], masks)[1]
        target = (1 - strength) * np.array(cast)
        assert np.hypot(*(after - target)) <= 0.5, (strength, after, target)
        assert np.allclose(result.residual_cast, after - target, atol=0.05)  # as reported
        assert np.allclose(dry.residual_cast, after - target, atol=0.1)  # as a dry run predicts it
        assert np.allclose(result.target_cast, target, atol=0.01)
        assert not result.warnings


def test_coverage_mask_follows_texel_centres_keeps_overlaps_and_udim_tiles():
    from uw_addon.geometry.raster import coverage_mask
    rect = (0.2, 0.1, 0.7, 0.6)
    u0, v0, u1, v1 = rect
    quad = np.array([[[u0, v0], [u1, v0], [u1, v1]], [[u0, v0], [u1, v1], [u0, v1]]])
    truth = page_mask(rect, 200, erode=0)
    got = coverage_mask(quad, 200, 200, erode_px=0)
    # Texels whose centre is inside are all covered; at most a one-texel rim more.
    assert got[truth].all()
    assert not (got & ~cv2.dilate(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).any()
    eroded = coverage_mask(quad, 200, 200, erode_px=2)
    assert eroded.sum() < got.sum() and got[eroded].all()
    # Overlapping islands (even-odd filling would punch a hole) and a second UDIM tile.
    overlap = np.concatenate([quad, quad + 0.05, quad + [1.0, 0.0]])
    both = coverage_mask(overlap, 200, 200, erode_px=0, tile=1001)
    assert both[truth].all()
    tile2 = coverage_mask(overlap, 200, 200, erode_px=0, tile=1002)
    assert np.array_equal(tile2, got)


def test_coverage_mask_equals_brute_force_centres_in_triangles():
    """Random overlapping, off-page and degenerate triangles against every texel centre tested
    against every triangle (same-side test of the three edges), in plain numpy."""
    from uw_addon.geometry.raster import coverage_mask
    rng = np.random.default_rng(11)
    width, height = 53, 41
    corners = rng.uniform(-0.2, 1.2, (60, 1, 2))
    tris = corners + rng.normal(0, 0.15, (60, 3, 2))          # small and large, many overlapping
    tris[0] = [[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]]            # a big one
    tris[1] = tris[0]                                          # the same again (even-odd would cancel it)
    tris[2] = [[0.2, 0.5], [0.4, 0.5], [0.8, 0.5]]            # degenerate: covers nothing
    got = coverage_mask(tris, width, height, erode_px=0)
    u = (np.arange(width) + 0.5) / width
    v = 1 - (np.arange(height) + 0.5) / height
    pu, pv = np.meshgrid(u, v)
    truth = np.zeros((height, width), bool)
    for a, b, c in tris:
        def side(p, q):
            return (q[0] - p[0]) * (pv - p[1]) - (q[1] - p[1]) * (pu - p[0])
        s1, s2, s3 = side(a, b), side(b, c), side(c, a)
        area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if area != 0:
            truth |= ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    assert truth.sum() > 500 and np.array_equal(got, truth)
    eroded = coverage_mask(tris, width, height, erode_px=1)
    assert np.array_equal(eroded, cv2.erode(truth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool))
    assert not coverage_mask(np.empty((0, 3, 2)), width, height).any()


def test_otsu_limits_the_estimate_to_bright_texels():
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    rng = np.random.default_rng(5)
    lab = np.zeros((64, 128, 3), np.float32)
    lab[:, :64, 0] = rng.uniform(15, 30, (64, 64))    # shadows with a red cast
    lab[:, :64, 1] = 20
    lab[:, 64:, 0] = rng.uniform(60, 85, (64, 64))    # lit seabed with a green cast
    lab[:, 64:, 1] = -10
    lab[..., 2] = rng.normal(-5, 2, (64, 128))
    page = bgr_of(lab)
    result = recolour([TexturePage("p", array=page)], RecolourOptions(use_otsu=True))
    ref_lab = lab_of(page)
    l8 = np.clip(np.rint(ref_lab[..., 0] * 2.55), 0, 255).astype(np.uint8)
    threshold, bright = cv2.threshold(l8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    bright = bright > 0
    assert abs(result.otsu_l * 2.55 - threshold) <= 1
    assert np.allclose(result.cast_before, ref_lab[..., 1:][bright].mean(axis=0), atol=0.05)
    assert result.cast_before[0] < -9  # not the +5 of all texels together


def _exr_is_half_on_disk(path):
    from uw_addon.recolour.pages import exr_is_half
    return exr_is_half(Path(path).read_bytes())


@pytest.mark.parametrize("suffix,dtype,channels", [
    (".png", np.uint16, 3), (".tif", np.uint16, 3), (".jpg", np.uint8, 3), (".png", np.uint8, 4),
    (".exr", np.float32, 3)])
def test_formats_depths_and_alpha_are_kept(tmp_path, monkeypatch, suffix, dtype, channels):
    import os
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    rng = np.random.default_rng(7)
    linear = suffix == ".exr"
    lab = np.empty((96, 96, 3), np.float32)
    lab[..., 0] = rng.uniform(30, 80, (96, 96))
    lab[..., 1] = rng.normal(-8, 4, (96, 96))
    lab[..., 2] = rng.normal(-12, 4, (96, 96))
    page = bgr_of(lab, dtype, linear)
    if channels == 4:
        page = np.dstack([page, rng.integers(0, 256, (96, 96), dtype=np.uint8)])
    path = tmp_path / f"tex{suffix}"
    params = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_HALF] if linear else []
    assert cv2.imwrite(str(path), page, params)
    original = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    original_bytes, synced, fsync = path.read_bytes(), [], os.fsync

    def watch_fsync(fd):  # which file the kernel is asked to flush, and the texture at that moment
        synced.append((Path(os.readlink(f"/proc/self/fd/{fd}")).name, os.fstat(fd).st_size,
                       path.read_bytes() == original_bytes))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", watch_fsync)
    result = recolour([TexturePage(path.name, path=path)], RecolourOptions())
    monkeypatch.undo()
    new = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert result.written == [path.name] and path.exists()
    # The new texture was flushed once, complete, while the original was still in place.
    temp = [(size, before) for name, size, before in synced if name.startswith(f".{path.stem}.") and ".part" in name]
    assert temp == [(path.stat().st_size, True)], synced
    assert new.dtype == original.dtype and new.shape == original.shape
    mean_ab = lab_of(new[..., :3], linear)[..., 1:].reshape(-1, 2).mean(axis=0)
    assert np.all(np.abs(mean_ab) <= (1.0 if suffix == ".jpg" else 0.5)), mean_ab
    if channels == 4:
        assert np.array_equal(new[..., 3], original[..., 3])
    if linear:
        assert _exr_is_half_on_disk(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path.name, "uw_recolour_backup"])


def test_cancel_while_writing_leaves_every_texture_as_it_was(tmp_path):
    from uw_addon.progress import Cancelled, Progress
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    pages, masks = _array_pages()
    paths = write_pages(tmp_path, [p for p in pages])
    before = {p: sha(p) for p in paths}
    messages = []

    def watch(fraction, message):
        messages.append((fraction, message))
        if message.startswith("writing texture_0"):  # the last one: the others wait in temp files
            progress.cancel()

    progress = Progress(watch)
    with pytest.raises(Cancelled):
        items = [TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)]
        recolour(items, RecolourOptions(), progress)
        progress.update(1.0)
    assert {p: sha(p) for p in paths} == before
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted([p.name for p in paths] + ["uw_recolour_backup"])
    fractions = [f for f, _ in messages]
    assert fractions == sorted(fractions) and fractions[-1] < 1.0
    assert restore(tmp_path / "uw_recolour_backup")["failed"] == []


def test_picture_has_swatches_and_histograms(tmp_path):
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, masks = _array_pages()
    picture = tmp_path / "recolour.png"
    items = [TexturePage(f"p{k}", array=p, coverage=m) for k, (p, m) in enumerate(zip(pages, masks))]
    result = recolour(items, RecolourOptions(picture=str(picture)))
    image = cv2.imread(str(picture))
    assert result.picture == str(picture) and image is not None
    assert image.shape[0] > 3 * 192 + 2 * 150 and image.shape[1] >= 2 * 192
    # The left swatch of the first row is the page before; the right one after (bluer -> less blue).
    left, right = image[20:20 + 192, 4:4 + 192], image[20:20 + 192, 204:204 + 192]
    assert left[..., 0].mean() > right[..., 0].mean() + 3


@pytest.mark.parametrize("table_min", [0, 1 << 40])
def test_page_cache_decodes_each_file_once_and_changes_nothing(tmp_path, monkeypatch, table_min):
    """cache_bytes keeps pass 1's decoded pages for pass 2; any budget gives the same bytes."""
    import uw_addon.recolour as recolour_api
    from uw_addon.recolour import pages as page_io
    pages, masks = _array_pages()
    page_bytes = pages[0].nbytes
    decodes, outputs = [], {}
    real_read = page_io.read_image
    monkeypatch.setattr(page_io, "read_image", lambda path: decodes.append(Path(path).name) or real_read(path))
    for budget in (0, page_bytes, 1 << 30):  # one page at a time, a budget for one page, the default
        folder = tmp_path / str(budget)
        folder.mkdir()
        paths = write_pages(folder, pages)
        originals = [p.read_bytes() for p in paths]
        decodes.clear()
        items = [recolour_api.TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)]
        recolour_api.recolour(items, recolour_api.RecolourOptions(cache_bytes=budget, table_min_texels=table_min))
        outputs[budget] = [p.read_bytes() for p in paths]
        counts = {p.name: decodes.count(p.name) for p in paths}
        if budget == 1 << 30:
            assert counts == {p.name: 1 for p in paths}
        elif budget == 0:  # streamed: only the last page measured stays in memory for pass 2
            assert counts == {"texture_0.png": 2, "texture_1.png": 2, "texture_2.png": 1}
        else:  # the first page fits the budget, the last is the one in memory
            assert counts == {"texture_0.png": 1, "texture_1.png": 2, "texture_2.png": 1}
        assert recolour_api.restore(folder / "uw_recolour_backup")["failed"] == []
        assert [p.read_bytes() for p in paths] == originals
    assert outputs[0] == outputs[page_bytes] == outputs[1 << 30]


def test_colour_counts_stay_exact_beyond_float32_bins():
    """One colour on more than 2^24 texels: float32 calcHist would round; the banded fallback is exact."""
    from uw_addon.recolour.cast import colour_counts
    image = np.full((4097, 4096, 3), (7, 80, 200), np.uint8)
    image[0, 0] = (1, 2, 3)
    words, counts = colour_counts(image, None)
    assert list(words) == [1 | 2 << 8 | 3 << 16, 7 | 80 << 8 | 200 << 16]
    assert list(counts) == [1, 4097 * 4096 - 1]  # odd and > 2^24: not a float32 value
    cover = np.zeros((4097, 4096), bool)
    cover[:100] = True
    words, counts = colour_counts(image, cover)  # small counts: the one-call path
    assert list(counts) == [1, 100 * 4096 - 1]


def test_a_texture_changed_after_a_run_gets_a_new_backup_and_the_old_one_stays(tmp_path):
    """Someone edits a recoloured texture: the next run backs the edit up under a new name
    (a backup is never overwritten), so Restore brings back the edit, and the first original remains."""
    import json
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    pages, masks = _array_pages()
    paths = write_pages(tmp_path, pages)
    originals = [p.read_bytes() for p in paths]
    recolour([TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)], RecolourOptions())
    edited = cv2.add(pages[0], (0, 0, 60, 0))  # a user's own edit of the first texture
    assert cv2.imwrite(str(paths[0]), edited)
    edited_bytes = paths[0].read_bytes()
    recolour([TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)], RecolourOptions())
    folder = tmp_path / "uw_recolour_backup"
    manifest = json.loads((folder / "manifest.json").read_text())
    backups = {Path(e["texture"]).name: e["backup"] for e in manifest["entries"]}
    assert (folder / backups[paths[0].name]).read_bytes() == edited_bytes
    kept = sorted(p.name for p in folder.glob(f"*_{paths[0].name}"))
    assert len(kept) == 2 and any((folder / name).read_bytes() == originals[0] for name in kept)
    restore(folder)
    assert paths[0].read_bytes() == edited_bytes
    assert [p.read_bytes() for p in paths[1:]] == originals[1:]


def test_the_lock_is_refused_while_held_and_free_once_its_holder_is_killed(tmp_path):
    """The lock is the operating system's (flock): a second holder is refused, naming the first
    one's PID; a holder killed with SIGKILL (no cleanup ran) leaves a lock that is free at once."""
    import subprocess
    import sys

    from tests.helpers import python_env
    from uw_addon.recolour.backup import locked
    from uw_addon.recolour.options import LOCK, RecolourError
    code = ("import time\n"
            "from pathlib import Path\n"
            "from uw_addon.recolour.backup import locked\n"
            f"with locked(Path({str(tmp_path)!r})):\n"
            "    print('HOLDING', flush=True); time.sleep(120)\n")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=python_env())
    try:
        assert child.stdout.readline().strip() == "HOLDING"
        with pytest.raises(RecolourError, match=f"another recolour or restore \\(process {child.pid}\\)"):
            with locked(tmp_path):
                pass
    finally:
        child.kill()
        child.wait()
    assert (tmp_path / LOCK).is_file()  # the killed holder could not remove it
    with locked(tmp_path):
        with pytest.raises(RecolourError, match="another recolour or restore"):  # one holder, also in-process
            with locked(tmp_path):
                pass
    assert list(tmp_path.iterdir()) == []  # released: the lock file is gone


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_a_second_run_on_neutral_textures_writes_nothing(tmp_path, suffix):
    """Every JPEG write re-encodes (up to 20 levels of change for a cast shift of 0.3): once the
    textures are neutral, a second run leaves the files and the backup folder byte for byte."""
    from uw_addon.recolour.options import NEUTRAL_DELTA_E, RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, _ = cast_pages(256)
    paths = write_pages(tmp_path, pages, suffix=suffix)

    def items():
        return [TexturePage(p.name, path=p, coverage=page_mask(r, 256)) for p, r in zip(paths, RECTS)]

    first = recolour(items(), RecolourOptions())
    assert len(first.written) == 4
    folder = tmp_path / "uw_recolour_backup"
    after_first = {p: p.read_bytes() for p in sorted(folder.iterdir()) + paths}
    second = recolour(items(), RecolourOptions())
    assert {p: p.read_bytes() for p in sorted(folder.iterdir()) + paths} == after_first
    assert second.written == [] and second.backup is None and second.backups == []
    assert 0 < np.hypot(*second.shift) < NEUTRAL_DELTA_E  # the computed shift, not applied
    assert second.cast_after == second.cast_before  # the files are as they were
    assert any("already neutral" in w and "nothing written" in w for w in second.warnings)
    out = second.as_dict()
    assert out["written"] == [] and sorted(out["images"]) == sorted(p.name for p in paths)


def _blocked_scene(tmp_path):
    """Pages 0-2 in ok/, page 3 (a strong tint of its own) in blocked/, where a FILE named
    uw_recolour_backup stands in the backup folder's way (mkdir fails there, for root too).
    Returns (paths, masks, {path: original bytes}, pages)."""
    pages, _ = cast_pages(128, tints=((0.0, 0.0),) * 3 + ((12.0, 12.0),))
    masks = [page_mask(r, 128) for r in RECTS]
    (tmp_path / "ok").mkdir()
    (tmp_path / "blocked").mkdir()
    paths = write_pages(tmp_path / "ok", pages[:3]) + write_pages(tmp_path / "blocked", pages[3:], ["odd.png"])
    (tmp_path / "blocked" / "uw_recolour_backup").write_text("not a folder")
    return paths, masks, {p: p.read_bytes() for p in paths}, pages


def test_a_texture_whose_backup_cannot_be_made_is_skipped_and_the_rest_recoloured(tmp_path):
    """The backup folder of one texture cannot be created: that texture is skipped and named, with
    the folder, before anything is written; the others are recoloured with the cast measured over
    them alone, so together they come out neutral (the skipped page's tint counts in nothing)."""
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    paths, masks, originals, pages = _blocked_scene(tmp_path)
    blocker = tmp_path / "blocked" / "uw_recolour_backup"
    _, cast_all = covered_means(pages, masks)
    _, cast_written = covered_means(pages[:3], masks[:3])
    assert np.abs(cast_all - cast_written).max() > 2  # measuring the skipped page too would show

    result = recolour([TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)], RecolourOptions())

    assert [name for name, _ in result.skipped] == ["odd.png"]
    reason = result.skipped[0][1]
    assert "no backup can be made" in reason and str(blocker) in reason
    assert "not a folder (a file is in the way)" in reason
    assert paths[3].read_bytes() == originals[paths[3]] and blocker.read_text() == "not a folder"
    assert sorted(p.name for p in (tmp_path / "blocked").iterdir()) == ["odd.png", "uw_recolour_backup"]
    assert sorted(result.written) == sorted(p.name for p in paths[:3])
    assert np.allclose(result.cast_before, cast_written, atol=0.15)
    after = [cv2.imread(str(p)) for p in paths[:3]]
    assert np.all(np.abs(covered_means(after, masks[:3])[1]) <= 0.5)
    assert result.backups == [str(tmp_path / "ok" / "uw_recolour_backup")]
    assert result.as_dict()["failed"] == [{"image": "odd.png", "reason": reason}]  # the CLI exits 1
    assert restore(tmp_path / "ok" / "uw_recolour_backup")["failed"] == []
    assert all(p.read_bytes() == originals[p] for p in paths)


def test_a_backup_folder_under_a_file_skips_the_files_and_the_other_pages_go_on(tmp_path):
    """--backup-dir under a file (mkdir fails with ENOTDIR, for root too): the file page is skipped
    naming the folder, an array page is still recoloured (alone it decides the cast)."""
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, _ = cast_pages(128)
    masks = [page_mask(r, 128) for r in RECTS]
    path, = write_pages(tmp_path, pages[:1])
    original = path.read_bytes()
    (tmp_path / "notes.txt").write_text("a file")
    backups = tmp_path / "notes.txt" / "backups"
    items = [TexturePage(path.name, path=path, coverage=masks[0]),
             TexturePage("arr", array=pages[1], coverage=masks[1])]
    result = recolour(items, RecolourOptions(backup_dir=str(backups)))
    assert [name for name, _ in result.skipped] == [path.name]
    assert "no backup can be made" in result.skipped[0][1] and str(backups) in result.skipped[0][1]
    assert path.read_bytes() == original and result.written == ["arr"]
    assert np.allclose(result.cast_before, covered_means(pages[1:2], masks[1:2])[1], atol=0.15)
    assert np.all(np.abs(covered_means([items[1].new_array], masks[1:2])[1]) <= 0.5)


def _chmod_stops_writes(folder) -> bool:
    """False for root (or CAP_DAC_OVERRIDE), where a folder's mode bits do not stop writes."""
    probe = folder / ".probe"
    try:
        probe.write_text("")
    except PermissionError:
        return True
    probe.unlink()
    return False


def test_read_only_folders_are_skipped_by_name(tmp_path):
    """A texture in a read-only folder, and a texture whose existing backup folder is read-only:
    both skipped naming the folder, the third page recoloured. Needs mode bits that stop writes."""
    import os
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, _ = cast_pages(128)
    masks = [page_mask(r, 128) for r in RECTS]
    folders = [tmp_path / name for name in ("ro", "ro_backup", "ok")]
    paths = []
    for folder, page in zip(folders, pages):
        folder.mkdir()
        paths += write_pages(folder, [page])
    (folders[1] / "uw_recolour_backup").mkdir()
    originals = {p: p.read_bytes() for p in paths}
    read_only = [folders[0], folders[1] / "uw_recolour_backup"]
    for folder in read_only:
        os.chmod(folder, 0o555)
    try:
        if not _chmod_stops_writes(folders[0]):
            pytest.skip("running as root: chmod does not stop writes (the FILE-in-the-way tests cover "
                        "a backup folder that cannot be made)")
        result = recolour([TexturePage(f"{p.parent.name}/{p.name}", path=p, coverage=m)
                           for p, m in zip(paths, masks)], RecolourOptions())
    finally:
        for folder in read_only:
            os.chmod(folder, 0o755)
    skipped = dict(result.skipped)
    assert sorted(skipped) == ["ro/texture_0.png", "ro_backup/texture_0.png"]
    assert "read-only folder" in skipped["ro/texture_0.png"] and str(folders[0]) in skipped["ro/texture_0.png"]
    reason = skipped["ro_backup/texture_0.png"]
    assert "no backup can be made" in reason and str(read_only[1]) in reason
    assert result.written == ["ok/texture_0.png"]
    assert [p.read_bytes() == originals[p] for p in paths] == [True, True, False]
    assert list(read_only[1].iterdir()) == []


def test_lock_retries_when_another_run_removes_the_empty_backup_folder(tmp_path, monkeypatch):
    """Another run removes the empty backup folder it made (its cleanup) between our mkdir and our
    open of the lock: the mkdir is tried again and the run goes through, no bare FileNotFoundError."""
    import os
    import uw_addon.recolour as core
    pages, masks = _array_pages()
    paths = write_pages(tmp_path, pages)
    folder = tmp_path / "uw_recolour_backup"
    real_open, opens = os.open, []

    def racing_open(path, *args, **kwargs):
        if Path(path).name == core.LOCK:
            opens.append(path)
            if len(opens) == 1:
                Path(path).parent.rmdir()  # the other run's finally, just in time
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", racing_open)
    result = core.recolour([core.TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)],
                           core.RecolourOptions())
    assert len(opens) == 2 and len(result.written) == 3 and (folder / "manifest.json").is_file()
    assert not (folder / core.LOCK).exists()


def test_a_lock_that_cannot_be_written_is_a_recolour_error_naming_the_folder(tmp_path, monkeypatch):
    """Any other OSError from the lock (here EACCES, as on a read-only backup folder): restore raises
    a RecolourError naming the folder; recolour skips that folder's textures by name."""
    import errno
    import os
    import uw_addon.recolour as core
    pages, masks = _array_pages()
    paths = write_pages(tmp_path, pages)
    items = [core.TexturePage(p.name, path=p, coverage=m) for p, m in zip(paths, masks)]
    core.recolour(items, core.RecolourOptions())
    folder = tmp_path / "uw_recolour_backup"
    real_open = os.open

    def refused(path, *args, **kwargs):
        if Path(path).name == core.LOCK:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", refused)
    with pytest.raises(core.RecolourError, match=re.escape(f"cannot write in the folder {folder} (Permission denied)")):
        core.restore(folder)
    with pytest.raises(core.RecolourError, match="nothing to recolour: texture_0.png: no backup can be made"):
        core.recolour(items, core.RecolourOptions())


def test_a_low_strength_on_a_small_cast_writes_nothing_and_says_so(tmp_path):
    """As documented for --strength: strength x cast under 0.5 delta E is not written (a warning
    names the strength), although the textures are not neutral; strength 1 then writes them."""
    from uw_addon.recolour.options import NEUTRAL_DELTA_E, RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    pages, _ = cast_pages(128, cast=(-2.0, -2.0), tints=((0.0, 0.0),) * 4)
    paths = write_pages(tmp_path, pages)
    originals = [p.read_bytes() for p in paths]

    def items():
        return [TexturePage(p.name, path=p, coverage=page_mask(r, 128)) for p, r in zip(paths, RECTS)]

    weak = recolour(items(), RecolourOptions(strength=0.1))
    assert np.hypot(*weak.cast_before) > 2 and 0 < np.hypot(*weak.shift) < NEUTRAL_DELTA_E
    assert weak.written == [] and [p.read_bytes() for p in paths] == originals
    assert any("at strength 0.1 the shift is too small" in w and "nothing written" in w for w in weak.warnings)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in paths)  # no backup folder
    assert len(recolour(items(), RecolourOptions()).written) == 4
