"""Issue 4 (import): the numpy COLMAP and PLY readers, checked against pycolmap and Blender."""

import shutil
import struct

import numpy as np
import pytest

from uw_addon import deps, import_model
from uw_addon.io import colmap, ply
from uw_addon.io.workspace import safe_photo_path

pycolmap = deps.pycolmap()

SCEAUX = "sbcv_colmap_examples_sceaux"
REAL_MODELS = [
    "statue_of_liberty_colmap/sparse/0",
    f"{SCEAUX}/colmap_example_model_bin",
    f"{SCEAUX}/colmap_example_model_txt",
    f"{SCEAUX}/colmap_example_model_not_shared_txt",
    f"{SCEAUX}/colmap_example_model_txt_missing_cams_and_subfolders",
    "batmobile_colmap312_rigs_frames/sparse/0",
    "marychrisgo_colmap_dense_poisson/dense/0/sparse",
]


def synthetic(num_rigs=2, cameras_per_rig=2, frames=3, points=200, model_id=None):
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig = num_rigs, cameras_per_rig
    options.num_frames_per_rig, options.num_points3D = frames, points
    if model_id is not None:
        options.camera_model_id = model_id
        params = pycolmap.Camera.create_from_model_id(1, model_id, 1000.0, 1024, 768).params
        params[len(params) // 2:] += 1e-3 * np.arange(1, len(params) - len(params) // 2 + 1)
        options.camera_params = params
    return pycolmap.synthesize_dataset(options)


@pytest.fixture(scope="module")
def rig_model(tmp_path_factory):
    """A COLMAP >= 3.12 model with 2-camera rigs (non-identity sensor_from_rig), bin and txt."""
    rec = synthetic()
    root = tmp_path_factory.mktemp("rig_model")
    (root / "bin").mkdir()
    (root / "txt").mkdir()
    rec.write_binary(str(root / "bin"))
    rec.write_text(str(root / "txt"))
    return rec, root


def assert_same_as_pycolmap(model, rec):
    assert set(model.images) == set(rec.images)
    assert set(model.cameras) == set(rec.cameras)
    for image_id, image in model.images.items():
        truth = rec.images[image_id]
        assert image.name == truth.name and image.camera_id == truth.camera_id
        matrix = truth.cam_from_world().matrix()
        np.testing.assert_allclose(image.rotation, matrix[:, :3], atol=2e-6)
        np.testing.assert_allclose(image.tvec, matrix[:, 3], atol=2e-6 * max(1, np.abs(matrix[:, 3]).max()))
        assert image.num_points2D == truth.num_points2D()
    for camera_id, camera in model.cameras.items():
        truth = rec.cameras[camera_id]
        assert camera.model == truth.model.name
        assert (camera.width, camera.height) == (truth.width, truth.height)
        np.testing.assert_array_equal(camera.params, truth.params)
    assert len(model.points) == rec.num_points3D()
    ids = model.points.ids
    truth_xyz = np.array([rec.points3D[int(i)].xyz for i in ids])
    np.testing.assert_allclose(model.points.xyz, truth_xyz, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(model.points.rgb, [rec.points3D[int(i)].color for i in ids])
    np.testing.assert_allclose(model.points.error, [rec.points3D[int(i)].error for i in ids], rtol=1e-12)
    np.testing.assert_array_equal(model.points.track_length, [rec.points3D[int(i)].track.length() for i in ids])


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_rig_model_matches_pycolmap(rig_model, fmt):
    rec, root = rig_model
    model = colmap.read_model(root / fmt)
    assert model.format == fmt and len(model.rigs) == 2 and len(model.frames) == 6
    # Non-reference sensors carry a real sensor_from_rig: poses come through frames.
    assert any(pose is not None for rig in model.rigs.values() for pose in rig.sensors.values())
    assert_same_as_pycolmap(model, rec)
    assert model.warnings == []


@pytest.mark.parametrize("model_id", range(17))
def test_every_camera_model_reads_like_pycolmap(tmp_path, model_id):
    rec = synthetic(num_rigs=1, cameras_per_rig=1, frames=2, points=20, model_id=pycolmap.CameraModelId(model_id))
    rec.write_binary(str(tmp_path))
    model = colmap.read_model(tmp_path)
    (camera,) = model.cameras.values()
    truth = next(iter(rec.cameras.values()))
    assert camera.model == truth.model.name
    assert len(camera.params) == len(truth.params)
    focal_idx, pp_idx = truth.focal_length_idxs(), truth.principal_point_idxs()
    assert camera.focal == (truth.params[focal_idx[0]], truth.params[focal_idx[-1]])
    assert camera.principal_point == tuple(truth.params[pp_idx])


def test_real_models_match_pycolmap(datasets):
    for relative in REAL_MODELS:
        path = datasets / relative
        assert_same_as_pycolmap(colmap.read_model(path), pycolmap.Reconstruction(str(path)))


def test_stored_image_pose_is_cross_checked_against_frames(tmp_path, rig_model):
    # COLMAP takes poses from frames.bin; a contradicting images.txt pose is reported, not used.
    rec, root = rig_model
    shutil.copytree(root / "txt", tmp_path / "m")
    lines = (tmp_path / "m" / "images.txt").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    fields = lines[first].split(" ")
    fields[5] = str(float(fields[5]) + 1.0)  # TX
    lines[first] = " ".join(fields)
    (tmp_path / "m" / "images.txt").write_text("\n".join(lines) + "\n")
    model = colmap.read_model(tmp_path / "m")
    assert_same_as_pycolmap(model, pycolmap.Reconstruction(str(tmp_path / "m")))
    assert any("differs from frames.txt" in w for w in model.warnings)


# ----------------------------------------------------------------------------- bad input

@pytest.fixture
def bin_model(tmp_path, rig_model):
    shutil.copytree(rig_model[1] / "bin", tmp_path / "bin")
    return tmp_path / "bin"


@pytest.fixture
def txt_model(tmp_path, rig_model):
    shutil.copytree(rig_model[1] / "txt", tmp_path / "txt")
    return tmp_path / "txt"


def read_error(folder) -> str:
    with pytest.raises(colmap.ModelError) as info:
        colmap.read_model(folder)
    return str(info.value)


@pytest.mark.parametrize("name", ["images.bin", "points3D.bin", "cameras.bin", "frames.bin", "rigs.bin"])
def test_truncated_binary_files_are_named(bin_model, name):
    path = bin_model / name
    data = path.read_bytes()
    for cut in (len(data) - 3, len(data) // 2, 5):
        path.write_bytes(data[:cut])
        message = read_error(bin_model)
        assert str(path) in message and ("truncated" in message or "only" in message), message


def test_trailing_bytes_are_refused(bin_model):
    path = bin_model / "points3D.bin"
    path.write_bytes(path.read_bytes() + b"\0" * 10)
    assert "10 unexpected bytes" in read_error(bin_model)


def test_malformed_text_line_names_file_and_line(txt_model):
    path = txt_model / "points3D.txt"
    lines = path.read_text().splitlines()
    bad = next(i for i, line in enumerate(lines) if line and not line.startswith("#")) + 2
    lines[bad - 1] = "12 0.5 oops 0.1 10 20 30 0.5 1 2"
    path.write_text("\n".join(lines) + "\n")
    message = read_error(txt_model)
    assert f"{path}: line {bad}:" in message and "oops" in message


def test_odd_points2d_line(txt_model):
    path = txt_model / "images.txt"
    lines = path.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    lines[first + 1] = lines[first + 1] + " 1.5"
    path.write_text("\n".join(lines) + "\n")
    assert f"{path}: line {first + 2}: POINTS2D" in read_error(txt_model)


def test_unknown_camera_model(txt_model, bin_model):
    path = txt_model / "cameras.txt"
    text = path.read_text()
    for name in ("SIMPLE_RADIAL", "PINHOLE"):
        text = text.replace(f" {name} ", " WEIRD_LENS ")
    path.write_text(text)
    message = read_error(txt_model)
    assert str(path) in message and "unknown camera model 'WEIRD_LENS'" in message
    # binary: the model id at byte 12 (after the count and the camera id)
    path = bin_model / "cameras.bin"
    data = bytearray(path.read_bytes())
    data[12:16] = struct.pack("<i", 99)
    path.write_bytes(bytes(data))
    message = read_error(bin_model)
    assert str(path) in message and "unknown camera model 99" in message


def test_wrong_parameter_count(txt_model):
    path = txt_model / "cameras.txt"
    lines = [line + " 0.5" if line and not line.startswith("#") else line
             for line in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")
    assert "parameters" in read_error(txt_model)


def test_missing_files(bin_model):
    (bin_model / "points3D.bin").unlink()
    message = read_error(bin_model)
    assert "points3D.bin missing" in message and str(bin_model) in message
    (bin_model / "frames.bin").unlink()
    (bin_model / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    message = read_error(bin_model)
    assert "rigs.bin" in message and "frames.bin is missing" in message


def test_empty_model(tmp_path):
    for name in ("cameras", "images", "points3D"):
        (tmp_path / f"{name}.txt").write_text("# nothing\n")
    message = read_error(tmp_path)
    assert str(tmp_path / "images.txt") in message and "no registered images" in message


def test_image_with_unknown_camera(txt_model):
    path = txt_model / "cameras.txt"
    lines = path.read_text().splitlines()
    data_lines = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    del lines[data_lines[0]]
    path.write_text("\n".join(lines) + "\n")
    assert "which cameras.txt does not have" in read_error(txt_model)


def test_image_names_cannot_leave_the_folder(tmp_path):
    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    assert safe_photo_path(images, "sub/a.jpg") == images / "sub" / "a.jpg"
    for name in ("../a.jpg", "sub/../../a.jpg", "/etc/passwd", "..\\a.jpg", "C:/x.jpg", ".."):
        with pytest.raises(ValueError):
            safe_photo_path(images, name)
    # The name is judged, not a link's target: a linked folder inside is the user's own.
    (images / "out").symlink_to(tmp_path)
    assert safe_photo_path(images, "out/a.jpg") == images / "out" / "a.jpg"


# ----------------------------------------------------------------------------- PLY

def test_ply_matches_blenders_own_importer(datasets, empty_blend):
    bpy = empty_blend
    for path in (datasets / "marychrisgo_colmap_dense_poisson/dense/0/meshed-poisson.ply",
                 datasets / SCEAUX / "Example.ply"):
        ours = ply.read_ply(path)
        bpy.ops.wm.ply_import(filepath=str(path))
        mesh = bpy.context.selected_objects[0].data
        co = np.empty(len(mesh.vertices) * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        np.testing.assert_array_equal(co.reshape(-1, 3), ours.vertices.astype(np.float32))
        colors = np.empty(len(mesh.vertices) * 4, np.float32)
        mesh.color_attributes["Col"].data.foreach_get("color_srgb", colors)
        assert np.abs(colors.reshape(-1, 4)[:, :3] * 255 - ours.colors).max() < 0.5
        if ours.faces is not None:
            loops = np.empty(len(mesh.loops), np.int32)
            mesh.loops.foreach_get("vertex_index", loops)
            np.testing.assert_array_equal(loops.reshape(-1, 3), ours.faces)
        for name, values in ours.attributes.items():  # Poisson's "value" density
            theirs = np.empty(len(mesh.vertices), np.float32)
            mesh.attributes[name].data.foreach_get("value", theirs)
            np.testing.assert_array_equal(theirs, values)


def test_ply_ascii_binary_and_mixed_faces(tmp_path):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], np.float32)
    head = ("ply\nformat {fmt} 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "property float value\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n")
    colors = np.arange(15, dtype=np.uint8).reshape(5, 3)
    value = np.linspace(9.5, 10.5, 5, dtype=np.float32)
    ascii_body = "".join(f"{x} {y} {z} {r} {g} {b} {v}\n" for (x, y, z), (r, g, b), v
                         in zip(vertices, colors, value)) + "4 0 1 2 3\n3 1 4 2\n"
    (tmp_path / "a.ply").write_text(head.format(fmt="ascii") + ascii_body)
    record = np.dtype([("p", "<f4", 3), ("c", "u1", 3), ("v", "<f4")])
    table = np.empty(5, record)
    table["p"], table["c"], table["v"] = vertices, colors, value
    faces = b"\x04" + struct.pack("<4i", 0, 1, 2, 3) + b"\x03" + struct.pack("<3i", 1, 4, 2)
    (tmp_path / "b.ply").write_bytes(head.format(fmt="binary_little_endian").encode() + table.tobytes() + faces)
    for name in ("a.ply", "b.ply"):
        mesh = ply.read_ply(tmp_path / name)
        np.testing.assert_array_equal(mesh.vertices, vertices)
        np.testing.assert_array_equal(mesh.colors, colors)
        np.testing.assert_array_equal(mesh.attributes["value"], value)
        assert [f.tolist() for f in mesh.face_lists] == [[0, 1, 2, 3], [1, 4, 2]]
    (tmp_path / "c.ply").write_bytes(head.format(fmt="binary_little_endian").encode() + table.tobytes()[:40])
    with pytest.raises(ply.PlyError, match="c.ply: truncated"):
        ply.read_ply(tmp_path / "c.ply")


# ----------------------------------------------------------------------------- rotations

# 180 degrees about x, y, z and skew axes: w is 0 there, and the old copysign method
# took the signs of x, y, z from differences that are ~0 (a random sign each).
HALF_TURN_AXES = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3], [-0.3, 0.2, -0.9]]


def assert_quaternions_match_scipy(rotations):
    for reference in rotations:
        x, y, z, w = reference.as_quat()  # scipy is xyzw; ours is COLMAP's wxyz
        expected = np.array([w, x, y, z])
        q = colmap.matrix_to_quaternion(reference.as_matrix())
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        # q and -q are the same rotation: compare up to that sign.
        assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-9, (reference.as_rotvec(), q)
        np.testing.assert_allclose(colmap.quaternion_to_matrix(q), reference.as_matrix(), atol=1e-9)


def half_turn(axis) -> np.ndarray:
    """The textbook 180-degree rotation 2nn^T - I: exactly symmetric, so the old method's
    differences r21 - r12 ... are exactly 0 and say nothing about the signs."""
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    return 2 * np.outer(n, n) - np.eye(3)


@pytest.mark.parametrize("axis", HALF_TURN_AXES, ids=str)
def test_half_turn_quaternion(axis):
    from scipy.spatial.transform import Rotation
    n = np.asarray(axis, float) / np.linalg.norm(axis)
    q = colmap.matrix_to_quaternion(half_turn(n))
    # The truth: (0, n) or (0, -n).
    assert abs(q[0]) < 1e-12 and min(np.abs(q[1:] - n).max(), np.abs(q[1:] + n).max()) < 1e-12, q
    np.testing.assert_allclose(colmap.quaternion_to_matrix(q), half_turn(n), atol=1e-12)
    # scipy's half turn, and a hair either side of it (where the largest component changes).
    assert_quaternions_match_scipy(Rotation.from_rotvec(n * angle)
                                   for angle in (np.pi, np.pi - 1e-7, np.pi + 1e-7))


def test_random_quaternions_match_scipy():
    from scipy.spatial.transform import Rotation
    assert_quaternions_match_scipy(Rotation.random(2000, random_state=7))


def test_half_turn_rig_sensor_composes_like_pycolmap(tmp_path):
    # sensor_from_rig chosen so that one image's composed cam_from_world is a half turn about
    # a skew axis: the pose read through frames.txt must equal pycolmap's own composition.
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 2, 3
    options.num_points3D = 50
    rec = pycolmap.synthesize_dataset(options)
    (rig,) = rec.rigs.values()
    (sensor, pose), = rig.non_ref_sensors.items()
    frame = next(iter(rec.frames.values()))
    rig_from_world = frame.rig_from_world.rotation.matrix()
    from scipy.spatial.transform import Rotation
    wanted = half_turn([1.0, -2.0, 3.0]) @ rig_from_world.T
    quat = Rotation.from_matrix(wanted).as_quat()  # xyzw, as Rotation3d takes it
    rig.set_sensor_from_rig(sensor, pycolmap.Rigid3d(pycolmap.Rotation3d(quat), pose.translation))
    rec.write_text(str(tmp_path))
    model = colmap.read_model(tmp_path)
    assert_same_as_pycolmap(model, pycolmap.Reconstruction(str(tmp_path)))
    assert model.warnings == []  # images.txt (written by COLMAP) agrees with the composition


def test_continuous_quaternions_keep_one_side():
    # A slow turn through 720 degrees: (cos a/2, sin a/2 n) is continuous by construction;
    # the keys come with random signs, as matrix decompositions give them.
    angle = np.linspace(0, 4 * np.pi, 50)
    truth = np.c_[np.cos(angle / 2), np.sin(angle / 2)[:, None] * [0.0, 0.6, 0.8]]
    signs = np.random.default_rng(3).choice([-1.0, 1.0], len(truth))
    fixed = import_model.continuous_quaternions(truth * signs[:, None])
    assert (np.einsum("ij,ij->i", fixed[1:], fixed[:-1]) > 0).all()
    np.testing.assert_allclose(fixed * signs[0], truth, atol=1e-12)  # the truth, up to one sign


# Faces that carry more than their vertex indices, as some tools write them.
FACE_EXTRAS_HEADER = ("ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
                      "property float z\nelement face {nf}\nproperty int flags\n"
                      "property list uchar int vertex_indices\nproperty uchar red\nproperty uchar green\n"
                      "property uchar blue\nproperty list uchar float texcoord\nend_header\n")


def write_faces_with_extras(path, fmt, vertices, faces, flags, colors, texcoords):
    """A handmade PLY writer (numpy structured records), independent of the reader."""
    header = FACE_EXTRAS_HEADER.format(fmt=fmt, nv=len(vertices), nf=len(faces)).encode()
    if fmt == "ascii":
        body = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in vertices.tolist())
        for face, flag, color, uv in zip(faces, flags, colors, texcoords):
            body += " ".join(map(str, [flag, len(face), *face, *color, len(uv), *np.asarray(uv).tolist()])) + "\n"
        path.write_bytes(header + body.encode())
        return
    order = "<" if fmt == "binary_little_endian" else ">"
    chunks = [vertices.astype(order + "f4").tobytes()]
    for face, flag, color, uv in zip(faces, flags, colors, texcoords):
        record = np.dtype([("flags", order + "i4"), ("n", "u1"), ("v", order + "i4", (len(face),)),
                           ("rgb", "u1", (3,)), ("m", "u1"), ("uv", order + "f4", (len(uv),))])
        row = np.zeros(1, record)
        row["flags"], row["n"], row["v"], row["rgb"], row["m"], row["uv"] = flag, len(face), face, color, len(uv), uv
        chunks.append(row.tobytes())
    path.write_bytes(header + b"".join(chunks))


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("sizes", ["triangles", "mixed"])
def test_ply_faces_with_extra_properties(tmp_path, fmt, sizes):
    rng = np.random.default_rng(5)
    vertices = rng.normal(size=(30, 3)).astype(np.float32)
    corner_counts = [3] * 40 if sizes == "triangles" else [3, 4, 5, 3] * 10
    faces = [rng.choice(30, k, replace=False) for k in corner_counts]
    flags = rng.integers(-1000, 1000, len(faces))
    colors = rng.integers(0, 256, (len(faces), 3))
    texcoords = [rng.random(2 * k).astype(np.float32) for k in corner_counts]
    path = tmp_path / "extras.ply"
    write_faces_with_extras(path, fmt, vertices, faces, flags, colors, texcoords)
    mesh = ply.read_ply(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)
    if sizes == "triangles":
        assert mesh.face_lists is None
        np.testing.assert_array_equal(mesh.faces, np.array(faces))
    else:
        assert mesh.faces is None
        assert [f.tolist() for f in mesh.face_lists] == [f.tolist() for f in faces]
    np.testing.assert_array_equal(mesh.face_attributes["flags"], flags)
    for k, name in enumerate(("red", "green", "blue")):
        np.testing.assert_array_equal(mesh.face_attributes[name], colors[:, k])
    got = mesh.face_attributes["texcoord"]
    assert len(got) == len(texcoords)
    for a, b in zip(got, texcoords):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_faces_with_extras_as_blender_reads_them(tmp_path, empty_blend, fmt):
    # Blender's own PLY importer is the independent reader of the same handmade file.
    bpy = empty_blend
    rng = np.random.default_rng(6)
    vertices = rng.normal(size=(50, 3)).astype(np.float32)
    faces = [np.array([i, (i + 1) % 50, (i + 7) % 50]) for i in range(50)]  # distinct (Blender merges twins)
    path = tmp_path / "extras.ply"
    write_faces_with_extras(path, fmt, vertices, faces, rng.integers(0, 9, 50), rng.integers(0, 256, (50, 3)),
                            [rng.random(6).astype(np.float32) for _ in faces])
    ours = ply.read_ply(path)
    bpy.ops.wm.ply_import(filepath=str(path))
    theirs = bpy.context.selected_objects[0].data
    assert len(theirs.polygons) == len(ours.faces) == 50
    corners = np.empty(len(theirs.loops), np.int32)
    theirs.loops.foreach_get("vertex_index", corners)
    co = np.empty(len(theirs.vertices) * 3, np.float32)
    theirs.vertices.foreach_get("co", co)
    # Blender may merge or reorder vertices: compare the faces' corner positions.
    np.testing.assert_array_equal(co.reshape(-1, 3)[corners].reshape(-1, 3, 3), ours.vertices[ours.faces])


@pytest.mark.parametrize("ascii_format", [False, True])
def test_ply_written_by_blenders_exporter(tmp_path, empty_blend, ascii_format):
    bpy = empty_blend
    from uw_addon.blender.mesh import mesh_from_arrays
    rng = np.random.default_rng(8)
    vertices = rng.normal(size=(80, 3))
    triangles = np.array([rng.choice(80, 3, replace=False) for _ in range(100)])
    obj = bpy.data.objects.new("exported", mesh_from_arrays("exported", vertices, triangles))
    bpy.context.scene.collection.objects.link(obj)
    obj.select_set(True)
    path = tmp_path / "blender.ply"
    bpy.ops.wm.ply_export(filepath=str(path), ascii_format=ascii_format, export_selected_objects=True,
                          export_uv=False, export_normals=False, export_colors="NONE")
    mesh = ply.read_ply(path)
    corners = np.empty(len(obj.data.loops), np.int32)
    obj.data.loops.foreach_get("vertex_index", corners)
    np.testing.assert_allclose(mesh.vertices[mesh.faces], vertices[corners.reshape(-1, 3)], atol=1e-6)


def test_ply_bad_faces_with_extras_are_named(tmp_path):
    vertices = np.zeros((4, 3), np.float32)
    faces = [np.array([0, 1, 2]), np.array([1, 2, 3])]
    args = (vertices, faces, [1, 2], [[1, 2, 3], [4, 5, 6]], [np.zeros(6, np.float32)] * 2)
    binary = tmp_path / "cut.ply"
    write_faces_with_extras(binary, "binary_little_endian", *args)
    binary.write_bytes(binary.read_bytes()[:-5])
    with pytest.raises(ply.PlyError, match="cut.ply: truncated at 'face' 1"):
        ply.read_ply(binary)
    text = tmp_path / "short.ply"
    write_faces_with_extras(text, "ascii", *args)
    lines = text.read_text().splitlines()
    lines[-1] = " ".join(lines[-1].split()[:-2])  # the last face lost two texture coordinates
    text.write_text("\n".join(lines) + "\n")
    with pytest.raises(ply.PlyError, match="short.ply: 'face' 1 .* does not match its properties"):
        ply.read_ply(text)
    lines[-1] = lines[-1].replace(" 3 ", " x ", 1)
    text.write_text("\n".join(lines) + "\n")
    with pytest.raises(ply.PlyError, match="short.ply: 'face' 1"):
        ply.read_ply(text)
