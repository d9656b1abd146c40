"""Bad input at every CLI stage, as a table: the exit status, one line on stderr that names
the file and the problem, no traceback, and the whole temporary tree (inputs and outputs,
hidden ``.part`` files and folders included) exactly as it was before the run.

The cases run ``uw_addon.cli.main`` in this process (the real bpy and pycolmap, as the
command line runs them) so the sweep takes seconds; ``test_the_real_command_line`` runs a
few of the same cases as child processes. Every input is tiny: photos of 64 x 48 pixels
made with numpy, a COLMAP text model written out here, a .blend with one 32 x 32 texture.
Cases that would reconstruct fail before any heavy work.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import run_cli

# ---------------------------------------------------------------- the inputs

W, H = 64, 48
CAMERAS_TXT = f"1 PINHOLE {W} {H} 60 60 32 24\n"
IMAGES_TXT = ("1 1 0 0 0 0 0 4 1 p0.jpg\n32 24 1 10 10 2\n"
              "2 1 0 0 0 -0.5 0 4 1 p1.jpg\n30 24 1 8 10 2\n")
POINTS3D_TXT = "1 0 0 0 200 100 50 0.5 1 0 2 0\n2 -0.5 -0.4 0 90 90 90 0.4 1 1 2 1\n"


def tiny_photo(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (5, 5), 0)
    assert cv2.imwrite(str(path), image)


def textured_scene(folder: Path) -> None:
    """scene.blend with a mesh "Wreck" (6 x 6 quads) whose one texture, tex_0.png beside it,
    has a strong blue-green cast (a recolour would rewrite it)."""
    import bpy

    from tests.synthetic.recolour_scene import textured_object
    rng = np.random.default_rng(7)
    page = np.clip(np.array([150, 120, 60]) + rng.normal(0, 12, (32, 32, 3)), 0, 255).astype(np.uint8)
    assert cv2.imwrite(str(folder / "tex_0.png"), page)
    bpy.ops.wm.read_homefile(use_empty=True)
    textured_object(bpy, "Wreck", [bpy.data.images.load(str(folder / "tex_0.png"))])
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "scene.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)


@pytest.fixture(scope="module")
def templates(tmp_path_factory):
    """Good inputs, copied into each case's own tree: photos/ (three photos), ws/ (a workspace:
    sparse/0 as text, images/), bin/ (the same model in binary), scene/ (scene.blend + tex_0.png)."""
    import pycolmap
    root = tmp_path_factory.mktemp("templates")
    (root / "photos").mkdir()
    for k in range(3):
        tiny_photo(root / "photos" / f"p{k}.jpg", k)
    model = root / "ws" / "sparse" / "0"
    model.mkdir(parents=True)
    for name, text in (("cameras.txt", CAMERAS_TXT), ("images.txt", IMAGES_TXT), ("points3D.txt", POINTS3D_TXT)):
        (model / name).write_text(text)
    shutil.copytree(root / "photos", root / "ws" / "images")
    (root / "bin").mkdir()
    pycolmap.Reconstruction(str(model)).write_binary(str(root / "bin"))
    (root / "scene").mkdir()
    textured_scene(root / "scene")
    return root


def put(root: Path, templates: Path, name: str, as_name: str | None = None) -> Path:
    """A copy of the template ``name`` in the case's tree."""
    target = root / (as_name or name)
    shutil.copytree(templates / name, target)
    return target


