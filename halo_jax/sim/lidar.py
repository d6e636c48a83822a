"""2-D LiDAR: a planar scan of a `World` at the sensor's height; glass is invisible to it.

Beams are horizontal rays from the sensor (robot origin + `x_m` forward, at `height_m`); a beam
returns the nearest valid, non-glass box, cylinder or pedestrian whose height reaches the scan
plane (low curbs below the plane are not seen, as on a real robot). Ranges follow the episode
format: metres, `inf` where nothing is hit within `range_max_m`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.sim.render import _box_hits, _circle_hits

__all__ = ["LidarConfig", "scan_angles", "lidar_scan"]


@dataclasses.dataclass(frozen=True)
class LidarConfig:
    """LiDAR settings.

    Attributes:
      beams: number of beams over the full circle (default 360: ours, one beam per degree).
      height_m: scan-plane height above the ground (m; default 0.35: ours, about a Jackal's
        top-mounted Velodyne's lowest useful ring).
      x_m: sensor offset ahead of the robot origin (m; default 0.0: ours).
      range_min_m: returns nearer than this are dropped (m; default 0.1: ours).
      range_max_m: returns beyond this read `inf` (m; default 30.0: ours).
      noise_std_m: Gaussian range noise (m; default 0.0: ours, exact by default).
    """

    beams: int = 360
    height_m: float = 0.35
    x_m: float = 0.0
    range_min_m: float = 0.1
    range_max_m: float = 30.0
    noise_std_m: float = 0.0


def scan_angles(config: LidarConfig = LidarConfig()) -> np.ndarray:
    """(B,) float32 beam angles (rad, robot frame, 0 = forward, > 0 = left), from -pi upwards."""
    return (-math.pi + np.arange(config.beams) * (2 * math.pi / config.beams)).astype(np.float32)


def lidar_scan(world, pose, config: LidarConfig = LidarConfig(), key=None):
    """Ranges of one scan.

    Args:
      world: a `World` (pedestrians where they are now).
      pose: (3,) robot pose (x, y, yaw).
      config: sensor settings (static).
      key: optional PRNG key for range noise.
    Returns:
      (B,) float32 ranges (m), inf for no return.
    """
    yaw = pose[2]
    ang = jnp.asarray(scan_angles(config)) + yaw
    d = jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)
    o = pose[:2] + config.x_m * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    zc = jnp.float32(config.height_m)
    tb = _box_hits(o, zc, d, world.box_center, world.box_half, world.box_yaw, world.box_height)
    tb = jnp.where((world.box_valid & ~world.box_glass)[:, None], tb, jnp.inf)
    centers = jnp.concatenate([world.cyl_center, world.ped_pos])
    radii = jnp.concatenate([world.cyl_radius, world.ped_radius])
    heights = jnp.concatenate([world.cyl_height, world.ped_height])
    valid = jnp.concatenate([world.cyl_valid, world.ped_valid])
    tc = _circle_hits(o, zc, d, centers, radii, heights)
    tc = jnp.where(valid[:, None], tc, jnp.inf)
    r = jnp.minimum(jnp.min(tb, 0, initial=jnp.inf), jnp.min(tc, 0, initial=jnp.inf))
    if key is not None and config.noise_std_m > 0:
        r = r + config.noise_std_m * jax.random.normal(key, r.shape)
    ok = (r >= config.range_min_m) & (r <= config.range_max_m)
    return jnp.where(ok, r, jnp.inf).astype(jnp.float32)
