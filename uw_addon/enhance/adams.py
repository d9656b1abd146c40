"""Local enhancement of Adams et al. (2023), section 3.1, on one image.

sRGB to LAB; CLAHE on L only; OTSU on the enhanced L gives a mask; grey world
shifts a and b so that their means inside the mask sit at neutral; merge and back
to sRGB. Defaults follow section 4.2: a 16x16 tile grid and clip limit 1.0.

Depths and layouts:
- 8-bit colour: OpenCV's 8-bit LAB and 8-bit CLAHE, the fast path.
- 16-bit (and float) colour: float LAB (``cvtColor`` refuses 16-bit) and
  :func:`clahe_continuous`, OpenCV's CLAHE algorithm with 256 bins whose look-up
  tables are interpolated between bins, so 16-bit precision survives (OpenCV's own
  16-bit CLAHE barely responds to the clip limit: docs/decisions/adams-clahe.md).
- grey: CLAHE only; BGRA: the colour channels as above, alpha untouched.

The statistics of the grey-world step come from inside the mask; the shift is
applied to the whole picture (shifting only inside would draw the mask's edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import color
from ..deps import cv2 as _cv2
from .options import EnhanceOptions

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
