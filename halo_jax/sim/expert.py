"""The privileged expert ("human teleoperator") and danger scenes.

Global plan: a jitted wavefront (Bellman-Ford value iteration, 8-connected) on a cost map at
`plan_cell_m` resolution built from ground truth: obstacle cells inflated by the robot's half
width plus a margin are (almost) impassable, a soft clearance cost keeps the path off obstacles,
and terrain costs prefer sidewalks, crosswalks and indoor floor over grass and, much more, road.
The result is a cost-to-go field over the map (computed once per world; vmappable).

Local controller: pure pursuit towards a look-ahead point found by descending the field from
the robot's position, followed by a small sampled safety layer: candidate (v, omega) around the
pure-pursuit command are rolled out for `check_s`, rejected when the footprint would hit a static
obstacle or a pedestrian (pedestrians predicted at constant velocity), and scored by deviation
from pure pursuit, social distance to pedestrians and cost-to-go at the end. This keeps social
distance from pedestrians; the global plan itself ignores them (they move).

Danger scenes (the paper's negative examples): a driver heads straight at an obstacle; the run
is cut short before the collision (`cut_danger_trace`), and the oracle supplies the corrective
action (reduced speed, sharp turn).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from halo_jax.geometry import rollout_from_pose
from halo_jax.robots import RobotConfig
from halo_jax.sim.dynamics import _rect_circle_gap, footprint_clearance

__all__ = ["ExpertConfig", "ExpertCarry", "plan_costs", "cost_to_go", "expert_init", "make_expert_policy",
           "UnsteadyCarry", "unsteady_init", "steer_perturbation", "make_unsteady_expert_policy", "run_expert", "run_danger",
           "make_danger_policy", "danger_init", "cut_danger_trace"]

_BLOCKED = 500.0  # traversal cost of an inflated obstacle cell (finite, so the field stays finite)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Expert settings (all ours unless noted).

    Attributes:
      plan_factor: raster cells per planning cell side (default 2: 0.25 m with the default raster).
      inflation_m: extra clearance over the robot's half width that counts as blocked (m; 0.12).
      clearance_cost: weight of the soft clearance cost near obstacles (default 2.0).
      clearance_decay_m: its decay length (m; default 0.35).
      terrain_cost: per-type traversal cost, order grass, sidewalk, road, crosswalk, floor
        (default (4, 1, 25, 1, 1): sidewalks and crosswalks preferred, the paper's Scenario 1).
      edge_share: share of the costliest terrain within 2 cells a cell inherits (default 0.25).
      max_iterations: wavefront iteration cap (default 1500).
      speed: cruise speed (m/s; default 1.0, clipped to the robot's v_max: a walking teleoperator).
      lookahead_m: pure-pursuit look-ahead (m; default 1.0).
      turn_in_place_rad: heading error above which the robot turns on the spot (rad; default 1.0).
      check_s: safety-layer rollout (s; default 2.0).
      social_m: distance to pedestrians the expert tries to keep (m; default 1.2).
      social_weight: weight of the social cost (default 3.0).
      margin_m: footprint margin against obstacles in the safety layer (m; default 0.05).
      ped_margin_m: footprint margin against pedestrians (m; default 0.2).
      goal_slow_m: start slowing down this far from the goal (m; default 1.5).
      steer_noise: std of a perturbation added to the pure-pursuit yaw rate before the safety
        layer (rad/s; default 0: a steady driver). Above 0 the expert is an unsteady
        teleoperator whose commands wander (`make_unsteady_expert_policy`); the safety layer
        still keeps every command clear, and pure pursuit steers back onto the path.
      steer_noise_tau_s: correlation time of that perturbation (s; default 1.0: an AR(1)
        process with factor exp(-dt / tau) per step).
    """

    plan_factor: int = 2
    inflation_m: float = 0.12
    clearance_cost: float = 2.0
    clearance_decay_m: float = 0.35
    terrain_cost: tuple[float, ...] = (4.0, 1.0, 25.0, 1.0, 1.0)
    edge_share: float = 0.25
    max_iterations: int = 1500
    speed: float = 1.0
    lookahead_m: float = 1.0
    turn_in_place_rad: float = 1.0
    check_s: float = 2.0
    social_m: float = 1.2
    social_weight: float = 3.0
    margin_m: float = 0.05
    ped_margin_m: float = 0.2
    goal_slow_m: float = 1.5
    steer_noise: float = 0.0
    steer_noise_tau_s: float = 1.0

    def __post_init__(self):
        if not (math.isfinite(self.steer_noise) and self.steer_noise >= 0):
            raise ValueError(f"ExpertConfig.steer_noise: a finite std >= 0 (rad/s), got {self.steer_noise}")
        if not (math.isfinite(self.steer_noise_tau_s) and self.steer_noise_tau_s > 0):
            raise ValueError(f"ExpertConfig.steer_noise_tau_s: a time > 0 (s), got {self.steer_noise_tau_s}")


