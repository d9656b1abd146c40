"""Recolouring from Blender: bad input, the CLI, the operators, UDIM and packed images, a kill half-way."""

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import last_json, python_env, run_cli
from tests.synthetic.recolour_scene import RECTS, cast_pages, lab_of, page_mask, textured_object


def sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def covered_cast(images, masks):
    ab = np.concatenate([lab_of(i[..., :3])[..., 1:][m] for i, m in zip(images, masks)])
    return ab.astype(np.float64).mean(axis=0)


def packed_image(bpy, path, page):
    """An image packed into the .blend (its file is gone afterwards); returns (image, file bytes)."""
    cv2.imwrite(str(path), page)
    image = bpy.data.images.load(str(path))
    image.pack()
    data = path.read_bytes()
    path.unlink()
    return image, data


def page_files(folder, pages):
    """pages written as page_<k>.png; returns (paths, {path: original bytes})."""
    paths = [folder / f"page_{k}.png" for k in range(len(pages))]
    for path, page in zip(paths, pages):
        assert cv2.imwrite(str(path), page)
    return paths, {p: p.read_bytes() for p in paths}


@pytest.fixture
def scene(empty_blend, tmp_path):
    """Four textures on disk, an object "Wreck" using them; returns (bpy, obj, paths, masks)."""
    bpy = empty_blend
    pages, _ = cast_pages(128)
    paths = []
    for k, page in enumerate(pages):
        paths.append(tmp_path / f"wreck_{k}.png")
        cv2.imwrite(str(paths[-1]), page)
    obj = textured_object(bpy, "Wreck", [bpy.data.images.load(str(p)) for p in paths])
    return bpy, obj, paths, [page_mask(r, 128) for r in RECTS]


def test_object_without_material_and_material_without_images(empty_blend):
    from uw_addon.blender.mesh import mesh_from_arrays
    from uw_addon.blender.textures import recolour_objects
    from uw_addon.recolour.options import RecolourError
    bpy = empty_blend
    bare = bpy.data.objects.new("Bare", mesh_from_arrays("Bare", np.eye(3), np.array([[0, 1, 2]])))
    bpy.context.scene.collection.objects.link(bare)
    with pytest.raises(RecolourError, match="Bare: has no material"):
        recolour_objects([bare])
    plain = bpy.data.objects.new("Plain", mesh_from_arrays("Plain", np.eye(3), np.array([[0, 1, 2]])))
    plain.data.materials.append(bpy.data.materials.new("Grey paint"))
    with pytest.raises(RecolourError, match="material 'Grey paint' has no image texture"):
        recolour_objects([plain])


def test_missing_and_read_only_textures_are_skipped_and_the_rest_recoloured(scene):
    from uw_addon.blender.textures import recolour_objects
    bpy, obj, paths, masks = scene
    paths[1].unlink()
    os.chmod(paths[2], 0o444)
    read_only_sha = sha(paths[2])
    try:
        result, _ = recolour_objects([obj])
    finally:
        os.chmod(paths[2], 0o644)
    skipped = dict(result.skipped)
    assert "missing on disk" in skipped[paths[1].name]
    assert "read-only" in skipped[paths[2].name]
    assert sha(paths[2]) == read_only_sha
    assert sorted(result.written) == sorted([paths[0].name, paths[3].name])
    kept = [cv2.imread(str(paths[k])) for k in (0, 3)]
    assert np.all(np.abs(covered_cast(kept, [masks[0], masks[3]])) <= 0.5)
    assert result.as_dict()["failed"]  # the CLI exits 1


def test_texture_shared_with_an_unselected_object_warns(scene):
    from uw_addon.blender.textures import recolour_objects
    bpy, obj, paths, masks = scene
    other = obj.copy()
    other.name = "Wreck copy"
    bpy.context.scene.collection.objects.link(other)
    result, _ = recolour_objects([obj])
    warnings = [w for w in result.warnings if "Wreck copy" in w]
    assert len(warnings) == 4 and all("changes there too" in w for w in warnings)


