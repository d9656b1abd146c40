"""Why COLMAP's mapper built no model, told from the figures in the matching database.

The incremental mapper starts a model from one pair of photos. It re-estimates the
pair's two-view geometry and relative pose, and takes the pair only with at least
``init_min_num_inliers`` inlier matches (100) whose rays meet at a median
triangulation angle above ``init_min_tri_angle`` (16 degrees); before it gives up it
halves both, twice (to 25 matches and 4 degrees: COLMAP's IncrementalPipeline).
:func:`explain` measures the same figures on the best-matched pairs (pycolmap's own
estimators, the mapper's settings), so the message says which requirement the photos
missed, with the numbers, instead of blaming the matches whatever the cause.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..deps import pycolmap as _pycolmap

# COLMAP halves the mapper's two start requirements twice before it gives up.
RELAXATION = 4
# Matched features less than this far apart (median, pixels): the same view, not a move.
SAME_VIEW_PX = 0.5
# Pairs measured: the best-matched ones (each costs a RANSAC of its matches).
PAIRS_MEASURED = 10


@dataclass
class PairFigures:
    names: tuple                 # the two photos
    matches: int                 # verified (inlier) matches in the database
    shift_px: float              # median distance between matched features in the two photos
    angle: Optional[float]       # median triangulation angle in degrees; None: no relative pose
    rotation_only: bool          # the best model of the pair is a pure rotation


def mapper_requirements() -> dict:
    """The mapper's start requirements: as set (``matches``, ``angle``) and the lowest it relaxes to."""
    mapper = _pycolmap().IncrementalPipelineOptions().mapper
    return {"matches": mapper.init_min_num_inliers, "angle": mapper.init_min_tri_angle,
            "least_matches": mapper.init_min_num_inliers // RELAXATION,
            "least_angle": mapper.init_min_tri_angle / RELAXATION,
            "max_error": mapper.init_max_error}


def measure_pairs(database, limit: int = PAIRS_MEASURED) -> list:
    """:class:`PairFigures` of the ``limit`` photo pairs with the most verified matches."""
    pycolmap = _pycolmap()
    requirements = mapper_requirements()
    options = pycolmap.TwoViewGeometryOptions()  # as the mapper re-estimates its first pair
    options.ransac.min_num_trials = 30
    options.ransac.max_error = requirements["max_error"]
    figures = []
    with contextlib.closing(pycolmap.Database.open(str(database))) as db:
        images = {image.image_id: image for image in db.read_all_images()}
        cameras = {camera.camera_id: camera for camera in db.read_all_cameras()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
        ranked = sorted((count, pair_id) for pair_id, count in zip(pair_ids, counts) if count > 0)[::-1]
        for count, pair_id in ranked[:limit]:
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            inliers = db.read_two_view_geometry(id1, id2).inlier_matches
            points1 = db.read_keypoints(id1)[:, :2].astype(np.float64)
            points2 = db.read_keypoints(id2)[:, :2].astype(np.float64)
            shift = float(np.median(np.linalg.norm(points1[inliers[:, 0]] - points2[inliers[:, 1]], axis=1)))
            camera1, camera2 = cameras[images[id1].camera_id], cameras[images[id2].camera_id]
            geometry = pycolmap.estimate_two_view_geometry(camera1, points1, camera2, points2, inliers, options)
            posed = pycolmap.estimate_two_view_geometry_pose(camera1, points1, camera2, points2, geometry)
            figures.append(PairFigures(
                names=(images[id1].name, images[id2].name), matches=int(count), shift_px=shift,
                angle=math.degrees(geometry.tri_angle) if posed else None,
                rotation_only=geometry.config == pycolmap.TwoViewGeometryConfiguration.PANORAMIC))
    return figures


def explain(database, images_dir, num_images: int, matcher: str) -> tuple:
    """``(reason, message)`` for a mapping that gave no model; reason is "matches" (too few),
    "same-view" (no baseline: identical views), "baseline" (too small a triangulation
    angle) or "other"."""
    need = mapper_requirements()
    start = f"{images_dir}: COLMAP could not build a model from {num_images} photos"
    overlap = "try more overlap between the photos" + (
        ", or the exhaustive matcher (--matcher exhaustive)" if matcher != "exhaustive" else "")
    try:
        pairs = measure_pairs(database)
    except (ValueError, RuntimeError) as error:  # pycolmap's failed checks: say what we know
        return "other", f"{start} (its matches could not be measured: {error}); {overlap}"
    candidates = [p for p in pairs if p.matches >= need["least_matches"]]
    if not candidates:
        found = (f"the best pair, {_pair(pairs[0])}, has {pairs[0].matches:,} verified matches"
                 if pairs else "no two photos have verified matches")
        return "matches", (f"{start}: too few matches between them ({found}; the mapper needs "
                           f"{need['least_matches']:,} at the least to start a model); {overlap}")
    moving = [p for p in candidates if p.shift_px >= SAME_VIEW_PX]
    if not moving:
        same = candidates[0]
        return "same-view", (f"{start}: the photos are the same view ({_pair(same)}: {same.matches:,} "
                             f"matches at the same pixels, a median shift of {same.shift_px:.1f} px), "
                             f"so there is no baseline to triangulate from; take the photos from "
                             f"different places")
    best = max(moving, key=lambda p: (p.angle is not None, p.angle or 0.0, p.matches))
    if best.angle is not None and best.angle < need["angle"]:
        turned = "; the camera only turned" if best.rotation_only else ""
        return "baseline", (f"{start}: too little baseline between them (the best pair, {_pair(best)}, "
                            f"has {best.matches:,} verified matches, but their rays meet at a median "
                            f"triangulation angle of only {best.angle:.1f} degrees{turned}; COLMAP's mapper "
                            f"starts a model from {need['angle']:g} degrees, relaxing to "
                            f"{need['least_angle']:g} before it gives up); "
                            f"take the photos further apart: move between shots, not only turn")
    angle = f"a median triangulation angle of {best.angle:.1f} degrees" if best.angle is not None else \
        "no relative pose could be estimated"
    return "other", (f"{start} (the best pair, {_pair(best)}: {best.matches:,} verified matches, "
                     f"{angle}); {overlap}")


def _pair(figures: PairFigures) -> str:
    return f"{figures.names[0]} and {figures.names[1]}"
