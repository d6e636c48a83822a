"""Candidate trajectories drawn on camera images (host-side, OpenCV + NumPy).

Used by the grid demo and the benchmark's reward heat-maps: each candidate's 3-s arc is
projected by `halo_jax.geometry.project_trajectories` and drawn as a polyline coloured by a score.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import CameraConfig, ground_homography, project_trajectories
from halo_jax.io import atomic_write_bytes

# Points closer to the camera than this along its axis are not drawn (m; ours: they project far
# outside the image or behind it).
MIN_DEPTH_M = 1e-6


def pixel_paths(actions, camera: CameraConfig, *, horizon_s: float = 3.0, dt: float = 0.1):
    """Host pixel paths of the arcs of `actions` (A, 2): uv (A, T+1, 2) float64 and valid
    (A, T+1) bool (the point lies in front of the camera)."""
    uv, depth = project_trajectories(jnp.asarray(actions, jnp.float32), camera, horizon_s=horizon_s, dt=dt)
    return np.asarray(uv, np.float64), np.asarray(depth) > MIN_DEPTH_M


def save_png(path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG atomically."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"{path}: OpenCV could not encode the PNG")
    atomic_write_bytes(path, buf.tobytes())


def score_colors(scores, cmap: str = "RdYlGn") -> np.ndarray:
    """(A,) scores -> (A, 3) uint8 RGB colours, min red ... max green."""
    import matplotlib

    s = np.asarray(scores, np.float64)
    span = s.max() - s.min()
    t = (s - s.min()) / span if span > 0 else np.full_like(s, 0.5)
    rgba = matplotlib.colormaps[cmap](t)
    return (rgba[:, :3] * 255).astype(np.uint8)


def draw_trajectories(image, actions, camera: CameraConfig, scores=None, *, highlight: int | None = None,
                      horizon_s: float = 3.0, thickness: int = 2) -> np.ndarray:
    """Draw the projected arcs of `actions` on a copy of `image` (H, W, 3) uint8 RGB.

    `camera` must describe `image` (use `CameraConfig.resized` for a scaled frame). Lines are
    coloured by `scores` (worst first, so the best lie on top); `highlight` is drawn white and thick.
    """
    out = np.ascontiguousarray(np.asarray(image, np.uint8).copy())
    uv, valid = pixel_paths(actions, camera, horizon_s=horizon_s)
    n = uv.shape[0]
    scores = np.zeros(n) if scores is None else np.asarray(scores, np.float64)
    colors = score_colors(scores)
    order = np.argsort(scores, kind="stable")
    limit = 4 * max(camera.width, camera.height)
    for i in order:
        pts = uv[i][valid[i]]
        pts = pts[(np.abs(pts) < limit).all(-1)]
        if len(pts) < 2:
            continue
        poly = np.round(pts * 4).astype(np.int32).reshape(-1, 1, 2)
        color = tuple(int(c) for c in colors[i])
        cv2.polylines(out, [poly], False, color, thickness, cv2.LINE_AA, shift=2)
    if highlight is not None:
        pts = uv[highlight][valid[highlight]]
        if len(pts) >= 2:
            poly = np.round(pts * 4).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [poly], False, (255, 255, 255), thickness + 2, cv2.LINE_AA, shift=2)
    return out


def ground_checkerboard(camera: CameraConfig, *, square_m: float = 1.0) -> np.ndarray:
    """A synthetic camera frame: a checkerboard ground plane and a sky, seen through `camera`.

    Used where no recorded frame exists (the grid demo); every ground pixel is inverse-projected
    through the homography, so trajectories drawn on it line up exactly.
    """
    H = np.asarray(ground_homography(camera), np.float64)
    uu, vv = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    pix = np.stack([uu, vv, np.ones_like(uu)], -1)
    g = pix @ np.linalg.inv(H).T
    ground = np.abs(g[..., 2]) > 1e-12
    xy = g[..., :2] / np.where(ground, g[..., 2], 1.0)[..., None]
    # In front of the camera: the camera-frame depth of the ground point is positive.
    s, c = np.sin(camera.pitch_rad), np.cos(camera.pitch_rad)
    depth = c * (xy[..., 0] - camera.x_m) + camera.height_m * s
    ground &= depth > 0
    cells = (np.floor(xy[..., 0] / square_m) + np.floor(xy[..., 1] / square_m)).astype(np.int64) % 2
    fade = np.clip(1.0 - depth / 40.0, 0.2, 1.0)[..., None]
    light, dark = np.array([170, 170, 160]), np.array([95, 105, 95])
    ground_rgb = np.where(cells[..., None] == 0, light, dark) * fade + (1 - fade) * np.array([150, 160, 170])
    sky = np.array([160, 190, 230]) * (0.8 + 0.2 * vv[..., None] / camera.height)
    return np.where(ground[..., None], ground_rgb, sky).clip(0, 255).astype(np.uint8)
