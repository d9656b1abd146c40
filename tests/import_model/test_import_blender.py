"""Issue 4 (import): cameras, points and meshes in Blender, checked against COLMAP itself."""

import shutil
import struct

import numpy as np
import pytest

from tests.helpers import last_json, run_cli
from uw_addon import deps, import_model
from uw_addon.io import ply
from uw_addon.blender import import_scene

pycolmap = deps.pycolmap()

SCEAUX = "sbcv_colmap_examples_sceaux"


def import_with_operator(bpy, path, **options):
    bpy.ops.uw.import_colmap(directory=str(path), **options)
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    return collection


def cameras_of(collection):
    return sorted((o for o in collection.all_objects if o.get("uw_role") == "camera"), key=lambda o: o.name)


def max_projection_difference(bpy, collection, reconstruction, points_xyz) -> tuple[float, int]:
    """Largest pixel distance between Blender's and pycolmap's pinhole projection of the points."""
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    scene = bpy.context.scene
    worst, compared = 0.0, 0
    homogeneous = np.c_[points_xyz, np.ones(len(points_xyz))]
    for obj in cameras_of(collection):
        import_scene.use_camera(obj, scene)  # render size = colmap_width x colmap_height
        image = reconstruction.images[obj["colmap_image_id"]]
        camera = reconstruction.cameras[image.camera_id]
        assert (scene.render.resolution_x, scene.render.resolution_y) == (camera.width, camera.height)
        pinhole = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                                  params=[camera.focal_length_x, camera.focal_length_y,
                                          camera.principal_point_x, camera.principal_point_y])
        in_camera = (image.cam_from_world().matrix() @ homogeneous.T).T
        front = in_camera[:, 2] > 1e-3 * np.abs(in_camera[:, 2]).max()
        expected = pinhole.img_from_cam(in_camera[front])
        view = np.array([world_to_camera_view(scene, obj, Vector(p))[:2] for p in points_xyz[front]])
        # Blender: 0..1 from the bottom left; COLMAP: pixels from the top left corner.
        got = np.c_[view[:, 0] * camera.width, (1.0 - view[:, 1]) * camera.height]
        worst = max(worst, float(np.abs(got - expected).max()))
        compared += int(front.sum())
    return worst, compared


PROJECTION_CASES = [
    ("statue_of_liberty_colmap", {}, 40),
    (f"{SCEAUX}/colmap_example_model_bin", {}, 11),
    (f"{SCEAUX}/colmap_example_model_txt", {}, 11),
    (f"{SCEAUX}/colmap_example_model_not_shared_txt", {}, 11),
    (f"{SCEAUX}/colmap_example_model_txt_missing_cams_and_subfolders", {}, 9),
    ("batmobile_colmap312_rigs_frames", {}, 25),
]


@pytest.mark.parametrize("relative, options, registered", PROJECTION_CASES,
                         ids=[c[0].split("/")[-1] for c in PROJECTION_CASES])
def test_projection_equals_colmap(datasets, empty_blend, relative, options, registered):
    bpy = empty_blend
    collection = import_with_operator(bpy, datasets / relative, **options)
    plan = import_model.load(import_model.ImportOptions(str(datasets / relative), import_meshes=False))
    reconstruction = pycolmap.Reconstruction(plan.model_dir)
    assert len(cameras_of(collection)) == registered == reconstruction.num_reg_images()
    worst, compared = max_projection_difference(bpy, collection, reconstruction, plan.points.xyz)
    print(f"{relative}: {compared} projections, max difference {worst:.5f} px")
    assert compared > 1000
    assert worst < 0.1