def cut(path: Path, fraction: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return path


def only(root: Path, templates: Path, make) -> Path:
    """A folder ``bad/`` holding one bad photo made by ``make(path_of_a_good_copy)``."""
    folder = root / "bad"
    folder.mkdir()
    shutil.copy(templates / "photos" / "p0.jpg", folder / "p0.jpg")
    make(folder / "p0.jpg")
    return folder


def empty_folder(root: Path) -> Path:
    (root / "empty").mkdir()
    return root / "empty"


def zero_bytes(path: Path) -> Path:
    path.write_bytes(b"")
    return path


def not_an_image(path: Path) -> Path:
    path.write_text("these are notes, not a photo\n")
    return path


def existing_file(path: Path) -> Path:
    path.write_text("keep me\n")
    return path


def existing_dir(path: Path) -> Path:
    path.mkdir()
    (path / "keep.txt").write_text("keep me\n")
    return path


def edited(path: Path, old: str, new: str) -> Path:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    return path


def dense_workspace(root: Path, templates: Path, truncate: str | None = None) -> Path:
    """ws/dense/{images,sparse} (the binary model), with one model file cut in half if asked."""
    dense = root / "ws" / "dense"
    shutil.copytree(templates / "photos", dense / "images")
    shutil.copytree(templates / "bin", dense / "sparse")
    if truncate:
        cut(dense / "sparse" / truncate)
    return root / "ws"


def missing_texture(root: Path, templates: Path) -> Path:
    scene = put(root, templates, "scene")
    (scene / "tex_0.png").unlink()
    return scene / "scene.blend"


def broken_texture(root: Path, templates: Path, make) -> Path:
    scene = put(root, templates, "scene")
    make(scene / "tex_0.png")
    return scene / "scene.blend"


# ---------------------------------------------------------------- the table

@dataclass
class Case:
    id: str
    build: object        # (root, templates) -> argv
    code: int            # the exit status
    needle: str | tuple  # in one message line on stderr (a tuple: all in that line); "{r}": the tree
    known: str = ""      # a defect another branch fixes: expected to fail here (strict: a pass fails)


CASES = [
    # enhance
    Case("enhance-missing-folder", lambda r, t: ["enhance", r / "nope", "--out", r / "out"],
         1, "{r}/nope: no such file or folder"),
    Case("enhance-empty-folder", lambda r, t: ["enhance", empty_folder(r), "--out", r / "out"],
         1, "no photos (.exr, .jpeg, .jpg, .png, .tif, .tiff) found in {r}/empty"),
    Case("enhance-0-byte-photo", lambda r, t: ["enhance", only(r, t, zero_bytes), "--out", r / "out"],
         1, "{r}/bad/p0.jpg: empty file"),
    Case("enhance-truncated-photo", lambda r, t: ["enhance", only(r, t, cut), "--out", r / "out"],
         1, "{r}/bad/p0.jpg"),
    Case("enhance-not-an-image", lambda r, t: ["enhance", only(r, t, not_an_image), "--out", r / "out"],
         1, "{r}/bad/p0.jpg"),
    Case("enhance-out-is-a-file", lambda r, t: ["enhance", put(r, t, "photos"), "--out", existing_file(r / "out")],
         1, "--out {r}/out: is a file, not a folder"),
    Case("enhance-out-under-a-file", lambda r, t: ["enhance", put(r, t, "photos"), "--out",
                                                   existing_file(r / "out") / "sub"],
         1, "{r}/out is a file, not a folder"),
    Case("enhance-jpeg-quality-500", lambda r, t: ["enhance", put(r, t, "photos"), "--out", r / "out",
                                                   "--jpeg-quality", "500"],
         2, "--jpeg-quality: 500 is out of range: must be 1..100"),
    Case("enhance-jpeg-quality-0", lambda r, t: ["enhance", put(r, t, "photos"), "--out", r / "out",
                                                 "--jpeg-quality", "0"],
         2, "--jpeg-quality: 0 is out of range"),
    Case("enhance-strength-out-of-range", lambda r, t: ["enhance", put(r, t, "photos"), "--out", r / "out",
                                                        "--strength", "5"],
         2, "--strength: 5 is out of range: must be 0..2"),  # refused by the command line, as every range
    # reconstruct (each fails before feature extraction)
    Case("reconstruct-missing-folder", lambda r, t: ["reconstruct", r / "nope", "--workspace", r / "ws"],
         1, "{r}/nope: no such folder"),
    Case("reconstruct-empty-folder", lambda r, t: ["reconstruct", empty_folder(r), "--workspace", r / "ws"],
         1, "{r}/empty: no photos"),
    Case("reconstruct-0-byte-photo", lambda r, t: ["reconstruct", only(r, t, zero_bytes), "--workspace", r / "ws"],
         1, "{r}/bad: 0 readable photo(s) of 1"),
    Case("reconstruct-truncated-photo", lambda r, t: ["reconstruct", only(r, t, cut), "--workspace", r / "ws"],
         1, "{r}/bad: 0 readable photo(s) of 1"),
    Case("reconstruct-not-an-image", lambda r, t: ["reconstruct", only(r, t, not_an_image), "--workspace", r / "ws"],
         1, "{r}/bad: 0 readable photo(s) of 1"),
    Case("reconstruct-unknown-camera-model", lambda r, t: ["reconstruct", put(r, t, "photos"), "--workspace",
                                                           r / "ws", "--camera-model", "BARREL_LENS"],
         2, "--camera-model: invalid choice: 'BARREL_LENS'"),  # a usage error, as every choice
    Case("reconstruct-workspace-is-a-file", lambda r, t: ["reconstruct", put(r, t, "photos"), "--workspace",
                                                          existing_file(r / "ws")],
         1, "--workspace {r}/ws: is a file, not a folder"),
    Case("reconstruct-workspace-is-the-photos", lambda r, t: ["reconstruct", put(r, t, "photos"), "--workspace",
                                                              r / "photos"],
         1, "must not be the photo folder"),
    Case("reconstruct-max-features-0", lambda r, t: ["reconstruct", put(r, t, "photos"), "--workspace", r / "ws",
                                                     "--max-features", "0"],
         2, "--max-features: 0 is out of range: must be >= 1"),
    # dense
    Case("dense-missing-folder", lambda r, t: ["dense", r / "nope"], 1, "{r}/nope: no such folder"),
    Case("dense-workspace-is-a-file", lambda r, t: ["dense", existing_file(r / "ws")], 1, "{r}/ws: not a folder"),
    Case("dense-no-dense-folder", lambda r, t: ["dense", put(r, t, "photos")],
         1, "{r}/photos: no dense/ folder"),  # not the dense/ folder that is not there
    Case("dense-sparse-only", lambda r, t: ["dense", put(r, t, "ws")], 1, "{r}/ws/sparse: no sparse model"),
    Case("dense-truncated-model", lambda r, t: ["dense", dense_workspace(r, t, "images.bin")],
         1, ("{r}/ws/dense/sparse/images.bin:", "truncated")),
    Case("dense-mesh-depth-0", lambda r, t: ["dense", dense_workspace(r, t), "--mesh-depth", "0"],
         2, "--mesh-depth: 0 is out of range"),
    # import
    Case("import-missing-model", lambda r, t: ["import", r / "nope", "--blend", r / "out.blend"],
         1, "{r}/nope: no such file or folder"),
    Case("import-photos-no-model", lambda r, t: ["import", put(r, t, "photos"), "--blend", r / "out.blend"],
         1, "{r}/photos: no COLMAP model found"),
    Case("import-truncated-images-bin", lambda r, t: ["import", cut(put(r, t, "bin") / "images.bin").parent,
                                                      "--blend", r / "out.blend"],
         1, ("{r}/bin/images.bin:", "truncated")),
    Case("import-truncated-points3d-bin", lambda r, t: ["import", cut(put(r, t, "bin") / "points3D.bin", 0.7).parent,
                                                        "--blend", r / "out.blend"],
         1, "{r}/bin/points3D.bin"),
    Case("import-truncated-images-txt", lambda r, t: ["import", cut(put(r, t, "ws") / "sparse/0/images.txt", 0.3)
                                                      .parent, "--blend", r / "out.blend"],
         1, "{r}/ws/sparse/0/images.txt"),
    Case("import-unknown-camera-model", lambda r, t: ["import", edited(put(r, t, "ws") / "sparse/0/cameras.txt",
                                                                       "PINHOLE", "BARREL_LENS").parent,
                                                      "--blend", r / "out.blend"],
         1, "unknown camera model 'BARREL_LENS'"),
    Case("import-name-climbs-out", lambda r, t: ["import", edited(put(r, t, "ws") / "sparse/0/images.txt",
                                                                  " p1.jpg", " ../../p1.jpg").parent,
                                                 "--blend", r / "out.blend"],
         1, "'../../p1.jpg', which climbs out of the images folder"),
    Case("import-blend-is-a-folder", lambda r, t: ["import", put(r, t, "ws"), "--blend", existing_dir(r / "out")],
         1, "--blend {r}/out: is a folder, not a file"),
    Case("import-blend-under-a-file", lambda r, t: ["import", put(r, t, "ws"), "--blend",
                                                    existing_file(r / "out") / "x.blend"],
         1, "{r}/out is a file, not a folder"),
    Case("import-blend-0-byte", lambda r, t: ["import", put(r, t, "ws"), "--blend", zero_bytes(r / "out.blend")],
         1, "{r}/out.blend: Blender could not open it"),
    Case("import-missing-images-folder", lambda r, t: ["import", put(r, t, "ws"), "--images", r / "nope",
                                                       "--blend", r / "out.blend"],
         1, "{r}/nope: no such images folder"),
    Case("import-undistort-into-a-file", lambda r, t: ["import", put(r, t, "ws"), "--undistort",
                                                       existing_file(r / "und"), "--blend", r / "out.blend"],
         1, "--undistort {r}/und: is a file, not a folder"),
    Case("import-point-radius-negative", lambda r, t: ["import", put(r, t, "ws"), "--point-radius", "-1",
                                                       "--blend", r / "out.blend"],
         2, "--point-radius: -1 is out of range"),
    # trim
    Case("trim-missing-blend", lambda r, t: ["trim", "--blend", r / "nope.blend", "--object", "Wreck"],
         1, "{r}/nope.blend: no such .blend file"),
    Case("trim-0-byte-blend", lambda r, t: ["trim", "--blend", zero_bytes(r / "x.blend"), "--object", "Wreck"],
         1, "{r}/x.blend: Blender could not open it"),
    Case("trim-truncated-blend", lambda r, t: ["trim", "--blend", cut(put(r, t, "scene") / "scene.blend"),
                                               "--object", "Wreck"],
         1, "{r}/scene/scene.blend: Blender could not open it"),
    Case("trim-not-a-blend", lambda r, t: ["trim", "--blend", not_an_image(r / "x.blend"), "--object", "Wreck"],
         1, "{r}/x.blend: Blender could not open it"),
    Case("trim-unknown-object", lambda r, t: ["trim", "--blend", put(r, t, "scene") / "scene.blend",
                                              "--object", "Nope"],
         1, "no object named 'Nope'"),
    Case("trim-out-is-a-folder", lambda r, t: ["trim", "--blend", put(r, t, "scene") / "scene.blend",
                                               "--object", "Wreck", "--out", existing_dir(r / "out")],
         1, "--out {r}/out: is a folder, not a file"),
    Case("trim-out-under-a-file", lambda r, t: ["trim", "--blend", put(r, t, "scene") / "scene.blend",
                                                "--object", "Wreck", "--out", existing_file(r / "out") / "x.blend"],
         1, "{r}/out is a file, not a folder"),
    Case("trim-far-spacing-negative", lambda r, t: ["trim", "--blend", put(r, t, "scene") / "scene.blend",
                                                    "--object", "Wreck", "--far-spacing", "-1"],
         2, "--far-spacing: -1 is out of range"),
    # recolour
    Case("recolour-missing-blend", lambda r, t: ["recolour", "--blend", r / "nope.blend"],
         1, "{r}/nope.blend: no such .blend file"),
    Case("recolour-truncated-blend", lambda r, t: ["recolour", "--blend", cut(put(r, t, "scene") / "scene.blend")],
         1, "{r}/scene/scene.blend: Blender could not open it"),
    Case("recolour-unknown-object", lambda r, t: ["recolour", "--blend", put(r, t, "scene") / "scene.blend",
                                                  "--object", "Nope"],
         1, "no object named 'Nope'"),
    Case("recolour-texture-missing", lambda r, t: ["recolour", "--blend", missing_texture(r, t)],
         1, "tex_0.png: missing on disk: expected at {r}/scene/tex_0.png"),
    Case("recolour-texture-0-byte", lambda r, t: ["recolour", "--blend", broken_texture(r, t, zero_bytes)],
         1, "tex_0.png: {r}/scene/tex_0.png: empty file (0 bytes)"),
    Case("recolour-texture-not-an-image", lambda r, t: ["recolour", "--blend", broken_texture(r, t, not_an_image)],
         1, "tex_0.png: {r}/scene/tex_0.png: not a readable image"),
    Case("recolour-jpeg-quality-500", lambda r, t: ["recolour", "--blend", put(r, t, "scene") / "scene.blend",
                                                    "--jpeg-quality", "500"],
         2, "--jpeg-quality: 500 is out of range: must be 1..100"),
    Case("recolour-strength-out-of-range", lambda r, t: ["recolour", "--blend", put(r, t, "scene") / "scene.blend",
                                                         "--strength", "3"],
         2, "--strength: 3 is out of range"),
    Case("recolour-picture-is-a-folder", lambda r, t: ["recolour", "--blend", put(r, t, "scene") / "scene.blend",
                                                       "--picture", existing_dir(r / "pic")],
         1, "--picture {r}/pic: is a folder, not a file"),
    # pipeline (each fails before enhancing)
    Case("pipeline-missing-folder", lambda r, t: ["pipeline", r / "nope", "--out", r / "out"],
         1, "{r}/nope: no such folder"),
    Case("pipeline-empty-folder", lambda r, t: ["pipeline", empty_folder(r), "--out", r / "out"],
         1, "no photos (.jpeg, .jpg, .png, .tif, .tiff) in {r}/empty"),
    Case("pipeline-only-bad-photos", lambda r, t: ["pipeline", only(r, t, zero_bytes), "--out", r / "out"],
         1, "{r}/bad/p0.jpg: empty file (0 bytes)"),
    Case("pipeline-out-is-a-file", lambda r, t: ["pipeline", put(r, t, "photos"), "--out", existing_file(r / "out")],
         1, "--out {r}/out: is a file, not a folder"),
    Case("pipeline-page-size-0", lambda r, t: ["pipeline", put(r, t, "photos"), "--out", r / "out",
                                               "--page-size", "0"],
         2, "--page-size: 0 is out of range"),
]


# ---------------------------------------------------------------- the checks

def snapshot(root: Path) -> dict:
    """Every path under ``root`` (hidden ones, folders included) -> sha256 of a file's bytes
    (None for a folder): a file changed, made or left behind shows as a difference."""
    found = {}
    for folder, dirs, names in os.walk(root):
        for name in dirs:
            found[os.path.relpath(os.path.join(folder, name), root)] = None
        for name in names:
            path = os.path.join(folder, name)
            with open(path, "rb") as f:
                found[os.path.relpath(path, root)] = hashlib.sha256(f.read()).hexdigest()
    return found


def run_in_process(argv) -> int:
    from uw_addon import cli
    try:
        return cli.main([str(a) for a in argv])
    except SystemExit as stop:  # argparse's usage errors
        return stop.code


def check(case: Case, root: Path, code: int, stdout: str, stderr: str, before: dict) -> None:
    needle = [part.format(r=root) for part in ((case.needle,) if isinstance(case.needle, str) else case.needle)]
    # A message line of ours or argparse's ("uw_addon STAGE: error: ..."), not a progress line.
    lines = [line for line in stderr.splitlines() if all(part in line for part in needle)
             and line.startswith(("uw_addon ", "python -m uw_addon "))]
    assert lines, f"{needle!r} not in a message line of:\n{stderr}"
    assert "Traceback" not in stderr and "Traceback" not in stdout, stderr
    assert code == case.code, f"exit {code}, expected {case.code}; stderr:\n{stderr}"
    after = snapshot(root)
    changed = sorted(set(before) ^ set(after)) + sorted(p for p in before if p in after and before[p] != after[p])
    assert not changed, f"changed or left behind: {changed}"


def marks(case: Case):
    return [pytest.mark.xfail(reason=case.known, strict=True)] if case.known else []


@pytest.mark.parametrize("case", [pytest.param(c, id=c.id, marks=marks(c)) for c in CASES])
def test_bad_input(case, templates, tmp_path, capfd, monkeypatch):
    root = tmp_path / "t"
    root.mkdir()
    argv = case.build(root, templates)
    monkeypatch.chdir(root)  # anything written to the working folder shows too
    before = snapshot(root)
    capfd.readouterr()
    code = run_in_process(argv)
    stdout, stderr = capfd.readouterr()
    check(case, root, code, stdout, stderr, before)


REAL_PROCESS = ("import-blend-is-a-folder", "enhance-jpeg-quality-500", "pipeline-empty-folder")


@pytest.mark.parametrize("case_id", REAL_PROCESS)
def test_the_real_command_line(case_id, templates, tmp_path):
    """The same checks on a child process, for a few cases: what a user's shell sees."""
    (case,) = [c for c in CASES if c.id == case_id]
    root = tmp_path / "t"
    root.mkdir()
    argv = case.build(root, templates)
    before = snapshot(root)
    done = run_cli(*argv, cwd=root)
    check(case, root, done.returncode, done.stdout, done.stderr, before)


# ---------------------------------------------------------------- the defects one by one

def test_an_output_that_is_a_folder_is_refused_before_the_work(tmp_path, templates):
    """Issue 10, defect 8: atomic_path refused a folder only at os.replace, after the work,
    and Blender's save left its 0-byte "<temporary>1" file behind."""
    from uw_addon.blender import session
    from uw_addon.io.files import atomic_path
    folder = existing_dir(tmp_path / "out.blend")
    before = snapshot(tmp_path)
    entered = False
    with pytest.raises(Exception, match="out.blend: is a folder, not a file"):
        with atomic_path(folder):
            entered = True
    assert not entered and snapshot(tmp_path) == before
    session.open_blend(templates / "scene" / "scene.blend")
    with pytest.raises(Exception, match="is a folder, not a file"):
        session.save_blend(folder)
    assert snapshot(tmp_path) == before


def test_a_photo_that_is_a_symbolic_link_is_imported(tmp_path, templates, capfd):
    """Issue 10, defect 9: the name in the model is judged, not where its link leads. A
    photo linked from a store outside the images folder, and a sub-folder that is a link,
    both import with their photos; the cameras keep the names' own paths."""
    from uw_addon import import_model
    workspace = put(tmp_path, templates, "ws")
    images = workspace / "images"
    store = tmp_path / "store"
    store.mkdir()
    shutil.move(images / "p1.jpg", store / "p1.jpg")
    os.symlink(store / "p1.jpg", images / "p1.jpg")
    (tmp_path / "elsewhere").mkdir()
    shutil.move(images / "p0.jpg", tmp_path / "elsewhere" / "p0.jpg")
    os.symlink(tmp_path / "elsewhere", images / "linked")
    edited(workspace / "sparse" / "0" / "images.txt", " p0.jpg", " linked/p0.jpg")

    plan = import_model.load(import_model.ImportOptions(str(workspace)))
    photos = {camera.name: camera.photo for camera in plan.cameras}
    assert photos == {"linked/p0.jpg": str(images.resolve() / "linked" / "p0.jpg"),
                      "p1.jpg": str(images.resolve() / "p1.jpg")}
    assert not [w for w in plan.warnings if "not there" in w]  # both photos were found
    capfd.readouterr()
    assert run_in_process(["import", workspace, "--blend", tmp_path / "out.blend", "--quiet"]) == 0
    assert (tmp_path / "out.blend").is_file(), capfd.readouterr().err


def test_trim_counts_the_meshs_own_faces_throughout(tmp_path, templates, capfd):
    """Issue 10, defect 8: trim's progress said "0 of 72 faces are cocoon" (triangles) and
    then "0 of 36 faces removed" (the 6 x 6 quads the user sees). Every count names its unit."""
    import re
    blend = put(tmp_path, templates, "scene") / "scene.blend"
    capfd.readouterr()
    assert run_in_process(["trim", "--blend", blend, "--object", "Wreck"]) == 0
    counts = re.findall(r"(\d+) of (\d+) (faces|triangles)", capfd.readouterr().err)
    assert counts[-1] == ("0", "36", "faces")
    assert {total for _, total, unit in counts if unit == "faces"} == {"36"}
    assert {total for _, total, unit in counts if unit == "triangles"} <= {"72"}


def test_recolour_names_each_texture_it_could_not_do_on_stderr(tmp_path, capfd):
    """Issue 10, defect 8: a texture missing on disk was named by its image only, and only in
    the --json figures. Now one line each on stderr with the image and the path it was
    expected at; the other texture is recoloured and the exit status is 1."""
    import bpy

    from tests.synthetic.recolour_scene import textured_object
    rng = np.random.default_rng(3)
    paths = []
    for k in range(2):
        paths.append(tmp_path / f"tex_{k}.png")
        page = np.clip(np.array([150, 120, 60]) + rng.normal(0, 12, (32, 32, 3)), 0, 255).astype(np.uint8)
        assert cv2.imwrite(str(paths[-1]), page)
    bpy.ops.wm.read_homefile(use_empty=True)
    textured_object(bpy, "Wreck", [bpy.data.images.load(str(p)) for p in paths])
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    paths[1].unlink()
    capfd.readouterr()
    assert run_in_process(["recolour", "--blend", tmp_path / "scene.blend", "--quiet"]) == 1
    err = capfd.readouterr().err
    assert f"uw_addon recolour: error: tex_1.png: missing on disk: expected at {paths[1]}" in err.splitlines(), err
