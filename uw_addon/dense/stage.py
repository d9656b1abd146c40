"""The dense stage: depth maps for every photo of a COLMAP dense workspace, then fusion.

``run_dense(dense_dir)`` takes the folder ``pycolmap.undistort_images`` writes
(``images/``, ``sparse/`` with PINHOLE cameras, ``stereo/``) and leaves what COLMAP's
own patch match would: ``stereo/{depth,normal}_maps/<photo>.{photometric,geometric}.bin``,
``stereo/patch-match.cfg``, ``stereo/fusion.cfg`` and ``fused.ply`` (+ ``.vis``).

Order of work:

1. photometric pass: one plane sweep per photo (``stereo.plane_sweep``) in a pool of
   ``jobs`` 'spawn' processes, or as tasks on a Dask cluster (``executor.py``);
   a task reads only its photo and that photo's sources and writes its maps atomically;
2. geometric pass, once all raw maps exist: each map keeps the pixels its neighbours'
   raw maps confirm (``stereo.consistent``) and gets normals from the kept depth;
3. fusion of the geometric maps by COLMAP (``fuse.fuse``).

With CUDA in pycolmap (``pycolmap.has_cuda``) steps 1-2 are COLMAP's own
``patch_match_stereo`` instead; the CPU path is the default everywhere else.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import multiprocessing
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..deps import cv2 as _cv2, pycolmap as _pycolmap
from ..io import colmap
from ..io.files import atomic_path, stat_pair, write_synced
from ..executor import task_executor
from ..progress import Cancelled, cancellation_token, null_progress
from ..surface.build import mesh_workspace  # the surface stage's meshing, shared
from . import maps, stereo
from .fuse import fuse
from .neighbours import load_views
from ..options import option

RECORD = "uw_dense.json"
# Bytes per map pixel on disk: depth (4) + normal (12), photometric and geometric.
BYTES_PER_MAP_PIXEL = 2 * (4 + 12)
# fused.ply: about 27 bytes a point (xyz, normal, rgb) plus the .vis; at most one point
# per map pixel, and fusion keeps far fewer; this is the upper bound we reserve.
BYTES_PER_FUSED_PIXEL = 32


class DenseError(Exception):
    """The dense stage cannot run; the message says why and what to do."""


@dataclass
class DenseOptions:
    """What the dense stage does (``stereo.PRESETS`` holds each quality's parameters)."""

    quality: str = option("medium", "low: quarter-side images, fastest; medium: half the side, as the Adams "
                                    "workflow; high: full resolution, about 3x medium's time",
                          choices=(("low", "Low", "Quarter-side images: fastest"),
                                   ("medium", "Medium", "Half-side images, as the Adams workflow"),
                                   ("high", "High", "Full resolution, about 3x medium's time")),
                          panel="main", label="Dense Quality")
    jobs: int = option(0, "worker processes for the depth maps (0: up to 2)", low=0, metavar="N")
    max_neighbours: int | None = option(None, "source photos per photo (unset: the quality's)", low=1, metavar="N")
    min_angle_deg: float = option(3.0, "smallest median triangulation angle of a source photo", low=0.0,
                                  high=90.0, unit="degrees")
    fuse: bool = option(True, "fuse the depth maps into dense/fused.ply at the end")
    use_cuda: bool | None = option(None, "COLMAP's CUDA PatchMatch (unset: when pycolmap has CUDA)")
    # why: docs/decisions/dense-fusion-min-pixels.md
    fusion_min_num_pixels: int = option(2, "photos that must agree on a fused point", low=1, metavar="N")

@dataclass
class DenseResult:
    """What ``run_dense`` did; ``as_dict()`` is the JSON the CLI prints.

    depth_maps: photos with a geometric map; fused_points: points in fused.ply;
    method: "cpu" or "cuda"; skipped: photos without maps, by name, with the reason;
    reused: photos whose raw map a previous run had made for the same inputs.
    """
    depth_maps: int = 0
    fused_points: int = 0
    seconds: float = 0.0
    method: str = "cpu"
    skipped: list = field(default_factory=list)   # [{"image": name, "reason": text}]
    reused: int = 0
    remade: int = 0     # maps a previous run had made for the same inputs, found changed or cut short
    fused_ply: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------- entry point

def run_dense(dense_dir, options: DenseOptions | None = None, progress=None, cluster: str | None = None
              ) -> DenseResult:
    """Depth maps, normal maps and ``fused.ply`` for the dense workspace ``dense_dir``.

    The depth maps are computed in this machine's worker processes, or with ``cluster`` (a
    Dask scheduler's address, :mod:`uw_addon.executor`) on that cluster's workers,
    which must see ``dense_dir`` at the same path; the same maps either way. A scheduler that
    cannot be reached raises :class:`~uw_addon.executor.ClusterError` before anything
    is written.

    Raises :class:`DenseError` (naming the folder) when ``images/`` or ``sparse/`` is
    missing or unreadable, or the disk lacks room for the maps; :class:`Cancelled`
    after ``progress.cancel()``. Photos without usable neighbours are skipped by name
    (``DenseResult.skipped``); the others go on.

    Overwrites the maps in ``stereo/`` and ``fused.ply``, each file atomically, and writes
    ``stereo/uw_dense.json``: per photo, a key of everything its maps depend on (the
    photo's and its sources' size+mtime, cameras and poses, the depth range and the stereo
    parameters), rewritten after every finished photo; a re-run reuses maps whose key is
    unchanged. A cancel is checked between photos and, through an event the workers poll,
    every few planes inside a photo, so it stops within about a second, and a cancelled
    photo leaves no file.
    """
    started = time.perf_counter()
    options = options or DenseOptions()
    progress = progress if progress is not None else null_progress()
    dense = Path(dense_dir)
    _check_workspace(dense)
    params = stereo.params_for(options.quality, neighbours=options.max_neighbours)
    progress.update(0.0, "reading the sparse model")
    try:
        views = load_views(dense / "sparse", max_neighbours=params.neighbours, min_angle_deg=options.min_angle_deg)
    except ValueError as exc:  # pycolmap's unreadable model, or a camera that is not PINHOLE
        raise DenseError(f"{dense / 'sparse'}: {exc}") from None
    except (RuntimeError, IndexError) as exc:
        raise DenseError(_unreadable_model(dense / "sparse", exc)) from None
    result = DenseResult()
    missing = {n for n in views if not (dense / "images" / n).is_file()}
    for name, view in views.items():
        if name in missing:
            view.sources, view.reason = [], f"photo missing from {dense / 'images'}"
            continue
        had = bool(view.sources)
        view.sources = [s for s in view.sources if s not in missing]
        if had and not view.sources:
            view.reason = "the photos of all its neighbours are missing"
    usable = {n: v for n, v in views.items() if v.sources}
    result.skipped = [{"image": n, "reason": v.reason} for n, v in views.items() if not v.sources]
    _check_disk(dense, usable.values(), params)
    pycolmap = _pycolmap()
    cuda = pycolmap.has_cuda and options.use_cuda is not False
    pool = _Pool(options.jobs or min(2, os.cpu_count() or 1), None if cuda else cluster)
    if pool.address is not None:
        pool.get()  # a scheduler that cannot be reached is said before anything is written
    try:
        for sub in ("depth_maps", "normal_maps"):
            (dense / "stereo" / sub).mkdir(parents=True, exist_ok=True)
        maps.write_configs(dense, {n: v.sources for n, v in usable.items()}, fusion_names=[])
        if cuda:
            result.method = "cuda"
            _cuda_patch_match(dense, usable, params, progress.sub(0.0, 0.9))
            done = [n for n in usable if maps.map_paths(dense, n, "geometric")[0].is_file()]
        else:
            done = _cpu_maps(dense, views, usable, params, pool, progress.sub(0.0, 0.9), result)
    finally:
        pool.close()
    result.depth_maps = len(done)
    maps.write_configs(dense, {n: v.sources for n, v in usable.items()}, fusion_names=done)
    if options.fuse and done:
        progress.update(0.9, "fusing the depth maps")
        fusion_options = pycolmap.StereoFusionOptions()
        fusion_options.min_num_pixels = options.fusion_min_num_pixels
        # COLMAP checks each pixel against up to 50 overlapping photos: where every photo sees
        # the whole scene (an object shot all round) fusion grows with the square of the photos.
        # Twice the sources per photo bounds it, as the depth maps themselves are bounded.
        fusion_options.check_num_images = max(2 * params.neighbours, 10)
        result.fused_points = fuse(dense, options=fusion_options, progress=progress)
        result.fused_ply = str(dense / "fused.ply")
    progress.update(1.0, f"{result.depth_maps} depth maps, {result.fused_points} fused points")
    result.seconds = round(time.perf_counter() - started, 3)
    return result


def _unreadable_model(sparse: Path, error: Exception) -> str:
    """What is wrong with a model pycolmap refused: pycolmap says only, for a truncated
    images.bin, "unordered_map::at"; the project's own reader names the file and the offset."""
    try:
        colmap.read_model(sparse)
    except colmap.ModelError as problem:
        return str(problem)
    return f"{sparse}: pycolmap cannot read the model ({error})"


def _check_workspace(dense: Path) -> None:
    if not dense.is_dir():  # name the folder given, not one that is not there
        raise DenseError(f"{dense.parent}: no dense/ folder (nor images/ and sparse/ in it); run `reconstruct` "
                         "with undistortion, which makes the dense/ folder")
    missing = [p for p in ("images", "sparse") if not (dense / p).is_dir()]
    if missing:
        raise DenseError(f"{dense}: not a dense workspace (no {' or '.join(m + '/' for m in missing)}); "
                         "run `reconstruct` with undistortion, which makes the dense/ folder")
    if not any((dense / "sparse" / f"images.{ext}").is_file() for ext in ("bin", "txt")):
        raise DenseError(f"{dense / 'sparse'}: no sparse model (images.bin); run `reconstruct` with "
                         "undistortion, which makes the dense/ folder")


def _check_disk(dense: Path, views, params) -> None:
    pixels = sum(np.prod(stereo.map_size(v.width, v.height, params.scale)) for v in views)
    need = int(pixels * (BYTES_PER_MAP_PIXEL + BYTES_PER_FUSED_PIXEL) * 1.1)
    free = shutil.disk_usage(dense).free
    if free < need:
        raise DenseError(f"{dense}: the depth maps need about {need / 1e9:.2f} GB and only "
                         f"{free / 1e9:.2f} GB is free on that disk")


# ---------------------------------------------------------------- CPU path

def _cpu_maps(dense, views, usable, params, pool, progress, result) -> list:
    """Both passes, their tasks in ``pool``; returns the names that have geometric maps."""
    record_path = dense / "stereo" / RECORD
    record = _load_record(record_path)
    photo_keys = {n: _photo_key(dense, views, v, params) for n, v in usable.items()}
    failed = {}

    def reusable(name, kind, key):
        """The maps a run made for this key, as it wrote them (a file changed since, truncated or
        rewritten, is made again and counted in ``remade``)."""
        entry = record.get(name, {})
        if entry.get(kind) != key:
            return False
        paths = maps.map_paths(dense, name, kind)
        files = entry.get(f"{kind}_files")  # absent in a record an earlier version wrote: whole is enough
        if all(maps.is_whole(p) for p in paths) and files in (None, [_stat(p) for p in paths]):
            return True
        result.remade += 1
        return False

    def finished(kind, key):
        def on_done(name, outcome):
            if isinstance(outcome, str):
                failed[name] = outcome
                return
            entry = record.setdefault(name, {})
            if kind == "photometric":
                entry.clear()
            entry[kind] = key[name]
            entry[f"{kind}_files"] = [_stat(p) for p in maps.map_paths(dense, name, kind)]
            _save_record(record_path, record)
        return on_done

    # Pass 1: photometric maps.
    todo = [n for n in usable if not reusable(n, "photometric", photo_keys[n])]
    tasks = [(n, (str(dense), usable[n], [views[s] for s in usable[n].sources], params)) for n in todo]
    if len(todo) <= 1:
        pool.jobs = 1  # no processes to start for one photo
    _run(_photometric_job, tasks, pool, progress.sub(0.0, 0.85), finished("photometric", photo_keys), "depth map")
    # Pass 2: geometric maps, from the photometric maps of the photo and its sources.
    # Cheap (a few remaps per photo): in the pool only if pass 1 already started it.
    have = [n for n in usable if n not in failed]
    geo_keys = {n: _hash([photo_keys[n], [photo_keys[s] for s in usable[n].sources if s in have],
                          asdict(params)]) for n in have}
    todo2 = [n for n in have if not reusable(n, "geometric", geo_keys[n])]
    tasks = [(n, (str(dense), usable[n], [views[s] for s in usable[n].sources if s in have], params))
             for n in todo2]
    if pool.executor is None:
        pool.jobs = 1
    _run(_geometric_job, tasks, pool, progress.sub(0.85, 1.0), finished("geometric", geo_keys),
         "consistency check")
    result.reused = len([n for n in have if n not in todo])  # raw maps reused (the costly part)
    result.skipped += [{"image": n, "reason": r} for n, r in failed.items()]
    return [n for n in usable if n not in failed]


def _stat(path):
    try:
        return stat_pair(path)
    except OSError:
        return None


class _Pool:
    """The executor of the depth-map tasks (:func:`task_executor`), made on first use (starting
    a process pool costs about a second: each worker imports numpy and OpenCV) and shared by
    both passes. ``jobs`` <= 1 without a cluster ``address`` runs the tasks in this process."""

    def __init__(self, jobs, address=None):
        self.jobs = jobs
        self.address = address
        self.executor = None
        self.stop = None

    @property
    def in_process(self) -> bool:
        return self.address is None and self.jobs <= 1

    def get(self):
        if self.executor is None:
            # The pool's workers ignore Ctrl-C: this process cancels them through ``stop``, an
            # event they inherit; a cluster's tasks are released instead.
            self.stop = multiprocessing.get_context("spawn").Event() if self.address is None else None
            self.executor = task_executor(self.jobs, self.address, initializer=_worker_init,
                                          initargs=(self.stop,))
        return self.executor

    def abort(self):
        if self.executor is not None:
            if self.stop is not None:
                self.stop.set()
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None

    def close(self):
        if self.executor is not None:
            self.executor.shutdown(wait=True)
            self.executor = None


def _run(fn, tasks, pool, progress, on_done, what):
    """Run ``fn(*args)`` for every (name, args) in ``tasks``; ``on_done(name, outcome)``
    in this process after each. Stops with :class:`Cancelled` within about a second
    of ``progress.cancelled`` (workers poll a shared event every few planes)."""
    total = max(len(tasks), 1)
    if not tasks:
        return
    if pool.in_process:  # cancel through the plane-sweep callback
        for i, (name, args) in enumerate(tasks):
            progress.update(i / total, f"{what} {i + 1}/{len(tasks)}: {name}")
            on_done(name, fn(*args, cancelled=lambda: progress.cancelled))
        progress.update(1.0, f"{what}s done")
        return
    executor = pool.get()
    try:
        futures = {executor.submit(fn, *args): name for name, args in tasks}
        finished = 0
        pending = set(futures)
        while pending:
            if progress.cancelled:
                raise Cancelled("cancelled by the user")
            ready, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for future in ready:
                finished += 1
                name = futures[future]
                on_done(name, future.result())
                progress.update(finished / total, f"{what} {finished}/{len(tasks)}: {name}")
    except BaseException:
        pool.abort()
        raise


_STOP = None


def _worker_init(stop):
    global _STOP
    _STOP = stop
    _cv2().setNumThreads(1)  # one process per core already


def _cancel_check(cancelled):
    def check(_fraction=None):
        if (cancelled is not None and cancelled()) or (_STOP is not None and _STOP.is_set()):
            raise Cancelled("cancelled by the user")
    return check


def _read_grey(dense, view, map_w, map_h):
    cv2 = _cv2()
    img = cv2.imread(str(Path(dense) / "images" / view.name), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise OSError(f"cannot read {Path(dense) / 'images' / view.name}")
    if img.shape != (view.height, view.width):  # a photo not at its camera's size
        img = cv2.resize(img, (view.width, view.height), interpolation=cv2.INTER_AREA)
    return stereo.prepare_image(img, map_w, map_h)


def _map_geometry(view, params):
    mw, mh = stereo.map_size(view.width, view.height, params.scale)
    return mw, mh, stereo.scaled_K(view.K, view.width, view.height, mw, mh)


def _photometric_job(dense, view, source_views, params, cancelled=None):
    """Worker: the raw depth map of one photo. Returns seconds, or a reason string."""
    check = _cancel_check(cancelled)
    check()
    mw, mh, K = _map_geometry(view, params)
    try:
        ref = _read_grey(dense, view, mw, mh)
        sources = []
        for s in source_views:
            sw, sh, Ks = _map_geometry(s, params)
            R, t = stereo.relative_pose(view.R, view.t, s.R, s.t)
            sources.append((_read_grey(dense, s, sw, sh), Ks, R, t))
    except OSError as exc:
        return str(exc)
    started = time.perf_counter()
    depth, _cost = stereo.plane_sweep(ref, K, sources, view.depth_range, params, progress=check,
                                      ground_plane=view.ground_plane)
    normal = stereo.normals_from_depth(depth, K, params.normal_window)
    d_path, n_path = maps.map_paths(dense, view.name, "photometric")
    maps.write_map(n_path, normal)
    maps.write_map(d_path, depth)
    return time.perf_counter() - started


def _geometric_job(dense, view, source_views, params, cancelled=None):
    """Worker: keep the pixels of a raw map that its sources' raw maps confirm."""
    _cancel_check(cancelled)()
    mw, mh, K = _map_geometry(view, params)
    depth = maps.read_map(maps.map_paths(dense, view.name, "photometric")[0])
    others = []
    for s in source_views:
        _sw, _sh, Ks = _map_geometry(s, params)
        R, t = stereo.relative_pose(view.R, view.t, s.R, s.t)
        others.append((maps.read_map(maps.map_paths(dense, s.name, "photometric")[0]), Ks, R, t))
    if not others:
        return "none of its neighbours has a depth map to check it against"
    keep = stereo.consistent(depth, K, others, params)
    depth = np.where(keep, depth, 0).astype(np.float32)
    d_path, n_path = maps.map_paths(dense, view.name, "geometric")
    maps.write_map(n_path, stereo.normals_from_depth(depth, K, params.normal_window))
    maps.write_map(d_path, depth)
    return 0.0


# ---------------------------------------------------------------- resume record

def _hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=_plain).encode()).hexdigest()