def test_undistorted_dense_workspace_matches_the_full_camera(datasets, empty_blend):
    # dense/0/sparse is PINHOLE (undistorted): the pinhole part is the whole camera, and the
    # workspace's undistorted photos and Poisson mesh come along.
    bpy = empty_blend
    workspace = datasets / "marychrisgo_colmap_dense_poisson"
    collection = import_with_operator(bpy, workspace)
    plan = import_model.load(import_model.ImportOptions(str(workspace), import_meshes=False))
    assert plan.model_dir.endswith("dense/0/sparse")
    reconstruction = pycolmap.Reconstruction(plan.model_dir)
    assert {c.model.name for c in reconstruction.cameras.values()} == {"PINHOLE"}
    worst, compared = max_projection_difference(bpy, collection, reconstruction, plan.points.xyz)
    assert compared > 1000 and worst < 0.1
    for obj in cameras_of(collection):
        assert obj.data.background_images[0].image.filepath.endswith(f"dense/0/images/{obj['colmap_image_name']}")
    (mesh,) = [o for o in collection.all_objects if o.get("uw_role") == "mesh"]
    assert len(mesh.data.polygons) == 122532
    density = np.empty(len(mesh.data.vertices), np.float32)
    mesh.data.attributes["density"].data.foreach_get("value", density)
    assert 9 < density.min() < density.max() < 11
    assert "Col" in mesh.data.color_attributes


def test_batmobile_warns_about_the_frame_size(datasets, empty_blend):
    plan = import_model.load(import_model.ImportOptions(str(datasets / "batmobile_colmap312_rigs_frames")))
    assert any("720x1280" in w and "675x1200" in w for w in plan.warnings), plan.warnings
    assert any("SIMPLE_RADIAL" in w and "pinhole part" in w for w in plan.warnings)


@pytest.mark.parametrize("size, params", [((1024, 768), [900.0, 880.0, 500.0, 390.0]),
                                          ((600, 1000), [700.0, 760.0, 310.0, 480.0])],
                         ids=["landscape_fx_gt_fy", "portrait_fy_gt_fx"])
def test_synthetic_truth_cameras_and_points(tmp_path, empty_blend, size, params):
    """pycolmap.synthesize_dataset (2-camera rigs): centres and orientations equal the truth,
    and projection equals COLMAP's with fx != fy (pixel aspect) in both sensor fits."""
    bpy = empty_blend
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 2, 2, 4
    options.num_points3D = 300
    options.camera_width, options.camera_height = size
    options.camera_model_id, options.camera_params = pycolmap.CameraModelId.PINHOLE, params
    truth = pycolmap.synthesize_dataset(options)
    model = tmp_path / "workspace" / "sparse" / "0"
    model.mkdir(parents=True)
    truth.write(str(model))
    collection = import_with_operator(bpy, tmp_path / "workspace")
    assert collection.name == "workspace" and collection["uw_source"] == str(tmp_path / "workspace")
    cameras = cameras_of(collection)
    assert len(cameras) == truth.num_reg_images() == 16
    worst_centre = worst_axes = 0.0
    for obj in cameras:
        image = truth.images[obj["colmap_image_id"]]
        assert obj["colmap_image_name"] == image.name and obj["colmap_camera_id"] == image.camera_id
        assert (obj["colmap_width"], obj["colmap_height"]) == size
        matrix = np.array(obj.matrix_world)
        worst_centre = max(worst_centre, np.abs(matrix[:3, 3] - image.projection_center()).max())
        # Blender camera axes in the world: +X = COLMAP +X, +Y = COLMAP -Y, -Z = viewing direction.
        rotation = image.cam_from_world().rotation.matrix()
        expected_axes = np.stack([rotation[0], -rotation[1], -rotation[2]], axis=1)
        worst_axes = max(worst_axes, np.abs(matrix[:3, :3] - expected_axes).max())
        np.testing.assert_allclose(-matrix[:3, 2], image.viewing_direction(), atol=1e-6)
    print(f"synthetic: max centre error {worst_centre:.2e}, max axis error {worst_axes:.2e}")
    assert worst_centre < 1e-6 and worst_axes < 1e-6
    (points,) = [o for o in collection.all_objects if o.get("uw_role") == "points"]
    mesh = points.data
    assert len(mesh.vertices) == truth.num_points3D()
    assert {"Col", "error", "track_length"} <= set(mesh.attributes.keys())
    assert points.modifiers["Point Display"].node_group is not None
    xyz = np.array([p.xyz for p in truth.points3D.values()])
    worst, compared = max_projection_difference(bpy, collection, truth, xyz)
    assert compared > 1000 and worst < 0.1


