"""The CPU stereo on an analytic textured scene with exact depth, and run_dense's
behaviour: bad input, a photo without neighbours, cancel, resume."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests.synthetic.ball_scene import BALL_C, BALL_R, F, H, W, make_scene, render
from tests.synthetic.dense_workspace import look_at
from uw_addon.dense import maps, stereo
from uw_addon.dense.stage import DenseError, DenseOptions, run_dense
from uw_addon.io.files import is_partial
from uw_addon.progress import Cancelled, Progress

# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scene_template(tmp_path_factory):
    dense = tmp_path_factory.mktemp("scene") / "dense"
    K, poses, names = make_scene(dense)
    return dense, K, poses, names


@pytest.fixture
def scene(scene_template, tmp_path):
    import shutil
    dense, K, poses, names = scene_template
    copy = tmp_path / "dense"
    shutil.copytree(dense, copy)
    return copy, K, poses, names


def map_error(dense, K, poses, names, kind="geometric"):
    """Per view (relative depth errors on the ball where the map has a value, ball fill)."""
    out = []
    for name, (R, t) in zip(names, poses):
        depth = maps.read_map(maps.map_paths(dense, name, kind)[0])
        mh, mw = depth.shape
        Ks = stereo.scaled_K(K, W, H, mw, mh)
        _img, truth, ball = render(Ks, R, t, mw, mh)
        have = depth > 0
        out.append((np.abs(depth - truth)[have & ball] / truth[have & ball], have[ball].mean()))
    return out


def leftovers(dense):
    return [p for p in (dense / "stereo").rglob("*") if is_partial(p)] + \
        [p for p in dense.iterdir() if is_partial(p)]


# ---------------------------------------------------------------- stereo quality

def test_medium_depth_error_and_fill(scene):
    dense, K, poses, names = scene
    result = run_dense(dense, DenseOptions(quality="medium", jobs=2))
    assert result.method == "cpu" and result.depth_maps == len(names) and result.skipped == []
    per_view = map_error(dense, K, poses, names)
    errors = np.concatenate([e for e, _fill in per_view])
    assert np.median(errors) <= 0.01, np.median(errors)
    # Views with neighbours on both sides: the end views see parts of the ball only one
    # neighbour confirms, and the geometric check asks for two.
    inner_fill = np.mean([fill for _e, fill in per_view[1:-1]])
    assert inner_fill >= 0.8, [fill for _e, fill in per_view]
    # The raw maps are denser than the checked ones and still accurate.
    raw = map_error(dense, K, poses, names, "photometric")
    assert np.mean([f for _e, f in raw]) >= 0.85
    assert np.median(np.concatenate([e for e, _f in raw])) <= 0.01
    # Fusion: thousands of points, on the ball or the ground.
    assert result.fused_points > 3000 and Path(result.fused_ply).is_file()
    pycolmap_points = _read_ply_xyz(Path(result.fused_ply))
    assert len(pycolmap_points) == result.fused_points
    off = np.minimum(np.abs(np.linalg.norm(pycolmap_points - BALL_C, axis=1) - BALL_R),
                     np.abs(pycolmap_points[:, 2]))
    assert np.median(off) < 0.005 and np.mean(off < 0.02) > 0.95, (np.median(off), np.mean(off < 0.02))
    # The workspace is one COLMAP accepts: configs name the photos.
    cfg = (dense / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert cfg[0::2] == names and all(line for line in cfg[1::2])
    assert (dense / "stereo" / "fusion.cfg").read_text().split() == names
    assert json.loads(json.dumps(result.as_dict()))["depth_maps"] == len(names)
    assert leftovers(dense) == []


def _read_ply_xyz(path):
    from uw_addon import deps
    pycolmap = deps.pycolmap()
    rec = pycolmap.Reconstruction()
    rec.import_PLY(str(path))
    return np.array([p.xyz for p in rec.points3D.values()])


# ---------------------------------------------------------------- stage behaviour

def test_missing_images_is_a_clear_error(tmp_path):
    (tmp_path / "dense" / "sparse").mkdir(parents=True)
    with pytest.raises(DenseError) as info:
        run_dense(tmp_path / "dense")
    message = str(info.value)
    assert str(tmp_path / "dense") in message and "images/" in message and "reconstruct" in message


def test_photo_without_neighbours_is_skipped_by_name(tmp_path):
    dense = tmp_path / "dense"
    angles = np.radians([-20.0, 0.0, 20.0])
    poses = [look_at((3.2 * np.cos(a), 3.2 * np.sin(a), 2.0), (0, 0, 0.4)) for a in angles]
    poses.append(look_at((3.2, 0.0, 2.0), (3.2, 0.0, 10.0), up=(1.0, 0.0, 0.0)))  # looks at the sky
    _K, _poses, names = make_scene(dense, poses=poses)
    result = run_dense(dense, DenseOptions(quality="low", jobs=1))
    assert [s["image"] for s in result.skipped] == [names[3]], result.skipped
    assert "sparse points" in result.skipped[0]["reason"]
    assert result.depth_maps == 3 and result.fused_points > 0
    assert not maps.map_paths(dense, names[3], "photometric")[0].exists()
    assert (dense / "stereo" / "fusion.cfg").read_text().split() == names[:3]


def test_cancel_leaves_whole_maps_and_rerun_reuses_them(scene):
    dense, _K, _poses, names = scene
    asked = []

    def on_update(fraction, message):
        if message.startswith("depth map 2/") and not asked:
            asked.append(time.monotonic())
            progress.cancel()

    progress = Progress(on_update)
    started = time.monotonic()
    with pytest.raises(Cancelled):
        run_dense(dense, DenseOptions(quality="medium", jobs=2), progress)
    # Stopped once the maps under way are written: no longer than the first maps took.
    to_cancel, stopped = asked[0] - started, time.monotonic() - asked[0]
    assert stopped < to_cancel + 1.0, (stopped, to_cancel)
    assert leftovers(dense) == []
    raw = [n for n in names if maps.map_paths(dense, n, "photometric")[0].exists()]
    assert 1 <= len(raw) < len(names), raw
    for n in raw:  # every map there is whole, depth and normals alike
        for p in maps.map_paths(dense, n, "photometric"):
            maps.read_map(p)
    assert not (dense / "fused.ply").exists()

    again = run_dense(dense, DenseOptions(quality="medium", jobs=2))
    assert again.reused == len(raw) and again.depth_maps == len(names)
    stamps = {p: p.stat().st_mtime_ns for p in (dense / "stereo").rglob("*.bin")}
    third = run_dense(dense, DenseOptions(quality="medium", jobs=1))
    assert third.reused == len(names)
    assert {p: p.stat().st_mtime_ns for p in (dense / "stereo").rglob("*.bin")} == stamps
    # A changed photo invalidates its own maps and those of the photos using it as a source.
    photo = dense / "images" / names[0]
    photo.write_bytes(photo.read_bytes())
    users = sum(names[0] in line for line in (dense / "stereo" / "patch-match.cfg").read_text().splitlines()[1::2])
    fourth = run_dense(dense, DenseOptions(quality="medium", jobs=1, fuse=False))
    assert fourth.reused == len(names) - 1 - users
    # Other options are other maps.
    fifth = run_dense(dense, DenseOptions(quality="low", jobs=1, fuse=False))
    assert fifth.reused == 0


def test_corrupt_maps_are_remade_and_counted_not_reused(scene):
    """A map cut short, or rewritten with noise of the right size, is made again; the fused points
    are those of the first run (on an old record they were fused from the corrupt maps)."""
    dense, _K, _poses, names = scene
    first = run_dense(dense, DenseOptions(quality="low", jobs=1))
    cut = maps.map_paths(dense, names[1], "geometric")[0]
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 4])
    noisy = maps.map_paths(dense, names[2], "photometric")[0]
    header = noisy.read_bytes()[:noisy.read_bytes().index(b"&", noisy.read_bytes().index(b"&",
                                                                  noisy.read_bytes().index(b"&") + 1) + 1) + 1]
    noise = np.random.default_rng(1).random((noisy.stat().st_size - len(header)) // 4, dtype=np.float32)
    noisy.write_bytes(header + noise.tobytes())
    again = run_dense(dense, DenseOptions(quality="low", jobs=1))
    assert again.remade == 2, again
    assert again.reused == len(names) - 1  # the photometric maps but the noisy one
    assert maps.is_whole(cut) and not np.allclose(maps.read_map(noisy)[:2, :2], noise[:4].reshape(2, 2))
    assert abs(again.fused_points - first.fused_points) <= 0.01 * first.fused_points, (again, first)


def test_too_little_disk_is_said_before_any_map_is_written(scene, monkeypatch):
    """The maps' size is estimated from the photos and the preset; a disk with less free room
    is refused with both figures, before a single map exists."""
    import shutil
    from collections import namedtuple

    from uw_addon.dense import stage
    dense, _K, _poses, _names = scene
    real = shutil.disk_usage
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(stage.shutil, "disk_usage", lambda path: usage(real(path).total, real(path).total, 1000))
    with pytest.raises(DenseError, match=r"the depth maps need about [0-9.]+ GB and only 0\.00 GB is free"):
        run_dense(dense, DenseOptions(quality="low", jobs=1))
    assert not any((dense / "stereo").rglob("*.bin"))


def test_photos_that_frame_the_same_surface_are_sources_without_shared_matches():
    """Two photos of neighbouring survey strips that matching never paired (no sparse point in
    common) still see the same seabed: each one's points lie inside the other's frame, so each
    is the other's source; a photo of elsewhere is not."""
    from uw_addon.dense.neighbours import View, _choose_sources
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(0)
    seabed = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]
    elsewhere = seabed + [30.0, 0.0, 0.0]
    xyz = np.r_[seabed, elsewhere]
    views = {}
    for name, centre in (("a", (-0.3, 0.0, 3.0)), ("b", (0.3, 0.0, 3.0)), ("c", (30.0, 0.0, 3.0))):
        R, t = look_at(centre, np.array(centre) * [1, 1, 0], up=(0.0, 1.0, 0.0))
        views[name] = View(0, name, W, H, K, R, t, depth_range=(1.0, 5.0))
    # a matched the odd points of the seabed, b the even ones: no track in common.
    rows = {"a": np.arange(1, 400, 2), "b": np.arange(0, 400, 2), "c": np.arange(400, 800)}
    _choose_sources(views, rows, xyz, max_neighbours=4, min_angle_deg=3.0, max_angle_deg=45.0, min_shared=10)
    assert views["a"].sources == ["b"] and views["b"].sources == ["a"]
    assert views["c"].sources == [] and "no neighbour" in views["c"].reason