@struct.dataclass
class ExpertCarry:
    """The expert's privileged plan: field (Hp, Wp) cost-to-go, cell size, origin."""

    field: jnp.ndarray
    cell_m: jnp.ndarray
    origin: jnp.ndarray


def _static_clearance_points(points, world):
    """Distance (N,) from points (N, 2) to the nearest valid box or cylinder (negative inside)."""
    rel = points[:, None, :] - world.box_center[None]
    c, s = jnp.cos(world.box_yaw), jnp.sin(world.box_yaw)
    lx = c * rel[..., 0] + s * rel[..., 1]
    ly = -s * rel[..., 0] + c * rel[..., 1]
    qx = jnp.abs(lx) - world.box_half[:, 0]
    qy = jnp.abs(ly) - world.box_half[:, 1]
    db = jnp.hypot(jnp.maximum(qx, 0), jnp.maximum(qy, 0)) + jnp.minimum(jnp.maximum(qx, qy), 0)
    db = jnp.where(world.box_valid, db, jnp.inf)
    dc = jnp.linalg.norm(points[:, None, :] - world.cyl_center[None], axis=-1) - world.cyl_radius
    dc = jnp.where(world.cyl_valid, dc, jnp.inf)
    return jnp.minimum(jnp.min(db, -1, initial=jnp.inf), jnp.min(dc, -1, initial=jnp.inf))


def plan_costs(world, robot: RobotConfig, config: ExpertConfig = ExpertConfig()):
    """Traversal cost per planning cell (Hp, Wp) float32 and the grid's cell size (static) and origin."""
    rows, cols = world.terrain.shape
    factor = max(1, int(config.plan_factor))
    hp, wp = rows // factor, cols // factor
    cell = world.cell_m * factor
    ii, jj = jnp.meshgrid(jnp.arange(hp), jnp.arange(wp), indexing="ij")
    pts = jnp.stack([world.origin[0] + (jj + 0.5) * cell, world.origin[1] + (ii + 0.5) * cell], -1).reshape(-1, 2)
    ri = jnp.clip(((pts[:, 1] - world.origin[1]) / world.cell_m).astype(jnp.int32), 0, rows - 1)
    rj = jnp.clip(((pts[:, 0] - world.origin[0]) / world.cell_m).astype(jnp.int32), 0, cols - 1)
    terrain = world.terrain[ri, rj]
    cost = jnp.asarray(config.terrain_cost, jnp.float32)[terrain].reshape(hp, wp)
    # Keep a cell's distance from costly terrain (a person walks inside the crosswalk's stripes,
    # not on its edge): a share of the 5 x 5 neighbourhood's highest cost.
    pooled = jax.lax.reduce_window(cost, -jnp.inf, jax.lax.max, (5, 5), (1, 1), "SAME")
    cost = jnp.maximum(cost, config.edge_share * pooled).reshape(-1)
    dist = _static_clearance_points(pts, world)
    free = dist - (0.5 * robot.width_m + config.inflation_m)
    cost = cost + config.clearance_cost * jnp.exp(-jnp.maximum(free, 0.0) / config.clearance_decay_m)
    cost = jnp.where(free <= 0.0, _BLOCKED, cost)
    return cost.reshape(hp, wp), cell


_NBRS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _shift(a, di, dj, fill):
    """b[i, j] = a[i + di, j + dj] (fill outside)."""
    p = jnp.pad(a, 1, constant_values=fill)
    h, w = a.shape
    return jax.lax.dynamic_slice(p, (1 + di, 1 + dj), (h, w))


