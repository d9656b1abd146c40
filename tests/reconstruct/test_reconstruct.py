"""Reconstruct end to end with the real pycolmap: CLI, core, operator, bad input.

Real SfM runs on the repository's pool sample (10 underwater frames, downscaled:
always there, CI included) and on ``bundler_kermit`` (11 photos, 640x480) from
../shared/datasets (skipped when absent). The written model is checked with pycolmap's own reader and
projection, not with this project's code.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import interrupt_cli, last_json, run_cli
from uw_addon.cli import build_parser
from uw_addon.commands.reconstruct import options_from_args, to_argv
from uw_addon.deps import pycolmap as _pycolmap
from uw_addon.progress import Cancelled, Progress
from uw_addon.reconstruct.sfm import ReconstructError, ReconstructOptions, run_reconstruct
from uw_addon.reconstruct.reproj_filter import FilterOptions

pycolmap = _pycolmap()
cv2 = __import__("cv2")

# Fewer keypoints keep the tests that are not about detail fast.
FAST = ["--max-features", "2048", "--no-undistort"]


@pytest.fixture
def kermit(datasets):
    folder = datasets / "bundler_kermit"
    if not folder.is_dir():
        pytest.skip("bundler_kermit is not present")
    return folder


def colmap_rms(model) -> float:
    """RMS over all observations through COLMAP's own Image.project_point."""
    squared = []
    for image_id in model.reg_image_ids():
        image = model.images[image_id]
        for point2D in image.get_observation_points2D():
            projected = image.project_point(model.points3D[point2D.point3D_id].xyz)
            squared.append(np.sum((projected - point2D.xy) ** 2))
    return float(np.sqrt(np.mean(squared)))


def staging_left(workspace):
    return [p.name for p in workspace.iterdir() if p.name.startswith(".uw-reconstruct")]


@pytest.mark.slow
def test_cli_reconstructs_kermit_into_a_colmap_workspace(kermit, tmp_path):
    workspace = tmp_path / "ws"
    done = run_cli("reconstruct", kermit, "--workspace", workspace, "--json")
    assert done.returncode == 0, done.stderr[-2000:]
    result = last_json(done.stdout)
    assert result["registered"] == result["images"] == 11
    assert "filter round 1" in done.stderr

    model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    assert model.num_reg_images() == 11
    assert model.num_points3D() == result["points"] > 300
    assert model.num_cameras() == 1 and model.cameras[1].width == 640
    # The written model is the filtered one, and its RMS is what was reported.
    assert colmap_rms(model) == pytest.approx(result["rms_after"], rel=1e-6)
    assert result["rms_after"] <= result["rms_before"]
    assert result["filter_rounds"] and result["filter_rounds"][0]["removed"] >= 0
    assert (workspace / "database.db").stat().st_size > 0
    assert len(list((workspace / "dense" / "images").iterdir())) == 11
    assert pycolmap.Reconstruction(str(workspace / "dense" / "sparse")).num_reg_images() == 11
    assert staging_left(workspace) == []


# The pool sample is a video-like sequence: sequential matching, few keypoints.
POOL_FAST = ["--matcher", "sequential", "--sequential-overlap", "3", "--max-features", "1024"]


@pytest.mark.slow
def test_cli_reconstructs_the_pool_sample_and_sets_old_outputs_aside(pool_small, tmp_path):
    """A re-used workspace: the old meshes and dense/ must not stay beside the new model."""
    workspace = tmp_path / "ws"
    old = {"meshed-poisson.ply": "old mesh", "textured/textured.obj": "old obj", "dense/fused.ply": "old points",
           "dense/images/frame.jpg": "old photo", "sparse/0/cameras.bin": "old model"}
    old["stale-outputs/meshed-poisson.ply"] = "set aside by an earlier run"
    for name, text in old.items():
        (workspace / name).parent.mkdir(parents=True, exist_ok=True)
        (workspace / name).write_text(text)
    done = run_cli("reconstruct", pool_small, "--workspace", workspace, "--json", "--no-undistort", *POOL_FAST)
    assert done.returncode == 0, done.stderr[-2000:]
    result = last_json(done.stdout)
    assert result["images"] == 10 and result["registered"] >= 8 and result["failed"] == []

    model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    assert model.num_reg_images() == result["registered"]
    assert model.num_points3D() == result["points"] > 300
    assert colmap_rms(model) == pytest.approx(result["rms_after"], rel=1e-6)
    height, width = cv2.imread(str(sorted(pool_small.iterdir())[0])).shape[:2]
    assert [(c.width, c.height) for c in model.cameras.values()] == [(width, height)]

    assert not any((workspace / name).exists() for name in ("meshed-poisson.ply", "textured", "dense"))
    aside = workspace / "stale-outputs"  # only the latest set is kept there
    assert sorted(p.relative_to(aside).as_posix() for p in aside.rglob("*") if p.is_file()) == \
        ["dense/fused.ply", "meshed-poisson.ply", "textured/textured.obj"]
    for name in ("meshed-poisson.ply", "textured/textured.obj", "dense/fused.ply"):
        assert (aside / name).read_text() == old[name]
    warnings = "\n".join(result["warnings"])
    assert "meshed-poisson.ply" in warnings and str(aside) in warnings
    assert f"removed the previous model's {workspace / 'dense'}" in warnings
    assert staging_left(workspace) == []


