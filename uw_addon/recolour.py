"""Global grey-world recolouring of a set of texture pages (Adams et al., section 3.3).

The paper concatenates all texture pages into one image, removes the grey-world
cast of the whole, and splits it back. The same numbers come out of two streaming
passes, one page in memory at a time (four 8K pages are 3 GiB as float):

1. statistics: per page, sums of a and b in float LAB over the covered texels
   (the mesh's UV triangles, eroded; the atlas background would bias the mean),
   binned by L so an OTSU threshold of L over all pages can be applied afterwards;
2. correction: every page's a and b shift by the same amount, L is kept, the
   whole page (background included) is shifted, so no seams appear.

Decoded pages of the statistics pass are kept for the correction pass while they
fit in ``RecolourOptions.cache_bytes`` (default 1 GiB: four 8K 8-bit BGR pages are
768 MiB), so each file is decoded once; pages beyond the budget are streamed as
before, decoded again in the correction pass, and then at most the budget plus one
page is in memory (``cache_bytes=0``: one page in memory at a time). While the budget
has room, OpenCV decodes the next page, or encodes the previous one, in a second
thread during the numpy work on the current page (OpenCV releases the GIL).

File pages are backed up first (hard links in ``uw_recolour_backup/`` beside each
texture, one folder with its own manifest and lock per folder of textures; manifest
before anything else), then every new page is written to a temporary file and all are
moved into place at the very end: a cancel or a kill leaves every texture either
as it was or fully written, and :func:`restore` brings the originals back byte for byte.
The manifest notes each new file's size and mtime before any is moved into place
(a rename keeps both), so a re-run after a kill among the replaces knows them as
ours; a backup, once made, is never overwritten. One run (or restore) at a time per
backup folder: ``recolour.lock`` holds the PID, and a dead process's lock is stale; a run
over several folders takes their locks in sorted order.

Big 8-bit sRGB pages take an exact shortcut: their statistics come from a colour
histogram (cv2.calcHist) with LAB computed once per colour present, and the
float-LAB result of each of the 2^24 colours is computed once into a table that
every page is looked up in. The numbers are those of the per-texel float path.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import stat
import struct
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .color import bgr_to_lab_float, grey_world_shift, lab_float_to_bgr, max_value
from .deps import cv2 as _cv2
from .fileio import atomic_path, atomic_write_text, copy_file, is_partial, stat_pair, write_synced
from .imageio import ImageError, encode_image, read_image
from .progress import Progress, null_progress

BACKUP_FOLDER = "uw_recolour_backup"
MANIFEST = "manifest.json"
LOCK = "recolour.lock"  # beside the manifest: one recolour or restore at a time per backup folder
LINEAR_SUFFIXES = {".exr", ".hdr"}
# A LAB shift moves every unclipped colour by its length in ΔE (CIE76); under this length a run writes
# nothing (and backs nothing up). Measured: a run leaves a cast of about 0.07 on 8-bit PNG and 0.1-0.3
# on JPEG (its re-encode), and every JPEG re-encode moves texels by up to 20 levels, so a second run
# would only add loss. Counting levels instead fails: a shift of 0.3 moves 20% of all 8-bit colours by
# 2 levels or more (up to 12 where a channel is near 0), so such a rule would still rewrite the JPEGs.
NEUTRAL_DELTA_E = 0.5
_COLOURS = 1 << 24


class RecolourError(Exception):
    """A failure the user can act on (no covered texels, nothing to recolour...)."""


class BackupFolderError(RecolourError):
    """A backup folder that cannot be created or written: :func:`recolour` skips its textures
    (each reported by name) and goes on with the others; :func:`restore` raises it."""


@dataclass
class RecolourOptions:
    # 1 moves the global cast all the way to neutral. A shift (strength x cast) under NEUTRAL_DELTA_E
    # (0.5 delta E) is not written: a low strength on a small cast writes nothing, with a warning.
    strength: float = 1.0
    use_otsu: bool = False         # also limit the statistics to texels above OTSU of L (as the local stage)
    erode_px: int = 1              # coverage masks are eroded by this many texels
    backup_dir: str | None = None  # default: uw_recolour_backup/ beside each texture
    jpeg_quality: int = 95
    picture: str | None = None     # PNG with before/after swatches and a/b histograms
    dry_run: bool = False          # measure and report only; nothing is written
    band_rows: int = 1024          # rows per band on the float path (memory)
    cache_bytes: int = 1 << 30     # decoded pages kept between the two passes (0: one page at a time)
    table_min_texels: int = 1 << 24  # 8-bit pages of at least this many texels use the exact colour table


@dataclass
class TexturePage:
    """One texture page: a file (``path``), encoded bytes (``data``: a packed image) or an array.

    ``coverage``: None (every texel counts), a bool (H, W) mask, or a function
    ``(height, width) -> mask`` called when the page is read (keeps memory low).
    ``linear``: the pixel values are linear light (EXR); None guesses from the suffix.
    Outputs: ``new_data`` (encoded bytes for ``data`` pages), ``new_array`` (for arrays).
    """
    name: str
    path: Path | None = None
    data: bytes | None = None
    suffix: str = ""
    array: np.ndarray | None = None
    coverage: object = None
    linear: bool | None = None
    new_data: bytes | None = None
    new_array: np.ndarray | None = None

    def __post_init__(self):
        if self.path is not None:
            self.path = Path(self.path)
            self.suffix = self.suffix or self.path.suffix
        self.suffix = self.suffix.lower()

    @property
    def is_linear(self) -> bool:
        return self.linear if self.linear is not None else self.suffix in LINEAR_SUFFIXES


@dataclass
class PageStats:
    name: str
    width: int = 0
    height: int = 0
    dtype: str = ""
    channels: int = 0
    covered: int = 0                 # texels counted (coverage, and OTSU when asked)
    mean_ab: tuple = (float("nan"), float("nan"))
    mean_ab_after: tuple = (float("nan"), float("nan"))


@dataclass
class RecolourResult:
    pages: list = field(default_factory=list)     # PageStats of the pages recoloured
    cast_before: tuple = (0.0, 0.0)
    cast_after: tuple = (0.0, 0.0)
    shift: tuple = (0.0, 0.0)                     # as computed; not applied when ``written`` is empty
    otsu_l: float | None = None                   # L threshold (0..100) when use_otsu
    written: list = field(default_factory=list)   # names
    skipped: list = field(default_factory=list)   # (name, reason)
    warnings: list = field(default_factory=list)
    backups: list = field(default_factory=list)   # every backup folder this run used, sorted
    picture: str | None = None

    @property
    def backup(self) -> str | None:
        """The first of ``backups`` (None: no file backed up)."""
        return self.backups[0] if self.backups else None

    def as_dict(self) -> dict:
        def ab(pair):  # JSON has no NaN: a page without covered texels has no mean
            return [None if v != v else round(float(v), 3) for v in pair]
        return {
            "images": [p.name for p in self.pages],
            "cast_before": ab(self.cast_before),
            "cast_after": ab(self.cast_after),
            "shift": ab(self.shift),
            "otsu_l": self.otsu_l,
            "pages": [{"name": p.name, "size": [p.width, p.height], "dtype": p.dtype, "covered": p.covered,
                       "mean_ab": ab(p.mean_ab), "mean_ab_after": ab(p.mean_ab_after)} for p in self.pages],
            "written": list(self.written),
            "failed": [{"image": n, "reason": r} for n, r in self.skipped],
            "warnings": list(self.warnings),
            "backup": self.backup,
            "backups": list(self.backups),
            "picture": self.picture,
        }


# ---------------------------------------------------------------- colour maths

def to_lab(bgr: np.ndarray, linear: bool) -> np.ndarray:
    """BGR (uint8/uint16/float) to float32 LAB; ``linear`` skips the sRGB curve (EXR)."""
    if not linear:
        return bgr_to_lab_float(bgr)
    cv2 = _cv2()
    scale = np.float32(1.0 / max_value(bgr.dtype))
    return cv2.cvtColor(bgr.astype(np.float32) * scale, cv2.COLOR_LBGR2LAB)


def from_lab(lab: np.ndarray, dtype, linear: bool) -> np.ndarray:
    if not linear:
        return lab_float_to_bgr(lab, dtype)
    cv2 = _cv2()
    bgr = cv2.cvtColor(lab.astype(np.float32, copy=False), cv2.COLOR_LAB2LBGR)
    if np.dtype(dtype).kind == "f":
        return bgr.astype(dtype, copy=False)
    top = max_value(dtype)
    return np.clip(np.rint(bgr * np.float32(top)), 0, top).astype(dtype)


def _l_bin(lightness: np.ndarray) -> np.ndarray:
    """L (0..100) to the 0..255 bins of 8-bit LAB, where OTSU works."""
    return np.clip(np.rint(lightness * np.float32(2.55)), 0, 255).astype(np.intp)


def _ab_bin(channel: np.ndarray) -> np.ndarray:
    """a or b to 256 one-level bins over -128..127 (for the histograms in the picture)."""
    return np.clip(np.floor(channel) + 128, 0, 255).astype(np.intp)


def otsu_threshold(histogram: np.ndarray) -> int:
    """OTSU's threshold of a 256-bin histogram: bins > threshold are the bright class."""
    h = np.asarray(histogram, np.float64)
    total = h.sum()
    if total <= 0:
        return 0
    levels = np.arange(len(h), dtype=np.float64)
    w0 = np.cumsum(h)
    m0 = np.cumsum(h * levels)
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m0[-1] * w0 - m0 * total) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1
    return int(np.argmax(between))