def synthetic_workspace(folder, model_id="PINHOLE", params=(330.0, 320.0, 198.0, 152.0), frames=8,
                        points=300, sub_folders=()):
    """A workspace made by pycolmap alone: sparse/0 from synthesize_dataset and its photos
    rendered by synthesize_images, image names spread over ``sub_folders`` if given."""
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, frames
    options.num_points3D = points
    options.camera_width, options.camera_height = 400, 300
    options.camera_model_id, options.camera_params = getattr(pycolmap.CameraModelId, model_id), list(params)
    reconstruction = pycolmap.synthesize_dataset(options)
    photos = folder / "images"
    photos.mkdir(parents=True)
    for k, image in enumerate(sorted(reconstruction.images.values(), key=lambda im: im.name)):
        if sub_folders:
            image.name = f"{sub_folders[k % len(sub_folders)]}/{image.name}"
    for sub in sub_folders:
        (photos / sub).mkdir(parents=True, exist_ok=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), reconstruction, str(photos))
    model = folder / "sparse" / "0"
    model.mkdir(parents=True)
    reconstruction.write(str(model))
    return model, photos


def assert_nothing_half_imported(bpy, options):
    plan = import_model.load(options)
    assert any(cam.photo for cam in plan.cameras) and plan.points is not None  # photos and points too
    plan.meshes.append(import_model.MeshPlan("broken", "mesh", ply.PlyMesh(
        path="broken.ply", vertices=np.zeros((4, 2)), faces=np.array([[0, 1, 7]]))))
    before = {name: len(getattr(bpy.data, name)) for name in ("objects", "collections", "meshes",
                                                              "cameras", "images", "node_groups", "materials")}
    with pytest.raises(Exception):
        import_scene.build(plan, options)
    after = {name: len(getattr(bpy.data, name)) for name in before}
    assert after == before


def test_nothing_half_imported_when_building_fails(datasets, empty_blend):
    assert_nothing_half_imported(empty_blend, import_model.ImportOptions(str(datasets / "statue_of_liberty_colmap")))


def test_nothing_half_imported_when_building_fails_synthetic(empty_blend, tmp_path):
    synthetic_workspace(tmp_path / "dive", frames=3, points=50)
    assert_nothing_half_imported(empty_blend, import_model.ImportOptions(str(tmp_path / "dive")))


def assert_photos_found_in_subfolders(bpy, model, photos):
    collection = import_with_operator(bpy, model, images_dir=str(photos))
    cameras = cameras_of(collection)
    assert cameras and all("/" in obj["colmap_image_name"] for obj in cameras)
    for obj in cameras:
        path = obj.data.background_images[0].image.filepath
        assert path == str(photos / obj["colmap_image_name"])
    return collection


def test_photos_and_subfolder_names(datasets, empty_blend, tmp_path):
    # Image names with sub-folders resolve inside the photos' folder given.
    photos = tmp_path / "photos"
    for sub in ("sub1", "sub2"):
        (photos / sub).mkdir(parents=True)
    model = datasets / SCEAUX / "colmap_example_model_txt_missing_cams_and_subfolders"
    names = [line.split()[9] for line in (model / "images.txt").read_text().splitlines()
             if line and not line.startswith("#") and len(line.split()) == 10]
    for name in names:
        shutil.copy(datasets / "sceaux_castle" / "images" / name.split("/")[-1], photos / name)
    assert_photos_found_in_subfolders(empty_blend, model, photos)