def test_killed_half_way_leaves_no_texture_half_written_and_originals_restorable(tmp_path):
    """A child recolours four 1K textures and SIGKILLs itself while writing the third."""
    pages, _ = cast_pages(1024)
    paths, originals = page_files(tmp_path, pages)
    _run_killed_child(f"""
        import os, signal, sys
        from uw_addon.progress import Progress
        from uw_addon.recolour import RecolourOptions, TexturePage, recolour
        def die(fraction, message):
            if message.startswith("writing page_1"):
                os.kill(os.getpid(), signal.SIGKILL)
        paths = {[str(p) for p in paths]!r}
        recolour([TexturePage(os.path.basename(p), path=p) for p in paths], RecolourOptions(), Progress(die))
    """)
    for path in paths:  # every texture is whole: the new ones never replaced them
        assert path.read_bytes() == originals[path]
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers  # the killed run's temporary files (pages 3 and 2 were encoded)

    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    summary = restore(tmp_path / "uw_recolour_backup")
    assert not summary["failed"] and sorted(summary["unchanged"]) == sorted(map(str, paths))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # cleaned up
    # A new run then works and can still be undone byte for byte.
    recolour([TexturePage(p.name, path=p) for p in paths], RecolourOptions())
    assert all(p.read_bytes() != originals[p] for p in paths)
    restore(tmp_path / "uw_recolour_backup")
    assert all(p.read_bytes() == originals[p] for p in paths)


