"""An analytic scene with exact depth: a textured ball resting on a textured ground plane,
rendered from a ring of cameras into a dense workspace (tests.synthetic.dense_workspace)."""

from __future__ import annotations

import numpy as np

from .dense_workspace import VISIBLE, look_at, pixel_rays, write_workspace

# Scene: textured ground plane z = 0 and a textured ball resting on it.
BALL_C = np.array([0.0, 0.0, 0.6])
BALL_R = 0.6
W, H = 640, 480
F = 560.0


def scene_hit(origin, rays):
    """(distance along the rays, hit-the-ball mask) of the first hit; inf where none."""
    o = origin - BALL_C
    a = np.einsum("...i,...i", rays, rays)
    b = 2 * rays @ o
    c = o @ o - BALL_R ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        s_ball = (-b - np.sqrt(disc)) / (2 * a)
    s_ball = np.where((disc >= 0) & (s_ball > 0), s_ball, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_plane = -origin[2] / rays[..., 2]
    s_plane = np.where(np.isfinite(s_plane) & (s_plane > 0), s_plane, np.inf)
    ball = s_ball < s_plane
    return np.where(ball, s_ball, s_plane), ball


_RNG = np.random.default_rng(5)
_FREQ = _RNG.normal(size=(24, 3))
_FREQ *= (_RNG.uniform(8, 40, 24) / np.linalg.norm(_FREQ, axis=1))[:, None]
_PHASE = _RNG.uniform(0, 2 * np.pi, 24)


def texture(X):
    """A solid texture (sum of random 3D sinusoids), 0-1: the same on ball and ground."""
    s = np.sin(X @ _FREQ.T + _PHASE).sum(-1) / np.sqrt(len(_PHASE) / 2)
    return np.clip(0.5 + 0.18 * s, 0, 1)


def render(K, R, t, width, height):
    """(image u8, depth, ball mask) with depth the camera z of the first hit."""
    center = -R.T @ t
    rays = pixel_rays(K, R, width, height)
    s, ball = scene_hit(center, rays)
    hit = np.isfinite(s)
    X = center + np.where(hit, s, 0.0)[..., None] * rays
    img = np.where(hit, texture(X), 0.0)
    return (img * 255 + 0.5).astype(np.uint8), np.where(np.isfinite(s), s, 0.0), ball


def scene_visible(points, center):
    rays = points - center
    s, _ball = scene_hit(center, rays)
    return s > 1 - 1e-6


def make_scene(dense, count=6, poses=None):
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    if poses is None:
        angles = np.radians(np.linspace(-50, 50, count))
        poses = [look_at((3.2 * np.cos(a), 3.2 * np.sin(a), 2.0), (0, 0, 0.4)) for a in angles]
    images = [render(K, R, t, W, H)[0] for R, t in poses]
    rng = np.random.default_rng(3)
    ball = rng.normal(size=(600, 3))
    ball = BALL_C + BALL_R * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    ground = np.c_[rng.uniform(-2, 2, (600, 2)), np.zeros(600)]
    VISIBLE["fn"] = scene_visible
    try:
        names = write_workspace(dense, K, (W, H), poses, images, np.r_[ball, ground])
    finally:
        VISIBLE["fn"] = None
    return K, poses, names
