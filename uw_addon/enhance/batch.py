"""The enhance stage's batch: photos in, enhanced copies out, on N worker processes.

It runs either method (:mod:`.adams` per photo, :mod:`.noise_aware` per viewpoint
of several exposures), with atomic writes and EXIF kept, and records the outputs of
a run with a suffix so a re-run can tell them from the user's photos.
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..deps import cv2 as _cv2
from ..io.files import atomic_write_text, stat_pair, walk_files
from ..io.images import IMAGE_SUFFIXES, ImageError, read_photo, write_photo
from ..processes import WorkerPool
from ..progress import Cancelled, Progress, null_progress
from .adams import adams_enhance
from .noise_aware import enhance_viewpoint, group_exposures, load_fpn
from .options import EnhanceOptions

# --- the batch --------------------------------------------------------------------------

@dataclass
class Task:
    """One output file and the inputs it is made from (one photo, or a viewpoint's exposures)."""

    inputs: list
    output: Path


@dataclass
class BatchResult:
    processed: list = field(default_factory=list)  # output paths
    failed: list = field(default_factory=list)  # {"file", "error"}
    notes: list = field(default_factory=list)  # {"file", "note"}: what was kept or lost
    seconds: float = 0.0

    def as_dict(self) -> dict:
        result = asdict(self)
        result["processed"] = [str(p) for p in self.processed]
        return result


def collect_images(sources, exclude=()) -> tuple[list, list]:
    """(image files, failures) from files and folders; folders are walked recursively
    (sub-folders are viewpoints for the noise-aware method), but never into a folder
    of ``exclude`` (the output folder: re-running must not enhance the enhanced).
    Each file comes with the folder it was found under, so outputs keep their
    relative paths."""
    files, failed = [], []
    for source in map(Path, sources):
        if source.is_dir():
            found = walk_files(source, IMAGE_SUFFIXES, exclude)
            files += [(path, source) for path in sorted(found)]  # a broken link is listed: reported later
        elif source.exists() or source.is_symlink():
            files.append((source, source.parent))
        else:
            failed.append({"file": str(source), "error": f"{source}: no such file or folder"})
    return files, failed


def plan_tasks(sources, out_dir, options: EnhanceOptions) -> tuple[list, list]:
    """The tasks of a batch and the inputs refused before any work (duplicates, etc.)."""
    out_dir = Path(out_dir)
    files, failed = collect_images(sources, exclude=[out_dir])
    resolved_out = out_dir.resolve()
    if not options.suffix:
        for path, root in files:
            if path.resolve().parent == resolved_out:
                raise ValueError(f"the output folder {out_dir} holds input photos ({path.name}); "
                                 "choose another folder or give a suffix")
    planned = _outputs(files, out_dir, options)
    # With a suffix into the input folder, an earlier run's outputs are among the
    # inputs: leave them out (they are made again from their originals), but only
    # those recorded as ours and unchanged since. Any other file with an output's
    # name is the user's: it stays an input, and the photo whose output would
    # overwrite it is skipped and named in ``failed`` below.
    ours = _recorded_outputs(out_dir) if options.suffix else {}
    outputs = {output.resolve() for _, output in planned}
    originals = [(path, root) for path, root in files
                 if not (path.resolve() in outputs and _is_recorded(path, out_dir, ours))]
    if len(originals) < len(files):
        planned = _outputs(originals, out_dir, options)
    inputs = {path.resolve() for path, _ in originals}
    tasks, seen = [], {}
    for group, output in planned:
        key = str(output.resolve())
        if key in seen:
            failed.append({"file": str(group[0]),
                           "error": f"{group[0]}: same output name as {seen[key]} ({output.name}); skipped"})
            continue
        if any(Path(p).resolve() == output.resolve() for p in group):
            failed.append({"file": str(group[0]), "error": f"{group[0]}: output would overwrite the input"})
            continue
        # With a suffix the outputs sit among photos: an existing file there that we did not
        # write (or that changed since) is the user's, whether it is an input or not.
        if output.resolve() in inputs or (options.suffix and output.exists()
                                          and not _is_recorded(output, out_dir, ours)):
            failed.append({"file": str(group[0]),
                           "error": f"{group[0]}: output would overwrite {output}, a file this tool did not "
                                    f"write (or that changed since); skipped: move that file away or "
                                    f"choose another --suffix"})
            continue
        seen[key] = group[0]
        tasks.append(Task(list(group), output))
    return tasks, failed


# Beside the outputs of a run with a suffix: which files we wrote (size and mtime), so
# that a later run can tell its own earlier outputs from the user's photos of that name.
RECORD = ".uw_enhanced.json"


def _recorded_outputs(out_dir: Path) -> dict:
    """{relative posix path: [size, mtime_ns]}; an unreadable record counts as empty
    (the safe side: our outputs are then reported as clashes, not overwritten)."""
    try:
        record = json.loads((Path(out_dir) / RECORD).read_text("utf-8"))
        return {str(k): list(v) for k, v in record["outputs"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _is_recorded(path: Path, out_dir: Path, ours: dict) -> bool:
    try:
        relative = path.resolve().relative_to(Path(out_dir).resolve()).as_posix()
        return ours.get(relative) == stat_pair(path)
    except (ValueError, OSError):
        return False


def _record_outputs(out_dir: Path, written) -> None:
    """Add ``written`` to the record; drop entries whose files are gone or changed."""
    out_dir = Path(out_dir)
    ours = {k: v for k, v in _recorded_outputs(out_dir).items() if _is_recorded(out_dir / k, out_dir, {k: v})}
    for path in written:
        with contextlib.suppress(OSError, ValueError):
            ours[Path(path).resolve().relative_to(out_dir.resolve()).as_posix()] = stat_pair(path)
    # Failing to record is safe: the next run reports these files as clashes by name.
    with contextlib.suppress(OSError):
        atomic_write_text(out_dir / RECORD, json.dumps({"outputs": ours}, indent=0))


def _outputs(files, out_dir: Path, options: EnhanceOptions) -> list:
    """(inputs, output path) of each task: one photo, or one viewpoint's exposures."""
    if options.method == "adams":  # a photo's path: its name without the extension
        named = [([path], path.relative_to(root).with_suffix("")) for path, root in files]
    else:  # a viewpoint's name, used whole ("siteA.1" keeps its ".1")
        named = [(inputs, Path(key)) for inputs, key in group_exposures(files, options.group, options.group_pattern)]
    return [(inputs, out_dir / name.parent / f"{name.name}{options.suffix}{inputs[0].suffix}")
            for inputs, name in named]


def _write_params(output: Path, options: EnhanceOptions):
    cv2 = _cv2()
    if output.suffix.lower() in {".jpg", ".jpeg"}:
        return [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)]
    return []


def run_task(task: Task, options: EnhanceOptions, fpn=None) -> dict:
    """Make one output; never raises for bad input: returns {"output"} or {"file", "error"}."""
    try:
        if options.method == "adams":
            photo = read_photo(task.inputs[0])
            image = adams_enhance(photo.image, options).image
            exif_block, notes = photo.exif, list(photo.notes)
        else:
            image, exif_block, notes = enhance_viewpoint(task.inputs, options, fpn)
        write_photo(task.output, image, exif_block, _write_params(task.output, options))
        if exif_block is None:
            notes.append("the source had no EXIF")
        return {"output": str(task.output), "notes": notes}
    except (ImageError, ValueError, OSError, MemoryError) as error:
        return {"file": str(task.inputs[0]), "error": _message(task.inputs[0], error)}
    except Exception as error:  # noqa: BLE001 - OpenCV's cv2.error and the like; the batch goes on
        return {"file": str(task.inputs[0]), "error": _message(task.inputs[0], error)}


def _message(path, error) -> str:
    text = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
    return text if str(path) in text else f"{path}: {text}"


# A worker process's FPN calibration, loaded once by _worker_init: sent with every
# task it would be pickled per photo (two float32 planes of the sensor's size).
_worker_fpn = None
_worker_fpn_error = None


def _worker_init(fpn_file=None):
    global _worker_fpn, _worker_fpn_error
    # One OpenCV thread per worker process: N workers use N cores, not N x cores.
    _cv2().setNumThreads(1)
    if fpn_file:
        try:
            _worker_fpn = load_fpn(fpn_file)
        except ValueError as error:  # changed since the batch loaded it: each task says so
            _worker_fpn_error = str(error)


def _run_in_worker(task: Task, options: EnhanceOptions) -> dict:
    if _worker_fpn_error:
        return {"file": str(task.inputs[0]), "error": f"{task.inputs[0]}: {_worker_fpn_error}"}
    return run_task(task, options, _worker_fpn)


def run_enhance(sources, out_dir, options: EnhanceOptions | None = None,
                  progress: Progress | None = None) -> BatchResult:
    """Enhance ``sources`` (files and folders) into ``out_dir``; the one core function of the stage.

    Bad files are reported by name in ``failed`` and the batch goes on. A cancel
    stops at the next photo; every written file is complete (temp file, then rename).
    """
    options = options or EnhanceOptions()
    options.validate()
    progress = progress or null_progress()
    started = time.perf_counter()
    tasks, failed = plan_tasks(sources, out_dir, options)
    result = BatchResult(failed=list(failed))
    fpn = None
    if options.method == "noise-aware" and options.fpn_file:
        fpn = load_fpn(options.fpn_file)
    progress.update(0.0, f"{len(tasks)} photo(s) to enhance")

    def collect(task, outcome, done):
        if "error" in outcome:
            result.failed.append({"file": outcome["file"], "error": outcome["error"]})
        else:
            result.processed.append(Path(outcome["output"]))
            for note in outcome.get("notes", []):
                result.notes.append({"file": outcome["output"], "note": note})
        progress.update(done / max(len(tasks), 1), f"{done}/{len(tasks)} {task.output.name}")

    jobs = min(int(options.jobs), max(len(tasks), 1))
    try:
        if jobs <= 1:
            for done, task in enumerate(tasks, start=1):
                progress.check()
                collect(task, run_task(task, options, fpn), done)
        else:
            _run_pool(tasks, options, fpn, jobs, collect, progress)
    finally:  # a cancelled run's outputs are ours too
        if options.suffix and result.processed:
            _record_outputs(Path(out_dir), result.processed)
    result.seconds = round(time.perf_counter() - started, 3)
    return result


def _run_pool(tasks, options, fpn, jobs, collect, progress):
    """``jobs`` processes at work: this one and ``jobs - 1`` spawned workers.

    This process takes photos too, from the start: a spawned worker spends about
    0.3 s importing numpy and OpenCV before its first photo, and an idle parent
    would waste a core. Every process runs one OpenCV thread (N jobs, N cores);
    this one gets its own thread count back afterwards.
    """
    cv2 = _cv2()
    workers = jobs - 1
    # Its workers ignore Ctrl-C: a cancel reaches them through this process, which
    # stops handing out photos and shuts the pool down.
    pool = WorkerPool(workers, initializer=_worker_init,
                      initargs=(options.fpn_file if fpn is not None else None,))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        pending = {}
        queue = iter(tasks)
        done_count = 0

        def fill():
            # Only 2 tasks per worker in flight: results stream, a cancel is quick.
            while len(pending) < 2 * workers:
                task = next(queue, None)
                if task is None:
                    return
                pending[pool.submit(_run_in_worker, task, options)] = task

        def harvest(finished):
            nonlocal done_count
            for future in finished:
                task = pending.pop(future)
                done_count += 1
                collect(task, future.result(), done_count)

        fill()
        while True:
            harvest([f for f in pending if f.done()])
            fill()
            task = next(queue, None)
            if task is not None:  # this process's share
                progress.check()
                done_count += 1
                collect(task, run_task(task, options, fpn), done_count)
                continue
            if not pending:
                break
            finished, _ = futures.wait(pending, return_when=futures.FIRST_COMPLETED)
            harvest(finished)
    except Cancelled:
        for future in pending:
            future.cancel()
        raise
    finally:
        cv2.setNumThreads(threads)
        pool.shutdown(wait=True, cancel_futures=True)


def default_jobs() -> int:
    return max(1, min(os.cpu_count() or 1, 4))