def test_udim_tiles_and_packed_images(empty_blend, tmp_path):
    from uw_addon.blender.textures import recolour_objects, restore_objects
    bpy = empty_blend
    pages, _ = cast_pages(128)
    for k, tile in enumerate((1001, 1002)):
        cv2.imwrite(str(tmp_path / f"hull.{tile}.png"), pages[k])
    tiled = bpy.data.images.load(str(tmp_path / "hull.1001.png"))
    tiled.source = "TILED"
    tiled.filepath = str(tmp_path / "hull.<UDIM>.png")
    tiled.tiles.new(tile_number=1002)
    cv2.imwrite(str(tmp_path / "hull.1003.png"), pages[0])  # on disk, but not a tile of the image
    for tile in tiled.tiles:
        tile.label = f"hull {tile.number - 1000}"
    packed, packed_bytes = packed_image(bpy, tmp_path / "packed.png", pages[2])
    obj = textured_object(bpy, "Hull", [tiled, packed], rects=RECTS[:2], through_group=(False, False))
    # Half of the first material's quads move to the second UDIM tile (u + 1).
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers[0].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2)
    slots = np.array([polygon.material_index for polygon in obj.data.polygons])
    first = np.flatnonzero(slots == 0)
    moved = first[len(first) // 2:]
    uv[(moved[:, None] * 4 + np.arange(4)).ravel(), 0] += 1.0
    obj.data.uv_layers[0].uv.foreach_set("vector", uv.ravel())
    tile_files = [tmp_path / f"hull.{tile}.png" for tile in (1001, 1002)]
    tile_bytes = [p.read_bytes() for p in tile_files]

    result, gathered = recolour_objects([obj])
    assert sorted(result.written) == ["hull.1001.png", "hull.1002.png", "packed.png"]
    assert {p.name for p in gathered.pages} == {"hull.1001.png", "hull.1002.png", "packed.png"}
    covered = {p.name: p.covered for p in result.pages}
    assert covered["hull.1001.png"] > 0 and covered["hull.1002.png"] > 0
    assert bytes(packed.packed_file.data) != packed_bytes
    assert bpy.data.images[packed.name + ".uw_backup"].use_fake_user
    new_packed = cv2.imdecode(np.frombuffer(bytes(packed.packed_file.data), np.uint8), cv2.IMREAD_UNCHANGED)
    assert new_packed.shape == pages[2].shape and new_packed.dtype == np.uint8
    for path, old in zip(tile_files, tile_bytes):
        assert path.read_bytes() != old and cv2.imread(str(path)).shape == pages[0].shape
    # The image reloaded the new files, its tiles as they were (Blender's reload alone finds 1003 again).
    assert [(tile.number, tile.label) for tile in tiled.tiles] == [(1001, "hull 1"), (1002, "hull 2")]
    summary = restore_objects([obj])
    assert [(tile.number, tile.label) for tile in tiled.tiles] == [(1001, "hull 1"), (1002, "hull 2")]
    assert packed.name in summary["restored"] and bytes(packed.packed_file.data) == packed_bytes
    assert [p.read_bytes() for p in tile_files] == tile_bytes


def test_a_udim_image_with_a_tile_missing_is_recoloured_whole_or_not_at_all(empty_blend, tmp_path):
    """One tile's file gone: none of the image's tiles is written (a tile alone would leave a seam).
    The tile back, one run recolours both with one global estimate: both end neutral together."""
    from uw_addon.blender.textures import recolour_objects
    from uw_addon.recolour.options import RecolourError
    bpy = empty_blend
    pages, _ = cast_pages(128)
    tiles = [tmp_path / f"hull.{tile}.png" for tile in (1001, 1002)]
    for k, path in enumerate(tiles):
        cv2.imwrite(str(path), pages[k])
    tiled = bpy.data.images.load(str(tiles[0]))
    tiled.source = "TILED"
    tiled.filepath = str(tmp_path / "hull.<UDIM>.png")
    tiled.tiles.new(tile_number=1002)
    obj = textured_object(bpy, "Hull", [tiled], rects=RECTS[:1], through_group=(False,))
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers[0].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2)
    half = np.arange(len(obj.data.polygons))[len(obj.data.polygons) // 2:]
    uv[(half[:, None] * 4 + np.arange(4)).ravel(), 0] += 1.0  # half the faces on tile 1002
    obj.data.uv_layers[0].uv.foreach_set("vector", uv.ravel())
    first = tiles[0].read_bytes()
    kept = tiles[1].read_bytes()
    tiles[1].unlink()
    with pytest.raises(RecolourError, match="tile 1002: missing on disk"):
        recolour_objects([obj])
    assert tiles[0].read_bytes() == first and not (tmp_path / "uw_recolour_backup").exists()
    tiles[1].write_bytes(kept)
    result, _ = recolour_objects([obj])
    assert sorted(result.written) == ["hull.1001.png", "hull.1002.png"]
    assert np.hypot(*result.cast_after) <= 0.5


def test_operators_recolour_then_restore(scene):
    bpy, obj, paths, masks = scene
    originals = {p: p.read_bytes() for p in paths}
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.context.scene.uw.recolour.strength = 1.0
    assert bpy.ops.uw.recolour_textures() == {"FINISHED"}
    assert np.all(np.abs(covered_cast([cv2.imread(str(p)) for p in paths], masks)) <= 0.5)
    recoloured = {p: p.read_bytes() for p in paths}
    assert bpy.ops.uw.recolour_textures() == {"FINISHED"}  # already neutral: nothing written
    assert all(p.read_bytes() == recoloured[p] for p in paths)
    assert bpy.ops.uw.restore_textures() == {"FINISHED"}
    assert all(p.read_bytes() == originals[p] for p in paths)


@pytest.mark.slow
def test_cli_recolour_json_and_restore(scene, tmp_path):
    bpy, obj, paths, masks = scene
    originals = {p: p.read_bytes() for p in paths}
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    picture = tmp_path / "recolour.png"
    done = run_cli("recolour", "--blend", blend, "--object", "Wreck", "--json", "--picture", picture)
    assert done.returncode == 0, done.stderr
    out = last_json(done.stdout)
    assert sorted(out["images"]) == sorted(p.name for p in paths)
    before = np.array(out["cast_before"])
    assert before[0] < -8 and before[1] < -10 and np.all(np.abs(out["cast_after"]) <= 0.5)
    assert np.allclose(out["shift"], -before, atol=1e-3)
    assert Path(out["backup"]).is_dir() and picture.is_file()
    assert np.all(np.abs(covered_cast([cv2.imread(str(p)) for p in paths], masks)) <= 0.5)

    recoloured = {p: p.read_bytes() for p in paths}

    done = run_cli("recolour", "--blend", blend, "--object", "Wreck", "--restore", "--json")
    assert done.returncode == 0, done.stderr
    assert len(last_json(done.stdout)["restored"]) == 4
    assert all(p.read_bytes() == originals[p] for p in paths)

    # One page in memory at a time (each read twice): the same files, byte for byte.
    done = run_cli("recolour", "--blend", blend, "--object", "Wreck", "--page-cache", "0", "--json")
    assert done.returncode == 0, done.stderr
    assert all(p.read_bytes() == recoloured[p] for p in paths)
    done = run_cli("recolour", "--blend", blend, "--object", "Wreck", "--restore", "--json")
    assert done.returncode == 0 and all(p.read_bytes() == originals[p] for p in paths)

    done = run_cli("recolour", "--blend", blend, "--object", "Nope", "--json")
    assert done.returncode == 1 and "no object named 'Nope'" in done.stderr


def test_cli_packed_image_saved_in_the_blend_and_restored(empty_blend, tmp_path):
    bpy = empty_blend
    pages, _ = cast_pages(128)
    image, original = packed_image(bpy, tmp_path / "hull.png", pages[0])
    textured_object(bpy, "Hull", [image], rects=RECTS[:1], through_group=(False,))
    blend = tmp_path / "packed.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))

    done = run_cli("recolour", "--blend", blend, "--json", "--save")  # default objects: uw_role == "mesh"
    assert done.returncode == 0, done.stderr
    out = last_json(done.stdout)
    assert out["images"] == ["hull.png"] and out["objects"] == ["Hull"] and out["backup"] is None
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    new = bytes(bpy.data.images["hull.png"].packed_file.data)
    assert new != original and bytes(bpy.data.images["hull.png.uw_backup"].packed_file.data) == original
    decoded = cv2.imdecode(np.frombuffer(new, np.uint8), cv2.IMREAD_UNCHANGED)
    mask = page_mask(RECTS[0], 128)
    assert np.all(np.abs(covered_cast([decoded], [mask])) <= 0.5)

    done = run_cli("recolour", "--blend", blend, "--object", "Hull", "--restore", "--save", "--json")
    assert done.returncode == 0, done.stderr
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert bytes(bpy.data.images["hull.png"].packed_file.data) == original


def test_restore_touches_only_the_selected_objects_textures(scene):
    from uw_addon.blender.textures import recolour_objects, restore_objects
    bpy, obj, paths, masks = scene
    other_path = paths[0].parent / "anchor.png"
    cv2.imwrite(str(other_path), cast_pages(64)[0][3])
    other = textured_object(bpy, "Anchor", [bpy.data.images.load(str(other_path))], through_group=(False,))
    recolour_objects([obj])
    recolour_objects([other])
    anchor_recoloured = other_path.read_bytes()
    summary = restore_objects([obj])
    assert len(summary["restored"]) == 4 and str(other_path) not in summary["restored"]
    assert other_path.read_bytes() == anchor_recoloured


def _run_killed_child(code: str):
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=120, env=python_env())
    assert done.returncode == -signal.SIGKILL, done.stderr
    return done


