"""Global grey-world recolouring of a set of texture pages (Adams et al., section 3.3).

The paper concatenates all texture pages into one image, removes the grey-world
cast of the whole, and splits it back. The same numbers come out of two streaming
passes, one page in memory at a time (four 8K pages are 3 GiB as float):

1. statistics: per page, sums of a and b in float LAB over the covered texels
   (the mesh's UV triangles, eroded; the atlas background would bias the mean),
   binned by L so an OTSU threshold of L over all pages can be applied afterwards;
2. correction: every page's a and b shift by the same amount, L is kept, the
   whole page (background included) is shifted, so no seams appear.

File pages are backed up first (hard links beside the textures; manifest before
anything else), then every new page is written to a temporary file and all are
moved into place at the very end: a cancel or a kill leaves every texture either
as it was or fully written, and :func:`restore` brings the originals back byte for byte.

8-bit sRGB pages take an exact shortcut: the float-LAB result of each of the
2^24 colours is computed once into a table, then pages are looked up in it.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np

from .color import bgr_to_lab_float, grey_world_shift, lab_float_to_bgr, max_value
from .deps import cv2 as _cv2
from .fileio import atomic_path, atomic_write_text, copy_file, is_partial
from .imageio import ImageError, encode_image, read_image
from .progress import Progress, null_progress

BACKUP_FOLDER = "uw_recolour_backup"
MANIFEST = "manifest.json"
LINEAR_SUFFIXES = {".exr", ".hdr"}
_COLOURS = 1 << 24


class RecolourError(Exception):
    """A failure the user can act on (no covered texels, nothing to recolour...)."""


@dataclass
class RecolourOptions:
    strength: float = 1.0          # 1 moves the global cast all the way to neutral
    use_otsu: bool = False         # also limit the statistics to texels above OTSU of L (as the local stage)
    erode_px: int = 1              # coverage masks are eroded by this many texels
    backup_dir: str | None = None  # default: uw_recolour_backup/ beside the first texture
    jpeg_quality: int = 95
    picture: str | None = None     # PNG with before/after swatches and a/b histograms
    dry_run: bool = False          # measure and report only; nothing is written
    band_rows: int = 1024          # rows per band on the float path (memory)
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
    shift: tuple = (0.0, 0.0)
    otsu_l: float | None = None                   # L threshold (0..100) when use_otsu
    written: list = field(default_factory=list)   # names
    skipped: list = field(default_factory=list)   # (name, reason)
    warnings: list = field(default_factory=list)
    backup: str | None = None
    picture: str | None = None

    def as_dict(self) -> dict:
        return {
            "images": [p.name for p in self.pages],
            "cast_before": [round(v, 3) for v in self.cast_before],
            "cast_after": [round(v, 3) for v in self.cast_after],
            "shift": [round(v, 3) for v in self.shift],
            "otsu_l": self.otsu_l,
            "pages": [{"name": p.name, "size": [p.width, p.height], "dtype": p.dtype,
                       "covered": p.covered, "mean_ab": [round(v, 3) for v in p.mean_ab],
                       "mean_ab_after": [round(v, 3) for v in p.mean_ab_after]} for p in self.pages],
            "written": list(self.written),
            "failed": [{"image": n, "reason": r} for n, r in self.skipped],
            "warnings": list(self.warnings),
            "backup": self.backup,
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


class _ColourTable:
    """Float-LAB facts for all 2^24 8-bit sRGB colours, indexed by the little-endian BGRA word."""

    CHUNK = 1 << 20

    def __init__(self):
        self.a = np.empty(_COLOURS, np.float32)
        self.b = np.empty(_COLOURS, np.float32)
        self.l_bin = np.empty(_COLOURS, np.uint8)
        for start, colours in self._chunks():
            lab = bgr_to_lab_float(colours)[0]
            self.a[start:start + len(lab)] = lab[:, 1]
            self.b[start:start + len(lab)] = lab[:, 2]
            self.l_bin[start:start + len(lab)] = _l_bin(lab[:, 0])

    @classmethod
    def _chunks(cls):
        for start in range(0, _COLOURS, cls.CHUNK):
            words = np.arange(start, start + cls.CHUNK, dtype=np.uint32)
            yield start, words.view(np.uint8).reshape(1, -1, 4)[:, :, :3]

    @classmethod
    def shifted(cls, da: float, db: float) -> np.ndarray:
        """uint32 words: the output BGR of every colour after the shift (alpha byte 0)."""
        cv2 = _cv2()
        table = np.empty(_COLOURS, np.uint32)
        for start, colours in cls._chunks():
            lab = bgr_to_lab_float(colours)
            lab[..., 1] += np.float32(da)
            lab[..., 2] += np.float32(db)
            out = cv2.cvtColor(lab_float_to_bgr(lab, np.uint8), cv2.COLOR_BGR2BGRA)
            table[start:start + cls.CHUNK] = out.view(np.uint32).ravel() & 0xFFFFFF
        return table


def _colour_words(bgr_or_bgra: np.ndarray) -> np.ndarray:
    """(H, W) uint32 colour index of an 8-bit page (alpha ignored)."""
    cv2 = _cv2()
    if bgr_or_bgra.shape[2] == 3:
        bgr_or_bgra = cv2.cvtColor(bgr_or_bgra, cv2.COLOR_BGR2BGRA)
    words = np.ascontiguousarray(bgr_or_bgra).view(np.uint32)[..., 0]
    return words & np.uint32(0xFFFFFF)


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
    cover = np.asarray(cover, bool)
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
    if not os.access(page.path, os.W_OK) or not os.access(page.path.parent, os.W_OK):
        return "read-only: cannot be written in place"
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


def _stat_pair(path: Path):
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def _keep_original(source: Path, backup: Path) -> None:
    """Backup by hard link (free; our writes replace the inode), else by copy."""
    tmp = backup.with_name(f".{backup.name}.link")
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    try:
        os.link(source, tmp)
        os.replace(tmp, backup)
    except OSError:
        copy_file(source, backup)


def _plan_backups(pages, folder: Path) -> dict:
    """The manifest after this run's backups; keeps an older backup when the file is still our output."""
    manifest = _read_manifest(folder)
    entries = {e["texture"]: e for e in manifest["entries"]}
    used = {e["backup"] for e in manifest["entries"]}
    for page in pages:
        key = str(page.path.resolve())
        old = entries.get(key)
        now = _stat_pair(page.path)
        if old and old.get("written") == now and (folder / old["backup"]).is_file():
            old["fresh"] = False
            continue  # the backup already holds the true original: a second run keeps it
        if old:
            name = old["backup"]
        else:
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


