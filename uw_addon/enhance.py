"""Local photo enhancement before reconstruction, and the batch that runs it.

Adams et al. (2023), section 3.1: sRGB to LAB; CLAHE on L only; OTSU on the
enhanced L gives a mask; grey world shifts a and b so that their means inside the
mask sit at neutral; merge and back to sRGB. Defaults follow section 4.2: a 16x16
tile grid and clip limit 1.0 (OpenCV's own defaults are 8x8 and 40; "2.0" is the
tutorial value the paper compares against).

Depths and layouts:
- 8-bit colour: OpenCV's 8-bit LAB and 8-bit CLAHE, the fast path.
- 16-bit (and float) colour: float LAB (``cvtColor`` refuses 16-bit) and
  :func:`clahe_continuous`, OpenCV's CLAHE algorithm with 256 bins whose look-up
  tables are interpolated between bins, so 16-bit precision survives. OpenCV's own
  16-bit CLAHE uses 65,536 bins and barely responds to the clip limit (NOTES.md).
- grey: CLAHE only; BGRA: the colour channels as above, alpha untouched.

The statistics of the grey-world step come from inside the mask; the shift is
applied to the whole picture (shifting only inside would draw the mask's edge).

The noise-aware method (Aldeeb & Hellwich) lives in :mod:`.noise_aware`; the
batch below runs either, on N worker processes, with atomic writes and EXIF kept.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import color
from .deps import cv2 as _cv2
from .fileio import atomic_write_text, stat_pair, walk_files
from .imageio import IMAGE_SUFFIXES, ImageError, read_photo, write_photo
from .progress import Cancelled, Progress, null_progress

METHODS = ("adams", "noise-aware")
MASK_SIDES = ("bright", "dark")


@dataclass
class EnhanceOptions:
    """Everything the enhance stage needs; shared by the operator, the CLI and tests."""

    method: str = "adams"
    # Adams
    tile: int = 16  # CLAHE tile grid (tiles per side)
    clip_limit: float = 1.0
    use_mask: bool = True  # grey-world statistics inside the OTSU mask only
    mask_side: str = "bright"  # which side of the OTSU threshold is the mask
    strength: float = 1.0  # 0 = no colour shift, 1 = means moved to neutral
    # noise-aware (Aldeeb & Hellwich)
    fpn_file: str | None = None  # calibration made by noise_aware.calibrate_fpn
    group: str = "subfolder"  # how exposures are grouped per viewpoint: subfolder | pattern
    group_pattern: str = r"^(.*?)[_-]\d+$"  # group 1 of the file stem names the viewpoint
    band: str = "green"  # green | L
    window: int = 65  # sliding window side in pixels
    bins: int = 256
    noise_cap: float = 10.0 / 255.0  # 3 sigma of the remaining noise after amplification
    # files
    suffix: str = ""  # appended to output stems; required to write into the input folder
    jobs: int = 1
    jpeg_quality: int = 95

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, not {self.method!r}")
        if self.mask_side not in MASK_SIDES:
            raise ValueError(f"mask side must be 'bright' or 'dark', not {self.mask_side!r}")
        if not 1 <= int(self.tile) <= 256:
            raise ValueError(f"tile grid must be 1..256, not {self.tile}")
        if not self.clip_limit >= 0:
            raise ValueError(f"clip limit must be >= 0, not {self.clip_limit}")
        if not 0.0 <= self.strength <= 2.0:
            raise ValueError(f"strength must be 0..2, not {self.strength}")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, not {self.jobs}")
        if self.group not in ("subfolder", "pattern"):
            raise ValueError(f"group must be 'subfolder' or 'pattern', not {self.group!r}")
        if self.band not in ("green", "L"):
            raise ValueError(f"band must be 'green' or 'L', not {self.band!r}")
        check_group_pattern(self.group_pattern)


def check_group_pattern(pattern: str) -> None:
    """ValueError naming ``pattern`` when it is not a regular expression."""
    try:
        re.compile(pattern)
    except re.error as error:
        raise ValueError(f"the name pattern {pattern!r} is not a regular expression ({error})") from None


# --- CLAHE on continuous values ---------------------------------------------------------

def clahe_continuous(values: np.ndarray, tile: int, clip_limit: float) -> np.ndarray:
    """CLAHE of float ``values`` in 0..255, OpenCV's algorithm without its 8-bit rounding.

    Tile histograms use 256 bins (``rint(values)``), clipped and redistributed as
    OpenCV does; each tile's cumulative table is then read with linear interpolation
    between bins, and tables are blended bilinearly between tile centres as in
    OpenCV. On integer input this equals ``cv2.createCLAHE(...).apply`` within 1
    (OpenCV rounds its tables before blending; we do not).
    """
    cv2 = _cv2()
    values = np.asarray(values, dtype=np.float32)
    height, width = values.shape
    q = np.clip(np.rint(values), 0, 255).astype(np.uint8)
    if height % tile or width % tile:
        # As OpenCV does: both sides padded, by a whole tile where already divisible.
        q = cv2.copyMakeBorder(q, 0, tile - height % tile, 0, tile - width % tile, cv2.BORDER_REFLECT_101)
    th, tw = q.shape[0] // tile, q.shape[1] // tile
    area = th * tw
    # One bincount for all tiles: bin index = tile * 256 + value.
    tile_of = (np.arange(q.shape[0]) // th)[:, None] * tile + (np.arange(q.shape[1]) // tw)[None, :]
    hist = np.bincount((tile_of * 256 + q).ravel(), minlength=tile * tile * 256)
    hist = hist.reshape(tile * tile, 256).astype(np.int64)
    if clip_limit > 0:
        limit = max(int(clip_limit * area / 256), 1)
        excess = np.maximum(hist - limit, 0).sum(axis=1)
        hist = np.minimum(hist, limit) + (excess // 256)[:, None]
        for t, residual in enumerate(excess % 256):
            if residual:  # OpenCV spreads the remainder with a fixed step from bin 0
                step = max(256 // residual, 1)
                hist[t, 0:step * residual:step][:residual] += 1
    luts = (np.cumsum(hist, axis=1) * (255.0 / area)).astype(np.float32).ravel()

    def axis(n, size):
        f = np.arange(n, dtype=np.float32) / size - 0.5
        i1 = np.floor(f).astype(np.int64)
        return np.maximum(i1, 0), np.minimum(i1 + 1, tile - 1), (f - i1).astype(np.float32)

    y1, y2, ya = axis(height, th)
    x1, x2, xa = axis(width, tw)
    low = np.clip(np.floor(values), 0, 255).astype(np.int64)
    high = np.minimum(low + 1, 255)
    frac = np.clip(values - low, 0.0, 1.0).astype(np.float32)

    def lookup(ty, tx):
        base = (ty[:, None] * tile + tx[None, :]) * 256
        lo = luts[base + low]
        return lo + (luts[base + high] - lo) * frac

    xa, ya = xa[None, :], ya[:, None]
    top = lookup(y1, x1) * (1 - xa) + lookup(y1, x2) * xa
    bottom = lookup(y2, x1) * (1 - xa) + lookup(y2, x2) * xa
    return np.clip(top * (1 - ya) + bottom * ya, 0, 255).astype(np.float32)


# --- Adams local enhancement ------------------------------------------------------------

@dataclass
class AdamsSteps:
    """The result and what the preview plots: 8-bit L before/after CLAHE and the threshold."""

    image: np.ndarray
    l_before: np.ndarray  # uint8
    l_after: np.ndarray  # uint8
    threshold: float | None  # OTSU threshold on l_after (None for grey images)
    mask_pixels: int = 0
    shift: tuple = (0.0, 0.0)  # (da, db) applied, in LAB units


def _otsu_mask(l8: np.ndarray, side: str):
    cv2 = _cv2()
    kind = cv2.THRESH_BINARY if side == "bright" else cv2.THRESH_BINARY_INV
    threshold, mask = cv2.threshold(l8, 0, 255, kind | cv2.THRESH_OTSU)
    return float(threshold), mask


def adams_enhance(image: np.ndarray, options: EnhanceOptions | None = None) -> AdamsSteps:
    """Adams local enhancement of one OpenCV image (grey, BGR or BGRA; 8/16-bit or float)."""
    cv2 = _cv2()
    options = options or EnhanceOptions()
    tile, clip = int(options.tile), float(options.clip_limit)
    if image.ndim == 2 or image.shape[2] == 1:
        grey = image.reshape(image.shape[:2])
        if grey.dtype == np.uint8:
            out = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(grey)
            return AdamsSteps(out, grey, out, None)
        top = color.max_value(grey.dtype)
        values = grey.astype(np.float32) * np.float32(255.0 / top)
        enhanced = clahe_continuous(values, tile, clip)
        out = _to_dtype(enhanced * np.float32(top / 255.0), grey.dtype)
        return AdamsSteps(out, _u8(values), _u8(enhanced), None)

    alpha = image[:, :, 3] if image.shape[2] == 4 else None
    bgr = image[:, :, :3]
    if bgr.dtype == np.uint8:
        steps = _adams_8bit(bgr, tile, clip, options)
    else:
        steps = _adams_float(bgr, tile, clip, options)
    if alpha is not None:
        steps.image = np.dstack([steps.image, alpha])
    return steps


# Rows per strip of the colour conversions: about 256k pixels (768 KB of BGR), so
# that a strip's BGR, LAB and output stay in cache between the calls on it.
STRIP_PIXELS = 1 << 18


def _adams_8bit(bgr, tile, clip, options) -> AdamsSteps:
    """The 8-bit path. The per-pixel steps run strip by strip (cache-sized rows), with
    the same OpenCV calls and the same result as on the whole image: BGR to LAB and
    taking L out; then the a/b shift (one 3-channel LUT, identity on L, in place),
    putting the CLAHE'd L in and LAB to BGR. Measured on 24 MP, one thread: about
    20% less time than whole-image cvtColor/split/LUT/merge/cvtColor, bit-identical.
    """
    cv2 = _cv2()
    height, width = bgr.shape[:2]
    rows = max(1, STRIP_PIXELS // width)
    lab = np.empty(bgr.shape, np.uint8)
    l = np.empty((height, width), np.uint8)
    for y in range(0, height, rows):
        part = lab[y:y + rows]
        cv2.cvtColor(bgr[y:y + rows], cv2.COLOR_BGR2LAB, dst=part)
        cv2.extractChannel(part, 0, dst=l[y:y + rows])
    l2 = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(l)
    threshold, mask = _otsu_mask(l2, options.mask_side)
    count = cv2.countNonZero(mask) if options.use_mask else 0
    if not options.use_mask or count == 0:
        mask, count = None, l.size
    # 8-bit LAB stores a and b offset by 128; one unit is one float LAB unit.
    mean_a, mean_b = (m - 128.0 for m in cv2.mean(lab, mask)[1:3])
    da, db = color.grey_world_shift(mean_a, mean_b, options.strength)
    ramp = np.arange(256, dtype=np.float32)
    lut = np.empty((1, 256, 3), np.uint8)
    lut[0, :, 0] = np.arange(256)
    lut[0, :, 1] = np.clip(np.rint(ramp + da), 0, 255)
    lut[0, :, 2] = np.clip(np.rint(ramp + db), 0, 255)
    out = np.empty(bgr.shape, np.uint8)
    for y in range(0, height, rows):
        part = lab[y:y + rows]
        cv2.LUT(part, lut, dst=part)
        cv2.insertChannel(l2[y:y + rows], part, 0)
        cv2.cvtColor(part, cv2.COLOR_LAB2BGR, dst=out[y:y + rows])
    return AdamsSteps(out, l, l2, threshold, int(count), (da, db))


def _adams_float(bgr, tile, clip, options) -> AdamsSteps:
    lab = color.bgr_to_lab_float(bgr)
    l255 = lab[:, :, 0] * np.float32(2.55)
    enhanced = clahe_continuous(l255, tile, clip)
    lab[:, :, 0] = enhanced / np.float32(2.55)
    l2 = _u8(enhanced)
    threshold, mask = _otsu_mask(l2, options.mask_side)
    mask = mask.astype(bool) if options.use_mask else None
    mean_a, count = color.masked_mean(lab[:, :, 1], mask)
    mean_b, _ = color.masked_mean(lab[:, :, 2], mask)
    if count == 0:  # empty mask: fall back to the whole picture
        (mean_a, count), (mean_b, _) = color.masked_mean(lab[:, :, 1], None), color.masked_mean(lab[:, :, 2], None)
    da, db = color.grey_world_shift(mean_a, mean_b, options.strength)
    lab[:, :, 1] += np.float32(da)
    lab[:, :, 2] += np.float32(db)
    out = color.lab_float_to_bgr(lab, bgr.dtype)
    return AdamsSteps(out, _u8(l255), l2, threshold, int(count), (da, db))


def _u8(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


def _to_dtype(values: np.ndarray, dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return values.astype(dtype)
    return np.clip(np.rint(values), 0, color.max_value(dtype)).astype(dtype)


# --- the picture: before/after and the luminance histograms -----------------------------

def preview_picture(path, options: EnhanceOptions | None = None, width: int = 1600) -> np.ndarray:
    """Before/after side by side above the L histogram before (blue) and after CLAHE (red),
    with the OTSU threshold (yellow), as in the Adams paper's figure 4. 8-bit BGR."""
    cv2 = _cv2()
    options = options or EnhanceOptions()
    before = read_photo(path).image
    steps = adams_enhance(before, options)
    pair = [_display_bgr(before), _display_bgr(steps.image)]
    half = max(width // 2, 64)
    scale = half / pair[0].shape[1]
    pair = [cv2.resize(p, (half, max(int(round(p.shape[0] * scale)), 1)), interpolation=cv2.INTER_AREA)
            for p in pair]
    top = np.hstack(pair)
    plot = _histogram_plot(steps.l_before, steps.l_after, steps.threshold, top.shape[1], 320)
    for text, x in (("original", 10), (f"enhanced ({options.tile}x{options.tile}, clip {options.clip_limit:g})",
                                       half + 10)):
        cv2.putText(top, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(top, text, (x, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([top, plot])


def _display_bgr(image: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    if image.dtype != np.uint8:
        image = _u8(image.astype(np.float32) * np.float32(255.0 / color.max_value(image.dtype)))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(image[:, :, :3])


def _histogram_plot(before, after, threshold, width, height) -> np.ndarray:
    cv2 = _cv2()
    plot = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 50, width - 20, 20, height - 40
    hists = [cv2.calcHist([im], [0], None, [256], [0, 256]).ravel() for im in (before, after)]
    peak = max(h.max() for h in hists) or 1.0
    xs = left + np.arange(256) * (right - left) / 255.0
    for hist, colour in zip(hists, ((200, 80, 0), (0, 0, 220))):  # blue before, red after
        ys = bottom - hist / peak * (bottom - top)
        points = np.stack([xs, ys], axis=1).round().astype(np.int32)
        cv2.polylines(plot, [points], False, colour, 2, cv2.LINE_AA)
    if threshold is not None:
        x = int(round(left + threshold * (right - left) / 255.0))
        cv2.line(plot, (x, top), (x, bottom), (0, 200, 255), 2)  # yellow OTSU line
        cv2.putText(plot, f"OTSU {threshold:.0f}", (x + 5, top + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 140, 200), 1, cv2.LINE_AA)
    cv2.rectangle(plot, (left, top), (right, bottom), (0, 0, 0), 1)
    for value in (0, 64, 128, 192, 255):
        x = int(round(left + value * (right - left) / 255.0))
        cv2.putText(plot, str(value), (x - 10, bottom + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(plot, "L before (blue), after CLAHE (red)", (left + 10, height - 5),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return plot


def write_preview(path, destination, options: EnhanceOptions | None = None) -> Path:
    """:func:`preview_picture` written atomically as a PNG; returns its path."""
    from .imageio import write_image
    destination = Path(destination)
    write_image(destination, preview_picture(path, options))
    return destination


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
        from .noise_aware import group_exposures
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
            from .noise_aware import enhance_viewpoint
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
        from .noise_aware import load_fpn
        try:
            _worker_fpn = load_fpn(fpn_file)
        except ValueError as error:  # changed since the batch loaded it: each task says so
            _worker_fpn_error = str(error)


def _run_in_worker(task: Task, options: EnhanceOptions) -> dict:
    if _worker_fpn_error:
        return {"file": str(task.inputs[0]), "error": f"{task.inputs[0]}: {_worker_fpn_error}"}
    return run_task(task, options, _worker_fpn)


def enhance_batch(sources, out_dir, options: EnhanceOptions | None = None,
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
        from .noise_aware import load_fpn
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
    import concurrent.futures as futures
    import multiprocessing

    cv2 = _cv2()
    # spawn, not fork: the parent may be Blender or hold threads; a forked copy of
    # either is not safe.
    context = multiprocessing.get_context("spawn")
    workers = jobs - 1
    pool = futures.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_worker_init,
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