def cost_to_go(cost, goal_ij, max_iterations: int):
    """Wavefront: V(goal) = 0, V(x) = min_n V(n) + |x - n| (c(x) + c(n)) / 2 (in cells).

    Args:
      cost: (H, W) positive traversal costs; goal_ij: (2,) int32 goal cell; max_iterations: cap.
    Returns:
      (H, W) float32 cost-to-go (cell units; large where unreachable).
    """
    big = jnp.float32(1e9)
    h, w = cost.shape
    goal_mask = (jnp.arange(h)[:, None] == goal_ij[0]) & (jnp.arange(w)[None, :] == goal_ij[1])
    v0 = jnp.where(goal_mask, 0.0, big)
    shifted_cost = [_shift(cost, di, dj, 1e6) for di, dj in _NBRS]
    step = [math.hypot(di, dj) * 0.5 * (cost + sc) for (di, dj), sc in zip(_NBRS, shifted_cost)]

    def body(carry):
        v, _, it = carry
        cand = v
        for (di, dj), st in zip(_NBRS, step):
            cand = jnp.minimum(cand, _shift(v, di, dj, big) + st)
        cand = jnp.where(goal_mask, 0.0, cand)
        return cand, jnp.any(cand < v), it + 1

    def cond(carry):
        _, changed, it = carry
        return changed & (it < max_iterations)

    v, _, _ = jax.lax.while_loop(cond, body, (v0, jnp.bool_(True), jnp.int32(0)))
    return v


def expert_init(world, robot: RobotConfig, config: ExpertConfig = ExpertConfig()) -> ExpertCarry:
    """The expert's plan for `world` (jittable, vmappable)."""
    cost, cell = plan_costs(world, robot, config)
    gi = jnp.clip(((world.goal[1] - world.origin[1]) / cell).astype(jnp.int32), 0, cost.shape[0] - 1)
    gj = jnp.clip(((world.goal[0] - world.origin[0]) / cell).astype(jnp.int32), 0, cost.shape[1] - 1)
    field = cost_to_go(cost, jnp.stack([gi, gj]), config.max_iterations)
    return ExpertCarry(field=field * cell, cell_m=cell, origin=world.origin)


def _cell_of(carry: ExpertCarry, xy):
    h, w = carry.field.shape
    i = jnp.clip(jnp.floor((xy[..., 1] - carry.origin[1]) / carry.cell_m).astype(jnp.int32), 0, h - 1)
    j = jnp.clip(jnp.floor((xy[..., 0] - carry.origin[0]) / carry.cell_m).astype(jnp.int32), 0, w - 1)
    return i, j


def field_value(carry: ExpertCarry, xy):
    """Cost-to-go (m-equivalent) at points xy (..., 2), nearest cell."""
    i, j = _cell_of(carry, xy)
    return carry.field[i, j]


def lookahead_point(carry: ExpertCarry, xy, distance_m: float):
    """Follow the field's steepest descent about `distance_m` from xy; returns the world point (2,)."""
    h, w = carry.field.shape
    i, j = _cell_of(carry, xy)
    di = jnp.asarray([d[0] for d in _NBRS])
    dj = jnp.asarray([d[1] for d in _NBRS])
    lens = jnp.asarray([math.hypot(*d) for d in _NBRS], jnp.float32)

    def body(_, ij):
        i, j = ij
        ni, nj = jnp.clip(i + di, 0, h - 1), jnp.clip(j + dj, 0, w - 1)
        vals = carry.field[ni, nj]
        here = carry.field[i, j]
        # Steepest descent per unit length; stay put at the minimum.
        k = jnp.argmin((vals - here) / lens)
        better = vals[k] < here
        return jnp.where(better, ni[k], i), jnp.where(better, nj[k], j)

    steps = jnp.ceil(distance_m / carry.cell_m).astype(jnp.int32)
    i, j = jax.lax.fori_loop(0, steps, body, (i, j))
    return jnp.stack([carry.origin[0] + (j + 0.5) * carry.cell_m, carry.origin[1] + (i + 0.5) * carry.cell_m])


def _rollout(pose, action, steps: int, dt: float):
    """Poses (steps, 3) holding action from pose (exact arcs)."""
    return rollout_from_pose(pose, action, steps * dt, dt)