def test_killed_after_the_first_replace_a_rerun_keeps_the_true_originals(tmp_path):
    """SIGKILL right after the first new texture is moved into place (the critical point: before
    the run could note it in the manifest); a re-run must not back up that recoloured file."""
    pages, _ = cast_pages(256)
    paths, originals = page_files(tmp_path, pages)
    # Fault injection in the child only: os.replace kills the process after the first texture replace.
    _run_killed_child(f"""
        import os, signal, sys
        from uw_addon.recolour import RecolourOptions, TexturePage, recolour
        real_replace = os.replace
        def replace(source, destination):
            real_replace(source, destination)
            if str(destination).endswith(".png") and "uw_recolour_backup" not in str(destination):
                os.kill(os.getpid(), signal.SIGKILL)
        os.replace = replace
        paths = {[str(p) for p in paths]!r}
        recolour([TexturePage(os.path.basename(p), path=p) for p in paths], RecolourOptions())
    """)
    changed = [p for p in paths if p.read_bytes() != originals[p]]
    assert len(changed) == 1  # the kill came after exactly one replace
    assert cv2.imread(str(changed[0])).shape == pages[0].shape  # whole, not half-written

    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    recolour([TexturePage(p.name, path=p) for p in paths], RecolourOptions())  # the re-run
    assert all(p.read_bytes() != originals[p] for p in paths)
    summary = restore(tmp_path / "uw_recolour_backup")
    assert not summary["failed"], summary
    for path in paths:
        assert path.read_bytes() == originals[path], path.name


def test_a_second_concurrent_recolour_is_refused_and_a_dead_runs_lock_is_taken_over(tmp_path):
    """A child holds the textures (paused while measuring); a second run and a restore are refused
    while it lives; once it is killed its lock is stale and a new run goes through."""
    from uw_addon.recolour.options import LOCK, RecolourError, RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    pages, _ = cast_pages(64)
    paths, originals = page_files(tmp_path, pages)
    backup = tmp_path / "uw_recolour_backup"
    code = textwrap.dedent(f"""
        import os, sys, time
        from uw_addon.progress import Progress
        from uw_addon.recolour import RecolourOptions, TexturePage, recolour
        def pause(fraction, message):
            if message.startswith("measuring"):
                print("HOLDING", flush=True)
                time.sleep(120)
        paths = {[str(p) for p in paths]!r}
        recolour([TexturePage(os.path.basename(p), path=p) for p in paths], RecolourOptions(), Progress(pause))
    """)
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=python_env())
    try:
        assert child.stdout.readline().strip() == "HOLDING"
        assert (backup / LOCK).read_text().strip() == str(child.pid)
        items = [TexturePage(p.name, path=p) for p in paths]
        with pytest.raises(RecolourError, match=f"another recolour or restore \\(process {child.pid}\\)"):
            recolour(items, RecolourOptions())
        (backup / "manifest.json").write_text('{"version": 1, "entries": []}')
        with pytest.raises(RecolourError, match="another recolour or restore"):
            restore(backup)
        assert all(p.read_bytes() == originals[p] for p in paths)
        assert (backup / LOCK).read_text().strip() == str(child.pid)  # the refused runs left it alone
    finally:
        child.kill()
        child.wait()
    assert (backup / LOCK).is_file()  # the killed run could not remove it: stale now
    result = recolour([TexturePage(p.name, path=p) for p in paths], RecolourOptions())
    assert len(result.written) == 4 and not (backup / LOCK).exists()
    restore(backup)
    assert all(p.read_bytes() == originals[p] for p in paths) and not (backup / LOCK).exists()


