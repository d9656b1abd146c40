"""Photos in, a standard COLMAP workspace out (pycolmap, CPU).

``run_reconstruct(images, workspace, options, progress)`` runs SIFT extraction,
matching (:mod:`.matching`), mapping and the iterative reprojection filter
(:mod:`.reproj_filter`), and writes what COLMAP's GUI, OpenMVS and others open::

    workspace/database.db
    workspace/vocab_tree.bin                           (the survey's own, if a matcher used one)
    workspace/sparse/0/{cameras,images,points3D}.bin   (the filtered model)
    workspace/dense/{images,sparse,stereo}             (undistorted, if asked for)

SIFT's resolution and limits come from a sparse quality (:data:`SPARSE_QUALITIES`).
All the work happens in a hidden temporary folder inside the workspace, moved into
place only at the end: a failed or cancelled run never leaves a workspace that looks
complete. The database a killed run leaves there is taken up by the next run on the same
photos and options, whose features and matched pairs it reuses. In a re-used workspace,
meshes and textures made from the previous model go to ``stale-outputs/`` (the warnings say
so): they would not match the new one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..deps import pycolmap as _pycolmap
from ..io.files import walk_files
from ..options import OptionError, option, validate
from ..io.images import PHOTO_SUFFIXES, ImageError, image_size
from ..processes import available_memory
from ..progress import Cancelled, Progress, cancellation_token, null_progress
from ..recolour.backup import relocate_backups
from .mapping_failure import explain as explain_mapping_failure
from .matching import AUTO_EXHAUSTIVE_MAX, VOCAB_TREE_FILE, match_photos
from .reproj_filter import FilterOptions, filter_reconstruction, observation_rms

# (value, label, description): the choices as the panel shows them. The camera models are COLMAP's
# (pycolmap.CameraModelId), those a survey camera or housing is fitted with first.
CAMERA_MODEL_CHOICES = (("SIMPLE_PINHOLE", "Simple Pinhole", "f, cx, cy"), ("PINHOLE", "Pinhole", "fx, fy, cx, cy"),
                        ("SIMPLE_RADIAL", "Simple Radial", "f, cx, cy, k (COLMAP's default)"),
                        ("RADIAL", "Radial", "f, cx, cy, k1, k2"),
                        ("OPENCV", "OpenCV", "fx, fy, cx, cy, k1, k2, p1, p2"),
                        ("FULL_OPENCV", "Full OpenCV", "OpenCV with k3..k6"),
                        ("OPENCV_FISHEYE", "OpenCV Fisheye", "fx, fy, cx, cy, k1..k4"),
                        ("SIMPLE_RADIAL_FISHEYE", "Simple Radial Fisheye", "f, cx, cy, k"),
                        ("RADIAL_FISHEYE", "Radial Fisheye", "f, cx, cy, k1, k2"),
                        ("FOV", "FOV", "fx, fy, cx, cy, omega"),
                        ("THIN_PRISM_FISHEYE", "Thin Prism Fisheye", "fisheye with thin-prism terms"))
CAMERA_SHARING_CHOICES = (("single", "Single", "One camera for all photos (one per photo size)"),
                          ("per-folder", "Per Folder", "One camera per sub-folder"),
                          ("per-image", "Per Photo", "One camera per photo"))
MATCHER_CHOICES = (("auto", "Auto", f"Exhaustive up to {AUTO_EXHAUSTIVE_MAX} photos, Vocabulary Tree above"),
                   ("exhaustive", "Exhaustive", "Every pair of photos"),
                   ("vocabtree", "Vocabulary Tree", "Each photo with the photos that look most like it "
                                                    "(a tree built from the survey's own features)"),
                   ("sequential", "Sequential", "Neighbours in file order (video-like surveys)"),
                   ("spatial", "Spatial", "Neighbours by GPS position (needs GPS in EXIF)"))
MAPPER_CHOICES = (("incremental", "Incremental", "COLMAP's incremental mapper"),
                  ("global", "Global", "COLMAP's global mapper (GLOMAP)"))
# Beside the staging database: what it was made from (:func:`_made_from`).
MADE_FROM_FILE = "database.json"
# Peak memory of COLMAP's CPU SIFT per pixel of the extracted photo
# (why: docs/decisions/sparse-sift-memory.md).
SIFT_BYTES_PER_PIXEL = 300


class ReconstructError(Exception):
    """A failure the user can act on; the message names the folder or file. ``reason``
    says why mapping gave no model (:func:`.mapping_failure.explain`), for callers that
    add their own advice: "matches", "same-view", "baseline" or "other"."""

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        self.reason = reason


# What SIFT sees and keeps, by sparse quality. "colmap" is COLMAP's own defaults; "detail"
# native resolution and twice the keypoints and matches (as the Adams paper keeps detail).
# bench/bench_sparse_quality.py measures what "detail" buys once the dense stage carries the
# surface's detail. Why "colmap" by default: docs/decisions/sparse-quality.md.
SPARSE_QUALITIES = {
    "colmap": {"max_image_size": 3200, "max_num_features": 8192, "max_num_matches": 32768},
    "detail": {"max_image_size": 0, "max_num_features": 16384, "max_num_matches": 65536},
}
DEFAULT_SPARSE_QUALITY = "colmap"
_DEFAULT = SPARSE_QUALITIES[DEFAULT_SPARSE_QUALITY]


@dataclass
class ReconstructOptions:
    """Options of :func:`run_reconstruct`. ``max_image_size``, ``max_num_features`` and
    ``max_num_matches`` default to the sparse quality DEFAULT_SPARSE_QUALITY
    (:meth:`for_quality` gives the others); ``filter.max_error`` 0 turns the filter off."""

    camera_model: str = option("SIMPLE_RADIAL", "COLMAP camera model fitted to the photos (its parameters)",
                               choices=CAMERA_MODEL_CHOICES, panel="main", label="Camera Model")
    camera_sharing: str = option("single", "one camera for all photos, per folder, or per photo; photos of "
                                           "different sizes never share one", choices=CAMERA_SHARING_CHOICES,
                                 panel="advanced", label="Cameras")
    max_image_size: int = option(_DEFAULT["max_image_size"], "longest side SIFT sees; 0 = native resolution "
                                                             "(lowered when memory cannot hold it)", low=0, unit="px",
                                 panel="advanced")
    max_num_features: int = option(_DEFAULT["max_num_features"], "SIFT keypoints per photo", low=1,
                                   flag="--max-features", metavar="N", panel="advanced",
                                   label="Max Keypoints")
    max_num_matches: int = option(_DEFAULT["max_num_matches"], "matches per photo pair", low=1,
                                  flag="--max-matches", metavar="N")
    # why: docs/decisions/sparse-guided-matching.md
    guided_matching: bool = option(False, "re-match guided by the two-view geometry (on the CPU it costs about "
                                          "20x the time and GBs of memory per pair at high keypoint counts)",
                                   panel="advanced")
    # why: docs/decisions/matcher-default.md
    matcher: str = option("auto", "photo pairs to match: by photo count, all, the most similar ones "
                                  "(vocabulary tree), neighbours in name order (video-like surveys), or "
                                  "by GPS in the EXIF", choices=MATCHER_CHOICES, panel="main", label="Matcher")
    sequential_overlap: int = option(10, "sequential matcher: neighbours per photo", low=1, metavar="N",
                                     panel="main", label="Overlap")
    loop_detection: bool = option(False, "sequential matcher: also match every 10th photo with the "
                                         "photos that look most like it (a dive that comes back over the "
                                         "same ground)", panel="main")
    vocabtree_images: int = option(100, "vocabulary-tree matcher: the most similar photos each photo is "
                                        "matched with", low=1, metavar="N", panel="advanced",
                                   label="Similar Photos")
    mapper: str = option("incremental", "incremental or COLMAP's global mapper", choices=MAPPER_CHOICES,
                         panel="advanced", label="Mapper")
    filter: FilterOptions = field(default_factory=FilterOptions)
    undistort: bool = option(True, "also write dense/ with undistorted photos", panel="main",
                             label="Undistorted Workspace")
    num_threads: int = option(-1, "threads for COLMAP (-1: all cores)", low=-1, flag="--threads", metavar="N")

    @classmethod
    def for_quality(cls, quality: str, **overrides) -> "ReconstructOptions":
        """The options of a sparse quality (:data:`SPARSE_QUALITIES`), with ``overrides`` on top."""
        if quality not in SPARSE_QUALITIES:
            raise ValueError(f"sparse quality must be one of {', '.join(SPARSE_QUALITIES)}, not {quality!r}")
        return cls(**{**SPARSE_QUALITIES[quality], **overrides})


@dataclass
class ReconstructResult:
    registered: int                # photos with a pose in the model
    images: int                    # photos that went into COLMAP
    points: int                    # 3D points after the filter
    rms_before: float              # RMS reprojection error (px) before the filter
    rms_after: float               # ... and after it
    filter_rounds: list            # one dict per filter round
    seconds: float
    model_path: str                # workspace/sparse/0
    workspace: str = ""
    images_path: str = ""
    cameras: int = 0
    points_before_filter: int = 0
    unregistered: list = field(default_factory=list)   # photo names without a pose
    skipped: list = field(default_factory=list)        # [{"file", "error"}] unreadable photos
    warnings: list = field(default_factory=list)
    phase_seconds: dict = field(default_factory=dict)
    matcher: str = ""              # the matcher that ran ("auto" resolved)
    matched_pairs: int = 0         # photo pairs the matcher chose

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def list_photos(images_dir: Path, exclude=()) -> list:
    """Photo names under ``images_dir`` (relative, '/'-separated, sorted), skipping
    hidden files and folders and anything under ``exclude`` (the workspace)."""
    return sorted(path.relative_to(images_dir).as_posix()
                  for path in walk_files(images_dir, PHOTO_SUFFIXES, exclude, skip_hidden_folders=True))


def _check_options(options: ReconstructOptions) -> None:
    try:
        validate(options)
    except OptionError as error:
        raise ReconstructError(str(error)) from None
    pycolmap = _pycolmap()
    if options.camera_model not in pycolmap.CameraModelId.__members__:
        models = ", ".join(m for m in pycolmap.CameraModelId.__members__ if m != "INVALID")
        raise ReconstructError(f"unknown camera model '{options.camera_model}' (COLMAP knows {models})")
    if options.mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise ReconstructError("this pycolmap has no global mapper; use --mapper incremental")


def _scan_photos(images_dir: Path, names, progress: Progress):
    """Every photo's size from its header: ``({name: (width, height)}, skipped)``.

    The size is as stored (COLMAP ignores EXIF rotation). Unreadable, empty or
    truncated photos are skipped and named; COLMAP would otherwise drop them with
    only a log line.
    """
    sizes, skipped = {}, []
    for i, name in enumerate(names):
        progress.update(i / len(names), f"checking photo {i + 1}/{len(names)}: {name}")
        try:
            sizes[name] = image_size(images_dir / name)
        except ImageError as error:
            skipped.append({"file": str(images_dir / name), "error": str(error)})
    return sizes, skipped


def camera_groups(sizes: dict, sharing: str):
    """Photos that share one camera: same folder (for per-folder) and same size."""
    groups = {}
    for name, size in sizes.items():
        folder = name.rpartition("/")[0] if sharing == "per-folder" else ""
        groups.setdefault((folder, size), []).append(name)
    return list(groups.values())


def _reader_options(options):
    reader = _pycolmap().ImageReaderOptions()
    reader.camera_model = options.camera_model
    return reader


def _import(database, images_dir, sizes, options, warnings):
    """Photos and cameras into the database, one camera per sharing group."""
    pycolmap = _pycolmap()
    reader = _reader_options(options)
    names = sorted(sizes)
    if options.camera_sharing == "per-image":
        pycolmap.import_images(database, images_dir, pycolmap.CameraMode.PER_IMAGE, names, reader)
    else:
        groups = camera_groups(sizes, options.camera_sharing)
        distinct_sizes = sorted({sizes[g[0]] for g in groups})
        if options.camera_sharing == "single" and len(distinct_sizes) > 1:
            described = ", ".join(f"{w}x{h}" for w, h in distinct_sizes)
            warnings.append(f"the photos have {len(distinct_sizes)} different sizes ({described}): "
                            f"one camera per size instead of a single camera")
        for group in groups:  # each call makes one new camera for its group
            pycolmap.import_images(database, images_dir, pycolmap.CameraMode.SINGLE, group, reader)


def _check_gps(database, images_dir, options, warnings):
    """Spatial matching needs GPS: say so before the slow extraction starts."""
    if options.matcher != "spatial":
        return
    with contextlib.closing(_pycolmap().Database.open(database)) as db:
        num_images = db.num_images()
        with_gps = sum(1 for prior in db.read_all_pose_priors() if prior.has_position())
    if with_gps == 0:
        raise ReconstructError(
            f"{images_dir}: spatial matching needs GPS positions in the photos' EXIF, and none "
            f"of the {num_images} photos has one; use --matcher exhaustive or sequential")
    if with_gps < num_images:
        warnings.append(f"only {with_gps} of {num_images} photos have GPS: "
                        f"the others get no spatial matches")


def extraction_plan(largest, max_image_size, threads, available):
    """``(threads, max_image_size, note)`` so that the parallel SIFT extractions fit
    in half the available memory: fewer threads first, then a smaller size."""
    width, height = largest
    longest = max(width, height)
    size = max_image_size if 0 < max_image_size < longest else longest
    if available is None:
        return threads, size, None
    budget = available / 2
    per_photo = width * height * (size / longest) ** 2 * SIFT_BYTES_PER_PIXEL
    if per_photo * threads <= budget:
        return threads, size, None
    if per_photo <= budget:
        fit = int(budget // per_photo)
        return fit, size, (f"SIFT on {fit} photo(s) at a time instead of {threads}: "
                           f"{available / 2**30:.1f} GB of memory free")
    smaller = int(size * (budget / per_photo) ** 0.5)
    return 1, smaller, (f"photos downscaled to {smaller} px for SIFT (native {longest} px "
                        f"needs about {per_photo / 2**30:.1f} GB; {available / 2**30:.1f} GB free)")


def _made_from(images_dir: Path, sizes: dict, options) -> dict:
    """What a database's photos and features are made from: the photos (size and time of each
    file) and the options SIFT and the cameras depend on."""
    photos = {}
    for name in sorted(sizes):
        stat = (images_dir / name).stat()
        photos[name] = [stat.st_size, stat.st_mtime_ns]
    return {"images": str(images_dir), "photos": photos,
            **{key: getattr(options, key) for key in ("camera_model", "camera_sharing", "max_image_size",
                                                       "max_num_features")}}


def _take_up_killed_run(workspace: Path, staging: Path, made_from: dict) -> bool:
    """Move into ``staging`` the database a killed run left in its staging folder (the newest
    one made from ``made_from``), for its features and matched pairs; delete every staging
    folder a killed run left. True if a database was taken up."""
    stale = sorted((folder for folder in workspace.glob(".uw-reconstruct.*.part") if folder != staging),
                   key=lambda folder: folder.stat().st_mtime, reverse=True)
    taken = False
    for folder in stale:
        record = folder / MADE_FROM_FILE
        if not taken and (folder / "database.db").is_file() and record.is_file():
            with contextlib.suppress(OSError, ValueError):
                if json.loads(record.read_text(encoding="utf-8")) == made_from:
                    os.replace(record, staging / MADE_FROM_FILE)
                    for part in folder.glob("database.db*"):  # SQLite's -wal holds the last commits
                        os.replace(part, staging / part.name)
                    taken = True
        shutil.rmtree(folder, ignore_errors=True)
    return taken


def _extract(database, images_dir, names, largest, options, progress, warnings):
    """SIFT features, a few photos per call, for per-photo progress and cancel."""
    pycolmap = _pycolmap()
    reader = _reader_options(options)
    threads = options.num_threads if options.num_threads > 0 else (os.cpu_count() or 1)
    threads, size, note = extraction_plan(largest, options.max_image_size, threads,
                                          available_memory())
    if note:
        warnings.append(note)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.max_image_size = size
    extraction.sift.max_num_features = options.max_num_features
    # Batches as large as the thread count keep COLMAP's per-image parallelism
    # and still give per-photo progress and a prompt cancel.
    batch = threads
    for start in range(0, len(names), batch):
        progress.update(start / len(names),
                        f"SIFT features: photo {start + 1}/{len(names)} ({names[start]})")
        with cancellation_token(progress) as token:
            pycolmap.extract_features(database, images_dir, names[start:start + batch],
                                      pycolmap.CameraMode.SINGLE, reader, extraction,
                                      cancellation_token=token)


def _map(database, images_dir, output, options, num_images, progress):
    pycolmap = _pycolmap()
    output.mkdir(parents=True, exist_ok=True)
    if options.mapper == "global":
        progress.update(0.0, f"global mapping of {num_images} photos")
        pipeline = pycolmap.GlobalPipelineOptions()
        pipeline.num_threads = options.num_threads
        models = pycolmap.global_mapping(database, images_dir, output, pipeline)
        progress.check()
    else:
        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.num_threads = options.num_threads
        registered = [0]
        with cancellation_token(progress) as token:
            def next_image():  # called by COLMAP after each registration; never raise in here
                registered[0] += 1
                try:
                    progress.update(min(registered[0] / num_images, 1.0),
                                    f"incremental mapping: {registered[0]} photos registered")
                except Cancelled:
                    token.cancel()
            models = pycolmap.incremental_mapping(database, images_dir, output, pipeline,
                                                  next_image_callback=next_image,
                                                  cancellation_token=token)
    if not models:
        return None, 0
    best = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    return best, len(models)


@contextlib.contextmanager
def _phase(phases: dict, name: str, images_dir: Path):
    """Time one phase; pycolmap's failed checks (ValueError/RuntimeError) become a
    ReconstructError that says where it stopped."""
    started = time.perf_counter()
    try:
        yield
    except (ValueError, RuntimeError) as error:
        raise ReconstructError(f"{images_dir}: COLMAP stopped during '{name}': {error}") from None
    phases[name] = round(time.perf_counter() - started, 3)


# What later stages (or COLMAP's dense steps) make from a model, at the top of a
# workspace or in dense/: none of it matches a new model.
DERIVED_OUTPUTS = ("fused.ply", "meshed-poisson.ply", "meshed-delaunay.ply", "meshed-trimmed.ply",
                   "meshed-simplified.ply", "textured")
STALE_FOLDER = "stale-outputs"


def _set_aside_derived(workspace: Path):
    """Move the workspace's meshes and textures into ``workspace/stale-outputs``
    (out of the importer's and the surface step's way, but not deleted at once:
    they may have taken hours), first deleting what an earlier run left there, so
    re-runs do not pile up copies; moved textures' recolour backups are relocated
    with them. Returns that folder and the moved paths, or (None, [])."""
    found = [folder / name for folder in (workspace, workspace / "dense")
             for name in DERIVED_OUTPUTS if (folder / name).exists()]
    if not found:
        return None, []
    aside = workspace / STALE_FOLDER
    shutil.rmtree(aside, ignore_errors=True)
    for path in found:
        target = aside / path.relative_to(workspace)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
        if target.is_dir():  # recoloured textures: their backups must restore them where they are now
            relocate_backups(path, target)
    return aside, [str(p.relative_to(workspace)) for p in found]


def _move_into_place(staging: Path, workspace: Path, parts, warnings) -> None:
    """Swap the finished parts from ``staging`` into the workspace: the derived meshes and
    textures go to ``stale-outputs`` (:func:`_set_aside_derived`), the workspace's model
    parts move into ``staging/.old`` (deleted with the staging folder), the sparse model
    first; the new parts move in, the sparse model last, so a crash in between never
    leaves a workspace that looks complete. Parts this run does not write (``dense/``
    without undistort) are removed too: they belong to the replaced model."""
    aside, moved = _set_aside_derived(workspace)
    if moved:
        warnings.append(f"moved the previous model's {', '.join(moved)} to {aside} (replacing "
                        f"what an earlier run put there): they do not match the new model")
    trash = staging / ".old"
    trash.mkdir()
    order = ["sparse"] + [p for p in parts if p != "sparse"]
    for part in order:
        if (workspace / part).exists():
            if not (staging / part).exists():
                warnings.append(f"removed the previous model's {workspace / part} "
                                f"(this run did not make a new one)")
            os.replace(workspace / part, trash / part)
    for part in order[1:] + ["sparse"]:
        if (staging / part).exists():
            os.replace(staging / part, workspace / part)


def _remove_staging(staging: Path) -> None:
    """Remove the staging folder, also when a second Ctrl-C (KeyboardInterrupt, the CLI's
    "stop now") lands in the middle of it: raised again once the folder is gone."""
    interrupted = None
    while True:
        try:
            shutil.rmtree(staging, ignore_errors=True)
            break
        except KeyboardInterrupt as error:
            interrupted = error
    if interrupted is not None:
        raise interrupted


def run_reconstruct(images, workspace, options: ReconstructOptions | None = None,
                progress: Progress | None = None) -> ReconstructResult:
    """Reconstruct the photos in the folder ``images`` into the COLMAP workspace
    ``workspace``. Raises :class:`ReconstructError` for bad input (the message
    names the folder or file) and :class:`Cancelled` after a cancel."""
    options = options or ReconstructOptions()
    progress = progress or null_progress()
    _check_options(options)
    pycolmap = _pycolmap()
    started = time.perf_counter()
    phases = {}
    images_dir = Path(images).resolve()
    workspace = Path(workspace).resolve()
    if not images_dir.is_dir():
        raise ReconstructError(f"{images_dir}: no such folder of photos")
    if workspace == images_dir:
        raise ReconstructError(f"{workspace}: the workspace must not be the photo folder itself")

    names = list_photos(images_dir, exclude=[workspace])
    if not names:
        raise ReconstructError(f"{images_dir}: no photos ({', '.join(sorted(PHOTO_SUFFIXES))}) "
                               f"in this folder or its sub-folders")
    sizes, skipped = _scan_photos(images_dir, names, progress.sub(0.0, 0.03))
    if len(sizes) < 2:
        raise ReconstructError(f"{images_dir}: {len(sizes)} readable photo(s) of {len(names)}; "
                               f"a reconstruction needs at least two"
                               + "".join(f"\n  skipped {s['error']}" for s in skipped))
    warnings = [f"skipped {s['error']}" for s in skipped]
    phases["check"] = round(time.perf_counter() - started, 3)

    workspace.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".uw-reconstruct.", suffix=".part", dir=workspace))
    try:
        database = staging / "database.db"
        made_from = _made_from(images_dir, sizes, options)
        resumed = _take_up_killed_run(workspace, staging, made_from)
        with _phase(phases, "extract", images_dir):
            if not resumed:
                pycolmap.Database.open(database).close()  # import_images wants an existing database
                _import(database, images_dir, sizes, options, warnings)
                (staging / MADE_FROM_FILE).write_text(json.dumps(made_from), encoding="utf-8")
            _check_gps(database, images_dir, options, warnings)
            with contextlib.closing(pycolmap.Database.open(database)) as db:
                images = db.read_all_images()
                in_database = {image.name for image in images}
                extracted = {image.name for image in images if db.exists_keypoints(image.image_id)
                             and db.exists_descriptors(image.image_id)}
                reused_pairs = db.num_verified_image_pairs()
                num_cameras = db.num_cameras()
            for name in sorted(set(sizes) - in_database):
                warnings.append(f"skipped {images_dir / name}: COLMAP could not read it")
            if resumed:
                warnings.append(f"resumed a killed run's work: the features of {len(extracted)} photos "
                                f"and {reused_pairs} matched pairs")
            largest = max(sizes.values(), key=lambda size: size[0] * size[1])
            _extract(database, images_dir, sorted(in_database - extracted), largest, options,
                     progress.sub(0.03, 0.45), warnings)

        with _phase(phases, "match", images_dir):
            # The tree lives in the workspace, not the staging folder: made once, kept across runs.
            matched = match_photos(database, options, len(in_database), workspace / VOCAB_TREE_FILE,
                                   progress.sub(0.45, 0.65))

        with _phase(phases, "map", images_dir):
            model, num_models = _map(database, images_dir, staging / "mapped", options,
                                     len(in_database), progress.sub(0.65, 0.85))
        if model is None or model.num_reg_images() < 2:
            progress.update(0.85, "no model: measuring why")
            reason, message = explain_mapping_failure(database, images_dir, len(in_database),
                                                      matched["matcher"])
            raise ReconstructError(message, reason)
        if num_models > 1 and model.num_reg_images() < len(in_database):
            warnings.append(f"COLMAP made {num_models} separate models; kept the largest "
                            f"({model.num_reg_images()} of {len(in_database)} photos)")

        points_before = model.num_points3D()
        with _phase(phases, "filter", images_dir):
            if options.filter.max_error > 0:
                filtered = filter_reconstruction(model, options.filter, progress.sub(0.85, 0.92))
                rms_before, rms_after = filtered.rms_before, filtered.rms_after
                rounds = [r.as_dict() for r in filtered.rounds]
            else:
                rms_before = rms_after = observation_rms(model)
                rounds = []

        progress.update(0.92, "writing the model")
        (staging / "sparse" / "0").mkdir(parents=True)
        model.write(staging / "sparse" / "0")
        shutil.rmtree(staging / "mapped")
        if options.undistort:
            progress.update(0.93, "undistorting photos into dense/")
            with _phase(phases, "undistort", images_dir), cancellation_token(progress) as token:
                pycolmap.undistort_images(staging / "dense", staging / "sparse" / "0", images_dir,
                                          cancellation_token=token)

        progress.check()
        _move_into_place(staging, workspace, ["database.db", "sparse", "dense"], warnings)
    finally:
        _remove_staging(staging)

    registered_names = {model.images[i].name for i in model.reg_image_ids()}
    result = ReconstructResult(
        registered=len(registered_names), images=len(in_database), points=model.num_points3D(),
        rms_before=rms_before, rms_after=rms_after, filter_rounds=rounds,
        seconds=time.perf_counter() - started, model_path=str(workspace / "sparse" / "0"),
        workspace=str(workspace), images_path=str(images_dir), cameras=num_cameras,
        points_before_filter=points_before,
        unregistered=sorted(in_database - registered_names), skipped=skipped, warnings=warnings,
        phase_seconds=phases, matcher=matched["matcher"], matched_pairs=matched["pairs"])
    progress.update(1.0, f"{result.registered}/{result.images} photos registered, "
                         f"{result.points} points, RMS {rms_after:.3f} px")
    return result
