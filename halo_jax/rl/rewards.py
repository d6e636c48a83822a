"""Rewards that relabel offline transitions (jitted, batched over frames and candidate actions).

    halo = -(w_goal d_goal + w_head theta_err) + lambda_halo R_HALO(s, a)
    her  = hand_engineered_reward(a, goal, the frame's LiDAR scan, a_prev)

with d_goal / theta_err of the action's exact-arc rollout (`halo_jax.planning.costs`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable

import numpy as np

from halo_jax.errors import InputError
from halo_jax.planning.costs import CostConfig, RewardWeights

if TYPE_CHECKING:
    from halo_jax.rl.transitions import Transitions

__all__ = ["RewardConfig", "make_reward_fn", "relabel"]


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Which reward relabels the transitions, with the paper appendix's weights.

    Attributes:
      kind: 'halo' (learned reward + goal terms) or 'her' (hand-engineered with the LiDAR scan).
      weights: lambda_goal 1/5, lambda_head 1.0, lambda_obs 1/8, lambda_smooth 1.0 (paper).
      halo_weight: lambda_halo (paper: 1/5).
      costs: rollout horizon / spacing and obstacle shaping of the geometric terms (defaults of
        `CostConfig`: 1 s, the appendix's DWA horizon), except a finite collision cost (ours:
        10, so that Q targets stay finite: a colliding action gets -1/8 * 10 = -1.25).
      chunk: frames relabelled per jitted call (ours: 256).
    """

    kind: str = "halo"
    weights: RewardWeights = RewardWeights()
    halo_weight: float = 1.0 / 5.0
    costs: CostConfig = CostConfig(collision_cost=10.0)
    chunk: int = 256

    def __post_init__(self):
        if self.kind not in ("halo", "her"):
            raise ValueError(f"RewardConfig.kind: expected 'halo' or 'her', got {self.kind!r}")


def make_reward_fn(config: RewardConfig, *, robot_width_m: float, score: Callable | None = None):
    """Jitted batched reward: (features (B,P,d), actions (B,A,2) physical, goal_xy (B,2),
    scan (B,NB), angles (NB,), prev_action (B,2)) -> (B, A) float32.

    `score(features, actions) -> (B, A)` is the exported HALO reward (`halo_jax.export.load_reward`);
    required for kind 'halo'. `features` / `scan` may be None for the kind that does not read them.
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.planning.costs import goal_distance, hand_engineered_reward, heading_error, rollout_candidates

    w = config.weights
    if config.kind == "halo":
        if score is None:
            raise InputError("reward: kind 'halo' needs a reward bundle (--reward-bundle)")

        @jax.jit
        def geometric(actions, goal_xy):
            def one(a, g):
                end = rollout_candidates(a, config.costs)[:, -1, :]
                return -(w.goal * goal_distance(end, g) + w.head * heading_error(end, g))

            return jax.vmap(one)(actions, goal_xy)

        def fn(features, actions, goal_xy, scan, angles, prev_action):
            return geometric(actions, goal_xy) + config.halo_weight * jnp.asarray(score(features, actions), jnp.float32)

        return fn

    @jax.jit
    def fn_her(actions, goal_xy, scan, angles, prev_action):
        def one(a, g, r, p):
            return hand_engineered_reward(a, g, r, angles, p, robot_width_m=robot_width_m, weights=w, config=config.costs)

        return jax.vmap(one)(actions, goal_xy, scan, prev_action)

    def fn(features, actions, goal_xy, scan, angles, prev_action):
        if scan is None:
            raise InputError("reward: kind 'her' needs LiDAR scans (scan.npz) in every episode")
        return fn_her(actions, goal_xy, scan, angles, prev_action)

    return fn


def relabel(transitions: "Transitions", bank, reward_fn, config: RewardConfig, *, scans=None, scan_angles=None,
            progress: Callable | None = None) -> "Transitions":
    """Fill `reward` (and `grid_rewards`) chunk by chunk with `reward_fn` (see `make_reward_fn`).

    bank: (F, P, d) features; scans: (F, NB) ranges per bank row or None; scan_angles: (NB,).
    """
    n = len(transitions)
    grid = transitions.grid_actions is not None
    reward = np.zeros((n,), np.float32)
    grid_rewards = np.zeros(transitions.grid_actions.shape[:2], np.float32) if grid else None
    for start in range(0, n, config.chunk):
        sl = slice(start, min(n, start + config.chunk))
        rows = transitions.frame[sl]
        actions = transitions.grid_actions[sl] if grid else transitions.action[sl][:, None, :]
        # Pad to a fixed chunk so the jitted function compiles once.
        m = actions.shape[0]
        pad = config.chunk - m

        def padded(x):
            return None if x is None else np.concatenate([x, np.repeat(x[-1:], pad, 0)], 0) if pad else x

        feats = padded(np.asarray(bank[rows])) if config.kind == "halo" else None
        scan = padded(np.asarray(scans[rows], np.float32)) if scans is not None else None
        r = np.asarray(reward_fn(feats, padded(actions), padded(transitions.goal_xy[sl]), scan,
                                 None if scan_angles is None else np.asarray(scan_angles, np.float32),
                                 padded(transitions.prev_action[sl])))[:m]
        if not np.isfinite(r).all():
            raise InputError("reward: relabelling produced non-finite rewards (check the reward bundle and scans)")
        if grid:
            grid_rewards[sl] = r
            # The recorded action is the grid's reference (index size // 2).
            reward[sl] = r[:, r.shape[1] // 2]
        else:
            reward[sl] = r[:, 0]
        if progress is not None:
            progress(m)
    return dataclasses.replace(transitions, reward=reward, grid_rewards=grid_rewards)