def _two_folder_objects(bpy, tmp_path):
    """X with two textures in folder A, Y with two in folder B (a different cast, so Y alone still
    has one after a joint run); returns (x, y, {path: original bytes} of A, of B)."""
    pages_x, _ = cast_pages(128)
    pages_y, _ = cast_pages(128, seed=1, cast=(-4.0, -5.0))
    objects, originals = [], []
    for name, folder, pages in (("X", tmp_path / "A", pages_x[:2]), ("Y", tmp_path / "B", pages_y[2:])):
        folder.mkdir()
        paths, kept = page_files(folder, pages)
        images = [bpy.data.images.load(str(p)) for p in paths]
        objects.append(textured_object(bpy, name, images, rects=RECTS[:2], through_group=(False, False)))
        originals.append(kept)
    return objects[0], objects[1], originals[0], originals[1]


def test_each_texture_is_backed_up_beside_itself_and_restored_per_object(empty_blend, tmp_path):
    """X (folder A) and Y (folder B) recoloured together: each folder holds its own textures'
    backups, and Restore of either object alone brings its originals back byte for byte."""
    import json
    from uw_addon.blender.textures import recolour_objects, restore_objects
    x, y, originals_a, originals_b = _two_folder_objects(empty_blend, tmp_path)
    result, _ = recolour_objects([x, y])
    assert len(result.written) == 4
    for folder, originals in (("A", originals_a), ("B", originals_b)):
        backup = tmp_path / folder / "uw_recolour_backup"
        manifest = json.loads((backup / "manifest.json").read_text())
        # Stored relative to the manifest (a copied folder restores its own files).
        assert sorted(e["texture"] for e in manifest["entries"]) == sorted(f"../{p.name}" for p in originals)
        assert all(p.read_bytes() != old for p, old in originals.items())
    assert sorted(result.backups) == [str(tmp_path / f / "uw_recolour_backup") for f in ("A", "B")]
    summary = restore_objects([y])
    assert not summary["failed"] and len(summary["restored"]) == 2
    assert all(p.read_bytes() == old for p, old in originals_b.items())
    assert all(p.read_bytes() != old for p, old in originals_a.items())  # X's textures left alone
    restore_objects([x])
    assert all(p.read_bytes() == old for p, old in originals_a.items())


def test_a_rerun_of_one_object_keeps_its_original_backup(empty_blend, tmp_path):
    """After a joint run, recolouring Y alone must not back up Y's recoloured textures as originals:
    Restore of Y still gives the files as they were before the first run."""
    from uw_addon.blender.textures import recolour_objects, restore_objects
    x, y, originals_a, originals_b = _two_folder_objects(empty_blend, tmp_path)
    recolour_objects([x, y])
    second, _ = recolour_objects([y])
    assert len(second.written) == 2  # Y alone still had a cast: it was rewritten
    backups = tmp_path / "B" / "uw_recolour_backup"
    kept = sorted(sha(p) for p in backups.glob("*.png"))
    assert kept == sorted(hashlib.sha256(b).hexdigest() for b in originals_b.values())  # never a recoloured file
    restore_objects([y])
    assert all(p.read_bytes() == old for p, old in originals_b.items())
    restore_objects([x])
    assert all(p.read_bytes() == old for p, old in originals_a.items())


def test_neutral_textures_are_not_written_nor_backed_up(empty_blend, tmp_path):
    """Textures without a cast (a file and a packed image): nothing is written, no copy is kept in
    the .blend and no backup folder is left beside the file."""
    from uw_addon.blender.textures import recolour_objects, restore_objects
    from uw_addon.recolour.options import RecolourError
    bpy = empty_blend
    pages, _ = cast_pages(128, cast=(0.0, 0.0), tints=((0.0, 0.0),) * 4)
    paths, originals = page_files(tmp_path, pages[:1])
    packed, packed_bytes = packed_image(bpy, tmp_path / "packed.png", pages[1])
    obj = textured_object(bpy, "Calm", [bpy.data.images.load(str(paths[0])), packed], rects=RECTS[:2],
                          through_group=(False, False))
    result, _ = recolour_objects([obj])
    assert result.written == [] and result.backup is None
    assert any("already neutral" in w and "nothing written" in w for w in result.warnings), result.warnings
    assert paths[0].read_bytes() == originals[paths[0]] and bytes(packed.packed_file.data) == packed_bytes
    assert packed.name + ".uw_backup" not in bpy.data.images
    assert sorted(p.name for p in tmp_path.iterdir()) == [paths[0].name]  # no uw_recolour_backup/ left
    with pytest.raises(RecolourError, match="no recolour backup found"):
        restore_objects([obj])  # nothing to restore: nothing was changed


