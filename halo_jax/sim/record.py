"""Recording: a simulated drive written as a ROS 1 bag with SCAND's Jackal topics and types.

Topics (via `halo_jax.data.bagwrite.write_bag`, the same writer the data tools use):
CompressedImage on /camera/rgb/image_raw/compressed, Odometry on
/jackal_velocity_controller/odom, LaserScan on /velodyne_2dscan and Joy on /bluetooth_teleop/joy,
so `halo-jax extract` reads a simulated drive exactly like a real SCAND bag. Next to the bag,
`<bag>.sim.npz` keeps what the oracle needs later (the world and the per-step pedestrians).

The frames are rendered after the episode (`render_trace`), in chunks of steps, so the closed
loop itself need not carry images.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_bytes
from halo_jax.robots import RobotConfig
from halo_jax.sim.lidar import LidarConfig, scan_angles
from halo_jax.sim.render import RenderConfig, render

__all__ = ["render_trace", "record_drive", "read_sim_sidecar", "annotate_extracted", "EPOCH_S"]

#: Bag time of simulated t = 0 (any epoch works; a SCAND-like 2021 date).
EPOCH_S = 1_630_000_000.0


@functools.partial(jax.jit, static_argnames=("camera", "config", "noisy"))
def _render_chunk(world, poses, ped_pos, keys, camera, config, noisy):
    # The world is an argument (not closed over), so every drive of the same shapes reuses one compile.
    return jax.vmap(lambda p, pp, k: render(world.replace(ped_pos=pp), p, camera, k if noisy else None, config))(
        poses, ped_pos, keys)


def render_trace(world, poses, ped_pos, camera, key=None, config: RenderConfig = RenderConfig(), chunk: int = 16):
    """Camera frames along a recorded drive.

    Args: world; poses (T, 3); ped_pos (T, NP, 2); camera (static); key for sensor noise.
    Returns: (T, H, W, 3) uint8.
    """
    poses = jnp.asarray(poses, jnp.float32)
    ped_pos = jnp.asarray(ped_pos, jnp.float32)
    T = poses.shape[0]
    keys = jax.random.split(key if key is not None else jax.random.key(0), T)
    noisy = key is not None
    out = []
    for s in range(0, T, chunk):
        e = min(T, s + chunk)
        pad = chunk - (e - s)
        idx = jnp.concatenate([jnp.arange(s, e), jnp.full((pad,), e - 1)])  # one compiled shape
        out.append(np.asarray(_render_chunk(world, poses[idx], ped_pos[idx], keys[idx], camera, config, noisy))[: e - s])
    return np.concatenate(out) if out else np.zeros((0, camera.height, camera.width, 3), np.uint8)


def record_drive(path, world, trace, n_steps: int, camera, robot: RobotConfig = RobotConfig.jackal(), *,
                 dt: float = 0.1, lidar: LidarConfig = LidarConfig(), key=None,
                 render_config: RenderConfig = RenderConfig()) -> Path:
    """Write the first `n_steps` steps of one episode's `Trace` as a SCAND Jackal ROS 1 bag.

    Args:
      path: the `.bag` to create (must not exist).
      world: the episode's World; trace: its Trace (one trial, not a batch).
      n_steps: steps to keep (e.g. the active steps, or a danger run's cut).
      camera: camera to render the frames with (static).
      robot: preset, for the joystick's axis scaling.
      dt: the simulation step (s); frames, odometry, scans and joystick are stamped at k * dt.
      lidar: the scan's settings (for its angles and range limits).
      key: optional key for the frames' sensor noise.
    Returns:
      the bag path; `<bag>.sim.npz` is written beside it.
    """
    from halo_jax.data.bagwrite import write_bag
    from halo_jax.sim.world import save_world

    path = Path(path)
    if path.suffix != ".bag":
        raise InputError(f"{path}: a ROS 1 bag must end in .bag")
    n = int(n_steps)
    if n < 2:
        raise InputError(f"n_steps: need at least 2 steps, got {n}")
    poses = np.asarray(trace.pose)[:n].astype(np.float64)
    vel = np.asarray(trace.velocity)[:n].astype(np.float64)
    action = np.asarray(trace.action)[:n]
    ped_pos = np.asarray(trace.ped_pos)[:n]
    ped_vel = np.asarray(trace.ped_vel)[:n]
    scan = np.asarray(trace.scan)[:n]
    stamps = EPOCH_S + np.arange(n) * dt
    frames = render_trace(world, poses, ped_pos, camera, key, render_config)
    # SCAND's Jackal teleop: forward axis and turn axis in [-1, 1]; deadman button held.
    axes = np.stack([np.zeros(n), action[:, 0] / robot.v_max, np.zeros(n), action[:, 1] / robot.w_max], -1)
    write_bag(path, robot="jackal", ros_version=1, image_stamps=stamps, images=list(frames),
              odom_stamps=stamps, poses=poses, body_twists=vel,
              scan_stamps=stamps, scan_ranges=scan, scan_angles=scan_angles(lidar),
              scan_range_min=lidar.range_min_m, scan_range_max=lidar.range_max_m,
              joy_stamps=stamps, joy_axes=axes.astype(np.float32), joy_buttons=np.ones((n, 1), np.int32))
    side = path.with_name(path.name + ".sim.npz")
    save_world(side.with_suffix(".world.npz"), world)
    buf = io.BytesIO()
    np.savez(buf, stamps=stamps, pose=poses, velocity=vel, action=action, ped_pos=ped_pos, ped_vel=ped_vel,
             dt=np.float64(dt))
    atomic_write_bytes(side, buf.getvalue())
    return path


def read_sim_sidecar(bag_path):
    """(world, dict of per-step arrays) saved beside a recorded bag."""
    from halo_jax.sim.world import load_world

    side = Path(str(bag_path) + ".sim.npz")
    if not side.exists():
        raise InputError(f"{side}: no simulator sidecar beside the bag")
    with np.load(side) as z:
        steps = {k: z[k] for k in z.files}
    return load_world(side.with_suffix(".world.npz")), steps


def annotate_extracted(episode_dir, bag_path, robot: RobotConfig = RobotConfig.jackal(), config=None):
    """Answer an episode extracted from a recorded bag with the oracle and write answers.json.

    Each frame is matched to its simulation step by stamp; the reference action is the
    episode's own (v, omega) from odometry, as for real data.
    """
    from halo_jax.data.episode import read_episode
    from halo_jax.sim.oracle import OracleConfig, annotate_episode

    world, steps = read_sim_sidecar(bag_path)
    ep = read_episode(episode_dir)
    dt = float(steps["dt"])
    k = np.rint((np.asarray(ep.stamps) - EPOCH_S) / dt).astype(int)
    if np.any(k < 0) or np.any(k >= len(steps["stamps"])):
        raise InputError(f"{episode_dir}: frame stamps do not belong to {bag_path}")
    actions = np.stack([ep.v, ep.omega], -1)
    return annotate_episode(episode_dir, world, np.asarray(ep.pose), actions, steps["ped_pos"][k], steps["ped_vel"][k],
                            robot, config or OracleConfig())
