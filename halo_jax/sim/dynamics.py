"""Robot dynamics, collision tests and pedestrian motion.

Robot: a unicycle whose commanded (v, omega) is clipped to the `RobotConfig` preset's limits and
reached under its acceleration limits (acc_v, acc_w), integrated along exact arcs. The footprint
is the preset's length x width rectangle centred on the robot origin.

Collision: the footprint rectangle against every valid box (separating axes), cylinder and
pedestrian (rectangle / circle distance). Glass is solid here: only sensors treat it specially.

Pedestrians: constant preferred velocity plus simple avoidance (a social-force-like repulsion
from the robot and from each other with a bias to pass on the right), and a hard rule that a
pedestrian never closes in on someone already within arm's length.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from halo_jax.robots import RobotConfig

__all__ = [
    "RobotState", "PedestrianConfig", "initial_robot_state", "step_robot", "footprint_clearance",
    "in_collision", "HIT_KINDS", "collision_kind", "step_pedestrians",
]


@struct.dataclass
class RobotState:
    """pose (3,) x, y, yaw in the world frame; vel (2,) current (v m/s, omega rad/s)."""

    pose: jnp.ndarray
    vel: jnp.ndarray


def initial_robot_state(world) -> RobotState:
    """At rest at the world's start pose."""
    return RobotState(pose=jnp.asarray(world.start, jnp.float32), vel=jnp.zeros(2, jnp.float32))


def _arc(pose, v, w, dt):
    """Exact unicycle arc of duration dt (sinc form, smooth as w -> 0)."""
    th = w * dt
    fwd = v * dt * jnp.sinc(th / jnp.pi)
    side = v * dt * jnp.sin(th / 2) * jnp.sinc(th / (2 * jnp.pi))
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([pose[0] + c * fwd - s * side, pose[1] + s * fwd + c * side,
                      jnp.arctan2(jnp.sin(pose[2] + th), jnp.cos(pose[2] + th))])


def step_robot(state: RobotState, command, robot: RobotConfig, dt: float) -> RobotState:
    """One control step: clip the command to the limits, slew under the accelerations, move.

    Args:
      state: current state.
      command: (2,) commanded (v, omega).
      robot: the preset (static).
      dt: step (s, static).
    Returns:
      the next RobotState.
    """
    command = jnp.asarray(command, jnp.float32)
    v_t = jnp.clip(command[0], robot.v_min, robot.v_max)
    w_t = jnp.clip(command[1], -robot.w_max, robot.w_max)
    v = state.vel[0] + jnp.clip(v_t - state.vel[0], -robot.acc_v * dt, robot.acc_v * dt)
    w = state.vel[1] + jnp.clip(w_t - state.vel[1], -robot.acc_w * dt, robot.acc_w * dt)
    return RobotState(pose=_arc(state.pose, v, w, dt), vel=jnp.stack([v, w]))


def _rect_box_gap(pose, half_r, center, half, yaw):
    """Separating-axis gap (K,) between the robot rectangle and boxes (> 0: apart by at least that)."""
    axes_r = jnp.stack([jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]),
                        jnp.stack([-jnp.sin(pose[2]), jnp.cos(pose[2])])])          # (2, 2)
    ax_b = jnp.stack([jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1),
                      jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)], -1)], 1)            # (K, 2, 2)
    delta = center - pose[:2]                                                       # (K, 2)

    def gap_on(axis):  # axis (K, 2)
        dist = jnp.abs(jnp.sum(delta * axis, -1))
        rr = half_r[0] * jnp.abs(axis @ axes_r[0]) + half_r[1] * jnp.abs(axis @ axes_r[1])
        rb = half[:, 0] * jnp.abs(jnp.sum(ax_b[:, 0] * axis, -1)) + half[:, 1] * jnp.abs(jnp.sum(ax_b[:, 1] * axis, -1))
        return dist - rr - rb

    k = center.shape[0]
    gaps = [gap_on(jnp.broadcast_to(axes_r[0], (k, 2))), gap_on(jnp.broadcast_to(axes_r[1], (k, 2))),
            gap_on(ax_b[:, 0]), gap_on(ax_b[:, 1])]
    return jnp.max(jnp.stack(gaps), 0)


