"""A dense COLMAP workspace with exact cameras, as pycolmap.undistort_images writes it: the
writer and the camera maths that the analytic scenes (a sphere, tests.synthetic.ball_scene) share."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from uw_addon import deps

pycolmap = deps.pycolmap()


def look_at(center, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target`` (COLMAP axes:
    x right, y down, z forward)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def pixel_rays(K, R, width, height):
    """World ray directions (scaled so that camera z = 1) through every pixel of a map.

    COLMAP's MVS (patch match and fusion.cc: ``inv_P * (col*d, row*d, d, 1)``) puts map
    pixel (col, row) at image coordinate (col, row) of K, not at the pixel centre
    (col+0.5, row+0.5) the sparse model uses; exact maps follow the MVS convention
    (with +0.5, fusion of exact sphere maps lands 0.5% off the sphere)."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return cam @ R  # rows: R^T d


def write_workspace(dense, K, size, poses, images, points=None):
    """A dense workspace as pycolmap.undistort_images writes it: PINHOLE camera, images
    with their poses, and (for fusion's overlap graph) 3D points with tracks."""
    dense = Path(dense)
    width, height = size
    (dense / "images").mkdir(parents=True, exist_ok=True)
    (dense / "sparse").mkdir(parents=True, exist_ok=True)
    (dense / "stereo" / "depth_maps").mkdir(parents=True, exist_ok=True)
    (dense / "stereo" / "normal_maps").mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                             params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1)
    rec.add_camera_with_trivial_rig(camera)
    names = []
    observations = []  # per image: (point index, xy)
    for i, ((R, t), img) in enumerate(zip(poses, images), start=1):
        name = f"view_{i:02d}.png"
        names.append(name)
        assert cv2.imwrite(str(dense / "images" / name), img)
        obs = []
        if points is not None:
            p = points @ R.T + t
            uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            inside = (p[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 1] > 0) & (uv[:, 0] < width) & (uv[:, 1] < height)
            visible = inside & _visible(points, -R.T @ t)
            obs = [(j, uv[j]) for j in np.flatnonzero(visible)]
        observations.append(obs)
        keypoints = np.array([xy for _j, xy in obs], float).reshape(-1, 2)
        image = pycolmap.Image(name=name, keypoints=keypoints, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    if points is not None:
        tracks = {}
        for i, obs in enumerate(observations, start=1):
            for k, (j, _xy) in enumerate(obs):
                tracks.setdefault(j, []).append((i, k))
        for j, elements in tracks.items():
            if len(elements) >= 2:
                track = pycolmap.Track()
                for image_id, k in elements:
                    track.add_element(image_id, k)
                rec.add_point3D(points[j], track)
    rec.write_binary(str(dense / "sparse"))
    return names


VISIBLE = {"fn": None}


def _visible(points, center):
    fn = VISIBLE["fn"]
    return np.ones(len(points), bool) if fn is None else fn(points, center)