def test_photos_and_subfolder_names_synthetic(empty_blend, tmp_path):
    # The photos live elsewhere than beside the model, in two sub-folders named by the model.
    bpy = empty_blend
    model, photos = synthetic_workspace(tmp_path / "dive", sub_folders=("left", "right/deep"))
    moved = tmp_path / "elsewhere"
    shutil.move(str(photos), str(moved))
    collection = assert_photos_found_in_subfolders(bpy, model, moved)
    reconstruction = pycolmap.Reconstruction(str(model))
    assert {image.name.split("/")[0] for image in reconstruction.images.values()} == {"left", "right"}
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()])
    worst, compared = max_projection_difference(bpy, collection, reconstruction, xyz)
    assert compared > 1000 and worst < 0.1


# ----------------------------------------------------------------------------- bad input

def data_counts(bpy):
    return {name: len(getattr(bpy.data, name)) for name in ("objects", "collections", "meshes", "cameras",
                                                            "images")}


def expect_refusal(bpy, folder, *needles):
    before = data_counts(bpy)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.uw.import_colmap(directory=str(folder))
    for needle in needles:
        assert str(needle) in str(info.value), str(info.value)
    assert data_counts(bpy) == before  # nothing half-imported
    return str(info.value)


@pytest.fixture
def small_model(tmp_path):
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 50
    rec = pycolmap.synthesize_dataset(options)
    (tmp_path / "bin").mkdir()
    (tmp_path / "txt").mkdir()
    rec.write_binary(str(tmp_path / "bin"))
    rec.write_text(str(tmp_path / "txt"))
    return tmp_path