def pure_pursuit(pose, target, goal, robot: RobotConfig, config: ExpertConfig):
    """(2,) pure-pursuit command towards `target`, slowing near `goal`."""
    d = target - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    alpha = jnp.arctan2(ly, lx)
    ld = jnp.maximum(jnp.hypot(lx, ly), 1e-3)
    speed = min(config.speed, robot.v_max)
    dist_goal = jnp.linalg.norm(goal - pose[:2])
    v = speed * jnp.clip(1.0 - 0.8 * jnp.abs(alpha) / config.turn_in_place_rad, 0.2, 1.0)
    v = jnp.minimum(v, speed * jnp.clip(dist_goal / config.goal_slow_m, 0.3, 1.0))
    w = jnp.clip(v * 2.0 * jnp.sin(alpha) / ld, -robot.w_max, robot.w_max)
    spin = jnp.abs(alpha) > config.turn_in_place_rad
    w_spin = jnp.sign(alpha) * min(1.2, robot.w_max)
    return jnp.where(spin, jnp.stack([0.0, w_spin]), jnp.stack([v, w]))


def _safety_layer(obs, nominal, carry: ExpertCarry, robot: RobotConfig, config: ExpertConfig, dt: float,
                  use_field: bool = True):
    """Pick the candidate action nearest `nominal` that stays clear of obstacles and pedestrians."""
    world = obs.privileged
    pose = obs.pose
    speed = min(config.speed, robot.v_max)
    dw = jnp.asarray([-1.2, -0.8, -0.45, -0.2, 0.0, 0.2, 0.45, 0.8, 1.2], jnp.float32)
    fv = jnp.asarray([1.0, 0.6, 0.3], jnp.float32)
    vv, ww = jnp.meshgrid(fv, dw, indexing="ij")
    cand_v = jnp.clip(jnp.maximum(nominal[0], 0.3 * speed) * vv.reshape(-1), robot.v_min, robot.v_max)
    cand_w = jnp.clip(nominal[1] + ww.reshape(-1), -robot.w_max, robot.w_max)
    cands = jnp.concatenate([nominal[None], jnp.stack([cand_v, cand_w], -1),
                             jnp.asarray([[0.0, 0.0], [0.0, 1.0], [0.0, -1.0]], jnp.float32)], 0)
    steps = int(round(config.check_s / dt))
    half_r = jnp.asarray([0.5 * robot.length_m, 0.5 * robot.width_m], jnp.float32)
    t = (jnp.arange(steps, dtype=jnp.float32) + 1.0) * dt

    def score(a):
        poses = _rollout(pose, a, steps, dt)
        ped_future = world.ped_pos[None] + t[:, None, None] * world.ped_vel[None]          # (S, NP, 2)
        static_gap = jax.vmap(lambda p: footprint_clearance(p, world, robot, pedestrians=False))(poses)
        ped_gap = jax.vmap(lambda p, pp: jnp.min(jnp.where(world.ped_valid, _rect_circle_gap(p, half_r, pp, world.ped_radius),
                                                            jnp.inf), initial=jnp.inf))(poses, ped_future)
        hit = jnp.any(static_gap <= config.margin_m) | jnp.any(ped_gap <= config.ped_margin_m)
        social = jnp.sum(jnp.maximum(config.social_m - ped_gap, 0.0) ** 2) * dt
        dev = (a[0] - nominal[0]) ** 2 / max(speed, 1e-3) ** 2 + 0.5 * (a[1] - nominal[1]) ** 2
        prog = field_value(carry, poses[-1, :2]) - field_value(carry, pose[:2]) if use_field else 0.0
        return dev + config.social_weight * social + 0.3 * prog + 1e4 * hit, hit

    costs, hits = jax.vmap(score)(cands)
    best = jnp.argmin(costs)
    # Nothing safe: stop.
    return jnp.where(jnp.all(hits), jnp.zeros(2), cands[best])


def _nominal(obs, carry: ExpertCarry, robot: RobotConfig, config: ExpertConfig):
    """Pure pursuit of the plan's look-ahead point (the goal itself when it is nearer)."""
    world = obs.privileged
    target = lookahead_point(carry, obs.pose[:2], config.lookahead_m)
    near_goal = jnp.linalg.norm(world.goal - obs.pose[:2]) < config.lookahead_m
    target = jnp.where(near_goal, world.goal, target)
    return pure_pursuit(obs.pose, target, world.goal, robot, config)


