"""Colour maths of the global grey world: LAB both ways, binned statistics with an OTSU threshold over all pages, and the exact colour-table shortcut for 8-bit pages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..color import bgr_to_lab_float, lab_float_to_bgr, max_value
from ..deps import cv2 as _cv2
from .pages import bands

# ---------------------------------------------------------------- colour maths

_COLOURS = 1 << 24  # every 8-bit BGR colour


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


def lightness_bins(lightness: np.ndarray) -> np.ndarray:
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


class LabBins:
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


def lab_of_words(words: np.ndarray) -> np.ndarray:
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


def colour_counts(image: np.ndarray, cover, rows: int = 2048):
    """(colour words present, their texel counts) over the covered texels of an 8-bit page.

    cv2.calcHist counts in int32 and returns float32: exact while no bin reaches 2^24
    (checked; float32 rounding is monotonic), else band by band with at most 2^24 texels each.
    """
    cv2 = _cv2()
    mask = None if cover is None else cover.view(np.uint8)
    # channels R, G, B: the flat bin index is the little-endian colour word.
    hist = cv2.calcHist([image], [2, 1, 0], mask, [256, 256, 256], [0, 256] * 3).ravel()
    if hist.max() < _COLOURS:
        present = np.flatnonzero(hist > 0)  # a bool array: numpy's fast nonzero
        return present.astype(np.uint32), hist[present].astype(np.float64)
    del hist
    rows = max(1, min(rows, _COLOURS // image.shape[1]))
    counts = np.zeros(_COLOURS, np.float64)
    for band in bands(image.shape[0], rows):
        mask = None if cover is None else cover[band].view(np.uint8)
        # channels R, G, B: the flat bin index is the little-endian colour word.
        counts += cv2.calcHist([image[band]], [2, 1, 0], mask, [256, 256, 256], [0, 256] * 3).ravel()
    present = np.flatnonzero(counts > 0)  # as above (counts are never negative)
    return present.astype(np.uint32), counts[present]


def apply_colour_table(image: np.ndarray, table: np.ndarray, rows: int = 32) -> None:
    """Look every texel of an 8-bit BGR(A) page up in ``table``, in place (alpha kept).

    Strips of a few rows keep the scratch arrays in cache, leaving it to the table
    (see docs/decisions/recolour-colour-table.md).
    """
    cv2 = _cv2()
    h, w, channels = image.shape
    bgra = np.empty((min(rows, h), w, 4), np.uint8)
    words = np.empty((min(rows, h), w), np.uint32)
    index = np.empty((min(rows, h), w), np.intp)  # np.take is much slower with uint32 indices
    for band in bands(h, rows):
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


# ---------------------------------------------------------------- the shift that survives clipping

def sample_positions(cover, height: int, width: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """Flat indices of up to ``count`` texels drawn at random (with replacement) among the covered
    ones; all of them when there are no more. Rejection in bounded draws: no index array of the page."""
    total = height * width if cover is None else int(np.count_nonzero(cover))
    if total <= count:
        return np.arange(total) if cover is None else np.flatnonzero(cover)
    if cover is None:
        return rng.integers(0, total, count)
    picks, got = [], 0
    while got < count:
        draw = rng.integers(0, height * width, min(1 << 22, int((count - got) * height * width / total * 1.2) + 64))
        keep = draw[cover[draw // width, draw % width]]
        picks.append(keep)
        got += len(keep)
    return np.concatenate(picks)[:count]


@dataclass
class ClipSample:
    """Texels drawn from one page, as LAB (1, n, 3), standing for ``weight`` texels each."""
    lab: np.ndarray
    weight: float
    dtype: np.dtype
    linear: bool

    def moved(self, shift32) -> np.ndarray:
        """Weighted sum of (a, b) after - before, the page's way: shift, to its type (clipped), back to LAB."""
        shifted = self.lab.copy()
        shifted[..., 1] += shift32[0]
        shifted[..., 2] += shift32[1]
        back = to_lab(from_lab(shifted, self.dtype, self.linear), self.linear)
        return self.weight * (back[0, :, 1:] - self.lab[0, :, 1:]).sum(axis=0, dtype=np.float64)


def clipped_shift(samples: list, cast, target, tolerance: float = 0.1, iterations: int = 8):
    """The shift whose result, after the conversion back to each page's type and its clipping, has the
    mean (a, b) ``target``: (shift, predicted residual, evaluations).

    A texel that clips (at L 0 or 100 nothing moves; near the gamut edge part of the shift is cut) moves
    less than the shift, so ``-cast`` alone stops short. The predicted mean after is the exact ``cast``
    plus the samples' mean move (their own mean is not used: no sampling error on the cast itself).
    Broyden's method from ``target - cast`` (what an unclipped world needs): the Jacobian is learnt from
    the steps, so a world where only half the texels move converges in a few steps, not in a slow
    fixed-point series. Shifts are float32, as every page is shifted.
    """
    cast, target = np.asarray(cast, np.float64), np.asarray(target, np.float64)
    weight = sum(s.weight * s.lab.shape[1] for s in samples)

    def residual(shift):
        moved = sum((s.moved(shift.astype(np.float32)) for s in samples), np.zeros(2))
        return cast + moved / weight - target

    shift = (target - cast).astype(np.float32).astype(np.float64)
    if weight <= 0:
        return shift, cast + shift - target, 0
    r = residual(shift)
    best, evaluations, jacobian = (shift, r), 1, np.eye(2)
    while np.hypot(*r) >= tolerance and evaluations <= iterations:
        try:
            step = -np.linalg.solve(jacobian, r)
        except np.linalg.LinAlgError:
            step = -r
        # A Jacobian learnt from a flat stretch may ask for a huge step: no more than 10x the residual.
        limit = 10 * np.hypot(*r)
        if np.hypot(*step) > limit:
            step *= limit / np.hypot(*step)
        new = (shift + step).astype(np.float32).astype(np.float64)
        if np.array_equal(new, shift):  # float32 resolution reached
            break
        r_new = residual(new)
        evaluations += 1
        ds, dr = new - shift, r_new - r
        jacobian += np.outer(dr - jacobian @ ds, ds) / (ds @ ds)
        shift, r = new, r_new
        if np.hypot(*r) < np.hypot(*best[1]):
            best = (shift, r)
    return best[0], best[1], evaluations
