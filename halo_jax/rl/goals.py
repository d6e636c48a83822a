"""Hindsight goals for offline transitions (host side, seeded NumPy).

An episode is cut into stretches; a stretch starting at frame i lasts L ~ U{hold_frames} frames
and its goal is the recorded position D ~ N(goal_distance_mean_m, goal_distance_std_m) metres of
path ahead of frame i, D truncated to [goal_distance_min_m, path left in the episode]; with
probability `final_goal_share` it is instead the episode's last recorded position (the drive's
own destination: HER's "final" strategy). A stretch also ends where its goal is reached (s_t+1
within goal_tolerance_m: done = 1 there). Goals are given to the policies in the robot frame as
(distance m, bearing rad).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from halo_jax.rl.transitions import TransitionConfig

__all__ = ["goal_in_frame", "hindsight_goals", "future_paths"]


def goal_in_frame(goal_world, pose):
    """World goal (..., 2) seen from pose (..., 3) -> (xy (..., 2) robot frame, (distance, bearing) (..., 2))."""
    dx = goal_world[..., 0] - pose[..., 0]
    dy = goal_world[..., 1] - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    xy = np.stack([lx, ly], axis=-1)
    polar = np.stack([np.hypot(lx, ly), np.arctan2(ly, lx)], axis=-1)
    return xy.astype(np.float32), polar.astype(np.float32)


def hindsight_goals(pose, config: "TransitionConfig", rng: np.random.Generator):
    """One world goal per transition t = 0..T-2 of an episode, and done flags.

    Args:
      pose: (T, 3) x, y, yaw of the recording.
      config: goal distance and hold parameters.
      rng: NumPy generator (host-side data preparation).
    Returns:
      goal_world (T-1, 2) float64 and done (T-1,) float32 (1 where pose t+1 reaches the goal).
    """
    pose = np.asarray(pose, np.float64)
    t_len = pose.shape[0]
    step = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
    arc = np.concatenate([[0.0], np.cumsum(step)])
    goals = np.zeros((max(t_len - 1, 0), 2))
    done = np.zeros((max(t_len - 1, 0),), np.float32)
    i = 0
    lo_h, hi_h = config.hold_frames
    while i < t_len - 1:
        left = arc[-1] - arc[i]
        dist = rng.normal(config.goal_distance_mean_m, config.goal_distance_std_m)
        dist = float(np.clip(dist, min(config.goal_distance_min_m, left), left))
        j = int(np.searchsorted(arc, arc[i] + dist - 1e-9, side="left"))
        j = min(max(j, i + 1), t_len - 1)
        # The extra draw only when the share is set, so a share of 0 keeps the goals of before.
        if config.final_goal_share > 0 and rng.random() < config.final_goal_share:
            j = t_len - 1
        g = pose[j, :2]
        hold = int(rng.integers(lo_h, hi_h + 1))
        end = min(i + hold, t_len - 1)
        t = i
        while t < end:
            goals[t] = g
            if np.hypot(*(pose[t + 1, :2] - g)) <= config.goal_tolerance_m:
                done[t] = 1.0
                t += 1
                break
            t += 1
        i = t
    return goals, done


def future_paths(stamps, pose, config: "TransitionConfig"):
    """Recorded path of the next horizon seconds in each frame's robot frame: (T, S+1, 2), (T,) bool."""
    s = config.future_steps
    t_rel = np.arange(s + 1) * config.future_dt_s
    out = np.zeros((len(stamps), s + 1, 2), np.float32)
    has = stamps + config.future_horizon_s <= stamps[-1] + 1e-6
    for t in range(len(stamps)):
        q = stamps[t] + t_rel
        x = np.interp(q, stamps, pose[:, 0])
        y = np.interp(q, stamps, pose[:, 1])
        xy, _ = goal_in_frame(np.stack([x, y], -1), np.broadcast_to(pose[t], (s + 1, 3)))
        out[t] = xy
    return out, has

