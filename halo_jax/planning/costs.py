"""Navigation costs shared by the DWA planners and the offline-RL reward relabelling.

Every candidate action (v, omega) is held from the robot's current pose for `horizon_s`
(exact arcs, `halo_jax.geometry.rollout_unicycle`), giving poses at t = 0, dt, ..., T dt.
The four terms of the paper's hand-engineered reward (appendix, "Hand-Engineered Reward")
are then, per candidate:

- goal distance ``d_goal``: Euclidean distance from the rolled-out end point (x_T, y_T) to
  the goal (m).
- heading error ``theta_err``: |wrap(theta_T - atan2(g_y - y_T, g_x - x_T))| in [0, pi]
  (rad): the absolute, wrapped difference between the final heading and the bearing from
  the final point to the goal. 0 when the end point is on the goal (no bearing exists).
  The paper says "difference between the final trajectory angle and the goal orientation";
  our goals are positions, so the goal orientation is the bearing to it (ours).
- obstacle cost ``c_obs``: exp(obstacle_scale_m / clearance) - 1 >= 0, where clearance is
  the distance between the swept corridor and the nearest scan point: the smallest distance
  from any sampled pose t = dt..T (10 samples for 1 s at 0.1 s) to any valid scan point,
  minus the robot's half width (so 0 at contact). It is 0 with nothing in sight, about
  1.7 at clearance = scale, and grows without bound towards contact. A candidate whose
  sampled path comes within the half width of a scan point collides: c_obs =
  `collision_cost` (+inf by default). The paper only says "an exponential penalty ...
  weighting inversely with distance"; exp(scale / clearance) is our reading of both words,
  chosen over the bounded exp(-clearance / scale) because with the appendix's weights a
  bounded term (at most 1/8) never outweighs the heading term, and the closed-loop DWA then
  grazes obstacles (measured: docs/planning.md).
- smoothness ``smooth``: ||a - a_prev||_2 (the paper's L2 norm, in mixed units as the paper
  writes it).

hand_engineered_reward = -(1/5 d_goal + 1.0 theta_err + 1/8 c_obs + 1.0 smooth) with the
appendix's weights in `RewardWeights`.

Frames: everything here is in the robot frame (x forward, y left, theta ccw), goal included.
Scans are 2-D ranges (B,) at angles (B,) (rad, ccw from x) measured from the robot origin; a
beam whose range is not finite or not > 0 is "no return" and is ignored.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from halo_jax.geometry import rollout_unicycle

__all__ = [
    "CostConfig",
    "RewardWeights",
    "NavigationCosts",
    "rollout_candidates",
    "goal_distance",
    "heading_error",
    "smoothness",
    "scan_points",
    "corridor_clearance",
    "obstacle_cost",
    "navigation_costs",
    "navigation_costs_from_points",
    "hand_engineered_reward",
    "combine_costs",
]


@dataclasses.dataclass(frozen=True)
class RewardWeights:
    """Weights of the hand-engineered reward (all from the paper's appendix).

    Attributes:
      goal: lambda_goal, per metre of end-point goal distance (paper: 1/5).
      head: lambda_head, per radian of heading error (paper: 1.0).
      obs: lambda_obs, per unit of obstacle cost (paper: 1/8).
      smooth: lambda_smooth, per unit of ||a - a_prev|| (paper: 1.0).
    """

    goal: float = 1.0 / 5.0
    head: float = 1.0
    obs: float = 1.0 / 8.0
    smooth: float = 1.0


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """How candidates are rolled out and how the obstacle term is shaped.

    Attributes:
      horizon_s: how long each candidate is held (s; default 1.0: the appendix's DWA horizon).
      rollout_dt: spacing of the sampled poses (s; default 0.1: ours, 10 samples per second,
        so a 2 m/s path is sampled every 0.2 m, less than a Jackal's width).
      obstacle_scale_m: length scale of exp(scale / clearance) - 1 (m; default 0.35: ours,
        tuned in closed loop so the DWA passes a disc straight ahead with 0.1-0.3 m to spare).
      collision_cost: c_obs of a colliding candidate (default +inf: ours, "a collision is
        infinite cost"; the RL relabelling may set a finite penalty so targets stay finite).
    """

    horizon_s: float = 1.0
    rollout_dt: float = 0.1
    obstacle_scale_m: float = 0.35
    collision_cost: float = math.inf

    @property
    def steps(self) -> int:
        """Number of sampled poses after the start (T)."""
        return int(round(self.horizon_s / self.rollout_dt))


class NavigationCosts(NamedTuple):
    """Per-candidate cost terms, each (A,) float32 (collision bool)."""

    d_goal: jnp.ndarray
    theta_err: jnp.ndarray
    c_obs: jnp.ndarray
    smooth: jnp.ndarray
    collision: jnp.ndarray
    clearance: jnp.ndarray


def rollout_candidates(actions, config: CostConfig = CostConfig()) -> jnp.ndarray:
    """Exact-arc rollouts of every candidate from the origin.

    Args:
      actions: (A, 2) (v m/s, omega rad/s).
      config: horizon and sample spacing (static).
    Returns:
      (A, T+1, 3) poses (x, y, theta) at t = 0, dt, ..., T dt.
    """
    actions = jnp.asarray(actions, jnp.float32)
    return jax.vmap(lambda a: rollout_unicycle(a, config.horizon_s, config.rollout_dt))(actions)


def goal_distance(end_pose, goal) -> jnp.ndarray:
    """||(x_T, y_T) - goal||: end_pose (..., 3) or (..., 2), goal (2,) -> (...,) m."""
    d = end_pose[..., :2] - goal
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def heading_error(end_pose, goal) -> jnp.ndarray:
    """|wrap(theta_T - bearing from (x_T, y_T) to goal)| in [0, pi]: end_pose (..., 3) -> (...,) rad.

    0 where the end point is within 1e-6 m of the goal (the bearing is undefined there).
    """
    dx = goal[0] - end_pose[..., 0]
    dy = goal[1] - end_pose[..., 1]
    at_goal = dx * dx + dy * dy < 1e-12
    bearing = jnp.arctan2(jnp.where(at_goal, 0.0, dy), jnp.where(at_goal, 1.0, dx))
    diff = end_pose[..., 2] - bearing
    err = jnp.abs(jnp.arctan2(jnp.sin(diff), jnp.cos(diff)))
    return jnp.where(at_goal, 0.0, err)


def smoothness(actions, prev_action) -> jnp.ndarray:
    """||a - a_prev||_2: actions (..., 2), prev_action (2,) -> (...,)."""
    d = actions - prev_action
    return jnp.sqrt(jnp.sum(d * d, axis=-1))


def scan_points(ranges, angles):
    """Scan to robot-frame points.

    Args:
      ranges: (B,) m; not finite or <= 0 means no return.
      angles: (B,) rad, ccw from the robot's x axis.
    Returns:
      points (B, 2) float32 (0 where invalid) and valid (B,) bool.
    """
    ranges = jnp.asarray(ranges, jnp.float32)
    angles = jnp.asarray(angles, jnp.float32)
    valid = jnp.isfinite(ranges) & (ranges > 0)
    r = jnp.where(valid, ranges, 0.0)
    return jnp.stack([r * jnp.cos(angles), r * jnp.sin(angles)], axis=-1), valid


def corridor_clearance(paths_xy, points, valid, half_width_m: float) -> jnp.ndarray:
    """Distance between each swept corridor and the nearest valid scan point.

    All (A, T, B) sample-to-point distances are formed, as squared distances expanded to
    |p|^2 - 2 p.q + |q|^2 so that the A*T x B cross term is one (A*T, 3) x (3, B) matmul
    followed by a min over B (faster on CPU than the broadcast difference, and small enough
    that XLA does not split it across threads; the times are in docs/planning.md). In float32
    the expansion is off by ~1e-5 m at 10 m ranges, far below the scan's own noise.

    Args:
      paths_xy: (A, T, 2) sampled path points.
      points: (B, 2) scan points (finite; zeros where invalid); valid: (B,) bool.
      half_width_m: the robot's half width (m).
    Returns:
      (A,) min over samples and points of the centre-line distance, minus half_width_m
      (<= 0: the corridor touches a point; +inf with no valid point).
    """
    n_cand, n_t, _ = paths_xy.shape
    p = paths_xy.reshape(n_cand * n_t, 2)
    q2 = jnp.where(valid, jnp.sum(points * points, axis=-1), jnp.inf)  # (B,)
    lhs = jnp.concatenate([-2.0 * p, jnp.ones((p.shape[0], 1), p.dtype)], axis=1)  # (A*T, 3)
    rhs = jnp.stack([points[:, 0], points[:, 1], q2], axis=0)  # (3, B)
    cross = jnp.matmul(lhs, rhs, precision=jax.lax.Precision.HIGHEST)  # (A*T, B): |q|^2 - 2 p.q
    d2 = jnp.min(cross, axis=1) + jnp.sum(p * p, axis=-1)
    dmin = jnp.sqrt(jnp.maximum(d2, 0.0)).reshape(n_cand, n_t).min(axis=1)
    return dmin - half_width_m


def obstacle_cost(clearance, config: CostConfig = CostConfig()):
    """exp(scale / clearance) - 1 and the collision flag (clearance <= 0): (A,) -> ((A,), (A,) bool).

    Capped at config.collision_cost (so a finite collision cost also bounds near misses);
    +inf clearance (no valid point) gives 0.
    """
    collision = clearance <= 0.0
    ratio = config.obstacle_scale_m / jnp.maximum(clearance, 1e-6)
    c = jnp.minimum(jnp.expm1(jnp.minimum(ratio, 80.0)), config.collision_cost)
    return jnp.where(collision, config.collision_cost, c), collision


def navigation_costs_from_points(actions, goal, points, valid, prev_action, *, robot_width_m: float,
                                 config: CostConfig = CostConfig()) -> NavigationCosts:
    """All cost terms of every candidate, scan given as robot-frame points.

    Args:
      actions: (A, 2) candidates (v, omega).
      goal: (2,) goal position in the robot frame (m).
      points: (B, 2) scan points in the robot frame; valid: (B,) bool.
      prev_action: (2,) the previous command.
      robot_width_m: body width (m, static); the corridor's half width is half of it.
      config: rollout and obstacle shaping (static).
    Returns:
      NavigationCosts of (A,) arrays.
    """
    actions = jnp.asarray(actions, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    prev_action = jnp.asarray(prev_action, jnp.float32)
    poses = rollout_candidates(actions, config)  # (A, T+1, 3)
    end = poses[:, -1, :]
    clearance = corridor_clearance(poses[:, 1:, :2], points, valid, 0.5 * robot_width_m)
    c_obs, collision = obstacle_cost(clearance, config)
    return NavigationCosts(
        d_goal=goal_distance(end, goal),
        theta_err=heading_error(end, goal),
        c_obs=c_obs,
        smooth=smoothness(actions, prev_action),
        collision=collision,
        clearance=clearance,
    )


def navigation_costs(actions, goal, scan_ranges, scan_angles, prev_action, *, robot_width_m: float,
                     config: CostConfig = CostConfig()) -> NavigationCosts:
    """All cost terms of every candidate from a 2-D scan.

    Args:
      actions: (A, 2); goal: (2,) robot frame; scan_ranges, scan_angles: (B,);
      prev_action: (2,); robot_width_m: body width (m, static); config: static.
    Returns:
      NavigationCosts of (A,) arrays.
    """
    points, valid = scan_points(scan_ranges, scan_angles)
    return navigation_costs_from_points(actions, goal, points, valid, prev_action,
                                        robot_width_m=robot_width_m, config=config)


def combine_costs(costs: NavigationCosts, weights: RewardWeights = RewardWeights(), *,
                  obstacle: bool = True) -> jnp.ndarray:
    """Weighted cost sum: w_goal d_goal + w_head theta_err (+ w_obs c_obs) + w_smooth smooth, (A,)."""
    total = weights.goal * costs.d_goal + weights.head * costs.theta_err + weights.smooth * costs.smooth
    if obstacle:
        total = total + weights.obs * costs.c_obs
    return total


def hand_engineered_reward(actions, goal, scan_ranges, scan_angles, prev_action, *, robot_width_m: float,
                           weights: RewardWeights = RewardWeights(),
                           config: CostConfig = CostConfig()) -> jnp.ndarray:
    """The paper's hand-engineered reward of every candidate action.

    R = -(1/5 d_goal + 1.0 theta_err + 1/8 c_obs + 1.0 ||a - a_prev||) (appendix weights).

    Args:
      actions: (A, 2) candidate actions (v m/s, omega rad/s).
      goal: (2,) goal position in the robot frame (m).
      scan_ranges: (B,) m (not finite or <= 0: no return); scan_angles: (B,) rad.
      prev_action: (2,) previous action.
      robot_width_m: body width (m, static).
      weights, config: static.
    Returns:
      (A,) float32 rewards; -inf (or -w_obs * config.collision_cost) for colliding candidates.
    """
    costs = navigation_costs(actions, goal, scan_ranges, scan_angles, prev_action,
                             robot_width_m=robot_width_m, config=config)
    return -combine_costs(costs, weights, obstacle=True)