def test_ground_plane_of_a_seabed_with_an_object_on_it():
    """The plane the sparse points lie nearest (camera frame): its normal and range of n.X;
    a cloud that fits no plane (a ball alone) has none."""
    from uw_addon.dense.neighbours import _ground_plane
    rng = np.random.default_rng(0)
    R, t = look_at((3.0, 0.0, 1.2), (0.0, 0.0, 0.0))
    seabed = np.c_[rng.uniform(-2, 2, (400, 2)), rng.normal(0, 0.01, 400)]
    directions = rng.normal(size=(40, 3))
    ball = BALL_C + BALL_R * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    camera_frame = np.r_[seabed, ball] @ R.T + t
    normal, d_near, d_far = _ground_plane(camera_frame, (2.0, 98.0), 0.25)
    true_normal = R @ np.array([0.0, 0.0, -1.0])  # world up, seen from above: away from the camera
    assert np.degrees(np.arccos(np.clip(np.dot(normal, true_normal), -1, 1))) < 2.0
    height = np.dot(true_normal, t)  # the camera's distance from the seabed
    assert d_near < height < d_far and d_far < 1.5 * height
    sphere = rng.normal(size=(300, 3))
    assert _ground_plane(sphere / np.linalg.norm(sphere, axis=1)[:, None] + [0, 0, 5], (2.0, 98.0), 0.25) is None


