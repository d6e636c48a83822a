"""Navigation costs and the hand-engineered reward against a plain per-candidate NumPy reference."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.planning.costs import (CostConfig, RewardWeights, corridor_clearance, hand_engineered_reward,
                                     heading_error, navigation_costs, scan_points)

WIDTH = 0.43  # Jackal


# ---------------------------------------------------------------- NumPy reference (one candidate at a time)

def ref_rollout(v, w, horizon=1.0, dt=0.1):
    """Poses at t = 0, dt, ..., horizon from the textbook arc formulas (float64)."""
    out = []
    for k in range(int(round(horizon / dt)) + 1):
        t = k * dt
        if abs(w) < 1e-9:
            out.append((v * t, 0.0, 0.0))
        else:
            out.append((v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), w * t))
    return out


def ref_costs(action, goal, ranges, angles, prev, width=WIDTH, cfg=CostConfig()):
    v, w = float(action[0]), float(action[1])
    poses = ref_rollout(v, w, cfg.horizon_s, cfg.rollout_dt)
    xT, yT, thT = poses[-1]
    d_goal = math.hypot(goal[0] - xT, goal[1] - yT)
    if d_goal < 1e-6:
        th_err = 0.0
    else:
        diff = thT - math.atan2(goal[1] - yT, goal[0] - xT)
        th_err = abs(math.atan2(math.sin(diff), math.cos(diff)))
    smooth = math.hypot(v - prev[0], w - prev[1])
    dmin = math.inf
    for (x, y, _) in poses[1:]:
        for r, a in zip(ranges, angles):
            if not (math.isfinite(r) and r > 0):
                continue
            dmin = min(dmin, math.hypot(x - r * math.cos(a), y - r * math.sin(a)))
    clearance = dmin - width / 2
    collision = clearance <= 0
    if collision:
        c_obs = cfg.collision_cost
    elif math.isinf(clearance):
        c_obs = 0.0
    else:
        c_obs = min(math.expm1(min(cfg.obstacle_scale_m / clearance, 80.0)), cfg.collision_cost)
    return dict(d_goal=d_goal, theta_err=th_err, c_obs=c_obs, smooth=smooth, collision=collision,
                clearance=clearance)


def ref_reward(c, wts=RewardWeights()):
    return -(wts.goal * c["d_goal"] + wts.head * c["theta_err"] + wts.obs * c["c_obs"] + wts.smooth * c["smooth"])


def random_scene(seed, n_actions=25, n_beams=72):
    rng = np.random.default_rng(seed)
    actions = np.stack([rng.uniform(0.0, 2.0, n_actions), rng.uniform(-2.0, 2.0, n_actions)], -1)
    actions[0] = (1.0, 0.0)  # exactly straight
    actions[1] = (0.0, 1.0)  # rotation in place
    actions[2] = (0.0, 0.0)
    goal = rng.uniform(-4, 4, 2)
    angles = np.linspace(-np.pi, np.pi, n_beams, endpoint=False)
    ranges = rng.uniform(0.6, 6.0, n_beams)
    ranges[rng.integers(0, n_beams, 6)] = np.inf  # no return
    ranges[3] = 0.0
    ranges[4] = np.nan
    prev = rng.uniform([0, -1], [2, 1])
    return (actions.astype(np.float32), goal.astype(np.float32), ranges.astype(np.float32),
            angles.astype(np.float32), prev.astype(np.float32))


# ---------------------------------------------------------------- tests

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_costs_match_numpy_reference(seed):
    actions, goal, ranges, angles, prev = random_scene(seed)
    got = jax.jit(lambda *a: navigation_costs(*a, robot_width_m=WIDTH))(actions, goal, ranges, angles, prev)
    for i, a in enumerate(actions):
        ref = ref_costs(a, goal, ranges, angles, prev)
        np.testing.assert_allclose(got.d_goal[i], ref["d_goal"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got.theta_err[i], ref["theta_err"], rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(got.smooth[i], ref["smooth"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got.clearance[i], ref["clearance"], rtol=1e-4, atol=1e-4)
        assert bool(got.collision[i]) == ref["collision"]
        if ref["collision"]:
            assert np.isposinf(got.c_obs[i])
        else:
            np.testing.assert_allclose(got.c_obs[i], ref["c_obs"], rtol=2e-3, atol=1e-5)


@pytest.mark.parametrize("seed", [3, 4])
def test_hand_engineered_reward_matches_reference(seed):
    actions, goal, ranges, angles, prev = random_scene(seed)
    # Pull the obstacles back so that some candidates are collision-free and some are not.
    ranges = ranges + 0.6
    ranges[np.argmin(np.abs(angles))] = 0.5  # a point 0.5 m dead ahead: the straight candidate collides
    got = np.asarray(hand_engineered_reward(actions, goal, ranges, angles, prev, robot_width_m=WIDTH))
    ref = np.array([ref_reward(ref_costs(a, goal, ranges, angles, prev)) for a in actions])
    assert np.isfinite(ref).any() and np.isinf(ref).any()
    np.testing.assert_array_equal(np.isneginf(got), np.isneginf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(got[fin], ref[fin], rtol=2e-3, atol=1e-4)


def test_reward_hand_computed_empty_scan():
    # (1, 0) for 1 s from rest, goal 3 m ahead, nothing in sight:
    # d_goal = 2, theta_err = 0, c_obs = 0, smooth = 1  ->  R = -(2/5 + 1) = -1.4.
    r = hand_engineered_reward(jnp.array([[1.0, 0.0]]), jnp.array([3.0, 0.0]), jnp.full((8,), jnp.inf),
                               jnp.linspace(-3, 3, 8), jnp.zeros(2), robot_width_m=WIDTH)
    np.testing.assert_allclose(r, [-1.4], rtol=1e-6)


def test_weights_are_the_appendix_values():
    w = RewardWeights()
    assert (w.goal, w.head, w.obs, w.smooth) == (1 / 5, 1.0, 1 / 8, 1.0)
    assert CostConfig().horizon_s == 1.0 and CostConfig().steps == 10


def test_heading_error_hand_cases():
    goal = jnp.array([1.0, 3.0])
    # At (1, 1) heading +90 deg, goal straight ahead: 0.
    np.testing.assert_allclose(heading_error(jnp.array([1.0, 1.0, math.pi / 2]), goal), 0.0, atol=1e-6)
    # Heading -90 deg: goal straight behind: pi.
    np.testing.assert_allclose(heading_error(jnp.array([1.0, 1.0, -math.pi / 2]), goal), math.pi, atol=1e-6)
    # Wrapping: heading 3.0 rad, bearing -3.0 rad (goal at angle -3.0) -> 2 pi - 6.
    g = jnp.array([math.cos(-3.0), math.sin(-3.0)])
    np.testing.assert_allclose(heading_error(jnp.array([0.0, 0.0, 3.0]), g), 2 * math.pi - 6.0, atol=1e-5)
    # On the goal: no bearing, no error.
    assert float(heading_error(jnp.array([1.0, 3.0, 2.0]), goal)) == 0.0


def test_collision_and_near_miss():
    angles = jnp.array([0.0, math.pi / 2])
    actions = jnp.array([[1.0, 0.0]])
    # A point 0.5 m ahead: the straight path runs through it -> collision, infinite cost, -inf reward.
    c = navigation_costs(actions, jnp.array([3.0, 0.0]), jnp.array([0.5, jnp.inf]), angles, jnp.zeros(2),
                         robot_width_m=WIDTH)
    assert bool(c.collision[0]) and np.isposinf(c.c_obs[0])
    r = hand_engineered_reward(actions, jnp.array([3.0, 0.0]), jnp.array([0.5, jnp.inf]), angles, jnp.zeros(2),
                               robot_width_m=WIDTH)
    assert np.isneginf(r[0])
    # A point 0.3 m to the left of the start: the path's first sample (0.1, 0) is sqrt(0.1^2+0.3^2) away.
    c = navigation_costs(actions, jnp.array([3.0, 0.0]), jnp.array([jnp.inf, 0.3]), angles, jnp.zeros(2),
                         robot_width_m=WIDTH)
    clear = math.hypot(0.1, 0.3) - WIDTH / 2
    assert not bool(c.collision[0])
    np.testing.assert_allclose(c.clearance[0], clear, rtol=1e-5)
    np.testing.assert_allclose(c.c_obs[0], math.expm1(0.35 / clear), rtol=1e-4)


def test_finite_collision_cost_keeps_rewards_finite():
    cfg = CostConfig(collision_cost=50.0)
    r = hand_engineered_reward(jnp.array([[1.0, 0.0], [1.0, 0.0]]), jnp.array([3.0, 0.0]),
                               jnp.array([0.5, 0.82]), jnp.array([0.0, 0.0]), jnp.zeros(2),
                               robot_width_m=WIDTH, config=cfg)
    assert np.all(np.isfinite(r))
    # collision: -(2/5 + 50/8 + 1)
    np.testing.assert_allclose(r[0], -(0.4 + 50 / 8 + 1.0), rtol=1e-6)


def test_no_valid_beams_means_no_obstacle_cost():
    c = navigation_costs(jnp.array([[1.0, 0.3]]), jnp.array([2.0, 1.0]), jnp.array([jnp.nan, 0.0, -1.0, jnp.inf]),
                         jnp.arange(4.0), jnp.zeros(2), robot_width_m=WIDTH)
    assert float(c.c_obs[0]) == 0.0 and np.isposinf(c.clearance[0]) and not bool(c.collision[0])


def test_scan_points_and_clearance_broadcast_form_agree():
    rng = np.random.default_rng(7)
    paths = jnp.asarray(rng.uniform(-2, 2, (6, 10, 2)), jnp.float32)
    pts, valid = scan_points(jnp.asarray(rng.uniform(0.1, 9, 50), jnp.float32), jnp.linspace(-3, 3, 50))
    got = corridor_clearance(paths, pts, valid, 0.2)
    d = np.linalg.norm(np.asarray(paths)[:, :, None] - np.asarray(pts)[None, None], axis=-1).min(axis=(1, 2))
    np.testing.assert_allclose(got, d - 0.2, atol=2e-5)


def test_batched_over_transitions_for_relabelling():
    # The RL relabelling vmaps the reward over transitions: (N, A) rewards, same as one at a time.
    scenes = [random_scene(s, n_actions=4, n_beams=16) for s in range(3)]
    stacked = [jnp.stack([sc[i] for sc in scenes]) for i in range(5)]
    fn = jax.jit(jax.vmap(lambda a, g, r, an, p: hand_engineered_reward(a, g, r + 0.5, an, p, robot_width_m=WIDTH)))
    batched = np.asarray(fn(*stacked))
    assert batched.shape == (3, 4)
    for k, sc in enumerate(scenes):
        single = np.asarray(hand_engineered_reward(sc[0], sc[1], sc[2] + 0.5, sc[3], sc[4], robot_width_m=WIDTH))
        np.testing.assert_allclose(batched[k], single, rtol=1e-6)