def test_bad_input_is_refused_by_name(empty_blend, small_model, tmp_path):
    bpy = empty_blend
    # a truncated images.bin
    images_bin = small_model / "bin" / "images.bin"
    data = images_bin.read_bytes()
    images_bin.write_bytes(data[: len(data) // 2])
    expect_refusal(bpy, small_model / "bin", images_bin, "truncated")
    images_bin.write_bytes(data)
    # a malformed text line
    cameras_txt = small_model / "txt" / "cameras.txt"
    text = cameras_txt.read_text()
    cameras_txt.write_text(text.replace(" 1024 768 ", " 1024 seven ", 1))
    expect_refusal(bpy, small_model / "txt", cameras_txt, "line 4")
    # an unknown camera model
    cameras_txt.write_text(text.replace("SIMPLE_RADIAL", "BARREL_LENS"))
    expect_refusal(bpy, small_model / "txt", cameras_txt, "unknown camera model 'BARREL_LENS'")
    cameras_txt.write_text(text)
    # an image name that climbs out of the images folder
    images_txt = small_model / "txt" / "images.txt"
    text = images_txt.read_text()
    images_txt.write_text(text.replace(" camera000001_frame000001.png", " ../../secret.png"))
    expect_refusal(bpy, small_model / "txt", images_txt, "climbs out")
    images_txt.write_text(text)
    # missing files
    (small_model / "bin" / "cameras.bin").unlink()
    expect_refusal(bpy, small_model / "bin", small_model / "bin", "cameras.bin missing")
    # an empty model
    empty = tmp_path / "empty"
    empty.mkdir()
    for name in ("cameras", "images", "points3D"):
        (empty / f"{name}.bin").write_bytes(struct.pack("<Q", 0))
    expect_refusal(bpy, empty, empty / "images.bin", "empty model")
    # a folder of photos with no model
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        (photos / f"p{k}.jpg").write_bytes(b"\xff\xd8\xff\xd9")
    expect_refusal(bpy, photos, photos, "no COLMAP model", "3 photo(s)")
    # Blender is still running and imports a good model afterwards.
    bpy.ops.uw.import_colmap(directory=str(small_model / "txt"), import_photos=False)
    assert len(bpy.data.cameras) == 3


def test_cli_import_writes_a_blend(small_model, tmp_path):
    out = tmp_path / "out.blend"
    result = run_cli("import", small_model / "bin", "--blend", out, "--json", "--animate", "--quiet")
    assert result.returncode == 0, result.stderr
    figures = last_json(result.stdout)
    assert figures["cameras"] == 3 and figures["points"] == 50 and figures["meshes"] == []
    assert isinstance(figures["warnings"], list) and out.is_file()
    # added to, not replaced, when the .blend exists
    result = run_cli("import", small_model / "txt", "--blend", out, "--json", "--name", "again")
    assert last_json(result.stdout)["collection"] == "again"
    check = run_cli("import", tmp_path / "nothing_here", "--blend", tmp_path / "x.blend", "--json")
    assert check.returncode == 1 and "nothing_here: no such file" in last_json(check.stdout)["error"]
    assert not (tmp_path / "x.blend").exists()


def assert_undistorted_import_is_the_full_camera(bpy, source, undistorted):
    """pycolmap undistorts the photos and the model; the result is PINHOLE, so the pinhole
    projection is the full camera, and no "pinhole part only" warning remains."""
    options = import_model.ImportOptions(str(source), undistort_dir=str(undistorted))
    plan = import_model.load(options)
    assert not any("pinhole part" in w for w in plan.warnings)
    assert any("undistorted with pycolmap" in w for w in plan.warnings)
    import_scene.build(plan, options)
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    reconstruction = pycolmap.Reconstruction(plan.model_dir)
    assert {c.model.name for c in reconstruction.cameras.values()} == {"PINHOLE"}
    worst, compared = max_projection_difference(bpy, collection, reconstruction, plan.points.xyz)
    assert compared > 1000 and worst < 0.1
    for obj in cameras_of(collection):
        path = obj.data.background_images[0].image.filepath
        assert path == str(undistorted / "images" / obj["colmap_image_name"])
    return plan


def test_undistorted_import_matches_the_full_camera(datasets, empty_blend, tmp_path):
    source = datasets / "statue_of_liberty_colmap"
    assert_undistorted_import_is_the_full_camera(empty_blend, source, tmp_path / "undistorted")
    assert not any(p.name.startswith(".") for p in (source / "sparse" / "0").iterdir())  # input untouched


@pytest.mark.parametrize("model_id, params", [
    ("SIMPLE_RADIAL", (330.0, 198.0, 152.0, -0.12)),
    ("OPENCV", (330.0, 318.0, 203.0, 147.0, -0.1, 0.03, 0.002, -0.001))])
def test_undistorted_import_matches_the_full_camera_synthetic(empty_blend, tmp_path, model_id, params):
    model, _photos = synthetic_workspace(tmp_path / "dive", model_id, params, sub_folders=("a", "b"))
    before = sorted((p.name, p.stat().st_mtime_ns) for p in model.iterdir())
    plan = import_model.load(import_model.ImportOptions(str(tmp_path / "dive")))
    assert any(model_id in w and "pinhole part" in w for w in plan.warnings)  # distorted before
    plan = assert_undistorted_import_is_the_full_camera(empty_blend, tmp_path / "dive", tmp_path / "undistorted")
    # Undistortion changed the camera (not a pass-through of the distorted one).
    (camera,) = pycolmap.Reconstruction(plan.model_dir).cameras.values()
    assert (camera.width, camera.height) != (400, 300) or abs(camera.focal_length_x - params[0]) > 1
    assert sorted((p.name, p.stat().st_mtime_ns) for p in model.iterdir()) == before  # input untouched


def test_workspace_with_fused_points_and_delaunay_mesh(tmp_path, empty_blend, small_model):
    # A workspace as COLMAP lays it out: sparse/0 plus dense/fused.ply (x y z nx ny nz rgb).
    bpy = empty_blend
    workspace = tmp_path / "dive"
    shutil.copytree(small_model / "bin", workspace / "sparse" / "0")
    (workspace / "dense").mkdir()
    rng = np.random.default_rng(1)
    fused = np.empty(500, np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)]))
    fused["p"], fused["n"], fused["c"] = rng.normal(size=(500, 3)), [0, 0, 1], rng.integers(0, 255, (500, 3))
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 500\n" + "".join(
        f"property float {n}\n" for n in ("x", "y", "z", "nx", "ny", "nz")) +
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    (workspace / "dense" / "fused.ply").write_bytes(header.encode() + fused.tobytes())
    (workspace / "dense" / "meshed-delaunay.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    collection = import_with_operator(bpy, workspace, import_photos=False)
    by_name = {o.name: o for o in collection.all_objects}
    fused_obj = by_name["dive fused"]
    assert fused_obj["uw_role"] == "points" and len(fused_obj.data.vertices) == 500
    colors = np.empty(500 * 4, np.float32)
    fused_obj.data.color_attributes["Col"].data.foreach_get("color_srgb", colors)
    assert np.abs(colors.reshape(-1, 4)[:, :3] * 255 - fused["c"]).max() < 0.5
    delaunay = by_name["dive meshed-delaunay"]
    assert delaunay["uw_role"] == "mesh" and len(delaunay.data.polygons) == 1
    assert by_name["dive points"]["uw_role"] == "points"


def test_camera_path_animation(empty_blend, small_model):
    bpy = empty_blend
    collection = import_with_operator(bpy, small_model / "txt", import_photos=False, animate=True)
    (path,) = [o for o in collection.all_objects if o.get("uw_role") == "camera_path"]
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (1, 3)
    for frame, cam in enumerate(cameras_of(collection), start=1):  # one frame per photo, by name
        scene.frame_set(frame)
        np.testing.assert_allclose(np.array(path.matrix_world), np.array(cam.matrix_world), atol=1e-5)


def test_progress_advances_and_cancel_stops_before_any_data(empty_blend, small_model):
    from uw_addon.progress import Cancelled, Progress
    seen = []
    plan = import_model.load(import_model.ImportOptions(str(small_model / "bin")),
                             Progress(lambda fraction, message: seen.append(fraction)))
    assert len(seen) >= 4 and seen == sorted(seen) and seen[-1] == 1.0 and plan.cameras
    progress = Progress()
    progress.cancel()
    before = data_counts(empty_blend)
    with pytest.raises(Cancelled):
        import_model.load(import_model.ImportOptions(str(small_model / "bin")), progress)
    assert data_counts(empty_blend) == before


def write_orbit_model(folder, count=12, radius=5.0):
    """A hand-written text model: ``count`` cameras orbiting the origin once (360 degrees),
    looking at it, named in orbit order. Their quaternions pass through w = 0 twice."""
    from scipy.spatial.transform import Rotation
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 640 480 500 500 320 240\n")
    lines = []
    for k in range(count):
        angle = 2 * np.pi * k / count
        centre = radius * np.array([np.cos(angle), np.sin(angle), 0.3])
        forward = -centre / np.linalg.norm(centre)          # COLMAP +z
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)                       # COLMAP +x
        down = np.cross(forward, right)                      # COLMAP +y
        rotation = np.stack([right, down, forward])          # cam_from_world
        x, y, z, w = Rotation.from_matrix(rotation).as_quat()
        t = -rotation @ centre
        lines += [f"{k + 1} {w} {x} {y} {z} {t[0]} {t[1]} {t[2]} 1 orbit_{k:02d}.jpg", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    points = np.random.default_rng(0).normal(scale=0.5, size=(20, 3))
    (folder / "points3D.txt").write_text("".join(f"{i + 1} {p[0]} {p[1]} {p[2]} 128 128 128 0.5\n"
                                                 for i, p in enumerate(points)))


def rotation_angle(a, b) -> float:
    """Angle in degrees of the rotation between two 3x3 rotation matrices."""
    cos = (np.trace(np.asarray(a).T @ np.asarray(b)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))))


