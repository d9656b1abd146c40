"""The noise-aware method of Aldeeb & Hellwich for weakly-textured surfaces.

Per viewpoint, N exposures v_i become one 8-bit single-band image (green, or L):

1. Fixed-pattern noise (section 3.2): v = s * e + o per pixel; :func:`calibrate_fpn`
   estimates ``s`` and ``o`` from a stack of images of a uniform surface at several
   exposure stops, into a ``.npz`` file.
2. Correct each exposure, ``e_i = (v_i - o) / s`` (eq. 2), and average them (eq. 3):
   random noise falls by 1/sqrt(N).
3. Remaining noise variance (eqs. 5-7, :func:`average_and_noise`): the variance of the
   mean of the brightness-adjusted exposures, smoothed by a Gaussian of sigma 10; with
   one exposure, Immerkaer's single-image estimate (1996), constant over the picture.
4. Tone mapping (section 3.4, eqs. 4, 8-10, :func:`tone_map`): histogram equalisation
   in a square window around each pixel whose gain is capped so that 3 sigma of the
   remaining noise stays within ``cap`` (10/255) after amplification.

Where the paper leaves the computation open (the variance's divisor, the bins):
docs/decisions/noise-aware-tone-map.md.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..color import bgr_to_lab_float, max_value
from ..deps import cv2 as _cv2
from ..io.files import atomic_path
from ..io.images import ImageError, read_photo

NOISE_SIGMA = 10.0  # the paper's Gaussian for brightness adjustment and noise smoothing


# --- fixed-pattern noise ----------------------------------------------------------------

def _as_float(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) * np.float32(1.0 / max_value(image.dtype))


def calibrate_fpn(stops, blur_sigma: float = 25.0, progress=None) -> dict:
    """Per-pixel scale and offset from ``stops``: a list of stacks (lists of image paths),
    one stack per exposure stop, of a uniform surface. At least 2 stops.

    Each stack is averaged (streamed), blurred to give the expected true exposure,
    and the per-pixel line m = s * e + o is fitted over the stops by least squares.
    """
    cv2 = _cv2()
    stops = [list(stack) for stack in stops if len(stack)]
    if len(stops) < 2:
        raise ValueError("FPN calibration needs images at 2 or more exposure stops")
    sums = None
    for k, stack in enumerate(stops):
        mean = None
        for path in stack:
            image = _as_float(read_photo(path).image)
            if mean is None:
                mean = np.zeros_like(image, dtype=np.float64)
            if image.shape != mean.shape:
                raise ImageError(f"{path}: size {image.shape} differs from the stack's {mean.shape}")
            mean += image
        m = (mean / len(stack)).astype(np.float32)
        e = cv2.GaussianBlur(m, (0, 0), blur_sigma, borderType=cv2.BORDER_REFLECT)
        e = e.reshape(m.shape)
        if sums is None:
            sums = {key: np.zeros(m.shape, np.float64) for key in ("e", "m", "ee", "em")}
        if m.shape != sums["e"].shape:
            raise ImageError(f"{stack[0]}: size {m.shape} differs from the first stop's")
        sums["e"] += e
        sums["m"] += m
        sums["ee"] += e.astype(np.float64) ** 2
        sums["em"] += e.astype(np.float64) * m
        if progress is not None:
            progress.update((k + 1) / len(stops), f"FPN: stop {k + 1}/{len(stops)}")
    count = len(stops)
    denominator = count * sums["ee"] - sums["e"] ** 2
    safe = denominator > 1e-12
    scale = np.where(safe, (count * sums["em"] - sums["e"] * sums["m"]) / np.where(safe, denominator, 1), 1.0)
    offset = (sums["m"] - scale * sums["e"]) / count
    return {"scale": scale.astype(np.float32), "offset": offset.astype(np.float32),
            "stops": count, "blur_sigma": blur_sigma}


def save_fpn(path, fpn: dict) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, scale=fpn["scale"], offset=fpn["offset"],
                                stops=fpn["stops"], blur_sigma=fpn["blur_sigma"])
    return path


def load_fpn(path) -> dict:
    try:
        with np.load(path) as data:
            return {key: data[key] for key in ("scale", "offset", "stops", "blur_sigma")}
    except (OSError, KeyError, ValueError) as error:
        raise ValueError(f"{path}: not an FPN calibration file ({error})") from None


def correct_fpn(image01: np.ndarray, fpn: dict | None, name="") -> np.ndarray:
    """Eq. (2): (v - o) / s, on an image in 0..1 of the calibration's shape."""
    if fpn is None:
        return image01
    scale, offset = fpn["scale"], fpn["offset"]
    if scale.shape != image01.shape:
        raise ImageError(f"{name}: size {image01.shape} differs from the FPN calibration's {scale.shape}")
    safe = np.where(np.abs(scale) > 0.05, scale, 1.0).astype(np.float32)  # dead pixels: no gain
    return (image01 - offset) / safe


