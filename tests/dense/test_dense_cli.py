"""The dense stage as a user runs it: ``dense WORKSPACE`` on the analytic ball scene, its JSON,
its mesh against the true surface; a workspace without dense/; the surface's sparse fallback."""

from __future__ import annotations

import numpy as np

from tests.helpers import last_json, run_cli
from tests.synthetic.ball_scene import BALL_C, BALL_R, make_scene
from uw_addon.io.ply import read_ply


def true_distance(points):
    """Distance of each point to the scene's true surface: the ball or the ground z = 0."""
    to_ball = np.abs(np.linalg.norm(points - BALL_C, axis=1) - BALL_R)
    return np.minimum(to_ball, np.abs(points[:, 2]))


def test_dense_cli_makes_maps_fused_points_and_a_mesh_on_the_true_surface(tmp_path):
    workspace = tmp_path / "survey"
    _K, _poses, names = make_scene(workspace / "dense")
    done = run_cli("dense", workspace, "--quality", "low", "--mesh-depth", "8", "--json")
    assert done.returncode == 0, done.stderr
    result = last_json(done.stdout)
    assert result["method"] == "cpu" and result["depth_maps"] == len(names)
    assert result["fused_points"] > 2000 and result["faces"] > 1000  # low: 160x120 maps
    for key in ("seconds", "skipped", "fused_ply", "mesh"):
        assert key in result
    fused = read_ply(workspace / "dense" / "fused.ply")
    # The camera distance is about 3.7: 1% of it is 0.037.
    assert np.median(true_distance(fused.vertices)) < 0.01
    mesh = read_ply(workspace / "meshed-poisson.ply")
    # Poisson extrapolates beyond the seen surface (the cocoon): judge the part near the ball.
    near = np.linalg.norm(mesh.vertices[:, :2] - BALL_C[:2], axis=1) < BALL_R
    assert near.sum() > 100 and np.median(true_distance(mesh.vertices[near])) < 0.02
    # COLMAP's own stereo files are there too, so its GUI opens the workspace.
    assert (workspace / "dense" / "stereo" / "patch-match.cfg").is_file()
    assert (workspace / "dense" / "stereo" / "fusion.cfg").is_file()


def test_a_workspace_without_dense_says_which_step_makes_it(tmp_path):
    (tmp_path / "ws" / "sparse" / "0").mkdir(parents=True)
    done = run_cli("dense", tmp_path / "ws", "--json")
    assert done.returncode == 1
    error = last_json(done.stdout)["error"]
    assert "reconstruct" in error and "dense" in error, error
    assert "Traceback" not in done.stderr
    refused = run_cli("reconstruct", tmp_path / "photos", "--workspace", tmp_path / "w2", "--dense",
                      "--no-undistort", "--json")
    assert refused.returncode == 1 and "--no-undistort" in last_json(refused.stdout)["error"]


def test_the_surface_meshes_the_sparse_points_without_a_fused_cloud_and_says_so(tmp_path):
    from uw_addon import deps
    from uw_addon.surface.build import mesh_workspace
    pycolmap = deps.pycolmap()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_points3D = 400
    truth = pycolmap.synthesize_dataset(options)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    truth.write(str(tmp_path / "sparse" / "0"))
    result = mesh_workspace(tmp_path)
    assert result["mesh_source"] == "sparse" and result["mesh_faces"] > 0
    assert any("no fused dense cloud" in w for w in result["warnings"])
    quiet = mesh_workspace(tmp_path, use_dense=False)
    assert quiet["mesh_source"] == "sparse" and quiet["warnings"] == []