def test_camera_path_turns_the_short_way(empty_blend, tmp_path):
    # Through a full orbit, q and -q alternate as Blender decomposes the matrices; keys must
    # keep one sign, or the interpolation between two poses 30 degrees apart spins around.
    bpy = empty_blend
    write_orbit_model(tmp_path / "orbit", count=12)
    collection = import_with_operator(bpy, tmp_path / "orbit", import_photos=False, animate=True)
    (path,) = [o for o in collection.all_objects if o.get("uw_role") == "camera_path"]
    assert path.rotation_mode == "QUATERNION"
    cameras = cameras_of(collection)
    assert [c["colmap_image_name"] for c in cameras] == [f"orbit_{k:02d}.jpg" for k in range(12)]
    scene = bpy.context.scene
    for frame, cam in enumerate(cameras, start=1):  # on the keys: exactly the cameras
        scene.frame_set(frame)
        np.testing.assert_allclose(np.array(path.matrix_world), np.array(cam.matrix_world), atol=1e-5)
    quaternions = []
    for frame in range(1, len(cameras)):
        scene.frame_set(frame, subframe=0.5)  # half-way: between the two poses
        middle = np.array(path.matrix_world)[:3, :3]
        before, after = (np.array(c.matrix_world)[:3, :3] for c in cameras[frame - 1:frame + 1])
        step = rotation_angle(before, after)
        assert step == pytest.approx(30.0, abs=0.5)
        assert rotation_angle(before, middle) + rotation_angle(middle, after) < step + 1.0, frame
        quaternions.append(np.array(path.rotation_quaternion))
    quaternions = np.array(quaternions)
    assert (np.einsum("ij,ij->i", quaternions[1:], quaternions[:-1]) > 0).all()


