"""CPU multi-view stereo: a coarse-to-fine plane sweep on OpenCV/numpy, one photo at a time.

:func:`plane_sweep` makes a photo's depth map from its sources (grey float32 0-1, resampled by
the preset's scale), :func:`consistent` keeps the pixels its neighbours' maps confirm, and
:func:`normals_from_depth` gives camera-space normals facing the camera. Every step is a
whole-image OpenCV/numpy operation; no per-pixel Python.

Map pixel (col, row) is image coordinate (col/s, row/s) of the photo's K: COLMAP's MVS
convention (K scaled by the map/photo size ratio, not the pixel centre +0.5 of the sparse model;
exact sphere maps made with the +0.5 fuse 0.5% off the sphere), so fusion reads our maps as it
reads COLMAP's. Every view shares that half-pixel shift, so depths barely change.

Why a plane sweep: docs/decisions/dense-cpu-plane-sweep.md; the presets:
docs/decisions/dense-stereo-presets.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..deps import cv2 as _cv2


@dataclass(frozen=True)
class StereoParams:
    scale: float = 0.5          # map side / photo side
    neighbours: int = 5         # sources per photo
    min_planes: int = 48
    max_planes: int = 128
    plane_step_px: float = 1.0  # source motion between neighbouring planes
    window: int = 7             # NCC window side, map pixels
    fine_steps: int = 6         # finer levels: hypotheses each side of the coarser depth
    fine_step_px: float = 1.0   # their spacing, pixels of source motion at their level
    top_k: int = 2              # sources averaged per pixel (the best ones)
    max_cost: float = 0.5       # 1 - NCC
    min_texture: float = 0.004  # grey std in the window (0-1 images)
    depth_tol: float = 0.01     # geometric check: relative depth agreement
    # The geometric check (why: docs/decisions/dense-geometric-check.md):
    max_reproj_px: float = 2.0  # forward-backward reprojection, map pixels
    min_agree: int = 1          # neighbours that must agree (fusion still asks for two views)
    normal_window: int = 15     # plane-fit window of the normals, map pixels
    # A second sweep at the coarsest level, of planes parallel to the photo's ground plane
    # (the one its sparse points lie nearest), when that plane is tilted more than this from
    # the image plane; None: fronto-parallel planes only. Why: oblique photos see the seabed
    # slanted (docs/decisions/dense-cpu-plane-sweep.md).
    ground_sweep_min_tilt_deg: float | None = 0.0


# why: docs/decisions/dense-stereo-presets.md
PRESETS = {
    # quarter side: 1/16 of the pixels; a quick preview
    "low": StereoParams(scale=0.25, neighbours=6, min_planes=32, max_planes=64, window=5, top_k=2,
                        normal_window=11, max_reproj_px=1.0),
    # half side (as the paper's medium): 1/4 of the pixels; the default
    "medium": StereoParams(scale=0.5, neighbours=8, min_planes=48, max_planes=128, window=7, top_k=2,
                           fine_steps=16),
    # full side: every pixel, finer planes; about 4x the time of medium
    "high": StereoParams(scale=1.0, neighbours=8, min_planes=64, max_planes=256, window=9, top_k=2,
                         normal_window=21, plane_step_px=0.75, fine_steps=16),
}


def params_for(quality: str, **overrides) -> StereoParams:
    if quality not in PRESETS:
        raise ValueError(f"quality must be one of {', '.join(PRESETS)}, not {quality!r}")
    return replace(PRESETS[quality], **{k: v for k, v in overrides.items() if v is not None})


def map_size(width: int, height: int, scale: float) -> tuple[int, int]:
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def scaled_K(K, width, height, map_width, map_height) -> np.ndarray:
    """K of a map, scaled by the map/photo size ratio exactly as COLMAP's fusion does."""
    sx, sy = map_width / width, map_height / height
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, float)