class _Bins:
    """Sums per L bin (count, a, b) and a/b histograms, so OTSU can be applied after the pass."""

    def __init__(self):
        self.count = np.zeros(256)
        self.sum_a = np.zeros(256)
        self.sum_b = np.zeros(256)
        self.hist_a = np.zeros(256)
        self.hist_b = np.zeros(256)

    def add(self, l_bins, a, b, weights=None):
        w = weights
        self.count += np.bincount(l_bins, weights=w, minlength=256)
        self.sum_a += np.bincount(l_bins, weights=a if w is None else a * w, minlength=256)
        self.sum_b += np.bincount(l_bins, weights=b if w is None else b * w, minlength=256)
        self.hist_a += np.bincount(_ab_bin(a), weights=w, minlength=256)
        self.hist_b += np.bincount(_ab_bin(b), weights=w, minlength=256)

    def __iadd__(self, other):
        for name in ("count", "sum_a", "sum_b", "hist_a", "hist_b"):
            getattr(self, name).__iadd__(getattr(other, name))
        return self

    def mean(self, above: int = -1):
        keep = slice(above + 1, None)
        n = self.count[keep].sum()
        if n <= 0:
            return (float("nan"), float("nan")), 0
        return (self.sum_a[keep].sum() / n, self.sum_b[keep].sum() / n), int(round(n))