def test_a_folder_where_no_backup_can_be_made_is_skipped_and_the_rest_recoloured(empty_blend, tmp_path):
    """X (folder A) and Y (folder B, where a FILE named uw_recolour_backup is in the way: mkdir fails,
    for root too) recoloured together: Y's textures are reported by name with the folder and left
    as they were, X's are recoloured with the cast measured over X's alone (neutral); the CLI exits 1."""
    from uw_addon.blender.textures import recolour_objects, restore_objects
    x, y, originals_a, originals_b = _two_folder_objects(empty_blend, tmp_path)
    blocker = tmp_path / "B" / "uw_recolour_backup"
    blocker.write_text("in the way")
    result, gathered = recolour_objects([x, y])
    names = {folder: sorted(p.name for p in gathered.pages if p.path.parent.name == folder) for folder in "AB"}
    skipped = dict(result.skipped)
    assert sorted(skipped) == names["B"] and len(names["B"]) == 2  # Blender's image names
    assert all("no backup can be made" in r and str(blocker) in r for r in skipped.values()), skipped
    assert sorted(result.written) == names["A"]
    assert all(p.read_bytes() == old for p, old in originals_b.items()) and blocker.read_text() == "in the way"
    masks = [page_mask(r, 128) for r in RECTS[:2]]
    assert np.all(np.abs(covered_cast([cv2.imread(str(p)) for p in originals_a], masks)) <= 0.5)
    restore_objects([x])
    assert all(p.read_bytes() == old for p, old in originals_a.items())

    blend = tmp_path / "two.blend"
    empty_blend.ops.wm.save_as_mainfile(filepath=str(blend))
    done = run_cli("recolour", "--blend", blend, "--object", "X", "--object", "Y", "--json")
    assert done.returncode == 1, done.stderr
    out = last_json(done.stdout)
    assert sorted(f["image"] for f in out["failed"]) == names["B"]
    assert all(str(blocker) in f["reason"] for f in out["failed"])
    assert sorted(out["written"]) == names["A"]
    assert all(p.read_bytes() == old for p, old in originals_b.items())


# ---------------------------------------------------------------- a run killed among its replaces

def _kill_after_replace(textures, kill_after: int, run_code: str):
    """Run ``run_code`` in a child that SIGKILLs itself right after the ``kill_after``-th texture of
    ``textures`` is moved into place (its os.replace is wrapped in the child only: a real kill at
    the exact step, and no hook in the product)."""
    head = f"""
        import os, signal, sys
        textures, kill_after = {sorted(map(str, textures))!r}, {kill_after}
        real_replace, replaced = os.replace, []
        def replace(source, destination, *args, **kwargs):
            real_replace(source, destination, *args, **kwargs)
            if os.path.abspath(destination) in textures:
                replaced.append(destination)
                if len(replaced) == kill_after:
                    os.kill(os.getpid(), signal.SIGKILL)
        os.replace = replace
    """
    return _run_killed_child(textwrap.dedent(head) + textwrap.dedent(run_code))


def _core_run(paths, strength=1.0) -> str:
    """Child code: recolour ``paths`` (no coverage: every texel counts) with the core function."""
    return f"""
        from uw_addon.recolour import RecolourOptions, TexturePage, recolour
        paths = {[str(p) for p in paths]!r}
        recolour([TexturePage(os.path.basename(p), path=p) for p in paths], RecolourOptions(strength={strength}))
    """


def _big_scene(bpy, folder, relative=False):
    """Object "Big" using four 128-texel textures in ``folder``, saved as folder/scene.blend
    (texture paths relative to it when asked). Returns (blend, paths, {path: original bytes})."""
    bpy.ops.wm.read_homefile(use_empty=True)
    folder.mkdir()
    pages, _ = cast_pages(128)
    paths, originals = page_files(folder, pages)
    textured_object(bpy, "Big", [bpy.data.images.load(str(p)) for p in paths])
    blend = folder / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    if relative:
        bpy.ops.file.make_paths_relative()
        bpy.ops.wm.save_mainfile()
    return blend, paths, originals


def _cli(capsys, *argv) -> tuple:
    """``python -m uw_addon ARGV --json`` in this process (the CLI's own code, without a second bpy
    start-up): (exit code, its JSON, stderr)."""
    from uw_addon.cli import main
    capsys.readouterr()
    code = main([*map(str, argv), "--json"])
    captured = capsys.readouterr()
    return code, last_json(captured.out), captured.err