def prepare_image(image, map_width: int, map_height: int) -> np.ndarray:
    """Grey float32 0-1 at map size, sampled so that map pixel j is photo coordinate
    j/s (see the module docstring), with a Gaussian pre-blur against aliasing."""
    cv2 = _cv2()
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    scale = 255.0 if img.dtype == np.uint8 else (65535.0 if img.dtype == np.uint16 else 1.0)
    img = img.astype(np.float32) / np.float32(scale)
    h, w = img.shape
    sx, sy = map_width / w, map_height / h
    if abs(sx - 1) < 1e-9 and abs(sy - 1) < 1e-9:
        return img
    if sx < 1 or sy < 1:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=0.5 / min(sx, 1.0) if sx < 1 else 0.01,
                               sigmaY=0.5 / min(sy, 1.0) if sy < 1 else 0.01)
    M = np.array([[1 / sx, 0, 0], [0, 1 / sy, 0]], np.float64)
    return cv2.warpAffine(img, M, (map_width, map_height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def relative_pose(R_ref, t_ref, R_src, t_src):
    """(R, t) with x_src = R x_ref + t, from two cam_from_world poses."""
    R = R_src @ R_ref.T
    return R, t_src - R @ t_ref


def span_px(K_ref, sources, depth_range) -> float:
    """How far (pixels at K_ref's size) the depth range moves the widest-baseline source."""
    near, far = depth_range
    baseline = max(np.linalg.norm(t) for _img, _K, _R, t in sources)
    return float(K_ref[0, 0] * baseline * (1.0 / near - 1.0 / far))


def pyramid_levels(shape, span: float, params: StereoParams) -> int:
    """Halvings below the map size: at least one, more until the coarsest level's span
    fits ``max_planes`` planes, while its shorter side keeps 40 pixels."""
    side = min(shape)
    if side < 80:
        return 0
    levels = 1
    while span / 2 ** levels > params.max_planes * params.plane_step_px and side / 2 ** (levels + 1) >= 40:
        levels += 1
    return levels


class _GroundPlanes:
    """Per-pixel inverse depths of the planes n.X = d (camera frame) for ``n_planes`` values
    of 1/d evenly spaced over [1/d_far, 1/d_near]: rho = (n . K^-1 x) / d. Made one at a time
    (a list of them would be n_planes images). Pixels whose ray runs along or away from the
    plane get ``fallback`` (the same at every plane: no minimum, so never kept)."""

    def __init__(self, K, shape, plane, n_planes, fallback):
        normal, d_near, d_far = plane
        self.facing = (_rays(K, *shape) @ np.asarray(normal, np.float32)).astype(np.float32)
        self.hits = self.facing > 1e-3
        self.inverse_d = np.linspace(1.0 / d_far, 1.0 / d_near, n_planes)
        self.fallback = np.float32(fallback)
        self.step = np.where(self.hits, self.facing * np.float32(self.inverse_d[1] - self.inverse_d[0]), 0)

    def __len__(self):
        return len(self.inverse_d)

    def __getitem__(self, i):
        return np.where(self.hits, self.facing * np.float32(self.inverse_d[i]), self.fallback).astype(np.float32)


def _tilt_deg(plane) -> float:
    return float(np.degrees(np.arccos(np.clip(abs(plane[0][2]), 0, 1))))


def plane_sweep(ref, K_ref, sources, depth_range, params: StereoParams, progress=None, ground_plane=None):
    """Depth and cost maps of ``ref`` (grey float32 at map size), coarse to fine.

    ``sources``: [(image, K, R, t)] at map size, with x_src = R x_ref + t.
    Returns (depth, cost), depth 0 where no confident value; float32.

    The coarsest level of an image pyramid (halved until the depth range spans at
    most ``max_planes`` pixels of source motion) sweeps fronto-parallel planes over
    the whole range, about ``plane_step_px`` apart, evenly spaced in inverse depth (and
    as many planes parallel to ``ground_plane``; each pixel keeps the family that matched
    better). Each finer level tries only ``2*fine_steps+1`` per-pixel hypotheses around
    the upsampled depth of the level below, ``fine_step_px`` of source motion apart (at
    least a quarter of the level below's spacing, so together they cover 1.5 of its steps
    either side): the finer windows follow the coarse surface, and the work does not grow
    with the depth range.

    Each hypothesis warps every source into the reference (``cv2.remap`` by the
    plane-induced homography ``K_s (R + t n^T rho) K_r^-1`` written per pixel) and scores
    it by zero-mean NCC over a square window (cost = 1 - NCC); a pixel's cost is the mean
    of its ``top_k`` best sources, so a point hidden in some sources still matches in the
    others. Winner-take-all with a running best (no cost volume), a parabola through the
    best hypothesis' neighbours for sub-step depth; a pixel is confident when its cost is
    below ``max_cost``, its window's grey std above ``min_texture`` and its best
    hypothesis not at either end of the searched range.
    Why: docs/decisions/dense-cpu-plane-sweep.md.
    """
    cv2 = _cv2()
    h, w = ref.shape
    near, far = depth_range
    lo, hi = 1.0 / far, 1.0 / near
    span = span_px(K_ref, sources, depth_range)
    levels = pyramid_levels((h, w), span, params)
    sizes = [(w, h)]
    for _ in range(levels):
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))

    def at(level):
        lw, lh = sizes[level]
        if level == 0:
            return ref, K_ref, sources
        S = np.diag([lw / w, lh / h, 1.0])
        return (prepare_image(ref, lw, lh), S @ K_ref,
                [(prepare_image(img, lw, lh), S @ K, R, t) for img, K, R, t in sources])

    n_planes = int(np.clip(np.ceil(span * sizes[-1][0] / w / params.plane_step_px),
                           params.min_planes, params.max_planes))
    n_hyps = 2 * params.fine_steps + 1
    work = [n_planes * sizes[-1][0] * sizes[-1][1]] + [n_hyps * sw * sh for sw, sh in reversed(sizes[:-1])]
    done = np.cumsum([0] + work) / sum(work)

    def sub(i):
        return None if progress is None else (lambda f: progress(done[i] + f * (done[i + 1] - done[i])))

    r, K, srcs = at(levels)
    inv = np.linspace(lo, hi, n_planes)
    spacing = float(inv[1] - inv[0]) if n_planes > 1 else hi - lo
    ground = ground_plane is not None and params.ground_sweep_min_tilt_deg is not None and \
        _tilt_deg(ground_plane) > params.ground_sweep_min_tilt_deg
    coarse = sub(0)
    if ground and coarse is not None:  # two sweeps share the coarsest level's progress
        first, second = (lambda f: coarse(f / 2)), (lambda f: coarse(0.5 + f / 2))
    else:
        first = second = coarse
    best, best_i, rho, ok = _sweep(r, K, srcs, [np.float32(x) for x in inv], params, first)
    far_bound = lo  # the smallest inverse depth a pixel may keep
    if ground:
        # Oblique photos see the seabed slanted: a fronto-parallel window's match degrades with the
        # slant, and the finer levels only search near the coarse depth. The ground plane's family
        # matches it as it lies; each pixel keeps the family whose best cost is lower.
        planes = _GroundPlanes(K, r.shape, ground_plane, n_planes, 0.5 * (lo + hi))
        g_best, g_i, g_rho, g_ok = _sweep(r, K, srcs, planes, params, second, refine_step=planes.step)
        take = g_ok & (~ok | (g_best < best))
        best, best_i, rho, ok = (np.where(take, g, f) for g, f in
                                 ((g_best, best), (g_i, best_i), (g_rho, rho), (g_ok, ok)))
        # The far seabed of an oblique photo lies beyond its sparse points' depths: each pixel may
        # keep a depth out to where its ray meets the ground plane's farthest sweep.
        facing = _rays(K_ref, h, w) @ np.asarray(ground_plane[0], np.float32)
        far_bound = np.where(facing > 1e-3, np.minimum(lo, 0.9 * facing / ground_plane[2]), lo).astype(np.float32)
    for i, level in enumerate(range(levels - 1, -1, -1), start=1):
        # Start everywhere: coarse holes filled from valid neighbours (normalised box),
        # pixels with nothing near at the middle of the range; a median against spikes.
        good = ((best < params.max_cost + 0.2) & (best_i >= 0)).astype(np.float32)
        num = cv2.boxFilter(rho * good, cv2.CV_32F, (9, 9), normalize=False)
        den = cv2.boxFilter(good, cv2.CV_32F, (9, 9), normalize=False)
        rho = np.where(good > 0, rho, np.where(den > 0, num / np.maximum(den, 1e-6), 0.5 * (lo + hi)))
        rho = cv2.medianBlur(rho.astype(np.float32), 5)
        r, K, srcs = at(level)
        centre = cv2.resize(rho, sizes[level], interpolation=cv2.INTER_LINEAR)
        per_px = (hi - lo) / max(span_px(K, srcs, depth_range), 1e-9)  # inverse depth per pixel of motion
        spacing = max(params.fine_step_px * per_px, 0.25 * spacing)
        k = params.fine_steps
        hyps = [centre + np.float32(j * spacing) for j in range(-k, k + 1)]
        best, best_i, rho, ok = _sweep(r, K, srcs, hyps, params, sub(i), refine_step=spacing)
    return _finish(best, best_i, rho, ok, ref, params, (far_bound, hi))


