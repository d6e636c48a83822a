"""The closed loop: one episode is one `lax.scan`; trials are one scan of a step vmapped over them.

A policy is any callable `policy(obs, carry) -> (action, carry)` with `obs` an `Observation`
and `carry` a pytree of its own (a learned policy's parameters need not be in it: close over
them). The expert (`halo_jax.sim.expert`), DWA and learned policies all run in the same loop.

Per step: observe (camera image if a camera is configured, LiDAR scan, pose, velocity, goal in
the robot frame), ask the policy, move pedestrians and the robot, test collision and arrival.
After the episode ends (goal reached, collision or time-out) the state is frozen.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
from flax import struct

from halo_jax.geometry import CameraConfig
from halo_jax.robots import RobotConfig
from halo_jax.sim.dynamics import (PedestrianConfig, RobotState, in_collision, initial_robot_state, step_pedestrians,
                                   step_robot)
from halo_jax.sim.lidar import LidarConfig, lidar_scan
from halo_jax.sim.privileged import geometry_image
from halo_jax.sim.render import RenderConfig, default_camera, render

__all__ = ["SimConfig", "Observation", "SimState", "Trace", "goal_in_robot_frame", "observe", "make_episode",
           "batched_episodes", "run_trials"]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Closed-loop settings.

    Attributes:
      robot: robot preset (default Jackal, SCAND's wheeled robot).
      camera: camera for the image observation, or None to skip rendering (default: the robot's
        preset camera centre-cropped to 224 x 224, DINOv2's input).
      lidar: LiDAR settings.
      render: renderer settings.
      pedestrians: pedestrian motion settings.
      dt: control step (s; default 0.1: ours, 10 Hz).
      max_steps: episode length cap (steps; default 400: ours, 40 s).
      goal_radius_m: arrival radius (m; default 0.5: ours).
      record_images: keep every frame's image in the trace (memory heavy; default False).
      image_mode: what `Observation.image` holds when a camera is set: "rgb" (the rendered
        (H, W, 3) uint8 frame, default) or "geometry" ((H, W, 2) float32 depth in m and surface
        class id from `halo_jax.sim.render.render_geometry`, noise-free: the privileged features'
        input, `halo_jax.sim.privileged`).
    """

    robot: RobotConfig = RobotConfig.jackal()
    camera: Optional[CameraConfig] = dataclasses.field(default_factory=default_camera)
    lidar: LidarConfig = LidarConfig()
    render: RenderConfig = RenderConfig()
    pedestrians: PedestrianConfig = PedestrianConfig()
    dt: float = 0.1
    max_steps: int = 400
    goal_radius_m: float = 0.5
    record_images: bool = False
    image_mode: str = "rgb"

    def __post_init__(self):
        if self.image_mode not in ("rgb", "geometry"):
            raise ValueError(f"image_mode: 'rgb' or 'geometry', got {self.image_mode!r}")


@struct.dataclass
class Observation:
    """What a policy sees at one step.

    image: (H, W, 3) uint8, or (H, W, 2) float32 geometry (`SimConfig.image_mode`), or None (no
    camera); scan: (B,) float32 (inf = no return);
    pose: (3,) world pose; velocity: (2,) current (v, omega); goal: (2,) goal in the robot frame;
    privileged: the current World (ground truth; only privileged policies such as the expert
    may read it).
    """

    image: Any
    scan: jnp.ndarray
    pose: jnp.ndarray
    velocity: jnp.ndarray
    goal: jnp.ndarray
    privileged: Any


@struct.dataclass
class SimState:
    world: Any
    robot: RobotState
    step: jnp.ndarray
    done: jnp.ndarray
    reached: jnp.ndarray
    collided: jnp.ndarray


@struct.dataclass
class Trace:
    """Per-step record of an episode (T = max_steps), state before the step's action.

    pose (T, 3), velocity (T, 2), action (T, 2) commanded, ped_pos (T, NP, 2), ped_vel (T, NP, 2),
    scan (T, B), image (T, H, W, 3) uint8 or None, active (T,) bool (episode still running).
    After the end (active False) the state is frozen, the image is not rendered (black, or all sky
    in geometry mode) and `action` is the policy's discarded reply to that observation.
    """

    pose: jnp.ndarray
    velocity: jnp.ndarray
    action: jnp.ndarray
    ped_pos: jnp.ndarray
    ped_vel: jnp.ndarray
    scan: jnp.ndarray
    image: Any
    active: jnp.ndarray


def goal_in_robot_frame(pose, goal):
    """(2,) goal position in the robot frame (x forward, y left)."""
    d = goal - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def observe(state: SimState, config: SimConfig, key) -> Observation:
    """The observation of `state` (image rendered only when config.camera is set and the episode
    is still running)."""
    k_img, k_scan = jax.random.split(key)
    pose = state.robot.pose
    if config.camera is None:
        image = None
    # A finished trial's frame is not rendered (black / all sky): nothing reads it, its action is
    # discarded, and a vmapped batch then renders only the trials still running.
    elif config.image_mode == "geometry":
        image = geometry_image(state.world, pose, config.camera, config.render, skip=state.done)
    else:
        image = render(state.world, pose, config.camera, k_img, config.render, skip=state.done)
    scan = lidar_scan(state.world, pose, config.lidar, k_scan)
    return Observation(image=image, scan=scan, pose=pose, velocity=state.robot.vel,
                       goal=goal_in_robot_frame(pose, state.world.goal), privileged=state.world)