def make_expert_policy(robot: RobotConfig, config: ExpertConfig = ExpertConfig(), dt: float = 0.1):
    """The expert as a closed-loop policy `(obs, ExpertCarry) -> (action, ExpertCarry)`."""
    def policy(obs, carry: ExpertCarry):
        return _safety_layer(obs, _nominal(obs, carry, robot, config), carry, robot, config, dt), carry

    return policy


@struct.dataclass
class UnsteadyCarry:
    """An unsteady expert's carry: its plan, its PRNG key and the current steering perturbation."""

    plan: ExpertCarry
    key: jax.Array
    eps: jnp.ndarray


def unsteady_init(world, key, robot: RobotConfig, config: ExpertConfig) -> UnsteadyCarry:
    """The unsteady expert's start: the plan of `world` (`expert_init`), no perturbation yet."""
    return UnsteadyCarry(plan=expert_init(world, robot, config), key=key, eps=jnp.float32(0.0))


def steer_perturbation(key, eps, config: ExpertConfig, dt: float):
    """One step of the unsteady expert's yaw-rate perturbation: (next key, next eps)."""
    rho = math.exp(-dt / config.steer_noise_tau_s)
    key, sub = jax.random.split(key)
    return key, rho * eps + math.sqrt(1.0 - rho * rho) * config.steer_noise * jax.random.normal(sub, ())


def make_unsteady_expert_policy(robot: RobotConfig, config: ExpertConfig, dt: float = 0.1):
    """The expert with `config.steer_noise`: `(obs, UnsteadyCarry) -> (action, UnsteadyCarry)`.

    Each step the perturbation moves as eps' = rho eps + sqrt(1 - rho^2) steer_noise n, n ~ N(0, 1),
    rho = exp(-dt / steer_noise_tau_s) (stationary std `steer_noise`); it is added to the
    pure-pursuit yaw rate (clipped to the robot's limit) before the safety layer, which picks the
    clear command nearest it.
    """
    def policy(obs, carry: UnsteadyCarry):
        key, eps = steer_perturbation(carry.key, carry.eps, config, dt)
        nominal = _nominal(obs, carry.plan, robot, config)
        nominal = nominal.at[1].set(jnp.clip(nominal[1] + eps, -robot.w_max, robot.w_max))
        action = _safety_layer(obs, nominal, carry.plan, robot, config, dt)
        return action, carry.replace(key=key, eps=eps)

    return policy


# ----------------------------------------------------------------------------- danger scenes


@struct.dataclass
class DangerCarry:
    target: jnp.ndarray  # (2,) the point the careless driver heads for


def danger_init(world, key, robot: RobotConfig):
    """Pick an obstacle (box, cylinder or pedestrian) ahead of the start to drive at (jittable)."""
    centers = jnp.concatenate([world.box_center, world.cyl_center, world.ped_pos])
    valid = jnp.concatenate([world.box_valid & (world.box_height > 0.3), world.cyl_valid, world.ped_valid])
    rel = centers - world.start[:2]
    c, s = jnp.cos(world.start[2]), jnp.sin(world.start[2])
    fx = c * rel[:, 0] + s * rel[:, 1]
    fy = -s * rel[:, 0] + c * rel[:, 1]
    dist = jnp.hypot(fx, fy)
    ok = valid & (fx > 1.5) & (jnp.abs(jnp.arctan2(fy, fx)) < 0.7) & (dist < 12.0)
    score = jnp.where(ok, jax.random.uniform(key, dist.shape), -1.0)
    k = jnp.argmax(score)
    fallback = world.start[:2] + 6.0 * jnp.stack([c, s])
    return DangerCarry(target=jnp.where(jnp.any(ok), centers[k], fallback))


def make_danger_policy(robot: RobotConfig, speed: float = 1.0):
    """A careless driver heading straight for `DangerCarry.target` at `speed` (m/s)."""

    def policy(obs, carry: DangerCarry):
        d = carry.target - obs.pose[:2]
        c, s = jnp.cos(obs.pose[2]), jnp.sin(obs.pose[2])
        alpha = jnp.arctan2(-s * d[0] + c * d[1], c * d[0] + s * d[1])
        v = jnp.minimum(speed, robot.v_max)
        return jnp.stack([v, jnp.clip(2.0 * alpha, -robot.w_max, robot.w_max)]), carry

    return policy


