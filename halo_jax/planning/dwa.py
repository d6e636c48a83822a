"""Jitted Dynamic Window Approach (DWA) planners: plain (LiDAR) and HALO+DWA.

One control step (5 Hz, the appendix's rate):

1. The dynamic window: the (v, omega) reachable from the current (v, omega) within one control
   period under the robot's acceleration limits, intersected with its velocity limits.
2. n_v x n_w candidates spaced evenly in it (5 x 5 = 25: the appendix's 25 samples), row-major,
   v then omega (index = i_v * n_w + i_w).
3. Every candidate held for the 1.0 s horizon on an exact arc and scored in one batched call:
   - `make_dwa`:      J = 1/5 d_goal + theta_err + ||a - a_prev|| + 1/8 c_obs + k_v (1 - v / v_max)
                      (LiDAR obstacle term; a collision is +inf)
   - `make_halo_dwa`: J = 1/5 d_goal + theta_err + ||a - a_prev|| + k_v (1 - v / v_max) - lambda_halo R_HALO(s, a)
     (the appendix's J = J_DWA(without obstacle) - lambda_halo R_HALO, lambda_halo = 1/5).
   k_v (`DWAConfig.velocity`, ours) is the classic DWA velocity objective; see DWAConfig.
4. The arg-min candidate is the command. If every candidate is infinite (plain DWA: all collide)
   the command is an emergency brake (lowest v of the window, omega nearest 0) and
   info["blocked"] is True.

A step is a pure function `step(state, observation, goal) -> (action, info)`:
  state: (5,) float32 [x, y, theta, v, omega]: the pose in the world frame and the current
    velocity, which is also a_prev of the smoothness term (in the kinematic loop the robot
    does exactly what it was told, so measured = last command).
  observation: plain DWA: the scan ranges (B,) at the angles given to `make_dwa`;
    HALO+DWA: whatever `reward_fn` takes (features, an image, ...).
  goal: (2,) goal position in the world frame.
Jit it once (`jax.jit(step)`), or get an ahead-of-time executable with `compile_step`.

`make_closed_loop` runs steps in a `lax.scan` on a kinematic unicycle (the simulator's loop);
`circle_world_scan` / `circle_world_clearance` give a static world of discs for it.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import rollout_unicycle
from halo_jax.planning.costs import (CostConfig, RewardWeights, combine_costs,
                                     navigation_costs_from_points, scan_points)
from halo_jax.robots import RobotConfig

__all__ = [
    "DWAConfig",
    "dynamic_window",
    "make_dwa",
    "make_halo_dwa",
    "compile_step",
    "to_robot_frame",
    "advance_pose",
    "ClosedLoop",
    "make_closed_loop",
    "circle_world_scan",
    "circle_world_clearance",
]

RewardFn = Callable[[object, jnp.ndarray], jnp.ndarray]


@dataclasses.dataclass(frozen=True)
class DWAConfig:
    """Planner settings (static: changing one recompiles).

    Attributes:
      n_v: linear-velocity samples across the window (default 5: appendix, 25 = 5 x 5 samples).
      n_w: angular-velocity samples across the window (default 5: appendix).
      control_hz: control rate (Hz; default 5.0: appendix). The window spans one period.
      lambda_halo: weight of the HALO reward in HALO+DWA (default 1/5: appendix).
      velocity: weight k_v of the classic DWA velocity objective k_v (1 - v / v_max)
        (dimensionless; default 12.0: ours, Fox et al. 1997's "velocity" term, tuned in closed
        loop). Needed because with the appendix's weights alone a robot at rest never starts
        (over the 1 s horizon each m/s gains 1/5 in goal distance but costs 1.0 in smoothness),
        and a weak one makes the planner brake in front of an obstacle instead of swerving,
        then stay stuck there (measured: docs/planning.md). 0 gives the paper's terms exactly.
      weights: the hand-engineered weights (appendix: 1/5, 1.0, 1/8, 1.0).
      costs: rollout horizon (1.0 s: appendix), sample spacing and obstacle shaping (ours).
      goal_tolerance_m: the closed loop stops within this distance of the goal (m; default 0.3: ours).
    """

    n_v: int = 5
    n_w: int = 5
    control_hz: float = 5.0
    lambda_halo: float = 1.0 / 5.0
    velocity: float = 12.0
    weights: RewardWeights = RewardWeights()
    costs: CostConfig = CostConfig()
    goal_tolerance_m: float = 0.3

    def __post_init__(self):
        if self.n_v < 1 or self.n_w < 1:
            raise ValueError(f"DWAConfig.n_v/n_w: need >= 1 samples, got {self.n_v} x {self.n_w}")
        if not self.control_hz > 0:
            raise ValueError(f"DWAConfig.control_hz: must be > 0, got {self.control_hz}")

    @property
    def control_dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_hz

    @property
    def n_candidates(self) -> int:
        return self.n_v * self.n_w


def _window_bounds(velocity, robot: RobotConfig, dt: float):
    """(v_lo, v_hi, w_lo, w_hi) of the dynamic window around velocity (2,)."""
    v, w = velocity[0], velocity[1]
    v_hi = jnp.minimum(robot.v_max, v + robot.acc_v * dt)
    v_lo = jnp.maximum(robot.v_min, v - robot.acc_v * dt)
    w_hi = jnp.minimum(robot.w_max, w + robot.acc_w * dt)
    w_lo = jnp.maximum(-robot.w_max, w - robot.acc_w * dt)
    # A current velocity outside the limits (noisy odometry) would give an empty window:
    # collapse it onto the nearest limit instead.
    v_lo = jnp.minimum(v_lo, v_hi)
    w_lo = jnp.minimum(w_lo, w_hi)
    return v_lo, v_hi, w_lo, w_hi


def _fractions(n: int) -> np.ndarray:
    """n evenly spaced fractions of the window, 0..1 (0.5 for a single sample)."""
    return np.full((1,), 0.5, np.float32) if n == 1 else np.linspace(0.0, 1.0, n, dtype=np.float32)


def dynamic_window(velocity, robot: RobotConfig, config: DWAConfig = DWAConfig()) -> jnp.ndarray:
    """The candidate grid of the dynamic window.

    Args:
      velocity: (2,) current (v m/s, omega rad/s).
      robot: limits (static).
      config: n_v, n_w and the control period (static).
    Returns:
      (n_v * n_w, 2) float32 candidates, row-major (v outer, omega inner), both ascending.
    """
    velocity = jnp.asarray(velocity, jnp.float32)
    v_lo, v_hi, w_lo, w_hi = _window_bounds(velocity, robot, config.control_dt)
    fv = jnp.asarray(_fractions(config.n_v))
    fw = jnp.asarray(_fractions(config.n_w))
    vs = v_lo + (v_hi - v_lo) * fv
    ws = w_lo + (w_hi - w_lo) * fw
    vv = jnp.repeat(vs, config.n_w)
    ww = jnp.tile(ws, config.n_v)
    return jnp.stack([vv, ww], axis=-1)


def to_robot_frame(pose, point) -> jnp.ndarray:
    """World point (2,) in the frame of the robot at world pose (3,): -> (2,)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = point - pose[:2]
    return jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def advance_pose(pose, action, dt: float) -> jnp.ndarray:
    """World pose (3,) after holding action (2,) for dt seconds (exact arc): -> (3,)."""
    local = rollout_unicycle(action, dt, dt)[-1]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = pose[0] + c * local[0] - s * local[1]
    y = pose[1] + s * local[0] + c * local[1]
    theta = pose[2] + local[2]
    theta = jnp.arctan2(jnp.sin(theta), jnp.cos(theta))
    return jnp.stack([x, y, theta])