# --- per viewpoint ----------------------------------------------------------------------

def group_exposures(files, mode: str, pattern: str):
    """[(exposure paths, relative output name)] from (path, root) pairs.

    ``subfolder``: the exposures of a viewpoint are the images of one sub-folder,
    and the output is named after it; a photo directly in the root is its own
    viewpoint. ``pattern``: group 1 of ``pattern`` matched on the file stem names
    the viewpoint (``view3_01.jpg``, ``view3_02.jpg`` -> ``view3``).
    """
    regex = re.compile(pattern)
    groups: dict = {}
    for path, root in files:
        relative = path.relative_to(root)
        if mode == "subfolder":
            key = relative.parent if relative.parent != Path(".") else relative.with_suffix("")
        else:
            match = regex.match(path.stem)
            name = match.group(1) if match and match.groups() and match.group(1) else path.stem
            key = relative.parent / name
        groups.setdefault(str(key), (key, []))[1].append(path)
    return [(sorted(paths), key) for key, paths in groups.values()]


def band_of(image01: np.ndarray, band: str) -> np.ndarray:
    """Green, or L / 100 of an image in 0..1 (BGR, BGRA or grey)."""
    if image01.ndim == 2:
        return image01
    if band == "green":
        return image01[:, :, 1]
    return bgr_to_lab_float(np.clip(image01[:, :, :3], 0, 1))[:, :, 0] / np.float32(100.0)


def _gauss(image, sigma=NOISE_SIGMA):
    return _cv2().GaussianBlur(image, (0, 0), sigma, borderType=_cv2().BORDER_REFLECT)


def immerkaer_sigma(band: np.ndarray) -> float:
    """Single-image noise sigma (Immerkaer 1996): sqrt(pi/2) / (6 (W-2)(H-2)) * sum |I * M|."""
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    response = _cv2().filter2D(band.astype(np.float32), -1, kernel)[1:-1, 1:-1]
    h, w = band.shape
    return float(np.sqrt(np.pi / 2) * np.abs(response).sum(dtype=np.float64) / (6.0 * (w - 2) * (h - 2)))


def average_and_noise(exposures, fpn=None, band="green", name=""):
    """(e_bar, noise variance map, first photo) for a list of exposures (paths or arrays in 0..1).

    The noise: each corrected exposure brightness-adjusted, v'_i = e_i * G(e_bar) / G(e_i),
    then n = sum (v'_i - e_bar)^2 / (N (N-1)), the unbiased variance of the mean (the
    paper's eq. 7 divides by N^2), smoothed by G (sigma ``NOISE_SIGMA``).
    Streams: pass 1 sums the corrected bands; pass 2 re-reads each exposure for the
    noise estimate, so memory does not grow with N (arrays are used as given).
    """
    def load(item):
        if isinstance(item, np.ndarray):
            return band_of(correct_fpn(item.astype(np.float32), fpn, name), band), None
        photo = read_photo(item)
        return band_of(correct_fpn(_as_float(photo.image), fpn, item), band), photo

    total, first = None, None
    for item in exposures:
        value, photo = load(item)
        if total is None:
            total, first = np.zeros(value.shape, np.float64), photo
        if value.shape != total.shape:
            raise ImageError(f"{item}: size {value.shape[::-1]} differs from the viewpoint's "
                             f"first exposure {total.shape[::-1]}")
        total += value
    count = len(exposures)
    mean = (total / count).astype(np.float32)
    if count == 1:
        return mean, np.full(mean.shape, immerkaer_sigma(mean) ** 2, np.float32), first
    smooth_mean = _gauss(mean)
    acc = np.zeros(mean.shape, np.float64)
    for item in exposures:
        value, _ = load(item)
        adjusted = value * (smooth_mean / np.maximum(_gauss(value), 1e-6))  # eq. (6)
        acc += (adjusted - mean) ** 2
    variance = (acc / (count * (count - 1))).astype(np.float32)  # eq. (7), unbiased
    return mean, _gauss(variance), first  # eq. (5)


