"""The iterative reprojection-error filter (Adams et al., section 3.2.2).

Like Metashape's "gradual selection, then optimise": compute every 3D point's
RMS reprojection error, delete the points above a threshold, re-run bundle
adjustment, and repeat until a round removes less than a set fraction of the
points or a round limit is reached. Why 2 px by default:
docs/decisions/reproj-filter-max-error.md.

``Point3D.error`` in COLMAP is the MEAN pixel error of a track, not its RMS
(checked against pycolmap 4.2.1), so the RMS is computed here from the observations, projected with
COLMAP's own camera model (``Camera.img_from_cam``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..options import option
from ..deps import pycolmap as _pycolmap
from ..progress import Progress, null_progress


@dataclass
class FilterOptions:
    """Options of :func:`filter_reconstruction`."""

    # why: docs/decisions/reproj-filter-max-error.md
    max_error: float = option(2.0, "delete points whose RMS reprojection error exceeds this; 0 turns the "
                                   "filter off", low=0.0, unit="px", flag="--max-reproj-error",
                              panel="advanced", label="Max RMS Error")
    max_rounds: int = option(5, "at most this many delete-then-bundle-adjust rounds", low=0,
                             flag="--filter-rounds", metavar="N", panel="advanced", label="Filter Rounds")
    min_removed_fraction: float = option(0.01, "stop when a round removes less than this fraction of the "
                                               "points", low=0.0, high=1.0, flag="--filter-min-fraction",
                                         metavar="F", panel="advanced", label="Stop Below")
    min_observations_per_image: int = option(30, "never delete a point if that leaves one of its photos with "
                                                 "fewer observations than this (COLMAP's registration minimum)",
                                             low=0, flag="--min-observations", metavar="N",
                                             panel="advanced", label="Keep per Photo")
    refine_intrinsics: bool = option(True, "let bundle adjustment refine focal length and distortion")


@dataclass
class FilterRound:
    round: int
    points_before: int
    removed: int
    kept_by_guard: int  # over the threshold, kept so that no image is emptied
    rms_before: float   # over all observations, before this round's deletion
    rms_after: float    # after this round's bundle adjustment

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class FilterResult:
    points_before: int
    points_after: int
    rms_before: float
    rms_after: float
    rounds: list = field(default_factory=list)

    @property
    def removed(self) -> int:
        return self.points_before - self.points_after


def point_errors(reconstruction):
    """Per-point reprojection errors through COLMAP's projection.

    Returns ``(point_ids, rms, squared_sum, count)``: numpy arrays over the
    reconstruction's 3D points, in ``points3D`` order.
    """
    point_ids = np.fromiter(reconstruction.points3D.keys(), dtype=np.int64)
    index_of = {int(pid): i for i, pid in enumerate(point_ids)}
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()], dtype=np.float64).reshape(-1, 3)
    squared_sum = np.zeros(len(point_ids))
    count = np.zeros(len(point_ids), dtype=np.int64)
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        observations = image.get_observation_points2D()
        if not observations:
            continue
        rows = np.fromiter((index_of[p.point3D_id] for p in observations), dtype=np.int64,
                           count=len(observations))
        measured = np.array([p.xy for p in observations], dtype=np.float64)
        cam_from_world = image.cam_from_world().matrix()
        in_camera = xyz[rows] @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        projected = image.camera.img_from_cam(in_camera, check_cheirality=False)
        squared = np.sum((projected - measured) ** 2, axis=1)
        # A point behind the camera has no projection: count it as a huge error.
        squared = np.where(np.isfinite(squared), squared, 1e12)
        np.add.at(squared_sum, rows, squared)
        np.add.at(count, rows, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(squared_sum / np.maximum(count, 1))
    return point_ids, rms, squared_sum, count


def observation_rms(reconstruction) -> float:
    """RMS reprojection error over all observations of the reconstruction (pixels)."""
    _, _, squared_sum, count = point_errors(reconstruction)
    total = int(count.sum())
    return float(np.sqrt(squared_sum.sum() / total)) if total else 0.0


def bundle_adjust(reconstruction, refine_intrinsics: bool = True) -> None:
    """Global bundle adjustment of every registered image and point (gauge fixed)."""
    pycolmap = _pycolmap()
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = refine_intrinsics
    options.refine_extra_params = refine_intrinsics
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, reconstruction)
    adjuster.solve()
    reconstruction.update_point_3d_errors()


def _delete_over_threshold(reconstruction, point_ids, rms, options: FilterOptions):
    """Delete points over the threshold, worst first, keeping every image above the
    minimum number of observations. Returns ``(removed, kept_by_guard)``."""
    observations_left = {image_id: reconstruction.images[image_id].num_points3D
                         for image_id in reconstruction.reg_image_ids()}
    over = np.flatnonzero(rms > options.max_error)
    removed = kept = 0
    for i in over[np.argsort(-rms[over], kind="stable")]:
        point_id = int(point_ids[i])
        images = [element.image_id for element in reconstruction.points3D[point_id].track.elements]
        needed = {}
        for image_id in images:
            needed[image_id] = needed.get(image_id, 0) + 1
        if any(observations_left[image_id] - n < options.min_observations_per_image
               for image_id, n in needed.items()):
            kept += 1
            continue
        for image_id, n in needed.items():
            observations_left[image_id] -= n
        reconstruction.delete_point3D(point_id)
        removed += 1
    return removed, kept


def filter_reconstruction(reconstruction, options: FilterOptions | None = None,
                          progress: Progress | None = None) -> FilterResult:
    """Run the iterative filter on ``reconstruction`` in place; report every round.

    Each round: per-point RMS error, delete points over ``max_error`` (worst
    first, never taking an image below ``min_observations_per_image``), bundle
    adjustment. Stops when a round removes less than ``min_removed_fraction`` of
    the points, or after ``max_rounds``.
    """
    options = options or FilterOptions()
    progress = progress or null_progress()
    points_before = reconstruction.num_points3D()
    rms_start = observation_rms(reconstruction)
    result = FilterResult(points_before, points_before, rms_start, rms_start)
    rms_now = rms_start
    for number in range(1, options.max_rounds + 1):
        progress.update((number - 1) / options.max_rounds,
                        f"filter round {number}: measuring reprojection errors")
        point_ids, rms, _, _ = point_errors(reconstruction)
        removed, kept = _delete_over_threshold(reconstruction, point_ids, rms, options)
        if removed:
            progress.update((number - 0.5) / options.max_rounds,
                            f"filter round {number}: removed {removed} points, bundle adjustment")
            bundle_adjust(reconstruction, options.refine_intrinsics)
        rms_after = observation_rms(reconstruction) if removed else rms_now
        result.rounds.append(FilterRound(number, len(point_ids), removed, kept, rms_now, rms_after))
        rms_now = rms_after
        if removed < options.min_removed_fraction * max(len(point_ids), 1):
            break
    result.points_after = reconstruction.num_points3D()
    result.rms_after = rms_now
    progress.update(1.0, f"filter: {result.removed} of {points_before} points removed, "
                         f"RMS {rms_start:.3f} -> {rms_now:.3f} px")
    return result