def _finish(best, best_i, rho, ok, ref, params, inv_range):
    cv2 = _cv2()
    win = (params.window, params.window)
    mu_r = cv2.boxFilter(ref, cv2.CV_32F, win, borderType=cv2.BORDER_REFLECT)
    var_r = cv2.boxFilter(ref * ref, cv2.CV_32F, win, borderType=cv2.BORDER_REFLECT) - mu_r * mu_r
    texture = np.sqrt(np.maximum(var_r, 0)) > params.min_texture
    ok = ok & texture & (best < params.max_cost) & (rho >= inv_range[0]) & (rho <= inv_range[1])
    depth = np.where(ok, 1.0 / np.where(ok, rho, 1.0), 0.0).astype(np.float32)
    return depth, np.where(ok, best, 2.0).astype(np.float32)


def _sweep(ref, K_ref, sources, hypotheses, params, progress=None, refine_step=None):
    """Winner-take-all over ``hypotheses`` (inverse depths: scalars for planes, or
    per-pixel arrays), with parabolic refinement.

    Returns (best cost, best index, refined inverse depth, ok) where ok says the
    best hypothesis has a neighbour hypothesis on both sides (so it is a real minimum,
    not the end of the searched range)."""
    cv2 = _cv2()
    h, w = ref.shape
    win = (params.window, params.window)

    def box(a):
        return cv2.boxFilter(a, cv2.CV_32F, win, borderType=cv2.BORDER_REFLECT)

    mu_r = box(ref)
    var_r = np.maximum(box(ref * ref) - mu_r * mu_r, 0)
    top_k = min(params.top_k, max(1, len(sources) - 1))  # with 2 sources: the better one
    rays = _rays(K_ref, h, w)
    prepared = []
    for img, K_src, R, t in sources:
        # Source pixel of depth 1/rho: (A x + rho e) / (A_3 x + rho e_3).
        A = (rays @ (K_src @ R).T.astype(np.float32))
        e = (K_src @ t).astype(np.float32)
        prepared.append((img, [np.ascontiguousarray(A[..., i]) for i in range(3)], e))

    best = np.full((h, w), np.inf, np.float32)
    best_i = np.full((h, w), -1, np.int32)
    c_prev = np.full((h, w), np.nan, np.float32)   # cost at best_i - 1
    c_next = np.full((h, w), np.nan, np.float32)   # cost at best_i + 1
    last = np.full((h, w), np.nan, np.float32)     # cost at the previous hypothesis
    n = len(hypotheses)
    for p, rho in enumerate(hypotheses):
        lows = [np.full((h, w), 2.0, np.float32) for _ in range(top_k)]
        for img, (ax, ay, az), e in prepared:
            denom = 1.0 / (az + rho * e[2])
            mx = (ax + rho * e[0]) * denom
            my = (ay + rho * e[1]) * denom
            # Border -1 (images are 0-1): a negative sample means "outside the source".
            warped = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            outside = (warped < 0) | (denom <= 0)
            mu_s = box(warped)
            var_s = box(warped * warped) - mu_s * mu_s
            cov = box(warped * ref) - mu_r * mu_s
            cost = 1.0 - cov / np.sqrt(np.maximum(var_r * var_s, 1e-12))
            # A source that cannot see the pixel (outside its image) counts as a just-acceptable
            # match, not a failure: a pixel only one source sees then keeps that source's match
            # instead of averaging in a worst case (why: docs/decisions/dense-cpu-plane-sweep.md).
            np.putmask(cost, outside, np.float32(params.max_cost))
            for j in range(top_k):  # insert into the running k smallest
                lo = np.minimum(lows[j], cost)
                cost = np.maximum(lows[j], cost)
                lows[j] = lo
        c = lows[0] if top_k == 1 else sum(lows) / np.float32(top_k)
        just = best_i == p - 1
        c_next[just] = c[just]
        better = c < best
        best[better] = c[better]
        best_i[better] = p
        c_prev[better] = last[better]
        last = c
        if progress is not None and p % 8 == 7:
            progress((p + 1) / n)

    # Sub-step refinement: vertex of the parabola through (p-1, p, p+1).
    denom = c_prev - 2 * best + c_next
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(denom > 1e-6, 0.5 * (c_prev - c_next) / denom, 0.0)
    offset = np.clip(np.nan_to_num(offset), -0.5, 0.5).astype(np.float32)
    if refine_step is None:  # planes: scalar hypotheses, evenly spaced
        inv = np.array(hypotheses, np.float32)
        rho = inv[np.clip(best_i, 0, n - 1)] + offset * (inv[1] - inv[0] if n > 1 else 0)
    else:
        stack = hypotheses[0] + np.asarray(refine_step, np.float32) * (np.clip(best_i, 0, n - 1) + offset)
        rho = stack.astype(np.float32)
    ok = (best_i > 0) & (best_i < n - 1) & np.isfinite(c_prev) & np.isfinite(c_next) & (rho > 0)
    return best, best_i, rho.astype(np.float32), ok