def _rect_circle_gap(pose, half_r, center, radius):
    """Distance (K,) from the robot rectangle to circles (negative when overlapping)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    rel = center - pose[:2]
    lx = c * rel[:, 0] + s * rel[:, 1]
    ly = -s * rel[:, 0] + c * rel[:, 1]
    qx = jnp.maximum(jnp.abs(lx) - half_r[0], 0.0)
    qy = jnp.maximum(jnp.abs(ly) - half_r[1], 0.0)
    outside = jnp.hypot(qx, qy)
    inside = jnp.maximum(jnp.abs(lx) - half_r[0], jnp.abs(ly) - half_r[1])  # <= 0 when the centre is inside
    return jnp.where((qx > 0) | (qy > 0), outside, inside) - radius


def footprint_clearance(pose, world, robot: RobotConfig, *, pedestrians: bool = True, ped_pos=None):
    """Smallest gap between the robot footprint at `pose` and any obstacle (m; <= 0 is a collision).

    Box gaps are separating-axis gaps (a lower bound of the true distance, exact at 0).
    Args:
      pose: (3,); world: a World; robot: the preset (static);
      pedestrians: include pedestrians (static); ped_pos: optional (NP, 2) positions to use instead
      of the world's current ones (for predictions).
    Returns: () float32.
    """
    gb, gc, gp = _footprint_gaps(pose, world, robot, pedestrians=pedestrians, ped_pos=ped_pos)
    g = jnp.minimum(jnp.min(gb, initial=jnp.inf), jnp.min(gc, initial=jnp.inf))
    if pedestrians:
        g = jnp.minimum(g, jnp.min(gp, initial=jnp.inf))
    return g


def _footprint_gaps(pose, world, robot: RobotConfig, *, pedestrians: bool = True, ped_pos=None):
    """The footprint's gaps to every box (NB,), cylinder (NC,) and pedestrian (NP,; None without
    `pedestrians`), +inf for invalid slots (`footprint_clearance`'s and `collision_kind`'s)."""
    half_r = jnp.asarray([0.5 * robot.length_m, 0.5 * robot.width_m], jnp.float32)
    gb = jnp.where(world.box_valid, _rect_box_gap(pose, half_r, world.box_center, world.box_half, world.box_yaw), jnp.inf)
    gc = jnp.where(world.cyl_valid, _rect_circle_gap(pose, half_r, world.cyl_center, world.cyl_radius), jnp.inf)
    gp = None
    if pedestrians:
        pp = world.ped_pos if ped_pos is None else ped_pos
        gp = jnp.where(world.ped_valid, _rect_circle_gap(pose, half_r, pp, world.ped_radius), jnp.inf)
    return gb, gc, gp


def in_collision(pose, world, robot: RobotConfig, *, margin_m: float = 0.0, pedestrians: bool = True, ped_pos=None):
    """True where the footprint (inflated by margin_m) touches an obstacle or pedestrian."""
    return footprint_clearance(pose, world, robot, pedestrians=pedestrians, ped_pos=ped_pos) <= margin_m


#: What a footprint touches (`collision_kind`'s codes, in this order).
HIT_KINDS = ("none", "obstacle", "glass", "pedestrian")


def collision_kind(pose, world, robot: RobotConfig):
    """() int32 index into `HIT_KINDS` of what the footprint at `pose` touches: 0 nothing (every
    gap > 0, as `in_collision` is False), else the kind of the deepest touching thing: 1 an opaque
    box or a cylinder, 2 a glass box, 3 a pedestrian (at the world's current positions)."""
    gb, gc, gp = _footprint_gaps(pose, world, robot)
    gaps = jnp.stack([
        jnp.minimum(jnp.min(jnp.where(world.box_glass, jnp.inf, gb), initial=jnp.inf), jnp.min(gc, initial=jnp.inf)),
        jnp.min(jnp.where(world.box_glass, gb, jnp.inf), initial=jnp.inf),
        jnp.min(gp, initial=jnp.inf)])
    return jnp.where(jnp.min(gaps) <= 0.0, jnp.argmin(gaps).astype(jnp.int32) + 1, jnp.int32(0))


@dataclasses.dataclass(frozen=True)
class PedestrianConfig:
    """Pedestrian motion (all ours).

    Attributes:
      strength: repulsion speed at contact (m/s, default 1.2).
      range_m: repulsion decay length (m, default 0.5).
      react_m: agents farther than this (edge to edge) are ignored (m, default 3.0).
      pass_right: share of the repulsion turned to the walker's right (default 0.5).
      keep_out_m: edge-to-edge distance inside which a walker stops closing in (m, default 0.3).
      max_speed: speed cap (m/s, default 1.8).
    """

    strength: float = 1.2
    range_m: float = 0.5
    react_m: float = 3.0
    pass_right: float = 0.5
    keep_out_m: float = 0.3
    max_speed: float = 1.8


def _static_gaps(world):
    """Edge gaps (NP, NB+NC) from pedestrians to static obstacles and unit vectors pointing away from them."""
    p = world.ped_pos[:, None, :]
    c, s = jnp.cos(world.box_yaw), jnp.sin(world.box_yaw)
    rel = p - world.box_center[None]
    lx = c * rel[..., 0] + s * rel[..., 1]
    ly = -s * rel[..., 0] + c * rel[..., 1]
    qx = jnp.clip(lx, -world.box_half[:, 0], world.box_half[:, 0])
    qy = jnp.clip(ly, -world.box_half[:, 1], world.box_half[:, 1])
    ex, ey = lx - qx, ly - qy                     # from the box's nearest point, box frame
    vb = jnp.stack([c * ex - s * ey, s * ex + c * ey], -1)
    vc = p - world.cyl_center[None]
    v = jnp.concatenate([vb, vc], 1)
    dist = jnp.linalg.norm(v, axis=-1)
    gap = dist - jnp.concatenate([jnp.zeros_like(world.box_yaw), world.cyl_radius])[None] - world.ped_radius[:, None]
    valid = jnp.concatenate([world.box_valid, world.cyl_valid])[None]
    return jnp.where(valid, gap, jnp.inf), v / jnp.maximum(dist, 1e-6)[..., None]


def step_pedestrians(world, robot_pose, robot: RobotConfig, dt: float, config: PedestrianConfig = PedestrianConfig()):
    """Move every pedestrian one step; returns the world with new `ped_pos` / `ped_vel`.

    The robot counts as a disc of radius half its diagonal.
    """
    robot_r = 0.5 * float((robot.length_m ** 2 + robot.width_m ** 2) ** 0.5)
    pos = jnp.concatenate([world.ped_pos, robot_pose[None, :2]])            # (NP+1, 2)
    rad = jnp.concatenate([world.ped_radius, jnp.asarray([robot_r], jnp.float32)])
    valid = jnp.concatenate([world.ped_valid, jnp.asarray([True])])
    n = world.ped_pos.shape[0]
    rel = world.ped_pos[:, None, :] - pos[None, :, :]                       # (NP, NP+1, 2) from others to me
    dist = jnp.linalg.norm(rel, axis=-1)
    gap = dist - world.ped_radius[:, None] - rad[None, :]
    other = valid[None, :] & ~jnp.eye(n, n + 1, dtype=bool)
    unit = rel / jnp.maximum(dist, 1e-6)[..., None]
    act = other & (gap < config.react_m)
    mag = jnp.where(act, config.strength * jnp.exp(-jnp.maximum(gap, 0.0) / config.range_m), 0.0)
    pref = world.ped_pref_vel
    speed = jnp.linalg.norm(pref, axis=-1, keepdims=True)
    heading = pref / jnp.maximum(speed, 1e-6)
    right = jnp.stack([heading[:, 1], -heading[:, 0]], -1)                  # my right-hand side
    # Agents ahead of me push me sideways to my right as well as straight away.
    ahead = jnp.maximum(-jnp.sum(unit * heading[:, None, :], -1), 0.0)
    push = unit + config.pass_right * ahead[..., None] * right[:, None, :]
    vel = pref + jnp.sum(mag[..., None] * push, axis=1)
    # Static obstacles: repelled from the nearest point of every box and cylinder, and never
    # walking into one.
    sgap, sunit = _static_gaps(world)
    smag = jnp.where(sgap < config.react_m, config.strength * jnp.exp(-jnp.maximum(sgap, 0.0) / (0.5 * config.range_m)), 0.0)
    vel = vel + jnp.sum(smag[..., None] * sunit, axis=1)
    snear = sgap < config.keep_out_m
    sapp = jnp.sum(vel[:, None, :] * -sunit, -1)
    vel = vel - jnp.sum(jnp.where(snear, jnp.maximum(sapp, 0.0), 0.0)[..., None] * -sunit, axis=1)
    # Last, so that it wins: never close in on an agent that is already near: drop the approaching component.
    near = other & (gap < config.keep_out_m)
    approach = jnp.sum(vel[:, None, :] * -unit, -1)                         # speed towards each agent
    vel = vel - jnp.sum(jnp.where(near, jnp.maximum(approach, 0.0), 0.0)[..., None] * -unit, axis=1)
    sp = jnp.linalg.norm(vel, axis=-1, keepdims=True)
    vel = vel * jnp.minimum(1.0, config.max_speed / jnp.maximum(sp, 1e-6))
    vel = jnp.where(world.ped_valid[:, None], vel, 0.0)
    return world.replace(ped_pos=world.ped_pos + vel * dt, ped_vel=vel)