def _velocity_cost(candidates, robot: RobotConfig, config: DWAConfig):
    """k_v (1 - v / v_max) of every candidate: (A, 2) -> (A,)."""
    return config.velocity * (1.0 - candidates[:, 0] / robot.v_max)


def _select(candidates, costs, v_lo, w_lo, w_hi):
    """Arg-min candidate, or the emergency brake when no candidate has a finite cost."""
    costs = jnp.where(jnp.isnan(costs), jnp.inf, costs)
    index = jnp.argmin(costs)
    blocked = ~jnp.isfinite(costs[index])
    brake = jnp.stack([v_lo, jnp.clip(0.0, w_lo, w_hi)])
    action = jnp.where(blocked, brake, candidates[index])
    return action, index, blocked


def _check_state(state, goal):
    state = jnp.asarray(state, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    if state.shape != (5,):
        raise ValueError(f"state: expected shape (5,) [x, y, theta, v, omega], got {state.shape}")
    if goal.shape != (2,):
        raise ValueError(f"goal: expected shape (2,) world (x, y), got {goal.shape}")
    return state, goal


def make_dwa(config: DWAConfig, robot: RobotConfig, scan_angles) -> Callable:
    """Plain DWA with the LiDAR obstacle term.

    Args:
      config, robot: static settings.
      scan_angles: (B,) beam angles (rad, robot frame); fixed for the LiDAR, so the beam
        directions are computed once here and baked into the compiled step.
    Returns:
      step(state (5,), scan_ranges (B,), goal (2,) world) -> (action (2,), info) with info
      {"index": int32 chosen candidate, "blocked": bool, "costs": (A,), "candidates": (A, 2)}.
    """
    angles = np.asarray(scan_angles, np.float32).reshape(-1)
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=-1).astype(np.float32)  # (B, 2)
    n_beams = angles.shape[0]

    def step(state, scan_ranges, goal):
        state, goal = _check_state(state, goal)
        ranges = jnp.asarray(scan_ranges, jnp.float32)
        if ranges.shape != (n_beams,):
            raise ValueError(f"scan_ranges: expected shape ({n_beams},), got {ranges.shape}")
        valid = jnp.isfinite(ranges) & (ranges > 0)
        points = jnp.where(valid, ranges, 0.0)[:, None] * directions
        velocity = state[3:5]
        candidates = dynamic_window(velocity, robot, config)
        v_lo, _, w_lo, w_hi = _window_bounds(velocity, robot, config.control_dt)
        terms = navigation_costs_from_points(candidates, to_robot_frame(state[:3], goal), points, valid,
                                             velocity, robot_width_m=robot.width_m, config=config.costs)
        costs = combine_costs(terms, config.weights, obstacle=True) + _velocity_cost(candidates, robot, config)
        action, index, blocked = _select(candidates, costs, v_lo, w_lo, w_hi)
        return action, {"index": index.astype(jnp.int32), "blocked": blocked, "costs": costs,
                        "candidates": candidates}

    return step