# --- tone mapping -----------------------------------------------------------------------

def tone_map(band: np.ndarray, noise_variance: np.ndarray, window: int = 65, bins: int = 256,
             cap: float = 10.0 / 255.0, value_range=None, fill: bool = True) -> np.ndarray:
    """Noise-limited sliding-window histogram equalisation of a float band to float 0..1.

    ``noise_variance`` is in the band's units. ``value_range`` (lo, hi) defaults to
    the band's min and max. Gain is capped per pixel at cap / (3 sigma) in the
    normalised units (eq. 4); ``cap=inf`` gives plain sliding-window equalisation.
    ``fill=False`` leaves out the smoothed brightness in the range the cap leaves
    unused (the bare eqs. 8-10 mapping, for comparison).

    ``bins`` histogram bins over ``value_range`` stand for the paper's sorted samples: a
    bin of count h in a window of n pixels maps with gain h / (n * width), so capping the
    gain at t caps the count at n * t * width, a per-pixel clip limit without CLAHE's
    redistribution. Every bin's windowed count is one box filter over the picture: the
    loop runs over bins, never over pixels, holding one count plane at a time. The output
    range the cap leaves unused (1 - sum of capped counts / n) carries the
    Gaussian-smoothed brightness, so flat areas keep their brightness.
    """
    cv2 = _cv2()
    lo, hi = value_range if value_range is not None else (float(band.min()), float(band.max()))
    span = max(hi - lo, 1e-12)
    v = np.clip((band.astype(np.float32) - lo) / span, 0.0, 1.0)
    sigma = np.sqrt(np.maximum(noise_variance.astype(np.float32), 0)) / np.float32(span)
    window = int(window) | 1  # odd: centred on the pixel
    n = float(window * window)
    gain_cap = np.float32(cap) / (3.0 * np.maximum(sigma, 1e-9))  # eq. (4)
    count_cap = (gain_cap * np.float32(n / bins)).astype(np.float32)  # h / (n * width) <= t

    scaled = v * bins
    index = np.minimum(scaled.astype(np.int32), bins - 1)
    frac = (scaled - index).astype(np.float32)
    present = np.bincount(index.ravel(), minlength=bins) > 0
    below = np.zeros(v.shape, np.float32)  # capped counts of the bins below so far
    cdf = np.zeros(v.shape, np.float32)
    for k in np.flatnonzero(present):
        inside = index == k
        count = cv2.boxFilter(inside.view(np.uint8), cv2.CV_32F, (window, window), normalize=False,
                              borderType=cv2.BORDER_REFLECT)
        capped = np.minimum(count, count_cap, out=count)
        np.copyto(cdf, below + frac * capped, where=inside)
        below += capped
    mapped = cdf / np.float32(n)
    if fill:
        mapped += np.maximum(1.0 - below / np.float32(n), 0.0) * _gauss(v)
    return np.clip(mapped, 0.0, 1.0)


def enhance_viewpoint(inputs, options, fpn=None):
    """(8-bit single-band image, EXIF of the first exposure, notes) for one viewpoint."""
    mean, noise, first = average_and_noise(inputs, fpn, options.band, name=inputs[0])
    mapped = tone_map(mean, noise, options.window, options.bins, options.noise_cap)
    image = np.clip(np.rint(mapped * 255.0), 0, 255).astype(np.uint8)
    notes = [f"{len(inputs)} exposure(s) averaged, {options.band} band"]
    exif_block = None
    if first is not None:
        exif_block = first.exif
        notes.extend(first.notes)
    return image, exif_block, notes