@pytest.mark.parametrize("kill_after", [1, 2, 3, 4])
def test_a_cli_run_killed_after_each_replace_is_settled_by_a_plain_rerun(empty_blend, tmp_path, capsys, kill_after):
    """The CLI recolouring four textures gets SIGKILL right after the k-th is moved into place; a plain
    re-run then gives the pages of one uninterrupted run (within one level), its cast measured on the
    original pixels, and says in one line what it did first; Restore gives the originals back."""
    from uw_addon.blender.textures import recolour_objects
    from uw_addon.recolour.backup import restore
    bpy = empty_blend
    _, reference, _ = _big_scene(bpy, tmp_path / "uninterrupted")
    uninterrupted, _ = recolour_objects([bpy.data.objects["Big"]])
    expected = [cv2.imread(str(p)).astype(int) for p in reference]
    blend, paths, originals = _big_scene(bpy, tmp_path / "killed")
    argv = ["recolour", "--blend", str(blend), "--object", "Big"]
    _kill_after_replace(paths, kill_after, f"""
        import runpy
        sys.argv = ["uw_addon", *{argv!r}]
        runpy.run_module("uw_addon", run_name="__main__", alter_sys=True)
    """)
    changed = sorted(str(p) for p in paths if p.read_bytes() != originals[p])
    assert len(changed) == kill_after  # the kill came right after the k-th replace

    code, out, err = _cli(capsys, *argv)

    assert code == 0, err
    got = [cv2.imread(str(p)).astype(int) for p in paths]
    assert max(np.abs(a - b).max() for a, b in zip(got, expected)) <= 1
    lines = [line for line in err.splitlines() if "an interrupted recolour" in line]
    assert len(lines) == 1 and lines[0].startswith("uw_addon recolour: warning: "), err
    if kill_after < len(paths):  # undone from the backup first, then one whole run on the originals
        assert f"undone first: {kill_after} of its 4 textures put back" in lines[0]
        assert sorted(out["undone"]) == changed and len(out["written"]) == 4
        assert np.allclose(out["cast_before"], uninterrupted.cast_before, atol=0.01)
    else:  # every texture had been replaced: the run counts as finished, and this one finds them neutral
        assert "had replaced all 4 of its textures: kept as finished" in lines[0]
        assert out["undone"] == [] and out["written"] == []
    backup = tmp_path / "killed" / "uw_recolour_backup"
    assert not list(backup.glob("before_*")) and not [p for p in paths[0].parent.iterdir() if p.name.startswith(".")]
    assert not restore(backup)["failed"]
    assert all(p.read_bytes() == originals[p] for p in paths)


def test_restore_after_a_killed_run_lists_what_it_undid(empty_blend, tmp_path, capsys):
    """--restore after a run killed half-way: the originals back, and "undone" names the textures the
    killed run had replaced (put back from the backup first), as the README promises."""
    bpy = empty_blend
    blend, paths, originals = _big_scene(bpy, tmp_path / "killed")
    argv = ["recolour", "--blend", str(blend), "--object", "Big"]
    _kill_after_replace(paths, 2, f"""
        import runpy
        sys.argv = ["uw_addon", *{argv!r}]
        runpy.run_module("uw_addon", run_name="__main__", alter_sys=True)
    """)
    changed = sorted(str(p) for p in paths if p.read_bytes() != originals[p])
    assert len(changed) == 2
    code, out, err = _cli(capsys, *argv, "--restore")
    assert code == 0, err
    assert sorted(out["undone"]) == changed
    assert all(p.read_bytes() == originals[p] for p in paths)


def test_an_interrupted_second_run_is_undone_to_the_first_runs_output(tmp_path):
    """After a complete run at strength 0.5, a second one is killed after two of four replaces: the
    re-run puts back the first run's output (not the originals), so it equals an uninterrupted
    second run; Restore still gives the true originals."""
    from uw_addon.recolour import RecolourOptions, TexturePage, recolour, restore
    pages, _ = cast_pages(128)
    results = {}
    for name in ("uninterrupted", "killed"):
        (tmp_path / name).mkdir()
        paths, originals = page_files(tmp_path / name, pages)
        recolour([TexturePage(p.name, path=p) for p in paths], RecolourOptions(strength=0.5))
        first = {p: p.read_bytes() for p in paths}
        if name == "killed":
            _kill_after_replace(paths, 2, _core_run(paths, strength=0.5))
            assert sum(p.read_bytes() != first[p] for p in paths) == 2
        result = recolour([TexturePage(p.name, path=p) for p in paths], RecolourOptions(strength=0.5))
        results[name] = result, [cv2.imread(str(p)).astype(int) for p in paths]
    (clean, expected), (rerun, got) = results["uninterrupted"], results["killed"]
    assert np.allclose(rerun.cast_before, clean.cast_before, atol=0.01)
    assert max(np.abs(a - b).max() for a, b in zip(got, expected)) <= 1
    assert len(rerun.undone) == 2 and any("undone first: 2 of its 4" in w for w in rerun.warnings)
    restore(tmp_path / "killed" / "uw_recolour_backup")
    assert all(p.read_bytes() == originals[p] for p in paths)