def make_halo_dwa(config: DWAConfig, robot: RobotConfig, reward_fn: RewardFn) -> Callable:
    """HALO+DWA: goal, heading and smoothness terms minus lambda_halo times the learned reward.

    Args:
      config, robot: static settings.
      reward_fn: reward_fn(observation, actions (A, 2)) -> (A,) HALO rewards (higher = more
        preferred); an exported reward bundle's scorer or a live RewardModel closed over its
        parameters. It is traced into the step, so it must be jittable.
    Returns:
      step(state (5,), observation, goal (2,) world) -> (action (2,), info) with info
      {"index", "blocked", "costs" (A,), "candidates" (A, 2), "reward" (A,)}.
    """
    no_points = jnp.zeros((1, 2), jnp.float32)
    no_valid = jnp.zeros((1,), bool)

    def step(state, observation, goal):
        state, goal = _check_state(state, goal)
        velocity = state[3:5]
        candidates = dynamic_window(velocity, robot, config)
        v_lo, _, w_lo, w_hi = _window_bounds(velocity, robot, config.control_dt)
        # No LiDAR: the obstacle term is dropped (J_DWA without obstacle), so no scan points.
        terms = navigation_costs_from_points(candidates, to_robot_frame(state[:3], goal), no_points, no_valid,
                                             velocity, robot_width_m=robot.width_m, config=config.costs)
        reward = jnp.asarray(reward_fn(observation, candidates), jnp.float32)
        if reward.shape != (candidates.shape[0],):
            raise ValueError(f"reward_fn: expected ({candidates.shape[0]},) rewards, got {reward.shape}")
        costs = (combine_costs(terms, config.weights, obstacle=False) + _velocity_cost(candidates, robot, config)
                 - config.lambda_halo * reward)
        action, index, blocked = _select(candidates, costs, v_lo, w_lo, w_hi)
        return action, {"index": index.astype(jnp.int32), "blocked": blocked, "costs": costs,
                        "candidates": candidates, "reward": reward}

    return step