def default_backup_dir(path) -> Path:
    return Path(path).resolve().parent / BACKUP_FOLDER


def restore(backup_dir, progress: Progress | None = None) -> dict:
    """Put the originals listed in ``backup_dir``'s manifest back, byte for byte.

    Returns ``{"restored": [...], "unchanged": [...], "failed": [{"image", "reason"}]}``.
    """
    progress = progress or null_progress()
    folder = Path(backup_dir)
    if not (folder / MANIFEST).is_file():
        raise RecolourError(f"{folder}: no recolour backup here (no {MANIFEST})")
    manifest = _read_manifest(folder)
    restored, unchanged, failed = [], [], []
    entries = manifest["entries"]
    for number, entry in enumerate(entries):
        progress.update(number / max(len(entries), 1), f"restoring {Path(entry['texture']).name}")
        texture, backup = Path(entry["texture"]), folder / entry["backup"]
        if not backup.is_file():
            # Killed between the manifest and the backup: the texture was never written.
            if texture.is_file() and _stat_pair(texture) == entry["original"]:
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

def recolour(pages: list, options: RecolourOptions | None = None, progress: Progress | None = None) -> RecolourResult:
    """Measure the global cast of ``pages`` (as if concatenated) and shift every page by the same amount.

    File pages are rewritten in place (after a backup), ``data`` pages get
    ``new_data``, array pages ``new_array``. Pages that cannot be read or written
    are skipped and listed in ``result.skipped``; the others go on.
    """
    options = options or RecolourOptions()
    progress = progress or null_progress()
    result = RecolourResult()
    cv2 = _cv2()

    usable = []
    for page in pages:
        reason = _check_page(page)
        if reason:
            result.skipped.append((page.name, reason))
        else:
            usable.append(page)

    # Pass 1: statistics.
    stats_progress = progress.sub(0.0, 0.4)
    total_bins = _Bins()
    page_bins, page_colours, page_stats, kept = [], [], [], []
    table = None
    last_image = None
    for number, page in enumerate(usable):
        stats_progress.update(number / max(len(usable), 1), f"measuring {page.name}")
        try:
            image = _decode(page)
        except ImageError as error:
            result.skipped.append((page.name, str(error).replace(f"{page.path}: ", "")))
            continue
        if image.ndim == 2 or image.shape[2] < 3:
            result.skipped.append((page.name, "grey image: no colour to balance"))
            continue
        h, w = image.shape[:2]
        cover = _coverage(page, h, w)
        bins = _Bins()
        colours = None
        if _use_table(image, page, options, table is not None):
            table = table or _ColourTable()
            words = _colour_words(image)
            if cover is not None:
                words = np.where(cover, words, np.uint32(_COLOURS))
            counts = np.bincount(words.ravel(), minlength=_COLOURS + 1)[:_COLOURS]
            del words
            present = np.flatnonzero(counts)
            colours = (present.astype(np.uint32), counts[present].astype(np.float64))
            bins.add(table.l_bin[present].astype(np.intp), table.a[present].astype(np.float64),
                     table.b[present].astype(np.float64), weights=colours[1])
        else:
            for rows in _bands(h, options.band_rows):
                lab = to_lab(image[rows, :, :3], page.is_linear)
                m = None if cover is None else cover[rows]
                sel = (lambda c: c.ravel()) if m is None else (lambda c: c[m])
                bins.add(_l_bin(sel(lab[..., 0])), sel(lab[..., 1]).astype(np.float64),
                         sel(lab[..., 2]).astype(np.float64))
        del cover
        total_bins += bins
        page_bins.append(bins)
        page_colours.append(colours)
        page_stats.append(PageStats(page.name, w, h, str(image.dtype), image.shape[2]))
        kept.append(page)
        last_image = image
        del image

    if not kept:
        raise RecolourError("nothing to recolour: " + ("; ".join(f"{n}: {r}" for n, r in result.skipped)
                                                      or "no texture images"))
    threshold = -1
    if options.use_otsu:
        threshold = otsu_threshold(total_bins.count)
        result.otsu_l = round(threshold / 2.55, 2)
    cast, count = total_bins.mean(threshold)
    if count == 0:
        raise RecolourError("no covered texels: the objects' UVs do not cover any texel of their textures")
    result.cast_before = cast
    result.shift = grey_world_shift(*cast, strength=options.strength)
    for stats, bins in zip(page_stats, page_bins):
        stats.mean_ab, stats.covered = bins.mean(threshold)
    result.pages = page_stats

    if options.dry_run:
        result.cast_after = cast
        progress.update(1.0, "measured (dry run)")
        return result

    # Backups before any write: manifest first, then the hard links.
    file_pages = [p for p in kept if p.path is not None]
    folder = None
    if file_pages:
        folder = Path(options.backup_dir) if options.backup_dir else default_backup_dir(file_pages[0].path)
        folder.mkdir(parents=True, exist_ok=True)
        manifest = _plan_backups(file_pages, folder)
        _write_manifest(folder, _public(manifest))
        by_texture = {e["texture"]: e for e in manifest["entries"]}
        for page in file_pages:
            _remove_partials(page)
            entry = by_texture[str(page.path.resolve())]
            if entry.pop("fresh"):
                _keep_original(page.path, folder / entry["backup"])
        result.backup = str(folder)

    # Pass 2: correction, last page first (it is still in memory).
    da, db = (np.float32(v) for v in result.shift)
    shifted = _ColourTable.shifted(da, db) if any(c is not None for c in page_colours) else None
    fix_progress = progress.sub(0.4, 1.0)
    after_bins = [_Bins() for _ in kept]
    swatches = {}
    with contextlib.ExitStack() as commit:
        for step, k in enumerate(reversed(range(len(kept)))):
            page = kept[k]
            fix_progress.update(step / len(kept), f"recolouring {page.name}")
            image = last_image if step == 0 else _decode(page)
            last_image = None
            before_swatch = _thumbnail(image) if options.picture else None
            h, w = image.shape[:2]
            if page_colours[k] is not None:
                present, weights = page_colours[k]
                for rows in _bands(h, 2048):
                    band = image[rows]
                    new = np.take(shifted, _colour_words(band))
                    if band.shape[2] == 4:
                        words = band.view(np.uint32)[..., 0]
                        words &= np.uint32(0xFF000000)
                        words |= new
                    else:
                        band[...] = cv2.cvtColor(new.view(np.uint8).reshape(band.shape[0], w, 4),
                                                 cv2.COLOR_BGRA2BGR)
                after = cv2.cvtColor(shifted[present].view(np.uint8).reshape(1, -1, 4), cv2.COLOR_BGRA2BGR)
                lab = bgr_to_lab_float(after)[0]
                after_bins[k].add(_l_bin(lab[:, 0]), lab[:, 1].astype(np.float64),
                                  lab[:, 2].astype(np.float64), weights=weights)
            else:
                cover = _coverage(page, h, w)
                for rows in _bands(h, options.band_rows):
                    lab = to_lab(image[rows, :, :3], page.is_linear)
                    lab[..., 1] += da
                    lab[..., 2] += db
                    out = from_lab(lab, image.dtype, page.is_linear)
                    image[rows, :, :3] = out
                    lab = to_lab(out, page.is_linear)
                    m = None if cover is None else cover[rows]
                    sel = (lambda c: c.ravel()) if m is None else (lambda c: c[m])
                    after_bins[k].add(_l_bin(sel(lab[..., 0])), sel(lab[..., 1]).astype(np.float64),
                                      sel(lab[..., 2]).astype(np.float64))
                del cover
            if options.picture:
                swatches[k] = (before_swatch, _thumbnail(image))
            fix_progress.update((step + 0.7) / len(kept), f"writing {page.name}")
            if page.array is not None:
                page.new_array = image
            elif page.data is not None:
                page.new_data = _encode(page, image, options, page.data)
            else:
                original = _head(page.path) if page.suffix == ".exr" else None
                encoded = _encode(page, image, options, original)
                del image
                tmp = commit.enter_context(atomic_path(page.path))
                with open(tmp, "wb") as f:
                    f.write(encoded)
                shutil.copymode(page.path, tmp)  # mkstemp makes 0600 files
                del encoded
            image = None
        fix_progress.update(0.99, "moving the new textures into place")
    # Leaving the ExitStack moved every temporary file into place (or, on an error, removed them all).
    result.written = [p.name for p in kept]

    if folder is not None:
        for entry in manifest["entries"]:
            path = Path(entry["texture"])
            if any(path == p.path.resolve() for p in file_pages):
                entry["written"] = _stat_pair(path)
        _write_manifest(folder, _public(manifest))

    threshold_after = threshold
    after_total = _Bins()
    for stats, bins in zip(page_stats, after_bins):
        after_total += bins
        stats.mean_ab_after, _ = bins.mean(threshold_after)
    result.cast_after, _ = after_total.mean(threshold_after)
    if options.picture:
        from .recolour_picture import draw_picture
        result.picture = str(draw_picture(options.picture, kept, swatches, total_bins, after_total, result))
    progress.update(1.0, "recoloured")
    return result


def _head(path: Path, size: int = 65536) -> bytes:
    with open(path, "rb") as f:
        return f.read(size)


def _public(manifest: dict) -> dict:
    return {"version": 1, "entries": [{k: v for k, v in e.items() if k != "fresh"}
                                      for e in manifest["entries"]]}


def _use_table(image: np.ndarray, page: TexturePage, options: RecolourOptions, built: bool) -> bool:
    """The colour table pays for itself (about 1.5 s to build) on big 8-bit pages."""
    texels = image.shape[0] * image.shape[1]
    return (image.dtype == np.uint8 and not page.is_linear and np.little_endian
            and (built or texels >= options.table_min_texels))