def test_import_operator_undistorts_when_asked(empty_blend, tmp_path):
    """The panel's Undistort: pycolmap undistorts beside the model; the cameras are then
    the full (pinhole) camera, and without it the pinhole part is imported with a warning."""
    bpy = empty_blend
    synthetic_workspace(tmp_path / "dive", "OPENCV", (330.0, 318.0, 203.0, 147.0, -0.1, 0.03, 0.002, -0.001))
    assert bpy.ops.uw.import_colmap(directory=str(tmp_path / "dive"), undistort=True) == {"FINISHED"}
    undistorted = tmp_path / "dive_undistorted"
    reconstruction = pycolmap.Reconstruction(str(undistorted / "sparse"))
    assert {c.model.name for c in reconstruction.cameras.values()} == {"PINHOLE"}
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()])
    worst, compared = max_projection_difference(bpy, collection, reconstruction, xyz)
    assert compared > 1000 and worst < 0.1
    for obj in cameras_of(collection):
        assert obj.data.background_images[0].image.filepath == str(undistorted / "images" / obj["colmap_image_name"])


def test_undistort_never_writes_over_the_photos_or_the_model(empty_blend, tmp_path):
    """COLMAP's undistorter writes images/ with the photos' names: into the workspace itself it
    would replace the originals. Refused by name; an earlier undistortion folder is reused."""
    synthetic_workspace(tmp_path / "dive", "OPENCV", (330.0, 318.0, 203.0, 147.0, -0.1, 0.03, 0.002, -0.001))
    files = sorted(p for p in (tmp_path / "dive").rglob("*") if p.is_file())
    before = {p: p.read_bytes() for p in files}
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "diary.txt").write_text("mine")
    for target, reason in ((tmp_path / "dive", "overlaps the photos"),
                           (tmp_path / "dive" / "images" / "sub", "overlaps the photos"),
                           (tmp_path / "notes", "not empty")):
        with pytest.raises(import_model.ModelImportError, match=reason) as error:
            import_model.load(import_model.ImportOptions(str(tmp_path / "dive"), undistort_dir=str(target)))
        assert str(target) in str(error.value)
    assert sorted(p for p in (tmp_path / "dive").rglob("*") if p.is_file()) == files
    assert all(p.read_bytes() == data for p, data in before.items())
    for _ in range(2):  # a new folder, then the same one again
        plan = import_model.load(import_model.ImportOptions(str(tmp_path / "dive"),
                                                            undistort_dir=str(tmp_path / "undistorted")))
        assert any("undistorted with pycolmap" in w for w in plan.warnings)