_CHUNK = 1 << 20


def _word_colours(words: np.ndarray) -> np.ndarray:
    """(1, N, 3) uint8 BGR of colour words (little-endian B | G << 8 | R << 16)."""
    return np.ascontiguousarray(words, np.uint32).view(np.uint8).reshape(1, -1, 4)[:, :, :3]


def _lab_of_words(words: np.ndarray) -> np.ndarray:
    return bgr_to_lab_float(_word_colours(words))[0]


def shifted_colour_table(da: float, db: float) -> np.ndarray:
    """uint32 words: the float-LAB result of every 8-bit sRGB colour after the shift (alpha byte 0).

    A page looked up in it is identical to the page converted, shifted and converted back.
    """
    cv2 = _cv2()
    table = np.empty(_COLOURS, np.uint32)
    for start in range(0, _COLOURS, _CHUNK):
        lab = bgr_to_lab_float(_word_colours(np.arange(start, start + _CHUNK, dtype=np.uint32)))
        lab[..., 1] += np.float32(da)
        lab[..., 2] += np.float32(db)
        out = cv2.cvtColor(lab_float_to_bgr(lab, np.uint8), cv2.COLOR_BGR2BGRA)
        table[start:start + _CHUNK] = out.view(np.uint32).ravel() & 0xFFFFFF
    return table