def cut_danger_trace(collision_in: np.ndarray, active: np.ndarray, keep_s: float = 1.0, dt: float = 0.1) -> int:
    """Where to cut a danger run: frames [0, n) are kept.

    Args:
      collision_in: (T,) seconds until the recorded action would collide when held (inf if never),
        e.g. from `halo_jax.sim.oracle.time_to_collision`.
      active: (T,) bool, the episode still running.
      keep_s: keep frames until the held action is this close to colliding (s; default 1.0).
    Returns:
      n, the number of frames to keep (>= 1); the run stops before any collision.
    """
    collision_in = np.asarray(collision_in)
    active = np.asarray(active, bool)
    n_active = int(active.sum()) if active.any() else len(active)
    close = np.flatnonzero(collision_in[:n_active] <= keep_s)
    n = int(close[0]) + 1 if len(close) else n_active
    return max(1, min(n, n_active))


# ----------------------------------------------------------------------------- trials


def _check_robot(robot, sim_config):
    if sim_config.robot != robot:
        from halo_jax.errors import InputError

        raise InputError(f"sim_config.robot: {sim_config.robot.name} differs from the expert's robot {robot.name}")


def run_expert(worlds, key, robot: RobotConfig, sim_config=None, config: ExpertConfig = ExpertConfig()):
    """The expert's drive in every stacked world (one jitted, vmapped closed loop).

    Args:
      worlds: stacked Worlds (leading axis N); key: PRNG key.
      robot: the preset; sim_config: a `halo_jax.sim.loop.SimConfig` (default: no camera, this
        robot); config: expert settings.
    Returns:
      (final SimState, Trace), leading axis N; the expert trajectory of trial i is
      `trace.pose[i][trace.active[i]]`.
    """
    from halo_jax.sim.loop import SimConfig

    sim_config = sim_config or SimConfig(robot=robot, camera=None)
    _check_robot(robot, sim_config)
    n = worlds.start.shape[0]
    return _expert_runner(robot, sim_config, config)(worlds, jax.random.split(key, n))


@functools.lru_cache(maxsize=16)
def _expert_runner(robot, sim_config, config):
    """One compiled runner per (robot, sim config, expert config): repeated calls do not retrace."""
    from halo_jax.sim.loop import batched_episodes

    unsteady = config.steer_noise > 0
    policy = (make_unsteady_expert_policy if unsteady else make_expert_policy)(robot, config, sim_config.dt)
    run = batched_episodes(lambda _: policy, sim_config)

    def all_trials(worlds, keys):
        if unsteady:  # the driver's own noise from a key of its own, the loop's keys as they are
            carries = jax.vmap(lambda w, k: unsteady_init(w, jax.random.fold_in(k, 1), robot, config))(worlds, keys)
        else:
            carries = jax.vmap(lambda w: expert_init(w, robot, config))(worlds)
        final, trace, _ = run(worlds, carries, None, keys)
        return final, trace

    return jax.jit(all_trials)


def run_danger(worlds, key, robot: RobotConfig, sim_config=None, keep_s: float = 1.0, speed: float = 1.0):
    """Danger scenes in every stacked world: careless drives at an obstacle, and where to cut them.

    Returns:
      (Trace with leading axis N, n_keep (N,) int: frames to keep per trial, cut `keep_s`
      before the held action would collide; see `cut_danger_trace`).
    """
    from halo_jax.sim.loop import SimConfig, make_episode
    from halo_jax.sim.oracle import time_to_collision

    sim_config = sim_config or SimConfig(robot=robot, camera=None, max_steps=120)
    _check_robot(robot, sim_config)
    n = worlds.start.shape[0]

    def one(world, k):
        k1, k2 = jax.random.split(k)
        carry = danger_init(world, k1, robot)
        _, trace, _ = make_episode(make_danger_policy(robot, speed), sim_config)(world, carry, k2)
        ttc = jax.vmap(lambda p, a, pp, pv: time_to_collision(world, p, a, pp, pv, robot))(
            trace.pose, trace.action, trace.ped_pos, trace.ped_vel)
        return trace, ttc

    trace, ttc = jax.jit(jax.vmap(one))(worlds, jax.random.split(key, n))
    ttc, active = np.asarray(ttc), np.asarray(trace.active)
    n_keep = np.asarray([cut_danger_trace(ttc[i], active[i], keep_s, sim_config.dt) for i in range(n)])
    return trace, n_keep
