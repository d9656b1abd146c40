"""COLMAP depth/normal map files, and fusion of exact maps of a sphere by real pycolmap."""

from __future__ import annotations

import numpy as np
import pytest

from tests.synthetic.dense_workspace import VISIBLE, look_at, pixel_rays, write_workspace
from uw_addon import deps
from uw_addon.dense import maps

pycolmap = deps.pycolmap()


def ring_poses(count, radius, height, target=(0.0, 0.0, 0.0), arc=2 * np.pi, start=0.0):
    angles = start + arc * np.arange(count) / (count if arc >= 2 * np.pi else max(count - 1, 1))
    return [look_at((radius * np.cos(a), radius * np.sin(a), height), target) for a in angles]


def sphere_hit(center, rays, radius, sphere_center=(0.0, 0.0, 0.0)):
    """Depth (camera z) of the first hit of each ray with the sphere, NaN where it misses."""
    o = np.asarray(center, float) - sphere_center
    a = np.einsum("...i,...i", rays, rays)
    b = 2 * rays @ o
    c = o @ o - radius ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        s = (-b - np.sqrt(disc)) / (2 * a)
    s[(disc < 0) | (s <= 0)] = np.nan
    return s


# ---------------------------------------------------------------- sphere scene

SPHERE_R = 1.0
W, H = 320, 240


def sphere_scene(dense, count=8):
    K = np.array([[300.0, 0, W / 2], [0, 300.0, H / 2], [0, 0, 1]])
    poses = ring_poses(count, 4.0, 1.0)
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(400, 3))
    pts *= SPHERE_R / np.linalg.norm(pts, axis=1, keepdims=True)
    VISIBLE["fn"] = lambda p, c: np.einsum("ij,ij->i", p, c - p) > 0  # front side of the sphere
    images = [np.full((H, W), 128, np.uint8) for _ in poses]
    try:
        names = write_workspace(dense, K, (W, H), poses, images, pts)
    finally:
        VISIBLE["fn"] = None
    for name, (R, t) in zip(names, poses):
        center = -R.T @ t
        rays = pixel_rays(K, R, W, H)
        depth = sphere_hit(center, rays, SPHERE_R)
        world = center + depth[..., None] * rays
        normal = (world / SPHERE_R) @ R.T  # camera frame; points out of the sphere, towards the camera
        depth = np.nan_to_num(depth, nan=0.0).astype(np.float32)
        normal = np.nan_to_num(normal, nan=0.0).astype(np.float32)
        for kind in ("geometric", "photometric"):
            d_path, n_path = maps.map_paths(dense, name, kind)
            maps.write_map(d_path, depth)
            maps.write_map(n_path, normal)
    maps.write_configs(dense, {n: [m for m in names if m != n] for n in names})
    return names


# ---------------------------------------------------------------- tests

def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 9.0, (13, 17)).astype(np.float32)
    normal = rng.normal(size=(13, 17, 3)).astype(np.float32)
    maps.write_map(tmp_path / "d.bin", depth)
    maps.write_map(tmp_path / "n.bin", normal)
    assert (tmp_path / "d.bin").read_bytes()[:9] == b"17&13&1&" + depth.tobytes()[:1]
    np.testing.assert_array_equal(maps.read_map(tmp_path / "d.bin"), depth)
    np.testing.assert_array_equal(maps.read_map(tmp_path / "n.bin"), normal)
    # Planar layout: the first W*H floats after the header are the x channel, row by row.
    raw = (tmp_path / "n.bin").read_bytes()[len(b"17&13&3&"):]
    np.testing.assert_array_equal(np.frombuffer(raw, "<f4")[:13 * 17].reshape(13, 17), normal[..., 0])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_matches_pycolmap_writer(tmp_path):
    rng = np.random.default_rng(2)
    depth = rng.uniform(1.0, 5.0, (9, 14)).astype(np.float32)
    pycolmap.DepthMap.from_array(depth, 1.0, 5.0).write(str(tmp_path / "py.bin"))
    maps.write_map(tmp_path / "ours.bin", depth)
    assert (tmp_path / "py.bin").read_bytes() == (tmp_path / "ours.bin").read_bytes()
    np.testing.assert_array_equal(maps.read_map(tmp_path / "py.bin"), depth)
    back = pycolmap.DepthMap()
    back.read(str(tmp_path / "ours.bin"))
    np.testing.assert_array_equal(back.to_array(), depth)
    # The trap the module docstring describes: NormalMap.from_array keeps the interleaved
    # memory order, so its file read back as a planar map is not the array that went in.
    normal = rng.normal(size=(9, 14, 3)).astype(np.float32)
    pycolmap.NormalMap.from_array(normal).write(str(tmp_path / "npy.bin"))
    scrambled = maps.read_map(tmp_path / "npy.bin")
    assert not np.allclose(scrambled, normal)
    np.testing.assert_array_equal(scrambled.transpose(2, 0, 1).ravel(), normal.ravel())


def test_bad_header(tmp_path):
    (tmp_path / "x.bin").write_bytes(b"10&10&1&" + b"\0" * 12)
    with pytest.raises(maps.MapError, match="x.bin"):
        maps.read_map(tmp_path / "x.bin")


def test_configs(tmp_path):
    maps.write_configs(tmp_path, {"a.png": ["b.png", "c.png"], "b.png": 5})
    assert (tmp_path / "stereo" / "patch-match.cfg").read_text() == "a.png\nb.png, c.png\nb.png\n__auto__, 5\n"
    assert (tmp_path / "stereo" / "fusion.cfg").read_text() == "a.png\nb.png\n"


def test_fusion_of_exact_sphere_maps_lies_on_sphere(tmp_path):
    dense = tmp_path / "dense"
    sphere_scene(dense)
    out = tmp_path / "fused.ply"
    rec = pycolmap.stereo_fusion(output_path=str(out), workspace_path=str(dense), workspace_format="COLMAP",
                                 pmvs_option_name="option-all", input_type="geometric",
                                 options=pycolmap.StereoFusionOptions(), output_type="PLY")
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    assert len(xyz) > 3000, len(xyz)
    radius = np.linalg.norm(xyz, axis=1)
    assert np.abs(radius - SPHERE_R).max() < 0.01 * SPHERE_R, np.abs(radius - SPHERE_R).max()
    assert np.median(np.abs(radius - SPHERE_R)) < 0.001 * SPHERE_R
    assert out.is_file()


def test_fuse_writes_ply_atomically_and_cancel_keeps_the_old_one(tmp_path):
    from uw_addon.dense.fuse import fuse
    from uw_addon.progress import Cancelled, Progress
    dense = tmp_path / "dense"
    sphere_scene(dense)
    count = fuse(dense)
    ply = dense / "fused.ply"
    assert count > 3000 and ply.is_file() and (dense / "fused.ply.vis").is_file()
    header = ply.read_bytes()[:400].decode("ascii", "replace")
    assert f"element vertex {count}\n" in header
    before = ply.read_bytes()
    cancelled = Progress()
    cancelled.cancel()
    with pytest.raises(Cancelled):
        fuse(dense, progress=cancelled)
    assert ply.read_bytes() == before
    assert sorted(p.name for p in dense.iterdir()) == ["fused.ply", "fused.ply.vis", "images", "sparse", "stereo"]