def compile_step(step: Callable, state, observation, goal):
    """Ahead-of-time executable of a step for these argument shapes and dtypes.

    `jax.jit(step).lower(...).compile()`: calling the result skips tracing and the cache
    lookup of `jax.jit`; it accepts only arguments of the same shapes and dtypes.
    """
    return jax.jit(step).lower(state, observation, goal).compile()


class ClosedLoop(NamedTuple):
    """Result of a closed-loop run of N control steps.

    states: (N+1, 5) [x, y, theta, v, omega] world, including the start.
    actions: (N, 2) commands (zero once the goal is reached).
    reached: (N,) bool, True from the step that brings the robot within tolerance onward.
    blocked: (N,) bool, the planner found no finite-cost candidate.
    """

    states: jnp.ndarray
    actions: jnp.ndarray
    reached: jnp.ndarray
    blocked: jnp.ndarray


def make_closed_loop(step: Callable, observe: Callable, config: DWAConfig, n_steps: int) -> Callable:
    """A kinematic closed loop: observe, plan, hold the command for one control period.

    Args:
      step: a planner step (`make_dwa` / `make_halo_dwa`), un-jitted (it is traced into the scan).
      observe: observe(pose (3,) world) -> the step's observation (e.g. `circle_world_scan`).
      config: control period and goal tolerance (static).
      n_steps: control steps (static).
    Returns:
      run(state0 (5,), goal (2,) world) -> ClosedLoop; jit it once.
    """
    dt = config.control_dt
    tol = config.goal_tolerance_m

    def run(state0, goal):
        state0 = jnp.asarray(state0, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)

        def body(carry, _):
            state, done = carry
            action, info = step(state, observe(state[:3]), goal)
            action = jnp.where(done, jnp.zeros(2, jnp.float32), action)
            moved = jnp.concatenate([advance_pose(state[:3], action, dt), action])
            new_state = jnp.where(done, state, moved)
            reached = done | (jnp.linalg.norm(new_state[:2] - goal) <= tol)
            return (new_state, reached), (new_state, action, reached, info["blocked"] & ~done)

        (_, _), (states, actions, reached, blocked) = jax.lax.scan(
            body, (state0, jnp.linalg.norm(state0[:2] - goal) <= tol), None, length=n_steps)
        return ClosedLoop(jnp.concatenate([state0[None], states]), actions, reached, blocked)

    return run


def circle_world_scan(centers, radii, scan_angles, range_max: float = 10.0) -> Callable:
    """A LiDAR in a static world of discs (exact ray-circle intersection).

    Args:
      centers: (K, 2) disc centres (world, m); radii: (K,) m.
      scan_angles: (B,) beam angles in the robot frame (rad).
      range_max: returned where a beam hits nothing within it (m).
    Returns:
      observe(pose (3,) world) -> ranges (B,) float32; a sensor inside a disc reads 1e-3 m.
    """
    centers = jnp.asarray(centers, jnp.float32).reshape(-1, 2)
    radii = jnp.asarray(radii, jnp.float32).reshape(-1)
    angles = jnp.asarray(scan_angles, jnp.float32).reshape(-1)

    def observe(pose):
        a = pose[2] + angles
        d = jnp.stack([jnp.cos(a), jnp.sin(a)], axis=-1)  # (B, 2)
        f = pose[:2] - centers  # (K, 2)
        b = d @ f.T  # (B, K)
        c = jnp.sum(f * f, axis=-1) - radii ** 2  # (K,)
        disc = b * b - c
        t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
        hit = (disc >= 0) & (t > 0)
        t = jnp.where(c < 0, 1e-3, jnp.where(hit, t, range_max))
        return jnp.min(t, axis=-1, initial=range_max)  # no discs: nothing hit

    return observe


def circle_world_clearance(centers, radii) -> Callable:
    """clearance(points (..., 2) world) -> (...,) distance to the nearest disc surface (m, < 0 inside)."""
    centers = jnp.asarray(centers, jnp.float32).reshape(-1, 2)
    radii = jnp.asarray(radii, jnp.float32).reshape(-1)

    def clearance(points):
        d = jnp.linalg.norm(points[..., None, :] - centers, axis=-1) - radii
        return jnp.min(d, axis=-1, initial=jnp.inf)

    return clearance