def _step_fn(policy: Callable, config: SimConfig):
    """One control step of one trial: `step((SimState, policy carry), key) -> (carry, Trace row)`."""

    def step(carry, key):
        state, pcarry = carry
        k_obs, = jax.random.split(key, 1)
        obs = observe(state, config, k_obs)
        action, new_pcarry = policy(obs, pcarry)
        action = jnp.asarray(action, jnp.float32)
        world = step_pedestrians(state.world, state.robot.pose, config.robot, config.dt, config.pedestrians)
        robot = step_robot(state.robot, action, config.robot, config.dt)
        collided = in_collision(robot.pose, world, config.robot)
        reached = jnp.linalg.norm(robot.pose[:2] - world.goal) <= config.goal_radius_m
        moved = SimState(world=world, robot=robot, step=state.step + 1, done=collided | reached
                         | (state.step + 1 >= config.max_steps), reached=reached & ~collided, collided=collided)
        # A finished episode stays as it was.
        keep = lambda a, b: jnp.where(state.done, a, b)  # noqa: E731
        new_state = moved.replace(
            world=world.replace(ped_pos=keep(state.world.ped_pos, world.ped_pos),
                                ped_vel=keep(state.world.ped_vel, world.ped_vel)),
            robot=jax.tree.map(keep, state.robot, robot), step=keep(state.step, moved.step),
            done=keep(state.done, moved.done), reached=keep(state.reached, moved.reached),
            collided=keep(state.collided, moved.collided))
        new_pcarry = jax.tree.map(keep, pcarry, new_pcarry)
        rec = Trace(pose=state.robot.pose, velocity=state.robot.vel, action=action, ped_pos=state.world.ped_pos,
                    ped_vel=state.world.ped_vel, scan=obs.scan,
                    image=obs.image if config.record_images else None, active=~state.done)
        return (new_state, new_pcarry), rec

    return step


def _initial_state(world) -> SimState:
    return SimState(world=world, robot=initial_robot_state(world), step=jnp.int32(0), done=jnp.bool_(False),
                    reached=jnp.bool_(False), collided=jnp.bool_(False))


def make_episode(policy: Callable, config: SimConfig = SimConfig()):
    """Build `episode(world, policy_carry, key) -> (final SimState, Trace, final policy carry)`.

    The returned function is pure and jittable; `batched_episodes` runs many at once, exactly as
    `vmap(episode)` would (`run_trials`).
    """
    step = _step_fn(policy, config)

    def episode(world, policy_carry, key):
        keys = jax.random.split(key, config.max_steps)
        (final, pcarry), trace = jax.lax.scan(step, (_initial_state(world), policy_carry), keys)
        return final, trace, pcarry

    return episode


def batched_episodes(policy_of: Callable, config: SimConfig = SimConfig(), *, seeded: bool = False):
    """`run(worlds, carries, params, keys) -> (final SimState, Trace, carries)`: many episodes as
    one `lax.scan` over time of a step vmapped over the trials, `vmap(make_episode(...))` in one
    pass (tracing the step once under vmap costs far less than batching a traced scan).

    Trial n drives `worlds[n]` from `carries[n]` with the per-step keys `make_episode` draws
    from `keys[n]`. Unseeded, the policy is `policy_of(params)` for every trial and the outputs
    lead with N; `seeded=True`, `params` leads with S and seed s's policy is
    `policy_of(params[s])`: every seed drives every trial (same worlds, same noise), outputs
    lead with (S, N).
    """

    def run(worlds, carries, params, keys):
        state0 = jax.vmap(lambda w, c: (_initial_state(w), c))(worlds, carries)
        step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, config.max_steps))(keys), 0, 1)  # (T, N)

        def one(carry, key, p):
            return _step_fn(policy_of(p), config)(carry, key)

        if seeded:
            s = jax.tree.leaves(params)[0].shape[0]
            state0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (s,) + x.shape), state0)
            body = jax.vmap(jax.vmap(one, in_axes=(0, 0, None)), in_axes=(0, None, 0))
        else:
            body = jax.vmap(one, in_axes=(0, 0, None))
        (final, pcarry), trace = jax.lax.scan(lambda c, k: body(c, k, params), state0, step_keys)
        time_axis = 2 if seeded else 1
        return final, jax.tree.map(lambda x: jnp.moveaxis(x, 0, time_axis), trace), pcarry

    return run


def run_trials(policy: Callable, worlds, policy_carries, key, config: SimConfig = SimConfig()):
    """Run one episode per stacked world (`batched_episodes`, jitted once per policy and config).

    Args:
      policy: `(obs, carry) -> (action, carry)`.
      worlds: stacked Worlds (leading axis N).
      policy_carries: stacked initial carries (leading axis N).
      key: PRNG key (split per trial).
    Returns:
      (final SimState, Trace, carries), each with a leading axis N.
    """
    n = worlds.start.shape[0]
    return _trial_runner(policy, config)(worlds, policy_carries, jax.random.split(key, n))


@functools.lru_cache(maxsize=32)
def _trial_runner(policy, config):
    """One compiled runner per (policy, config), so repeated calls do not retrace."""
    run = jax.jit(batched_episodes(lambda _: policy, config))
    return lambda worlds, carries, keys: run(worlds, carries, None, keys)
