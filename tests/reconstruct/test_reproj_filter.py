"""The iterative reprojection filter against synthetic ground truth (real pycolmap).

The reference is what the test itself injected into a ``pycolmap.synthesize_dataset``
model: which observations are gross outliers, and COLMAP's own per-point projection.
"""

import numpy as np
import pytest

from uw_addon.deps import pycolmap as _pycolmap
from uw_addon.progress import Progress
from uw_addon.reconstruct.reproj_filter import FilterOptions, filter_reconstruction, point_errors

pycolmap = _pycolmap()


def synthetic_model(seed=1, frames=12, points=1000, track_length=5, noise_px=0.5):
    pycolmap.set_random_seed(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig = 1, 1
    options.num_frames_per_rig, options.num_points3D = frames, points
    options.track_length = track_length
    model = pycolmap.synthesize_dataset(options)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = noise_px
    pycolmap.synthesize_noise(noise, model)
    return model


def move_observation(model, element, offset):
    point2D = model.images[element.image_id].points2D[element.point2D_idx]
    point2D.xy = point2D.xy + offset


def inject_outliers(model, count, rng, low=15.0, high=50.0):
    """Move one observation of ``count`` random points by low..high pixels."""
    ids = np.array(sorted(model.points3D.keys()))
    bad = set(int(i) for i in rng.choice(ids, count, replace=False))
    for point_id in bad:
        elements = model.points3D[point_id].track.elements
        angle, length = rng.uniform(0, 2 * np.pi), rng.uniform(low, high)
        move_observation(model, elements[rng.integers(len(elements))],
                         length * np.array([np.cos(angle), np.sin(angle)]))
    model.update_point_3d_errors()
    return bad


def reference_rms(model, point_id):
    """RMS error of one point through COLMAP's own ``Image.project_point``."""
    squared = []
    for element in model.points3D[point_id].track.elements:
        image = model.images[element.image_id]
        projected = image.project_point(model.points3D[point_id].xyz)
        squared.append(np.sum((projected - image.points2D[element.point2D_idx].xy) ** 2))
    return float(np.sqrt(np.mean(squared)))


def test_point_rms_matches_colmaps_projection_and_mean_error():
    model = synthetic_model(points=200)
    inject_outliers(model, 20, np.random.default_rng(3))
    ids, rms, squared_sum, count = point_errors(model)
    for i in range(0, len(ids), 17):
        assert rms[i] == pytest.approx(reference_rms(model, int(ids[i])), rel=1e-9, abs=1e-9)
    # COLMAP's Point3D.error is the mean of the same per-observation errors:
    # mean <= RMS, and for track length 5 they differ visibly on outlier points.
    colmap_mean = np.array([model.points3D[int(i)].error for i in ids])
    assert np.all(colmap_mean <= rms + 1e-9)
    assert np.max(rms - colmap_mean) > 1.0
    assert set(count) == {5}


def test_filter_removes_injected_outliers_and_keeps_good_points():
    model = synthetic_model()
    rng = np.random.default_rng(0)
    bad = inject_outliers(model, 60, rng)
    good = set(model.points3D.keys()) - bad
    messages = []
    result = filter_reconstruction(model, FilterOptions(), Progress(lambda f, m: messages.append(m)))
    left = set(model.points3D.keys())
    removed_outliers = len(bad - left) / len(bad)
    lost_good = len(good - left) / len(good)
    print(f"outliers removed {removed_outliers:.1%}, good points lost {lost_good:.2%}, "
          f"RMS {result.rms_before:.3f} -> {result.rms_after:.3f}, rounds {len(result.rounds)}")
    assert removed_outliers >= 0.95
    assert lost_good < 0.05
    assert result.rms_after <= result.rms_before
    assert result.rms_before > 2.0 > 0.8 > result.rms_after  # 0.5 px noise: RMS about 0.6 after
    # Every round is reported; the rounds stop once one removes < 1% of the points.
    assert 1 <= len(result.rounds) <= FilterOptions().max_rounds
    assert sum(r.removed for r in result.rounds) == result.removed == len(bad | good) - len(left)
    assert result.rounds[-1].removed < 0.01 * result.rounds[-1].points_before
    for r in result.rounds:
        assert r.rms_after <= r.rms_before + 1e-9
    assert any("filter round 1" in m for m in messages)
    assert model.num_reg_images() == 12


def test_filter_never_empties_an_image():
    model = synthetic_model(points=600)
    victim = sorted(model.reg_image_ids())[3]
    # Every observation of one photo is off by 20 px: all its points exceed the threshold.
    image = model.images[victim]
    for idx in image.get_observation_point2D_idxs():
        image.points2D[idx].xy = image.points2D[idx].xy + np.array([20.0, 0.0])
    model.update_point_3d_errors()
    observed_before = model.images[victim].num_points3D
    assert observed_before > 100

    unguarded = pycolmap.Reconstruction(model)
    filter_reconstruction(unguarded, FilterOptions(min_observations_per_image=0, max_rounds=1))
    assert unguarded.images[victim].num_points3D == 0  # without the guard the photo is emptied

    result = filter_reconstruction(model, FilterOptions(min_observations_per_image=30))
    assert model.images[victim].num_points3D >= 30
    assert result.rounds[0].kept_by_guard > 0
    assert model.images[victim].has_pose


def test_filter_cancel_stops_before_any_deletion():
    model = synthetic_model(points=200)
    inject_outliers(model, 20, np.random.default_rng(5))
    progress = Progress()
    progress.cancel()
    from uw_addon.progress import Cancelled
    with pytest.raises(Cancelled):
        filter_reconstruction(model, FilterOptions(), progress)
    assert model.num_points3D() == 200