def test_bad_photos_are_skipped_and_sizes_get_their_own_camera(kermit, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    originals = sorted(kermit.glob("*.jpg"))[:8]
    for i, source in enumerate(originals):
        if i in (2, 5):  # smaller copies: a different size must not share the 640x480 camera
            image = cv2.imread(str(source))
            cv2.imwrite(str(photos / source.name), cv2.resize(image, (480, 360), interpolation=cv2.INTER_AREA))
        else:
            shutil.copy(source, photos / source.name)
    (photos / "empty.jpg").write_bytes(b"")
    data = originals[0].read_bytes()
    (photos / "truncated.jpg").write_bytes(data[: len(data) // 2])
    (photos / "notes.txt").write_text("not a photo")

    workspace = tmp_path / "ws"
    done = run_cli("reconstruct", photos, "--workspace", workspace, "--json", *FAST)
    result = last_json(done.stdout)
    assert done.returncode == 1, done.stderr[-2000:]  # the run went on; skipped photos are failures
    failed = {item["file"].rsplit("/", 1)[-1]: item["error"] for item in result["failed"]}
    assert set(failed) == {"empty.jpg", "truncated.jpg"}
    assert "empty" in failed["empty.jpg"] and "truncated" in failed["truncated.jpg"]
    assert result["images"] == 8 and result["cameras"] == 2
    assert any("different sizes" in w for w in result["warnings"])
    assert "different sizes" in done.stderr

    # Each photo's camera has that photo's own size (read back with pycolmap and OpenCV).
    database = pycolmap.Database.open(str(workspace / "database.db"))
    cameras = {c.camera_id: c for c in database.read_all_cameras()}
    for image in database.read_all_images():
        height, width = cv2.imread(str(photos / image.name)).shape[:2]
        camera = cameras[image.camera_id]
        assert (camera.width, camera.height) == (width, height), image.name
    database.close()
    assert result["registered"] >= 2 and (workspace / "sparse" / "0" / "points3D.bin").is_file()


def test_no_photos_is_a_clear_error_and_writes_nothing(tmp_path):
    photos = tmp_path / "no photos here"
    photos.mkdir()
    (photos / "readme.txt").write_text("x")
    workspace = tmp_path / "ws"
    done = run_cli("reconstruct", photos, "--workspace", workspace, "--json")
    assert done.returncode == 1
    error = last_json(done.stdout)["error"]
    assert str(photos) in error and "no photos" in error
    assert not workspace.exists()

    (photos / "one.jpg").write_bytes(b"")
    done = run_cli("reconstruct", tmp_path / "missing", "--workspace", workspace, "--json")
    assert "no such folder" in last_json(done.stdout)["error"]
    done = run_cli("reconstruct", photos, "--workspace", workspace, "--json")
    error = last_json(done.stdout)["error"]
    assert "at least two" in error and "one.jpg" in error


def _photo_set(folder, pool_small, kind):
    """Two consecutive frames of the pool video, one second apart (672 verified matches at
    400x225, a median triangulation angle of about 4 degrees), three copies of one frame, or
    a frame and blurred noise (nothing to match)."""
    folder.mkdir()
    first, second = sorted(pool_small.glob("*.jpg"))[:2]
    if kind == "close frames":
        shutil.copy(first, folder / first.name)
        shutil.copy(second, folder / second.name)
    elif kind == "copies":
        for i in range(3):
            shutil.copy(first, folder / f"copy{i}.jpg")
    else:
        shutil.copy(first, folder / first.name)
        noise = np.random.default_rng(0).integers(0, 256, cv2.imread(str(first)).shape, dtype=np.uint8)
        cv2.imwrite(str(folder / "noise.jpg"), cv2.GaussianBlur(noise, (0, 0), 3))
    return folder


@pytest.mark.parametrize("kind, says", [
    ("close frames", ["too little baseline", "verified matches", "triangulation angle of only",
                      "degrees", "further apart"]),
    ("copies", ["the photos are the same view", "no baseline", "median shift of 0.0 px"]),
    ("unrelated", ["too few matches", "no two photos have verified matches", "needs 25",
                   "more overlap"]),
])
def test_a_failed_mapping_says_why_from_the_figures(pool_small, tmp_path, kind, says):
    """The message was always "too few matches", also for two frames with thousands of
    verified matches and too little baseline, and for identical copies."""
    photos = _photo_set(tmp_path / "photos", pool_small, kind)
    workspace = tmp_path / "ws"
    with pytest.raises(ReconstructError) as failure:
        run_reconstruct(photos, workspace, ReconstructOptions(max_num_features=2048, undistort=False))
    message = str(failure.value)
    for words in says:
        assert words in message, message
    if kind != "unrelated":
        assert "too few matches" not in message and "exhaustive" not in message, message
        matches = int(message.split(" verified matches" if kind == "close frames" else " matches at")[0]
                      .rsplit(" ", 1)[1].replace(",", ""))
        assert matches > 100, message  # far above the mapper's needs: not the matches' fault
    assert staging_left(workspace) == [] and not (workspace / "database.db").exists()


def test_the_pipeline_does_not_advise_what_it_already_does(pool_small, tmp_path):
    """The pipeline matches exhaustively and enhances first: its failure must not advise it."""
    photos = _photo_set(tmp_path / "photos", pool_small, "copies")
    done = run_cli("pipeline", photos, "--out", tmp_path / "out", "--no-blender", "--json")
    assert done.returncode == 1, done.stderr
    error = last_json(done.stdout)["error"]
    assert "the photos are the same view" in error and "no baseline" in error, error
    assert "exhaustive" not in error and "enhanced photos" not in error and "traceback" not in error, error


def test_cancel_keeps_the_previous_workspace(kermit, tmp_path):
    workspace = tmp_path / "ws"
    (workspace / "sparse" / "0").mkdir(parents=True)
    (workspace / "sparse" / "0" / "marker").write_text("previous model")
    (workspace / ".uw-reconstruct.killed.part").mkdir()  # what a killed run leaves
    progress = Progress(lambda fraction, message: "SIFT" in message and progress.cancel())
    with pytest.raises(Cancelled):
        run_reconstruct(kermit, workspace, ReconstructOptions(max_num_features=1024), progress)
    assert (workspace / "sparse" / "0" / "marker").read_text() == "previous model"
    assert not (workspace / "database.db").exists()
    assert staging_left(workspace) == []


@pytest.mark.slow
@pytest.mark.parametrize("signals, to_group, when, limit", [
    (("SIGINT",), True, "matching of", 2.0),
    (("SIGINT", "SIGINT"), True, "matching of", 2.0),
    (("SIGTERM",), False, "matching of", 2.0),
    (("SIGTERM",), False, "SIFT features: photo 3/", 10.0),
], ids=["ctrl-c", "ctrl-c twice", "panel cancel", "panel cancel while extracting"])
def test_a_cancel_stops_matching_within_two_seconds_and_leaves_nothing(pool_small, tmp_path, signals, to_group,
                                                                       when, limit):
    """COLMAP's matcher checks its cancel token only between blocks of 50 x 50 photos: a
    cancel waited for the whole matching (15-22 s measured); a second Ctrl-C printed a
    traceback; the panel's cancel (operators/jobs.py: a SIGTERM to the CLI alone, killed
    after 10 s) met glog's signal handler, which printed a stack trace and killed the
    process, leaving the hidden staging folder behind. Guided matching makes this
    matching last well over 2 s; Ctrl-C goes to the whole process group (the matcher's
    child process too)."""
    workspace = tmp_path / "ws"
    run = interrupt_cli("reconstruct", pool_small, "--workspace", workspace, "--guided-matching",
                        "--no-undistort", "--json", when=when, delay=1.5 if "matching" in when else 0.0,
                        signals=signals, to_group=to_group, deadline=limit)
    assert run.returncode == 130 and run.seconds < limit, (run.seconds, run.stderr[-2000:])
    assert "Traceback" not in run.stderr and "KeyboardInterrupt" not in run.stderr, run.stderr
    assert [line for line in run.stderr.splitlines() if "cancelled" in line] == [
        "uw_addon reconstruct: cancelled; nothing half-written was left behind."]
    assert last_json(run.stdout)["cancelled"] is True
    assert staging_left(workspace) == [] and not (workspace / "database.db").exists()
    assert run.left == []  # the matcher's child process is gone too


def test_cli_options_round_trip():
    options = ReconstructOptions(
        camera_model="OPENCV", camera_sharing="per-folder", max_image_size=1600,
        max_num_features=4096, max_num_matches=1000, guided_matching=True, matcher="sequential",
        sequential_overlap=4, mapper="global", undistort=False, num_threads=2,
        filter=FilterOptions(max_error=1.5, max_rounds=3, min_removed_fraction=0.05,
                             min_observations_per_image=12))
    argv = to_argv("/photos", "/ws", options)
    args = build_parser().parse_args(argv)
    assert options_from_args(args) == options
    defaults = options_from_args(build_parser().parse_args(["reconstruct", "p", "--workspace", "w"]))
    assert defaults == ReconstructOptions()


def test_sparse_quality_presets_and_explicit_limits_on_top():
    from uw_addon.reconstruct.sfm import SPARSE_QUALITIES
    parse = build_parser().parse_args
    detail = options_from_args(parse(["reconstruct", "p", "--workspace", "w", "--sparse-quality", "detail"]))
    assert (detail.max_image_size, detail.max_num_features, detail.max_num_matches) == (0, 16384, 65536)
    colmap = options_from_args(parse(["reconstruct", "p", "--workspace", "w", "--sparse-quality", "colmap"]))
    assert (colmap.max_image_size, colmap.max_num_features, colmap.max_num_matches) == (3200, 8192, 32768)
    mixed = options_from_args(parse(["reconstruct", "p", "--workspace", "w", "--sparse-quality", "detail",
                                     "--max-features", "5000"]))
    assert (mixed.max_image_size, mixed.max_num_features) == (0, 5000)
    assert set(SPARSE_QUALITIES) == {"colmap", "detail"}
    with pytest.raises(ValueError, match="sparse quality must be one of"):
        ReconstructOptions.for_quality("ultra")


def test_unknown_camera_model_is_refused(tmp_path):
    done = run_cli("reconstruct", tmp_path, "--workspace", tmp_path / "ws", "--camera-model", "FISHEYE9",
                   "--json")
    # A usage error, as every value outside an option's choices (the registry holds COLMAP's models).
    assert done.returncode == 2 and "invalid choice: 'FISHEYE9'" in done.stderr


@pytest.mark.slow
def test_operator_runs_in_a_child_process(empty_blend, kermit, tmp_path):
    bpy = empty_blend
    settings = bpy.context.scene.uw.reconstruct
    settings.images_dir = str(tmp_path / "empty")
    (tmp_path / "empty").mkdir()
    settings.workspace_dir = str(tmp_path / "ws")
    with pytest.raises(RuntimeError, match="no photos"):  # reported as an error, Blender keeps running
        bpy.ops.uw.reconstruct()
    assert not (tmp_path / "ws" / "sparse").exists()

    settings.images_dir = str(kermit)
    settings.max_num_features, settings.guided_matching = 2048, False
    settings.undistort, settings.import_after = False, False
    assert bpy.ops.uw.reconstruct() == {"FINISHED"}
    assert settings.last_summary.startswith("11/11 photos registered")
    assert pycolmap.Reconstruction(str(tmp_path / "ws" / "sparse" / "0")).num_reg_images() == 11


@pytest.mark.slow
def test_operator_imports_the_photos_of_the_imported_model(empty_blend, pool_small, tmp_path):
    """Import When Done: undistorted cameras get the undistorted photos, the sparse
    model's cameras the original ones."""
    bpy = empty_blend
    settings = bpy.context.scene.uw.reconstruct
    settings.images_dir, settings.workspace_dir = str(pool_small), str(tmp_path / "ws")
    settings.matcher, settings.sequential_overlap, settings.max_num_features = "sequential", 3, 1024
    settings.import_after = True
    for undistort, photos in ((True, tmp_path / "ws" / "dense" / "images"), (False, pool_small)):
        settings.undistort = undistort
        before = set(bpy.data.objects)
        assert bpy.ops.uw.reconstruct() == {"FINISHED"}
        cameras = [o for o in bpy.data.objects if o not in before and "colmap_width" in o]
        assert len(cameras) >= 8, undistort
        for obj in cameras:
            photo = Path(obj.data.background_images[0].image.filepath)
            assert photo.parent == photos, (undistort, photo)
            height, width = cv2.imread(str(photo)).shape[:2]
            assert (width, height) == (obj["colmap_width"], obj["colmap_height"])
        # Dense Surface (on by default) runs with Undistort: its fused cloud and mesh come in too.
        roles = {o.get("uw_role") for o in bpy.data.objects if o not in before}
        assert ("depth maps" in settings.last_summary) == undistort, settings.last_summary
        assert ({"points", "mesh"} <= roles) == undistort, roles


def test_camera_groups_follow_sharing_and_size():
    from uw_addon.reconstruct.sfm import camera_groups
    sizes = {"a/1.jpg": (640, 480), "a/2.jpg": (640, 480), "b/3.jpg": (640, 480), "b/4.jpg": (320, 240)}
    as_sets = lambda groups: sorted(sorted(g) for g in groups)  # noqa: E731
    assert as_sets(camera_groups(sizes, "single")) == [["a/1.jpg", "a/2.jpg", "b/3.jpg"], ["b/4.jpg"]]
    assert as_sets(camera_groups(sizes, "per-folder")) == [["a/1.jpg", "a/2.jpg"], ["b/3.jpg"], ["b/4.jpg"]]


def test_extraction_plan_keeps_native_size_while_memory_allows():
    from uw_addon.reconstruct.sfm import SIFT_BYTES_PER_PIXEL, extraction_plan
    photo = (6000, 4000)  # 24 MP: about 7.2 GB of SIFT memory at native size
    need = 6000 * 4000 * SIFT_BYTES_PER_PIXEL
    assert extraction_plan(photo, 0, 2, None) == (2, 6000, None)
    assert extraction_plan(photo, 0, 2, 4 * need + 1) == (2, 6000, None)
    threads, size, note = extraction_plan(photo, 0, 2, 2 * need + 1)
    assert (threads, size) == (1, 6000) and "1 photo(s) at a time" in note
    threads, size, note = extraction_plan(photo, 0, 2, need)
    assert threads == 1 and size == int(6000 * 0.5 ** 0.5) and "downscaled" in note
    assert extraction_plan(photo, 3200, 2, None) == (2, 3200, None)


def test_panel_box_draws_only_existing_settings(empty_blend):
    """The panel's draw() and draw_advanced() name real properties and the real operator (no UI in -b)."""
    from uw_photogrammetry.operators import reconstruct as box
    bpy = empty_blend
    drawn = []

    class Layout:  # records what draw() asks for; Blender's UILayout needs a window
        def prop(self, data, name, **kw):
            assert name in data.bl_rna.properties, name
            drawn.append(name)

        def operator(self, idname, **kw):
            module, name = idname.split(".")
            assert hasattr(getattr(bpy.ops, module), name)
            drawn.append(idname)

        def column(self, **kw):
            return self

        def row(self, **kw):
            return self

        def label(self, **kw):
            pass

    box.draw(Layout(), bpy.context)
    box.draw_advanced(Layout(), bpy.context)  # the closed Advanced sub-panel
    assert "uw.reconstruct" in drawn and "max_reproj_error" in drawn
    assert "dense" in drawn and "dense_quality" in drawn


@pytest.mark.slow
def test_global_mapper_reconstructs_the_pool_sample(pool_small, tmp_path):
    """COLMAP's global mapper (GLOMAP in pycolmap), end to end on real photos."""
    workspace = tmp_path / "ws"
    done = run_cli("reconstruct", pool_small, "--workspace", workspace, "--mapper", "global",
                   "--json", "--no-undistort", *POOL_FAST)
    assert done.returncode == 0, done.stderr[-2000:]
    result = last_json(done.stdout)
    assert result["registered"] >= 8
    model = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    assert model.num_reg_images() == result["registered"]
    assert model.num_points3D() == result["points"] > 300
    assert colmap_rms(model) == pytest.approx(result["rms_after"], rel=1e-6)


def _gps_exif(lat: float, lon: float, altitude: float) -> bytes:
    """A minimal little-endian EXIF block, written by hand as the TIFF spec lays it out:
    IFD0 with a GPSInfo pointer, the GPS IFD (N/E degrees-minutes-seconds, altitude)."""
    import struct

    def rationals(values):
        return b"".join(struct.pack("<II", int(round(v * 10000)), 10000) for v in values)

    def dms(degrees):
        d, m = int(degrees), int((degrees - int(degrees)) * 60)
        return [d, m, (degrees - d - m / 60) * 3600]

    gps_at = 8 + 2 + 12 + 4
    entries = [(1, 2, 2, b"N\0\0\0"), (2, 5, 3, rationals(dms(lat))), (3, 2, 2, b"E\0\0\0"),
               (4, 5, 3, rationals(dms(lon))), (5, 1, 1, b"\0\0\0\0"), (6, 5, 1, rationals([altitude]))]
    data_at = gps_at + 2 + 12 * len(entries) + 4
    table, data = b"", b""
    for tag, kind, count, value in entries:
        if len(value) <= 4:
            table += struct.pack("<HHI", tag, kind, count) + value
        else:
            table += struct.pack("<HHII", tag, kind, count, data_at + len(data))
            data += value
    ifd0 = struct.pack("<HHHII", 1, 0x8825, 4, 1, gps_at) + struct.pack("<I", 0)
    return b"II*\0" + struct.pack("<I", 8) + ifd0 + struct.pack("<H", len(entries)) + table + b"\0" * 4 + data


@pytest.mark.slow
def test_spatial_matcher_uses_the_photos_gps(pool_small, tmp_path):
    """GPS in the EXIF (read by COLMAP itself into pose priors) drives spatial matching;
    photos without GPS are refused with a sentence before the slow extraction."""
    from uw_addon.io import exif
    photos = tmp_path / "gps"
    photos.mkdir()
    for i, path in enumerate(sorted(pool_small.glob("*.jpg"))):  # 1e-5 degrees: about a metre apart
        (photos / path.name).write_bytes(b"".join(exif.jpeg_parts(path.read_bytes(),
                                                        _gps_exif(43.0 + i * 1e-5, 5.0 + i * 1e-5, 2.0))))
    done = run_cli("reconstruct", photos, "--workspace", tmp_path / "ws", "--matcher", "spatial",
                   "--json", "--no-undistort", "--max-features", "1024")
    assert done.returncode == 0, done.stderr[-2000:]
    result = last_json(done.stdout)
    assert result["registered"] >= 8 and not result["warnings"]
    database = pycolmap.Database.open(str(tmp_path / "ws" / "database.db"))
    try:  # COLMAP's own reading of the positions we wrote
        positions = sorted(tuple(p.position) for p in database.read_all_pose_priors())
    finally:
        database.close()
    np.testing.assert_allclose(positions, [(43.0 + i * 1e-5, 5.0 + i * 1e-5, 2.0) for i in range(10)], atol=1e-6)

    # Two dives 110 km apart: spatial matching never pairs photos across them (exhaustive would).
    far = tmp_path / "far"
    far.mkdir()
    for i, path in enumerate(sorted(pool_small.glob("*.jpg"))):
        (far / path.name).write_bytes(b"".join(exif.jpeg_parts(path.read_bytes(), _gps_exif(43.0 + (i >= 5), 5.0, 2.0))))
    run_cli("reconstruct", far, "--workspace", tmp_path / "ws_far", "--matcher", "spatial",
            "--json", "--no-undistort", "--max-features", "1024")
    database = pycolmap.Database.open(str(tmp_path / "ws_far" / "database.db"))
    try:
        dive = {image.image_id: image.name < sorted(p.name for p in far.iterdir())[5]
                for image in database.read_all_images()}
        pairs = [pycolmap.pair_id_to_image_pair(pair_id) for pair_id in database.read_all_matches()[0]]
    finally:
        database.close()
    assert pairs and all(dive[a] == dive[b] for a, b in pairs)
    refused = run_cli("reconstruct", pool_small, "--workspace", tmp_path / "ws2", "--matcher", "spatial", "--json")
    assert refused.returncode != 0
    assert "spatial matching needs GPS" in last_json(refused.stdout)["error"]
    assert not (tmp_path / "ws2" / "sparse").exists()


def test_panel_settings_reach_every_filter_option(empty_blend):
    from uw_photogrammetry.operators.reconstruct import options_from_settings
    settings = empty_blend.context.scene.uw.reconstruct
    settings.max_reproj_error, settings.filter_rounds = 1.25, 4
    settings.filter_min_fraction, settings.min_observations = 0.125, 20  # exact in float32
    import dataclasses  # the extension's FilterOptions is its own class (loaded as uw_photogrammetry)
    assert dataclasses.asdict(options_from_settings(settings).filter) == dataclasses.asdict(FilterOptions(
        max_error=1.25, max_rounds=4, min_removed_fraction=0.125, min_observations_per_image=20))


@pytest.mark.slow
@pytest.mark.parametrize("sharing, model, cameras", [("per-folder", "PINHOLE", 2), ("per-image", "OPENCV", 10)])
def test_camera_sharing_and_model_end_to_end(pool_small, tmp_path, sharing, model, cameras):
    """The photos in two sub-folders (two dives): one camera per folder, or per photo, of the
    chosen model, as COLMAP's own reader sees the result."""
    photos = tmp_path / "photos"
    for i, path in enumerate(sorted(pool_small.glob("*.jpg"))):
        (photos / f"dive{i // 5}").mkdir(parents=True, exist_ok=True)
        shutil.copy(path, photos / f"dive{i // 5}" / path.name)
    done = run_cli("reconstruct", photos, "--workspace", tmp_path / "ws", "--camera-sharing", sharing,
                   "--camera-model", model, "--json", "--no-undistort", *POOL_FAST)
    assert done.returncode == 0, done.stderr[-2000:]
    assert last_json(done.stdout)["cameras"] == cameras
    database = pycolmap.Database.open(str(tmp_path / "ws" / "database.db"))
    try:
        found = database.read_all_cameras()
        by_image = {image.name: image.camera_id for image in database.read_all_images()}
    finally:
        database.close()
    assert len(found) == cameras and {c.model.name for c in found} == {model}
    if sharing == "per-folder":
        for folder in ("dive0", "dive1"):
            assert len({cid for name, cid in by_image.items() if name.startswith(folder + "/")}) == 1


@pytest.mark.slow
def test_recoloured_textures_set_aside_restore_where_they_now_are(pool_small, tmp_path):
    """A re-run moves the old textured/ (recoloured, with its backup) into stale-outputs/: its
    backup then restores the originals there, and never writes into the new workspace."""
    from uw_addon.recolour.options import RecolourOptions, TexturePage
    from uw_addon.recolour.engine import recolour
    from uw_addon.recolour.backup import restore
    workspace = tmp_path / "ws"
    (workspace / "textured").mkdir(parents=True)
    texture = workspace / "textured" / "textured.1001.png"
    rng = np.random.default_rng(3)
    cv2.imwrite(str(texture), np.clip(rng.normal([150, 120, 60], 20, (64, 64, 3)), 0, 255).astype(np.uint8))
    original = texture.read_bytes()
    result = recolour([TexturePage("textured.1001.png", path=texture)], RecolourOptions())
    assert result.written and texture.read_bytes() != original
    done = run_cli("reconstruct", pool_small, "--workspace", workspace, "--json", "--no-undistort", *POOL_FAST)
    assert done.returncode == 0, done.stderr[-2000:]
    moved = workspace / "stale-outputs" / "textured" / "textured.1001.png"
    assert moved.is_file() and not (workspace / "textured").exists()
    out = restore(moved.parent / "uw_recolour_backup")
    assert [Path(p) for p in out["restored"]] == [moved.resolve()]
    assert moved.read_bytes() == original
    assert not (workspace / "textured").exists()