def test_an_oblique_view_of_the_ground_is_matched_by_its_plane():
    """Low photos see the seabed at a grazing angle, where fronto-parallel planes match it
    poorly: the sweep of planes parallel to the ground fills more of it, at the same accuracy."""
    from uw_addon.dense.neighbours import _ground_plane
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    poses = [look_at((3.5, y, 0.9), (0.0, y, 0.0)) for y in (0.0, 0.35, -0.35)]
    images = [render(K, R, t, W, H) for R, t in poses]
    size = stereo.map_size(W, H, 0.5)
    Km = stereo.scaled_K(K, W, H, *size)
    ref = images[0][0]
    _img, truth, ball = render(Km, *poses[0], *size)  # the truth at the map's size
    sources = [(stereo.prepare_image(img, *size), Km, *stereo.relative_pose(*poses[0], R, t))
               for (img, _d, _b), (R, t) in zip(images[1:], poses[1:])]
    ground = np.c_[np.random.default_rng(1).uniform(-2, 2, (500, 2)), np.zeros(500)]
    in_front = ground @ poses[0][0].T + poses[0][1]
    plane = _ground_plane(in_front, (2.0, 98.0), 0.25)
    depth_range = tuple(np.percentile(in_front[:, 2], [2, 98]) * [0.75, 1.25])
    params = stereo.params_for("medium")
    seabed = (truth > 0) & ~ball
    right = {}
    for label, ground_plane in (("fronto", None), ("ground", plane)):
        depth, _cost = stereo.plane_sweep(stereo.prepare_image(ref, *size), Km, sources, depth_range, params,
                                          ground_plane=ground_plane)
        good = (depth > 0) & (np.abs(depth - truth) <= 0.01 * truth)
        right[label] = good[seabed].mean()
        assert np.median(np.abs(depth - truth)[(depth > 0) & seabed] / truth[(depth > 0) & seabed]) < 0.01
    assert right["ground"] >= right["fronto"] + 0.1, right  # measured: 0.63 and 0.92
