"""No-reference underwater image quality: UCIQE and UIQM, with their scales written down.

Published implementations of both disagree by 50-100x in scale and sometimes in ranking, so
only compare numbers from this module, at one resolution. Inputs are 8-bit BGR. UCIQE is
Yang & Sowmya 2015 (IEEE TIP 24(12)), UIQM Panetta, Gao & Agaian 2016 (IEEE J. Oceanic Eng.
41(3)); each function's docstring gives its definition.
"""

from __future__ import annotations

import numpy as np

from ..deps import cv2 as _cv2

UCIQE_C = (0.4680, 0.2745, 0.2576)
UIQM_C = (0.0282, 0.2953, 3.5753)
BLOCK = 8


def uciqe(bgr: np.ndarray) -> float:
    """UCIQE = c1 sigma_c + c2 con_l + c3 mu_s with (c1, c2, c3) = ``UCIQE_C`` = (0.4680,
    0.2745, 0.2576): roughly 0..1; grey world lowers it (it rewards colourfulness)."""
    return float(np.dot(UCIQE_C, uciqe_terms(bgr)))


def uciqe_terms(bgr: np.ndarray) -> tuple[float, float, float]:
    """(sigma_c, con_l, mu_s), in CIELab (D65, OpenCV's float conversion):

    - sigma_c: standard deviation of chroma C = sqrt(a^2 + b^2), divided by 100;
    - con_l: contrast of luminance, mean L of the brightest 1% minus mean L of the
      darkest 1% of pixels, divided by 100 (so 0..1);
    - mu_s: mean saturation C / sqrt(C^2 + L^2) (0..1; 0 for black).
    """
    cv2 = _cv2()
    lab = cv2.cvtColor(_bgr8(bgr).astype(np.float32) / np.float32(255.0), cv2.COLOR_BGR2LAB)
    l, a, b = lab[:, :, 0].ravel(), lab[:, :, 1].ravel(), lab[:, :, 2].ravel()
    chroma = np.hypot(a, b)
    sigma_c = float(chroma.std(dtype=np.float64)) / 100.0
    ordered = np.sort(l)
    k = max(1, ordered.size // 100)
    con_l = float(ordered[-k:].mean(dtype=np.float64) - ordered[:k].mean(dtype=np.float64)) / 100.0
    norm = np.hypot(chroma, l)
    saturation = np.divide(chroma, norm, out=np.zeros_like(chroma), where=norm > 0)
    return sigma_c, con_l, float(saturation.mean(dtype=np.float64))


def _bgr8(image: np.ndarray) -> np.ndarray:
    cv2 = _cv2()
    if image.dtype != np.uint8:
        top = float(np.iinfo(image.dtype).max) if image.dtype.kind in "ui" else 1.0
        image = np.clip(np.rint(image.astype(np.float32) * (255.0 / top)), 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image[:, :, :3]


def _trimmed(values: np.ndarray, alpha: float = 0.1) -> tuple[float, float]:
    ordered = np.sort(values.ravel())
    cut = int(np.floor(alpha * ordered.size))
    kept = ordered[cut:ordered.size - cut] if ordered.size - 2 * cut > 0 else ordered
    mu = float(kept.mean(dtype=np.float64))
    return mu, float(np.mean((values.astype(np.float64) - mu) ** 2))


def uicm(bgr: np.ndarray) -> float:
    """Colourfulness on R, G, B in 0..255: RG = R - G, YB = (R + G) / 2 - B; mu and sigma^2
    the alpha-trimmed mean (10% cut at each end) and the variance about it;
    UICM = -0.0268 sqrt(mu_RG^2 + mu_YB^2) + 0.1586 sqrt(sigma_RG^2 + sigma_YB^2)."""
    b, g, r = (c.astype(np.float32) for c in np.moveaxis(_bgr8(bgr), 2, 0))
    mu_rg, var_rg = _trimmed(r - g)
    mu_yb, var_yb = _trimmed((r + g) / 2 - b)
    return -0.0268 * np.hypot(mu_rg, mu_yb) + 0.1586 * np.sqrt(var_rg + var_yb)


def _blocks(channel: np.ndarray):
    """(max, min) per whole 8x8 block (the ragged edge is left out)."""
    h, w = (channel.shape[0] // BLOCK) * BLOCK, (channel.shape[1] // BLOCK) * BLOCK
    tiles = channel[:h, :w].reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK)
    return tiles.max(axis=(1, 3)).astype(np.float64), tiles.min(axis=(1, 3)).astype(np.float64)


def eme(channel: np.ndarray) -> float:
    """EME = 2 / (k1 k2) sum over 8x8-pixel blocks of ln(max / min), blocks with a zero
    max or min counting 0."""
    high, low = _blocks(channel)
    valid = (high > 0) & (low > 0)
    ratio = np.log(np.where(valid, high, 1.0) / np.where(valid, low, 1.0))
    return float(2.0 / high.size * ratio.sum())


def uism(bgr: np.ndarray) -> float:
    """Sharpness: the sum over R, G, B with weights 0.299, 0.587, 0.114 of the EME of the
    channel's edge map (Sobel magnitude times the channel)."""
    cv2 = _cv2()
    total = 0.0
    for channel, weight in zip(cv2.split(_bgr8(bgr).astype(np.float32)), (0.114, 0.587, 0.299)):
        edges = np.hypot(cv2.Sobel(channel, cv2.CV_32F, 1, 0), cv2.Sobel(channel, cv2.CV_32F, 0, 1))
        total += weight * eme(edges * channel)
    return total


def uiconm(bgr: np.ndarray) -> float:
    """Contrast: -1 / (k1 k2) sum over 8x8 blocks of the grey intensity of r ln r,
    r = (max - min) / (max + min) (plain arithmetic, not the PLIP operators; 0 for flat or
    empty blocks)."""
    cv2 = _cv2()
    grey = cv2.cvtColor(_bgr8(bgr), cv2.COLOR_BGR2GRAY).astype(np.float32)
    high, low = _blocks(grey)
    spread, total = high - low, high + low
    valid = (spread > 0) & (total > 0)
    r = np.where(valid, spread, 1.0) / np.where(valid, total, 1.0)
    return float(-(np.where(valid, r * np.log(r), 0.0)).sum() / high.size)


def uiqm(bgr: np.ndarray) -> float:
    """UIQM = c1 UICM + c2 UISM + c3 UIConM with (c1, c2, c3) = ``UIQM_C`` = (0.0282, 0.2953,
    3.5753)."""
    return float(np.dot(UIQM_C, (uicm(bgr), uism(bgr), uiconm(bgr))))