def test_a_run_over_two_folders_killed_is_undone_in_both_by_a_run_over_one(tmp_path):
    """Textures in folders A and B recoloured in one run (one backup folder each), killed after the
    first replace (a texture in A): a later run over B's textures alone settles the whole run, so
    A's replaced texture is put back too; a dry run before it measures the original pixels."""
    from uw_addon.recolour import RecolourOptions, TexturePage, recolour, restore
    pages, _ = cast_pages(128)
    (tmp_path / "A").mkdir()
    (tmp_path / "B").mkdir()
    paths_a, originals = page_files(tmp_path / "A", pages[:2])
    paths_b, originals_b = page_files(tmp_path / "B", pages[2:])
    originals.update(originals_b)
    everything = paths_a + paths_b
    _kill_after_replace(everything, 1, _core_run(everything))
    assert [p for p in everything if p.read_bytes() != originals[p]] == [paths_a[0]]  # replaced last to first

    dry = recolour([TexturePage(p.name, path=p) for p in everything], RecolourOptions(dry_run=True))
    clean = recolour([TexturePage(f"p{k}", array=page) for k, page in enumerate(pages)], RecolourOptions(dry_run=True))
    mixed = recolour([TexturePage(p.name, array=cv2.imread(str(p))) for p in everything], RecolourOptions(dry_run=True))
    assert np.allclose(dry.cast_before, clean.cast_before, atol=0.01)
    assert not np.allclose(mixed.cast_before, clean.cast_before, atol=0.5)  # the files as they are now
    assert any("left 1 of its 4 textures recoloured" in w and "measured as they were before it" in w
               for w in dry.warnings)
    assert paths_a[0].read_bytes() != originals[paths_a[0]]  # a dry run writes nothing

    result = recolour([TexturePage(p.name, path=p) for p in paths_b], RecolourOptions())
    assert result.undone == [str(paths_a[0])] and len(result.written) == 2
    assert all(p.read_bytes() == originals[p] for p in paths_a)  # A: as before the killed run
    for folder in ("A", "B"):
        assert restore(tmp_path / folder / "uw_recolour_backup")["failed"] == []
    assert all(p.read_bytes() == originals[p] for p in everything)


def test_a_copied_folder_restores_its_own_textures(empty_blend, tmp_path, capsys):
    """A recoloured folder (textures, .blend with relative paths, backup) copied elsewhere: --restore
    in the copy restores the copy's textures and leaves the first folder's alone (the manifest names
    its textures relative to itself). A manifest of the old format (absolute paths) still restores."""
    import json
    import shutil
    blend, paths, originals = _big_scene(empty_blend, tmp_path / "first", relative=True)
    code, out, err = _cli(capsys, "recolour", "--blend", blend, "--object", "Big")
    assert code == 0 and len(out["written"]) == 4, err
    recoloured = {p: p.read_bytes() for p in paths}
    shutil.copytree(tmp_path / "first", tmp_path / "copy")
    copies = [tmp_path / "copy" / p.name for p in paths]

    code, out, err = _cli(capsys, "recolour", "--blend", tmp_path / "copy" / "scene.blend", "--object", "Big",
                          "--restore")

    assert code == 0 and sorted(out["restored"]) == sorted(map(str, copies)), (out, err)
    assert all(copy.read_bytes() == originals[p] for copy, p in zip(copies, paths))
    assert all(p.read_bytes() == recoloured[p] for p in paths)  # the first folder: still recoloured
    # The old format: absolute paths, no run record.
    manifest_path = tmp_path / "first" / "uw_recolour_backup" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    old = {"version": 1, "entries": [{**e, "texture": str((manifest_path.parent / e["texture"]).resolve())}
                                     for e in manifest["entries"]]}
    manifest_path.write_text(json.dumps(old))
    from uw_addon.recolour import restore
    assert sorted(restore(manifest_path.parent)["restored"]) == sorted(map(str, paths))
    assert all(p.read_bytes() == originals[p] for p in paths)