def _rays(K, h, w) -> np.ndarray:
    """(H, W, 3) float32 K^-1 (u, v, 1) of every map pixel: the ray at depth 1."""
    u, v = _pixel_grid(h, w)
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T.astype(np.float32)


def _pixel_grid(h, w):
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return u, v


def backproject(depth, K):
    """Camera-space points (H, W, 3) of a depth map (map pixel (col, row) = K coordinate)."""
    h, w = depth.shape
    u, v = _pixel_grid(h, w)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], -1).astype(np.float32)


def consistent(depth, K, others, params: StereoParams) -> np.ndarray:
    """Mask of pixels of ``depth`` confirmed by at least ``params.min_agree`` of
    ``others`` = [(depth_j, K_j, R, t)] (x_j = R x + t, maps at map size)."""
    cv2 = _cv2()
    h, w = depth.shape
    valid = depth > 0
    X = backproject(depth, K).reshape(-1, 3)
    u0, v0 = _pixel_grid(h, w)
    agree = np.zeros((h, w), np.int32)
    for d_j, K_j, R, t in others:
        Xj = X @ R.T.astype(np.float32) + t.astype(np.float32)
        z = Xj[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uj = (K_j[0, 0] * Xj[:, 0] / z + K_j[0, 2]).astype(np.float32).reshape(h, w)
            vj = (K_j[1, 1] * Xj[:, 1] / z + K_j[1, 2]).astype(np.float32).reshape(h, w)
        uj = np.nan_to_num(uj, nan=-1e6, posinf=-1e6, neginf=-1e6)
        vj = np.nan_to_num(vj, nan=-1e6, posinf=-1e6, neginf=-1e6)
        dj = cv2.remap(d_j, uj, vj, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        z = z.reshape(h, w)
        ok = (dj > 0) & (z > 0) & (np.abs(z - dj) <= params.depth_tol * dj)
        # Forward-backward: the source's own point at that pixel, back in this view.
        Yj = np.stack([(uj - K_j[0, 2]) / K_j[0, 0] * dj, (vj - K_j[1, 2]) / K_j[1, 1] * dj, dj], -1)
        Y = (Yj.reshape(-1, 3) - t.astype(np.float32)) @ R.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            ub = (K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2]).reshape(h, w)
            vb = (K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]).reshape(h, w)
            ok &= (ub - u0) ** 2 + (vb - v0) ** 2 <= params.max_reproj_px ** 2
        agree += ok
    return valid & (agree >= min(params.min_agree, len(others)))


