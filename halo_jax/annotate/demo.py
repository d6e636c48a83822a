"""A small synthetic episode to try the annotation tool (and to test it) without a bag.

Frames show a tiled ground plane seen through the episode's camera preset, with a few posts,
while the robot drives a gentle S-curve; odometry matches the drive.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["synthetic_episode"]


def _render(camera, pose, posts, path_xy) -> np.ndarray:
    """(H,W,3) uint8 RGB: sky, a checkered ground (0.5 m tiles) and vertical posts, from `pose`."""
    from halo_jax.geometry import _ground_to_camera, _intrinsics  # same camera model as the overlay

    h, w = camera.height, camera.width
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    hom = _intrinsics(camera) @ _ground_to_camera(camera)
    g = pix @ np.linalg.inv(hom).T
    denom = g[..., 2]
    ground = denom > 1e-9
    # Pixel rays that hit the ground in front of the camera: sign test on the camera depth.
    xy = g[..., :2] / np.where(ground, denom, 1.0)[..., None]
    depth = (np.concatenate([xy, np.ones_like(xy[..., :1])], -1) @ _ground_to_camera(camera).T)[..., 2]
    ground &= depth > 0
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    wx = x0 + c * xy[..., 0] - s * xy[..., 1]
    wy = y0 + s * xy[..., 0] + c * xy[..., 1]
    tile = (np.floor(wx / 0.5) + np.floor(wy / 0.5)) % 2
    dist = np.hypot(xy[..., 0], xy[..., 1])
    fade = np.clip(1.0 - dist / 25.0, 0.25, 1.0)[..., None]
    ground_rgb = np.where(tile[..., None] > 0, [120, 128, 118], [88, 96, 90]) * fade
    # A paved path along the drive: the path's centre line is the driven (x, y), x increasing.
    path = np.abs(wy - np.interp(wx, path_xy[:, 0], path_xy[:, 1])) < 0.9
    ground_rgb = np.where(path[..., None], [150, 140, 120] * fade, ground_rgb)
    sky_t = (vv / h)[..., None]
    sky = (1 - sky_t) * np.array([110, 150, 205]) + sky_t * np.array([190, 205, 225])
    img = np.where(ground[..., None], ground_rgb, sky)
    # Posts: project their base and top and fill a column.
    for px, py in posts:
        rx = c * (px - x0) + s * (py - y0)
        ry = -s * (px - x0) + c * (py - y0)
        if rx < 0.5:
            continue
        base = hom @ np.array([rx, ry, 1.0])
        if base[2] <= 0:
            continue
        u, v = base[0] / base[2], base[1] / base[2]
        half = max(1, int(0.15 * camera.fx / rx))
        top = v - 1.5 * camera.fy / rx
        if -half <= u < w + half:
            u0, u1 = max(0, int(u - half)), min(w, int(u + half))
            v0, v1 = max(0, int(top)), min(h, int(v))
            img[v0:v1, u0:u1] = [200, 90, 60]
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_episode(path, *, num_frames: int = 40, image_hw=(360, 640), camera: str = "jackal",
                      dt: float = 0.2, overwrite: bool = False) -> Path:
    """Write a synthetic episode (frames, odometry, meta["camera"]) to `path` and return it.

    Args:
      num_frames: T.
      image_hw: (H, W) of the frames (the camera preset is resized to it).
      camera: camera preset name stored in meta.json ('jackal' or 'spot').
      dt: time between frames (s).
    """
    from halo_jax.data.episode import write_episode
    from halo_jax.geometry import CameraConfig

    cam = CameraConfig.preset(camera).resized(int(image_hw[1]), int(image_hw[0]))
    # Drive on past the last frame so the path ahead of every frame is drawn.
    n_drive = num_frames + int(math.ceil(30.0 / dt))
    t = np.arange(n_drive) * dt
    v = 0.9 + 0.3 * np.sin(t / 3.0)
    omega = 0.25 * np.sin(t / 2.5)
    pose = np.zeros((n_drive, 3))
    for i in range(1, n_drive):
        x, y, th = pose[i - 1]
        pose[i] = (x + v[i - 1] * math.cos(th) * dt, y + v[i - 1] * math.sin(th) * dt, th + omega[i - 1] * dt)
    path_xy = np.concatenate([[[-50.0, 0.0]], pose[:, :2], [[pose[-1, 0] + 50.0, pose[-1, 1]]]])
    t, v, omega, pose = t[:num_frames], v[:num_frames], omega[:num_frames], pose[:num_frames]
    rng = np.random.default_rng(0)
    posts = [(float(x), float(rng.choice([-1, 1]) * rng.uniform(1.5, 3.5))) for x in np.arange(4, 60, 5.0)]
    images = [_render(cam, pose[i], posts, path_xy) for i in range(num_frames)]
    return write_episode(path, stamps=1000.0 + t, pose=pose, v=v, omega=omega, images=images,
                         meta={"camera": camera, "robot": camera, "source": "halo_jax.annotate.demo"},
                         overwrite=overwrite)