def _plain(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _photo_key(dense, views, view, params) -> str:
    def one(v):
        return [v.name, stat_pair(Path(dense) / "images" / v.name), list(v.camera),
                np.round(v.R, 12), np.round(v.t, 12)]
    return _hash([one(view), [one(views[s]) for s in view.sources], view.depth_range, view.ground_plane,
                  asdict(params)])


def _load_record(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        return data.get("photos", {}) if data.get("version") == 1 else {}
    except (OSError, ValueError, AttributeError):
        return {}


def _save_record(path: Path, record: dict) -> None:
    with atomic_path(path) as tmp:
        write_synced(tmp, json.dumps({"version": 1, "photos": record}, indent=1).encode())


# ---------------------------------------------------------------- CUDA path

def _cuda_patch_match(dense, usable, params, progress) -> None:
    """COLMAP's CUDA patch match (photometric then geometric maps), same outputs."""
    pycolmap = _pycolmap()
    options = pycolmap.PatchMatchOptions()
    sizes = [max(v.width, v.height) for v in usable.values()]
    if sizes:
        options.max_image_size = int(round(max(sizes) * params.scale))
    options.geom_consistency = True
    progress.update(0.0, "COLMAP patch match (CUDA)")
    with cancellation_token(progress) as token:
        pycolmap.patch_match_stereo(str(dense), workspace_format="COLMAP", pmvs_option_name="option-all",
                                    options=options, cancellation_token=token)
    progress.update(1.0, "patch match done")


# ---------------------------------------------------------------- on a workspace

def dense_workspace(workspace, options: DenseOptions | None = None, mesh_options=None, progress=None,
                    cluster: str | None = None) -> dict:
    """The dense stage on a COLMAP workspace: depth maps and fusion in ``workspace/dense`` (on the
    Dask ``cluster`` when given, see :func:`run_dense`), then
    (unless ``mesh_options`` is False) the Poisson mesh of the fused points into
    ``workspace/meshed-poisson.ply``. Returns the figures the CLI prints: ``depth_maps``,
    ``fused_points``, ``faces``, ``seconds``, ``method`` ("cpu" or "cuda"), ``skipped``...
    """
    started = time.perf_counter()
    progress = progress if progress is not None else null_progress()
    workspace = Path(workspace)
    if not workspace.is_dir():
        raise DenseError(f"{workspace}: {'not a folder' if workspace.exists() else 'no such folder'}")
    dense = workspace / "dense" if (workspace / "dense").is_dir() or not (workspace / "images").is_dir() \
        else workspace  # the dense folder itself may be given
    meshing = mesh_options is not False
    result = run_dense(dense, options, progress.sub(0.0, 0.8 if meshing else 1.0), cluster).as_dict()
    result["faces"] = 0
    if meshing and result["fused_points"]:
        root = dense.parent if dense.name == "dense" else dense
        mesh = mesh_workspace(root, mesh_options, use_dense=True, progress=progress.sub(0.8, 1.0))
        result.update(faces=mesh["mesh_faces"], mesh=mesh["mesh"])
    result["seconds"] = round(time.perf_counter() - started, 3)
    return result
