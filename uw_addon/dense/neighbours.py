"""Which photos each photo is matched against, and the depth range it searches.

Read from the sparse model through pycolmap (``io.colmap`` does not keep tracks,
and the shared 3D points are what tells two photos overlap). A pair is a candidate
when the median triangulation angle over the points both see is at least
``min_angle_deg`` (default 3 degrees: below that the depth is poorly constrained,
COLMAP's fusion uses 1 degree and its patch-match auto selection 1-2 degrees) and at
most ``max_angle_deg`` (wide pairs look too different for window matching).
Candidates are ranked by shared points times an angle weight that saturates at
10 degrees, so a well-overlapping moderate-baseline pair beats a barely-overlapping
wide one.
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
        pts = xyz[rows[name]]
        z = (pts @ view.R.T + view.t)[:, 2] if len(pts) else np.zeros(0)
        z = z[z > 0]
        if len(z) < 5:
            view.reason = f"sees only {len(z)} sparse points, too few for a depth range"
            continue
        near, far = np.percentile(z, percentiles)
        view.depth_range = (float(near * (1 - widen)), float(far * (1 + widen)))


def _choose_sources(views, rows, xyz, max_neighbours, min_angle_deg, max_angle_deg, min_shared,
                    candidates_per_image: int = 30):
    """Shared-point counts of all pairs at once (a sparse image x point matrix times
    its transpose), then the median angle only for each photo's
    ``candidates_per_image`` best-overlapping others: the number of angle
    computations grows with the photos, not with their pairs."""
    from scipy import sparse

    names = list(views)
    unique = {n: np.unique(rows[n]) for n in names}
    lengths = [len(unique[n]) for n in names]
    indices = np.concatenate([unique[n] for n in names]) if names else np.zeros(0, np.int64)
    incidence = sparse.csr_matrix((np.ones(len(indices), np.float32), indices, np.r_[0, np.cumsum(lengths)]),
                                  shape=(len(names), max(len(xyz), 1)))
    counts = (incidence @ incidence.T).toarray()
    np.fill_diagonal(counts, 0)
    for i, name in enumerate(names):
        ref = views[name]
        if ref.depth_range is None:
            continue
        order = np.argsort(-counts[i], kind="stable")[:candidates_per_image]
        scored = []
        for j in order:
            if counts[i, j] < min_shared:
                break
            other = names[j]
            shared = np.intersect1d(unique[name], unique[other], assume_unique=True)
            p = xyz[shared]
            a = p - ref.center
            b = p - views[other].center
            cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
            angle = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
            if not (min_angle_deg <= angle <= max_angle_deg):
                continue
            scored.append((len(shared) * min(1.0, angle / 10.0), other))
        scored.sort(reverse=True)
        ref.sources = [other for _score, other in scored[:max_neighbours]]
        if not ref.sources:
            ref.reason = (f"no neighbour shares {min_shared}+ sparse points at a triangulation angle "
                          f"of {min_angle_deg:g}-{max_angle_deg:g} degrees")