def _colour_counts(image: np.ndarray, cover, rows: int = 2048):
    """(colour words present, their texel counts) over the covered texels of an 8-bit page.

    cv2.calcHist counts in int32 and returns float32: exact while no bin reaches 2^24
    (checked; float32 rounding is monotonic), else band by band with at most 2^24 texels each.
    """
    cv2 = _cv2()
    mask = None if cover is None else cover.view(np.uint8)
    # channels R, G, B: the flat bin index is the little-endian colour word.
    hist = cv2.calcHist([image], [2, 1, 0], mask, [256, 256, 256], [0, 256] * 3).ravel()
    if hist.max() < _COLOURS:
        present = np.flatnonzero(hist > 0)  # a bool array: numpy's fast nonzero (5x)
        return present.astype(np.uint32), hist[present].astype(np.float64)
    del hist
    rows = max(1, min(rows, _COLOURS // image.shape[1]))
    counts = np.zeros(_COLOURS, np.float64)
    for band in _bands(image.shape[0], rows):
        mask = None if cover is None else cover[band].view(np.uint8)
        # channels R, G, B: the flat bin index is the little-endian colour word.
        counts += cv2.calcHist([image[band]], [2, 1, 0], mask, [256, 256, 256], [0, 256] * 3).ravel()
    present = np.flatnonzero(counts > 0)  # as above (counts are never negative)
    return present.astype(np.uint32), counts[present]


def _apply_table(image: np.ndarray, table: np.ndarray, rows: int = 32) -> None:
    """Look every texel of an 8-bit BGR(A) page up in ``table``, in place (alpha kept).

    Strips of a few rows keep the scratch arrays in cache, leaving it to the table
    (measured on an 8K page: 0.55-0.6 s with 8-32 rows, 1.36 s with 1024).
    """
    cv2 = _cv2()
    h, w, channels = image.shape
    bgra = np.empty((min(rows, h), w, 4), np.uint8)
    words = np.empty((min(rows, h), w), np.uint32)
    index = np.empty((min(rows, h), w), np.intp)  # np.take is much slower with uint32 indices
    for band in _bands(h, rows):
        n = band.stop - band.start
        source = image[band]
        if channels == 3:
            cv2.cvtColor(source, cv2.COLOR_BGR2BGRA, dst=bgra[:n])
            view = bgra[:n].view(np.uint32)[..., 0]
        else:
            view = source.view(np.uint32)[..., 0]
        np.bitwise_and(view, np.uint32(0xFFFFFF), out=index[:n])
        # Every index is < 2^24 (masked): "clip" only skips the bounds check.
        np.take(table, index[:n], out=words[:n], mode="clip")
        if channels == 3:
            cv2.cvtColor(words[:n].view(np.uint8).reshape(n, w, 4), cv2.COLOR_BGRA2BGR, dst=source)
        else:
            view &= np.uint32(0xFF000000)
            view |= words[:n]


# ---------------------------------------------------------------- pages

def _exr_is_half(data: bytes) -> bool:
    """True when the EXR header's first channel is HALF (so we write HALF back)."""
    at = data.find(b"channels\x00chlist\x00")
    if at < 0:
        return False
    at += len(b"channels\x00chlist\x00") + 4
    name_end = data.find(b"\x00", at)
    return name_end > 0 and struct.unpack_from("<i", data, name_end + 1)[0] == 1


def _decode(page: TexturePage) -> np.ndarray:
    cv2 = _cv2()
    if page.array is not None:
        return page.array.copy()
    if page.suffix == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # off by default in opencv-python
    if page.data is not None:
        image = cv2.imdecode(np.frombuffer(page.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ImageError(f"{page.name}: packed data is not a readable image")
        return image
    return read_image(page.path)


def _encode(page: TexturePage, image: np.ndarray, options: RecolourOptions, original: bytes | None):
    cv2 = _cv2()
    params = []
    if page.suffix in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(options.jpeg_quality)]
    elif page.suffix == ".exr":
        half = original is not None and _exr_is_half(original)
        params = [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_HALF if half else cv2.IMWRITE_EXR_TYPE_FLOAT]
    return encode_image(page.path or f"{page.name}{page.suffix}", image, params)


def _coverage(page: TexturePage, height: int, width: int):
    cover = page.coverage
    if callable(cover):
        cover = cover(height, width)
    if cover is None:
        return None
    cover = np.ascontiguousarray(cover, bool)
    if cover.shape != (height, width):
        raise RecolourError(f"{page.name}: coverage mask is {cover.shape[::-1]}, image is {(width, height)}")
    return cover


def _check_page(page: TexturePage) -> str | None:
    """Why a file page cannot be recoloured in place (None when it can)."""
    if page.path is None:
        return None
    if not page.path.is_file():
        return "missing on disk"
    if not os.access(page.path, os.R_OK):
        return "cannot be read (permission denied)"
    # Mode bits too: root may write anything, but a file marked read-only means "do not touch".
    no_write_bits = not page.path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    if no_write_bits or not os.access(page.path, os.W_OK):
        return "read-only: cannot be written in place"
    if not os.access(page.path.parent, os.W_OK):  # the new file is written beside it, then renamed
        return f"read-only folder {page.path.parent}: the texture cannot be replaced there"
    return None


def _bands(height: int, rows: int):
    for start in range(0, height, rows):
        yield slice(start, min(height, start + rows))


def _thumbnail(image: np.ndarray, size: int = 192) -> np.ndarray:
    """A small 8-bit BGR swatch of a page, for the picture."""
    cv2 = _cv2()
    h, w = image.shape[:2]
    scale = size / max(h, w)
    small = cv2.resize(image[..., :3] if image.ndim == 3 else image,
                       (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    if small.dtype != np.uint8:
        top = max_value(small.dtype)
        if small.dtype.kind == "f":  # linear light: a display curve for the swatch only
            small = np.clip(small, 0, 1) ** (1 / 2.2)
        small = np.clip(small.astype(np.float32) * (255.0 / top), 0, 255).astype(np.uint8)
    if small.ndim == 2:
        small = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    return small


# ---------------------------------------------------------------- backup and restore

def _read_manifest(folder: Path) -> dict:
    try:
        return json.loads((folder / MANIFEST).read_text("utf-8"))
    except FileNotFoundError:
        return {"version": 1, "entries": []}


def _write_manifest(folder: Path, manifest: dict) -> None:
    atomic_write_text(folder / MANIFEST, json.dumps(manifest, indent=1))


def _keep_original(source: Path, backup: Path) -> None:
    """Backup by hard link (free; our writes replace the inode), else by copy; never over a backup."""
    if backup.exists():
        raise RecolourError(f"{backup}: a backup is already there; it is never overwritten")
    try:
        os.link(source, backup)
    except FileExistsError:
        raise RecolourError(f"{backup}: a backup is already there; it is never overwritten") from None
    except OSError:  # no hard links here (FAT, another device...): a full copy, on disk before we go on
        copy_file(source, backup, fsync=True)


def _is_original(texture: Path, backup: Path) -> bool:
    """The texture still holds the backed-up bytes (the same inode while nothing replaced it)."""
    try:
        return os.path.samefile(texture, backup) or _same_bytes(texture, backup)
    except OSError:
        return False


def _plan_backups(pages, folder: Path) -> dict:
    """The manifest after this run's backups. An existing backup is never replaced: it is kept while
    the texture is our output ("written", noted before it was moved into place) or still the original;
    a texture changed by someone else since gets a new backup under a new name."""
    manifest = _read_manifest(folder)
    entries = {e["texture"]: e for e in manifest["entries"]}
    used = {e["backup"] for e in manifest["entries"]} | {p.name for p in folder.iterdir()}
    for page in pages:
        key = str(page.path.resolve())
        old = entries.get(key)
        now = stat_pair(page.path)
        if old and (folder / old["backup"]).is_file():
            if old.get("written") == now or _is_original(page.path, folder / old["backup"]):
                old["fresh"] = False
                continue
        elif old:  # killed between the manifest and the backup: the texture was never replaced
            old.update(original=now, written=None, fresh=True)
            continue
        number = len(used)
        while f"{number:03d}_{page.path.name}" in used:
            number += 1
        name = f"{number:03d}_{page.path.name}"
        used.add(name)
        entries[key] = {"texture": key, "backup": name, "original": now, "written": None, "fresh": True}
    manifest["entries"] = list(entries.values())
    return manifest


def _remove_partials(page: TexturePage) -> None:
    """Temporary files a killed run left beside this texture (hidden ``.<stem>.*.part<suffix>``)."""
    if page.path is None:
        return
    for leftover in page.path.parent.glob(f".{glob.escape(page.path.stem)}.*"):
        if is_partial(leftover):
            with contextlib.suppress(OSError):
                os.unlink(leftover)


def _pid_alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would send CTRL_C_EVENT on Windows
        import ctypes
        kernel = ctypes.windll.kernel32
        handle = kernel.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return False
        code = ctypes.c_ulong()
        kernel.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel.CloseHandle(handle)
        return code.value == 259  # STILL_ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def _lock_owner(lock: Path) -> int | None:
    """The PID in a lock file; -1 while it is being written; None when gone or stale."""
    try:
        return int(lock.read_text("ascii").strip())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        with contextlib.suppress(OSError):  # no PID yet: held, unless its writer died long ago
            if time.time() - lock.stat().st_mtime < 10:
                return -1
        return None


def _take_over(lock: Path, stale: int | None) -> None:
    """Remove ``lock`` if it still is the stale lock seen (``stale``: what _lock_owner said).

    Two processes may both judge it stale: a plain unlink would let the slower one
    delete the fresh lock the faster one just made, and both would run. So it is
    moved aside first (of several renames of one file only one succeeds) and its
    content checked: a fresh lock moved by mistake is put back. The caller then
    tries O_EXCL again, and is refused if someone else holds the lock by then.
    (A third process creating a lock in the microseconds between the two renames
    would still get in; that needs a crash and three runs at once.)
    """
    aside = lock.with_name(f"{lock.name}.stale-{os.getpid()}")
    try:
        os.replace(lock, aside)
    except (FileNotFoundError, PermissionError):
        return  # someone else moved it first (or, on Windows, has it open: not stale)
    if _lock_owner(aside) == stale:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(aside)
    else:
        os.replace(aside, lock)  # another process's fresh lock: give it back


def _make_folder(folder: Path) -> bool:
    """Create ``folder`` (True) or find it there (False); BackupFolderError when neither works."""
    try:
        folder.mkdir(parents=True)
        return True
    except FileExistsError:
        if folder.is_dir():
            return False
        raise BackupFolderError(f"{folder} is not a folder (a file is in the way)") from None
    except OSError as error:
        raise BackupFolderError(f"cannot create the folder {folder} ({error.strerror or error})") from None


@contextlib.contextmanager
def _locked(folder: Path | None, create: bool = False):
    """Hold ``folder``'s lock file (our PID inside) for the block; a lock of a dead process is stale.

    ``create``: make the folder first, and remove it again afterwards if it is still empty (made
    for the lock only). Another run doing that may remove it between our mkdir and our open: the
    open then finds no folder, and the mkdir is tried again. A folder that cannot be created or
    written raises BackupFolderError naming it (never a bare OSError).
    """
    if folder is None:
        yield
        return
    lock = folder / LOCK
    made = False
    try:
        for _attempt in range(5):
            if create:
                made = _make_folder(folder)
            try:
                fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                break
            except FileNotFoundError:
                if not create:
                    raise BackupFolderError(f"the backup folder {folder} is gone") from None
                continue  # another run removed the empty folder it had made: make it again
            except FileExistsError:
                owner = _lock_owner(lock)
                if owner is not None and (owner < 0 or _pid_alive(owner)):
                    who = "another process" if owner < 0 else f"process {owner}"
                    raise RecolourError(
                        f"{folder}: another recolour or restore ({who}) is working on these textures; "
                        f"wait for it to finish (if none is running, delete {lock})") from None
                _take_over(lock, owner)  # stale: its process is gone (killed)
            except OSError as error:  # not writable (permissions, a read-only disk...)
                raise BackupFolderError(
                    f"cannot write in the folder {folder} ({error.strerror or error})") from None
        else:
            raise RecolourError(f"{lock}: cannot take the recolour lock (other runs keep taking or removing it)")
        try:  # the lock is ours from here on (never removed when taking it failed: someone else's)
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            yield
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(lock)
    finally:
        if made:  # made for the lock only (nothing written, or an error, the lock not taken included)
            with contextlib.suppress(OSError):
                folder.rmdir()  # fails on a folder with anything in it: a backup is never removed


def relocate_backups(old: Path, new: Path) -> list:
    """After a folder of textures moved from ``old`` to ``new`` (a rename keeps sizes and
    times): the manifests inside it name their textures at the new place, so a restore from
    them puts the originals back there, not over whatever now sits at the old paths.
    Returns the manifests found (each written again only if one of its entries changed)."""
    old, new = Path(old).resolve(), Path(new).resolve()
    found = []
    for manifest_path in sorted(new.rglob(f"{BACKUP_FOLDER}/{MANIFEST}")):
        folder = manifest_path.parent
        with _locked(folder):
            manifest, changed = _read_manifest(folder), False
            for entry in manifest["entries"]:
                texture = Path(entry["texture"])
                if texture == old or old in texture.parents:
                    moved = str(new / texture.relative_to(old))
                    changed |= moved != entry["texture"]
                    entry["texture"] = moved
            if changed:
                _write_manifest(folder, manifest)
        found.append(manifest_path)
    return found


def default_backup_dir(path) -> Path:
    return Path(path).resolve().parent / BACKUP_FOLDER


def restore(backup_dir, progress: Progress | None = None, only=None) -> dict:
    """Put the originals listed in ``backup_dir``'s manifest back, byte for byte.

    ``only``: restore just these texture paths (other objects' textures may share the folder).
    Returns ``{"restored": [...], "unchanged": [...], "failed": [{"image", "reason"}]}``.
    """
    progress = progress or null_progress()
    folder = Path(backup_dir)
    if not (folder / MANIFEST).is_file():
        raise RecolourError(f"{folder}: no recolour backup here (no {MANIFEST})")
    with _locked(folder):
        return _restore(folder, progress, only)


def _restore(folder: Path, progress: Progress, only) -> dict:
    manifest = _read_manifest(folder)
    restored, unchanged, failed = [], [], []
    wanted = None if only is None else {str(Path(p).resolve()) for p in only}
    entries = [e for e in manifest["entries"] if wanted is None or e["texture"] in wanted]
    for number, entry in enumerate(entries):
        progress.update(number / max(len(entries), 1), f"restoring {Path(entry['texture']).name}")
        texture, backup = Path(entry["texture"]), folder / entry["backup"]
        if not backup.is_file():
            # Killed between the manifest and the backup: the texture was never written.
            if texture.is_file() and stat_pair(texture) == entry["original"]:
                unchanged.append(str(texture))
            else:
                failed.append({"image": str(texture), "reason": f"backup {backup.name} is missing"})
            continue
        _remove_partials(TexturePage(texture.name, path=texture))
        if texture.is_file() and _same_bytes(texture, backup):
            unchanged.append(str(texture))
            continue
        try:
            copy_file(backup, texture, progress=None)
            shutil.copymode(backup, texture)
        except OSError as error:
            failed.append({"image": str(texture), "reason": f"cannot write ({error.strerror or error})"})
            continue
        entry["written"] = None
        restored.append(str(texture))
    _write_manifest(folder, manifest)
    progress.update(1.0, "restored")
    return {"restored": restored, "unchanged": unchanged, "failed": failed, "backup": str(folder)}


def _same_bytes(a: Path, b: Path) -> bool:
    import filecmp
    return filecmp.cmp(a, b, shallow=False)


# ---------------------------------------------------------------- the two passes

@dataclass
class _Measured:
    page: TexturePage
    stats: PageStats
    bins: _Bins
    colours: tuple | None   # (words, counts) on the colour-table path
    image: np.ndarray | None = None  # the decoded page, kept for the correction pass (cache_bytes)


def _add_lab(bins: _Bins, lab: np.ndarray, mask) -> None:
    pick = (lambda c: c.ravel()) if mask is None else (lambda c: c[mask])
    bins.add(_l_bin(pick(lab[..., 0])), pick(lab[..., 1]).astype(np.float64),
             pick(lab[..., 2]).astype(np.float64))


def _measure(page: TexturePage, image: np.ndarray, options: RecolourOptions, use_table: bool) -> _Measured:
    h, w = image.shape[:2]
    cover = _coverage(page, h, w)
    bins, colours = _Bins(), None
    if use_table:
        colours = _colour_counts(image, cover)
        lab = _lab_of_words(colours[0])
        bins.add(_l_bin(lab[:, 0]), lab[:, 1].astype(np.float64), lab[:, 2].astype(np.float64),
                 weights=colours[1])
    else:
        for rows in _bands(h, options.band_rows):
            _add_lab(bins, to_lab(image[rows, :, :3], page.is_linear), None if cover is None else cover[rows])
    return _Measured(page, PageStats(page.name, w, h, str(image.dtype), image.shape[2]), bins, colours)


def _correct(item: _Measured, image: np.ndarray, shift, table, options: RecolourOptions) -> _Bins:
    """Shift ``image`` in place; returns the statistics of the result over the same texels."""
    after = _Bins()
    if item.colours is not None:
        _apply_table(image, table)
        words, counts = item.colours
        lab = _lab_of_words(table[words])
        after.add(_l_bin(lab[:, 0]), lab[:, 1].astype(np.float64), lab[:, 2].astype(np.float64), weights=counts)
        return after
    page = item.page
    cover = _coverage(page, *image.shape[:2])
    for rows in _bands(image.shape[0], options.band_rows):
        lab = to_lab(image[rows, :, :3], page.is_linear)
        lab[..., 1] += shift[0]
        lab[..., 2] += shift[1]
        out = from_lab(lab, image.dtype, page.is_linear)
        image[rows, :, :3] = out
        _add_lab(after, to_lab(out, page.is_linear), None if cover is None else cover[rows])
    return after


def _back_up(pages: list, folder: Path):
    """Manifest first, then hard links of the originals: restorable whatever happens next."""
    manifest = _plan_backups(pages, folder)
    _write_manifest(folder, _public(manifest))
    by_texture = {e["texture"]: e for e in manifest["entries"]}
    for page in pages:
        _remove_partials(page)
        entry = by_texture[str(page.path.resolve())]
        if entry.pop("fresh"):
            _keep_original(page.path, folder / entry["backup"])
    _sync_folder(folder)
    return manifest


def _sync_folder(folder: Path) -> None:
    """The backups' directory entries reach the disk before any texture is replaced (POSIX only)."""
    if os.name == "nt":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _encode_page(page: TexturePage, image: np.ndarray, options: RecolourOptions):
    """The new bytes of a file or ``data`` page (None for an array page); may run in a worker thread."""
    if page.array is not None:
        return None
    if page.data is not None:
        return _encode(page, image, options, page.data)
    return _encode(page, image, options, _head(page.path) if page.suffix == ".exr" else None)


def _write_page(page: TexturePage, image: np.ndarray, encoded, commit: contextlib.ExitStack, written: dict):
    if page.array is not None:
        page.new_array = image
    elif page.data is not None:
        page.new_data = encoded
    else:
        # The temporary file is moved into place when ``commit`` closes, with all the others.
        tmp = commit.enter_context(atomic_path(page.path))
        # On disk before the rename replaces the original (whose backup is fsynced):
        # after a power cut the texture is the old or the new one, never empty.
        write_synced(tmp, encoded)  # atomic_path gave it the texture's mode
        # A rename keeps size and mtime: the texture will have these once it is in place.
        written[str(page.path.resolve())] = stat_pair(tmp)


def recolour(pages: list, options: RecolourOptions | None = None, progress: Progress | None = None) -> RecolourResult:
    """Measure the global cast of ``pages`` (as if concatenated) and shift every page by the same amount.

    File pages are rewritten in place (after a backup), ``data`` pages get
    ``new_data``, array pages ``new_array``. Pages that cannot be read or written
    are skipped and listed in ``result.skipped``; the others go on. That includes a
    file page whose backup cannot be made (its backup folder cannot be created or
    written): it is found when the folders are locked, before any page is measured.

    The global cast is measured over the pages that are recoloured only: a skipped page
    counts in nothing, so the written pages come out neutral together and seamless
    among themselves (a skipped page keeps its own cast, which it would have kept anyway).
    """
    options = options or RecolourOptions()
    progress = progress or null_progress()
    result = RecolourResult()
    usable = []
    for page in pages:
        reason = _check_page(page)
        if reason:
            result.skipped.append((page.name, reason))
        else:
            usable.append(page)

    folders = {}  # backup folder -> its file pages
    for page in usable if not options.dry_run else ():
        if page.path is not None:
            folders.setdefault(_backup_folder(page, options), []).append(page)
    with contextlib.ExitStack() as locks, ThreadPoolExecutor(1, thread_name_prefix="uw_recolour_io") as io:
        # Sorted: two runs over overlapping folders race for the same first lock, so one goes through.
        for folder in sorted(folders):
            try:
                locks.enter_context(_locked(folder, create=True))
            except BackupFolderError as error:  # these textures stay as they are; the others go on
                result.skipped.extend((page.name, f"no backup can be made: {error}") for page in folders[folder])
                skip = {id(page) for page in folders[folder]}  # dataclass == would compare arrays
                usable = [page for page in usable if id(page) not in skip]
        return _recolour(usable, folders, options, progress, result, io)


def _backup_folder(page: TexturePage, options: RecolourOptions) -> Path:
    """Where ``page``'s original goes: beside it, so Restore of any subset of objects finds it there."""
    return Path(options.backup_dir) if options.backup_dir else default_backup_dir(page.path)


def _read(page: TexturePage):
    """(image, None) or (None, ImageError): a decode, possibly in the I/O thread."""
    try:
        return _decode(page), None
    except ImageError as error:
        return None, error


def _recolour(usable: list, folders: dict, options: RecolourOptions, progress: Progress, result: RecolourResult,
              io: ThreadPoolExecutor) -> RecolourResult:
    """``folders``: backup folder -> its file pages (as :func:`recolour` locked them)."""
    # Pass 1: statistics, one page at a time; decoded pages are kept while they fit in cache_bytes,
    # and while a page of the same size still fits, the next one is decoded during this one's statistics.
    measured, total, last_image = [], _Bins(), None
    use_table, cached, ahead = False, 0, None
    for number, page in enumerate(usable):
        progress.update(0.4 * number / len(usable), f"measuring {page.name}")
        last_image = None  # an uncached page is dropped before the next is decoded
        image, error = ahead.result() if ahead is not None else _read(page)
        ahead = None
        if error is not None:
            result.skipped.append((page.name, str(error).replace(f"{page.path}: ", "")))
            continue
        if image.ndim == 2 or image.shape[2] < 3:
            result.skipped.append((page.name, "grey image: no colour to balance"))
            continue
        if number + 1 < len(usable) and cached + 2 * image.nbytes <= options.cache_bytes:
            ahead = io.submit(_read, usable[number + 1])
        use_table = _use_table(image, options, use_table)
        item = _measure(page, image, options, use_table and image.dtype == np.uint8 and not page.is_linear)
        total += item.bins
        measured.append(item)
        if cached + image.nbytes <= options.cache_bytes:
            item.image, cached = image, cached + image.nbytes
        else:
            last_image = image  # still in memory: the correction pass starts with it
        del image
    if last_image is not None:
        measured[-1].image = last_image
        last_image = None
    if not measured:
        raise RecolourError("nothing to recolour: " + ("; ".join(f"{n}: {r}" for n, r in result.skipped)
                                                      or "no texture images"))

    threshold = -1
    if options.use_otsu:
        threshold = otsu_threshold(total.count)
        result.otsu_l = round(threshold / 2.55, 2)
    result.cast_before, count = total.mean(threshold)
    if count == 0:
        raise RecolourError("no covered texels: the objects' UVs do not cover any texel of their textures")
    result.shift = grey_world_shift(*result.cast_before, strength=options.strength)
    for item in measured:
        item.stats.mean_ab, item.stats.covered = item.bins.mean(threshold)
    result.pages = [item.stats for item in measured]
    if options.dry_run:
        result.cast_after = result.cast_before
        progress.update(1.0, "measured (dry run)")
        return result
    if np.hypot(*result.shift) < NEUTRAL_DELTA_E:  # not worth a write: files, packed data and backups stay
        a, b = result.cast_before
        reason = ("the textures are already neutral" if np.hypot(a, b) < NEUTRAL_DELTA_E
                  else f"at strength {options.strength:g} the shift is too small")
        result.warnings.append(f"{reason} (cast a={a:+.2f} b={b:+.2f}, shift under {NEUTRAL_DELTA_E} delta E): "
                               f"nothing written")
        result.cast_after = result.cast_before  # the files are as they were
        for item in measured:
            item.stats.mean_ab_after = item.stats.mean_ab
        progress.update(1.0, "already neutral: nothing written")
        return result

    kept = {id(item.page) for item in measured}  # the pages skipped since the locking get no backup
    groups = {folder: [page for page in pages if id(page) in kept] for folder, pages in folders.items()}
    manifests = {folder: _back_up(pages, folder) for folder, pages in sorted(groups.items()) if pages}
    result.backups = [str(folder) for folder in manifests]

    # Pass 2: correction; pages still in memory first (so they are freed before others are decoded).
    shift = tuple(np.float32(v) for v in result.shift)
    table = shifted_colour_table(*shift) if any(m.colours is not None for m in measured) else None
    after_total, swatches, written = _Bins(), {}, {}
    with contextlib.ExitStack() as commit:
        order = sorted(reversed(range(len(measured))), key=lambda k: measured[k].image is None)
        pending = None  # (page, image, encoding): a page being encoded while the next is corrected
        for step, k in enumerate(order):
            item = measured[k]
            progress.update(0.4 + 0.6 * step / len(measured), f"recolouring {item.page.name}")
            image = item.image if item.image is not None else _decode(item.page)
            item.image = None
            before = _thumbnail(image) if options.picture else None
            after = _correct(item, image, shift, table, options)
            item.stats.mean_ab_after, _ = after.mean(threshold)
            after_total += after
            if options.picture:
                swatches[k] = (before, _thumbnail(image))
            if pending is not None:  # every earlier page is in its temporary file before "writing"
                _write_page(pending[0], pending[1], pending[2].result(), commit, written)
                pending = None
            progress.update(0.4 + 0.6 * (step + 0.7) / len(measured), f"writing {item.page.name}")
            if step + 1 < len(order) and measured[order[step + 1]].image is not None:
                # The next page is already in memory: encode this one meanwhile (no extra memory).
                pending = (item.page, image, io.submit(_encode_page, item.page, image, options))
            else:
                _write_page(item.page, image, _encode_page(item.page, image, options), commit, written)
            del image
        if pending is not None:
            _write_page(pending[0], pending[1], pending[2].result(), commit, written)
            pending = None
        progress.update(0.99, "moving the new textures into place")
        for folder, manifest in manifests.items():
            # Before any texture is replaced: a run killed among the replaces leaves a manifest that
            # knows every new texture as ours, so a re-run keeps the backups of the true originals.
            for entry in manifest["entries"]:
                entry["written"] = written.get(entry["texture"], entry.get("written"))
            _write_manifest(folder, _public(manifest))
    # Leaving the ExitStack moved every temporary file into place (on an error: removed them all).
    result.written = [item.page.name for item in measured]
    result.cast_after, _ = after_total.mean(threshold)

    if options.picture:
        from .recolour_picture import draw_picture
        result.picture = str(draw_picture(options.picture, [m.page for m in measured], swatches,
                                          total, after_total, result))
    progress.update(1.0, "recoloured")
    return result


def _head(path: Path, size: int = 65536) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def _public(manifest: dict) -> dict:
    return {"version": 1, "entries": [{k: v for k, v in e.items() if k != "fresh"}
                                      for e in manifest["entries"]]}


def _use_table(image: np.ndarray, options: RecolourOptions, built: bool) -> bool:
    """Once built (about 1 s), the colour table serves every later 8-bit page; worth it for big pages."""
    texels = image.shape[0] * image.shape[1]
    return np.little_endian and (built or texels >= options.table_min_texels)