def normals_from_depth(depth, K, window: int = 9, min_fraction: float = 0.5) -> np.ndarray:
    """Camera-space unit normals (H, W, 3) facing the camera; zero where unknown.

    For a plane, inverse depth is exactly linear in the pixel coordinates: with
    n.X = h, 1/z = m.(u, v, 1) where m = K^-T n / h. So a weighted least-squares fit
    of rho = a du + b dv + c over a ``window`` around each pixel (valid pixels only,
    sums by separable filters) gives m, and n = -K^T m (negated to face the camera).
    It matters: COLMAP's fusion drops pixels whose normals differ by more than 10
    degrees. Why a plane fit, and the window: docs/decisions/dense-normals-plane-fit.md.
    A normal needs the pixel valid and ``min_fraction`` of its window valid.
    """
    cv2 = _cv2()
    h, w = depth.shape
    valid = depth > 0
    wgt = valid.astype(np.float32)
    rho = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0).astype(np.float32) * wgt
    r = window // 2
    k = np.arange(-r, r + 1, dtype=np.float32)
    one = np.ones_like(k)

    def sums(img, kx, ky):  # sum over the window of img * kx(du) * ky(dv)
        return cv2.sepFilter2D(img, cv2.CV_32F, kx, ky, borderType=cv2.BORDER_CONSTANT)

    S, Su, Sv = sums(wgt, one, one), sums(wgt, k, one), sums(wgt, one, k)
    Suu, Svv, Suv = sums(wgt, k * k, one), sums(wgt, one, k * k), sums(wgt, k, k)
    Sr, Sur, Svr = sums(rho, one, one), sums(rho, k, one), sums(rho, one, k)
    ok = valid & (S >= min_fraction * window * window)
    # Solve the symmetric 3x3 normal equations per pixel by the adjugate (float64,
    # elementwise: 10x faster than np.linalg.solve on a stack of matrices).
    a11, a12, a13, a22, a23, a33 = (x.astype(np.float64) for x in (Suu, Suv, Su, Svv, Sv, S))
    b1, b2, b3 = (x.astype(np.float64) for x in (Sur, Svr, Sr))
    c11, c12, c13 = a22 * a33 - a23 * a23, a13 * a23 - a12 * a33, a12 * a23 - a13 * a22
    c22, c23, c33 = a11 * a33 - a13 * a13, a12 * a13 - a11 * a23, a11 * a22 - a12 * a12
    det = a11 * c11 + a12 * c12 + a13 * c13
    ok &= det > 1e-6 * np.maximum(a11 * a22 * a33, 1e-30)
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    a_ = (c11 * b1 + c12 * b2 + c13 * b3) * inv_det
    b_ = (c12 * b1 + c22 * b2 + c23 * b3) * inv_det
    c_ = (c13 * b1 + c23 * b2 + c33 * b3) * inv_det
    u, v = _pixel_grid(h, w)
    m0, m1 = a_.astype(np.float32), b_.astype(np.float32)
    m2 = (c_ - a_ * u - b_ * v).astype(np.float32)    # rho = m . (u, v, 1)
    K = np.asarray(K, np.float32)                       # PINHOLE: no skew
    nx, ny = -K[0, 0] * m0, -K[1, 1] * m1               # n = -(K^T m)
    nz = -(K[0, 2] * m0 + K[1, 2] * m1 + m2)
    with np.errstate(divide="ignore"):
        inv_norm = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    ok &= np.isfinite(inv_norm)
    scale = np.where(ok, inv_norm, 0).astype(np.float32)
    return _cv2().merge([nx * scale, ny * scale, nz * scale])
