"""Which photos each photo is matched against, and the depth range it searches.

Read from the sparse model through pycolmap (``io.colmap`` does not keep tracks). Two
photos overlap where the sparse points one of them sees lie inside the other's frame; the
points both matched are only part of that (sequential or spatial matching never pairs
photos of neighbouring strips, and sand has few features). So the candidates are the
photos sharing the most matched points and the nearest camera centres, each scored by the
reference's points inside its frame; a pair is kept when the median triangulation angle
over those points lies between ``min_angle_deg`` (below it the depth is poorly
constrained) and ``max_angle_deg`` (wide pairs look too different for window matching),
ranked by those points times an angle weight that saturates at 10 degrees. Half the
sources are the best by the points both matched, the rest the best by the points in frame.
Why: docs/decisions/dense-source-selection.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..deps import pycolmap as _pycolmap


@dataclass
class View:
    """One photo of the dense workspace: pinhole intrinsics and cam_from_world pose."""
    image_id: int
    name: str
    width: int
    height: int
    K: np.ndarray          # 3x3, COLMAP's convention (see stereo.py)
    R: np.ndarray          # 3x3 cam_from_world
    t: np.ndarray          # 3
    camera: tuple = ()     # (model, width, height, params): part of the resume key
    sources: list = field(default_factory=list)   # names of the chosen neighbours
    depth_range: tuple | None = None              # (near, far) from the sparse points
    # The plane the photo's sparse points lie nearest, in its camera frame: (unit normal n
    # with n.X > 0 in front, d_near, d_far) for n.X = d; None when they fit no plane.
    ground_plane: tuple | None = None
    reason: str = ""       # why it has no sources, if it has none

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def load_views(sparse_dir, max_neighbours: int = 5, min_angle_deg: float = 3.0,
               max_angle_deg: float = 45.0, min_shared: int = 10,
               percentiles=(2.0, 98.0), widen: float = 0.25) -> dict:
    """name -> :class:`View` with ``sources`` and ``depth_range`` filled in.

    Depth range: the ``percentiles`` of the depths of the sparse points the photo
    sees, then widened by ``widen`` (near * (1 - widen), far * (1 + widen)); the
    sparse points sit on the surface, so the dense surface lies within it apart from
    parts no feature was matched on.
    """
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(sparse_dir))
    views, seen = {}, {}
    for image_id, image in rec.images.items():
        if not image.has_pose:
            continue
        cam = image.camera
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise ValueError(f"{sparse_dir}: {image.name} has a {cam.model.name} camera; "
                             "the dense workspace needs undistorted PINHOLE cameras")
        K = np.array(cam.calibration_matrix(), float)
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        R = np.array(pose.rotation.matrix(), float)
        t = np.array(pose.translation, float)
        views[image.name] = View(image_id, image.name, cam.width, cam.height, K, R, t,
                                 (cam.model.name, cam.width, cam.height, [float(p) for p in cam.params]))
        seen[image.name] = np.array([p.point3D_id for p in image.points2D if p.has_point3D()], np.int64)
    ids = np.array(sorted(rec.points3D), np.int64)
    xyz = np.array([rec.points3D[i].xyz for i in ids], float).reshape(-1, 3)
    index = {int(i): k for k, i in enumerate(ids)}
    rows = {name: np.array([index[int(i)] for i in s if int(i) in index], np.int64) for name, s in seen.items()}
    _depth_ranges(views, rows, xyz, percentiles, widen)
    _choose_sources(views, rows, xyz, max_neighbours, min_angle_deg, max_angle_deg, min_shared)
    return dict(sorted(views.items()))  # by name: stable configs and progress


def _depth_ranges(views, rows, xyz, percentiles, widen):
    for name, view in views.items():
        in_camera = xyz[rows[name]] @ view.R.T + view.t
        in_camera = in_camera[in_camera[:, 2] > 0]
        if len(in_camera) < 5:
            view.reason = f"sees only {len(in_camera)} sparse points, too few for a depth range"
            continue
        near, far = np.percentile(in_camera[:, 2], percentiles)
        view.depth_range = (float(near * (1 - widen)), float(far * (1 + widen)))
        view.ground_plane = _ground_plane(in_camera, percentiles, widen)


def _ground_plane(points, percentiles, widen, max_flatness=0.6):
    """(n, d_near, d_far) of the plane through camera-frame ``points`` (least squares), the
    range of n.X over them widened as the depth range is; None unless the points are flat
    (smallest spread below ``max_flatness`` of the middle one: a seabed with objects on it)."""
    points = points[points[:, 2] > 0]
    if len(points) < 10:
        return None
    centre = points.mean(axis=0)
    _u, spread, axes = np.linalg.svd(points - centre, full_matrices=False)
    if spread[2] > max_flatness * spread[1]:
        return None
    normal = axes[2] if axes[2] @ centre > 0 else -axes[2]
    d_near, d_far = np.percentile(points @ normal, percentiles)
    if d_near <= 0:
        return None
    return (normal.astype(float).tolist(), float(d_near * (1 - widen)), float(d_far * (1 + widen)))


def _in_view(view, points):
    """Which ``points`` lie in front of ``view`` and inside its frame."""
    cam = points @ view.R.T + view.t
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / z[:, None] @ view.K[:2, :2].T + view.K[:2, 2]
    return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] < view.height)


def _choose_sources(views, rows, xyz, max_neighbours, min_angle_deg, max_angle_deg, min_shared,
                    candidates_per_image: int = 30):
    """Sources per photo, from the sparse points it sees that lie inside the other photo's
    frame (not only the points both matched: photos that sequential or spatial matching never
    paired, or that overlap on sand with few features, still see the same surface).

    Candidates: the ``candidates_per_image`` others sharing the most matched points (a sparse
    image x point matrix times its transpose) and as many nearest camera centres; for each,
    the reference's points inside its frame, their median triangulation angle, and a score of
    that count times an angle weight saturating at 10 degrees. The work grows with the
    photos, not with their pairs."""
    from scipy import sparse  # lazy: heavy (scipy), not needed by --help

    names = list(views)
    unique = {n: np.unique(rows[n]) for n in names}
    lengths = [len(unique[n]) for n in names]
    indices = np.concatenate([unique[n] for n in names]) if names else np.zeros(0, np.int64)
    incidence = sparse.csr_matrix((np.ones(len(indices), np.float32), indices, np.r_[0, np.cumsum(lengths)]),
                                  shape=(len(names), max(len(xyz), 1)))
    counts = (incidence @ incidence.T).toarray()
    np.fill_diagonal(counts, 0)
    centres = np.array([views[n].center for n in names]).reshape(-1, 3)
    for i, name in enumerate(names):
        ref = views[name]
        if ref.depth_range is None:
            continue
        by_shared = np.argsort(-counts[i], kind="stable")[:candidates_per_image]
        by_distance = np.argsort(np.linalg.norm(centres - centres[i], axis=1), kind="stable")[1:candidates_per_image + 1]
        points = xyz[unique[name]]
        scored = []  # (points both matched, points inside its frame, each times the angle weight; name; matches)
        for j in dict.fromkeys(np.r_[by_shared, by_distance].tolist()):
            if j == i:
                continue
            other = views[names[j]]
            p = points[_in_view(other, points)]
            if len(p) < min_shared:
                continue
            a = p - ref.center
            b = p - other.center
            cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            angle = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
            if not (min_angle_deg <= angle <= max_angle_deg):
                continue
            weight = min(1.0, angle / 10.0)
            scored.append((float(counts[i, j]) * weight, len(p) * weight, names[j], int(counts[i, j])))
        # Half the sources by the points both matched (photos that look alike: the objects
        # standing off the seabed), the rest by the surface both frame (what no match linked).
        matched = sorted((s for s in scored if s[3] >= min_shared), reverse=True)[:(max_neighbours + 1) // 2]
        chosen = [name for _m, _f, name, _n in matched]
        framed = sorted(((f, name) for _m, f, name, _n in scored if name not in chosen), reverse=True)
        ref.sources = chosen + [name for _f, name in framed[:max_neighbours - len(chosen)]]
        if not ref.sources:
            ref.reason = (f"no neighbour sees {min_shared}+ of its sparse points at a triangulation angle "
                          f"of {min_angle_deg:g}-{max_angle_deg:g} degrees")
