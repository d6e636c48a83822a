"""DWA and HALO+DWA: window, step against a per-candidate NumPy planner, closed-loop behaviour."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import rollout_unicycle
from halo_jax.planning.dwa import (DWAConfig, advance_pose, circle_world_clearance, circle_world_scan, compile_step,
                                   dynamic_window, make_closed_loop, make_dwa, make_halo_dwa)
from halo_jax.robots import RobotConfig

JACKAL = RobotConfig.jackal()
ANGLES = np.linspace(-np.pi, np.pi, 360, endpoint=False).astype(np.float32)
CFG = DWAConfig()


# ---------------------------------------------------------------- NumPy reference planner (PythonRobotics style)

def ref_window(v, w, robot, cfg):
    dt = 1.0 / cfg.control_hz
    v_lo, v_hi = max(robot.v_min, v - robot.acc_v * dt), min(robot.v_max, v + robot.acc_v * dt)
    w_lo, w_hi = max(-robot.w_max, w - robot.acc_w * dt), min(robot.w_max, w + robot.acc_w * dt)
    v_lo, w_lo = min(v_lo, v_hi), min(w_lo, w_hi)
    vs = [v_lo + (v_hi - v_lo) * i / (cfg.n_v - 1) for i in range(cfg.n_v)]
    ws = [w_lo + (w_hi - w_lo) * j / (cfg.n_w - 1) for j in range(cfg.n_w)]
    return [(a, b) for a in vs for b in ws], (v_lo, w_lo, w_hi)


def ref_candidate_cost(state, cand, goal_w, ranges, robot, cfg, reward=None):
    x0, y0, th0, v0, w0 = state
    c, s = math.cos(th0), math.sin(th0)
    gx, gy = goal_w[0] - x0, goal_w[1] - y0
    goal = (c * gx + s * gy, -s * gx + c * gy)
    v, w = cand
    dt = cfg.costs.rollout_dt
    poses = []
    for k in range(cfg.costs.steps + 1):
        t = k * dt
        poses.append((v * t, 0.0, 0.0) if abs(w) < 1e-9 else
                     (v / w * math.sin(w * t), v / w * (1 - math.cos(w * t)), w * t))
    xT, yT, thT = poses[-1]
    d_goal = math.hypot(goal[0] - xT, goal[1] - yT)
    diff = thT - math.atan2(goal[1] - yT, goal[0] - xT)
    th_err = abs(math.atan2(math.sin(diff), math.cos(diff)))
    smooth = math.hypot(v - v0, w - w0)
    wt = cfg.weights
    total = wt.goal * d_goal + wt.head * th_err + wt.smooth * smooth + cfg.velocity * (1 - v / robot.v_max)
    if reward is not None:
        return total - cfg.lambda_halo * reward, False
    dmin = math.inf
    for (x, y, _) in poses[1:]:
        for r, a in zip(ranges, ANGLES):
            if math.isfinite(r) and r > 0:
                dmin = min(dmin, math.hypot(x - r * math.cos(a), y - r * math.sin(a)))
    clear = dmin - robot.width_m / 2
    if clear <= 0:
        return math.inf, True
    c_obs = 0.0 if math.isinf(clear) else math.expm1(min(cfg.costs.obstacle_scale_m / clear, 80.0))
    return total + wt.obs * c_obs, False


def ref_step(state, ranges, goal, robot=JACKAL, cfg=CFG):
    cands, _ = ref_window(state[3], state[4], robot, cfg)
    out = [ref_candidate_cost(state, cd, goal, ranges, robot, cfg) for cd in cands]
    return np.array(cands), np.array([o[0] for o in out]), np.array([o[1] for o in out])


def random_state_scene(seed):
    rng = np.random.default_rng(seed)
    state = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi),
                      rng.uniform(0, 2), rng.uniform(-1.5, 1.5)], np.float32)
    goal = rng.uniform(-6, 6, 2).astype(np.float32)
    centers = rng.uniform(-4, 4, (6, 2)) + state[:2]
    ranges = np.asarray(circle_world_scan(centers, rng.uniform(0.2, 0.8, 6), ANGLES, 8.0)(jnp.asarray(state[:3])))
    return state, ranges.astype(np.float32), goal


@pytest.fixture(scope="module")
def dwa_step():
    return jax.jit(make_dwa(CFG, JACKAL, ANGLES))


def fine_clearance(states, actions, clearance_fn, dt):
    """World clearance along the executed motion, sampled 10x finer than the control period."""
    def seg(st, a):
        local = rollout_unicycle(a, dt, dt / 10)
        c, s = jnp.cos(st[2]), jnp.sin(st[2])
        return jnp.stack([st[0] + c * local[:, 0] - s * local[:, 1], st[1] + s * local[:, 0] + c * local[:, 1]], -1)
    pts = jax.vmap(seg)(states[:-1], actions)
    return float(jnp.min(clearance_fn(pts)))


# ---------------------------------------------------------------- window

def test_dynamic_window_hand_values():
    # Jackal at (1.0, 0.0), 5 Hz: v in 1.0 +- 2.0 * 0.2, omega in 0 +- 3.0 * 0.2.
    cands = np.asarray(dynamic_window(jnp.array([1.0, 0.0]), JACKAL, CFG))
    assert cands.shape == (25, 2)
    np.testing.assert_allclose(np.unique(cands[:, 0]), [0.6, 0.8, 1.0, 1.2, 1.4], atol=1e-6)
    np.testing.assert_allclose(np.unique(cands[:, 1]), [-0.6, -0.3, 0.0, 0.3, 0.6], atol=1e-6)
    np.testing.assert_allclose(cands[12], [1.0, 0.0], atol=1e-6)  # current velocity at the centre
    np.testing.assert_allclose(cands[1], [0.6, -0.3], atol=1e-6)  # row-major: v outer, omega inner
    # At rest: clipped at v_min = 0.
    np.testing.assert_allclose(np.unique(np.asarray(dynamic_window(jnp.zeros(2), JACKAL, CFG))[:, 0]),
                               [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    # Beyond the limits (odometry says 2.5 m/s): the window collapses onto v_max, never empties.
    c = np.asarray(dynamic_window(jnp.array([2.5, 0.0]), JACKAL, CFG))
    np.testing.assert_allclose(c[:, 0], 2.0)
    # Configurable grid.
    assert dynamic_window(jnp.zeros(2), JACKAL, DWAConfig(n_v=3, n_w=7)).shape == (21, 2)


# ---------------------------------------------------------------- one step against the reference

@pytest.mark.parametrize("seed", range(6))
def test_step_matches_numpy_reference(dwa_step, seed):
    state, ranges, goal = random_state_scene(seed)
    action, info = dwa_step(state, ranges, goal)
    cands, ref_costs, ref_coll = ref_step(state, ranges, goal)
    np.testing.assert_allclose(info["candidates"], cands, atol=1e-5)
    got = np.asarray(info["costs"])
    np.testing.assert_array_equal(np.isinf(got), ref_coll)
    fin = ~ref_coll
    np.testing.assert_allclose(got[fin], ref_costs[fin], rtol=2e-3, atol=1e-4)
    if fin.any():
        # The chosen candidate is the reference's best (up to float ties).
        assert ref_costs[int(info["index"])] <= ref_costs[fin].min() + 1e-3
        np.testing.assert_allclose(action, cands[int(info["index"])], atol=1e-6)


@pytest.mark.parametrize("seed", range(20))
def test_a_colliding_candidate_is_never_chosen(dwa_step, seed):
    # Cluttered random scenes, many candidates collide; the chosen one never does (reference check).
    rng = np.random.default_rng(1000 + seed)
    state = np.array([0, 0, 0, rng.uniform(0, 2), rng.uniform(-1, 1)], np.float32)
    centers = rng.uniform([-1, -3], [4, 3], (12, 2))
    ranges = np.asarray(circle_world_scan(centers, rng.uniform(0.1, 0.5, 12), ANGLES, 8.0)(jnp.asarray(state[:3])))
    goal = rng.uniform(-5, 5, 2).astype(np.float32)
    action, info = dwa_step(state, ranges, goal)
    cands, _, ref_coll = ref_step(state, ranges, goal)
    if ref_coll.all():
        assert bool(info["blocked"])
        v_lo = max(0.0, state[3] - 0.4)
        np.testing.assert_allclose(action, [v_lo, np.clip(0.0, state[4] - 0.6, state[4] + 0.6)], atol=1e-5)
    else:
        assert not bool(info["blocked"])
        assert not ref_coll[int(info["index"])]


def test_blocked_brakes():
    state = jnp.array([0, 0, 0, 1.0, 0.0])
    ranges = jnp.full((360,), 0.3)  # a ring 0.3 m around the robot: every candidate collides
    step = jax.jit(make_dwa(CFG, JACKAL, ANGLES))
    action, info = step(state, ranges, jnp.array([5.0, 0.0]))
    assert bool(info["blocked"]) and np.all(np.isinf(info["costs"]))
    np.testing.assert_allclose(action, [0.6, 0.0], atol=1e-6)


# ---------------------------------------------------------------- closed loop

@pytest.mark.parametrize("robot_name", ["jackal", "husky", "spot"])
def test_reaches_goal_in_empty_world(robot_name):
    robot = RobotConfig.preset(robot_name)
    world = circle_world_scan(np.zeros((0, 2)), np.zeros((0,)), ANGLES, 10.0)
    run = jax.jit(make_closed_loop(make_dwa(CFG, robot, ANGLES), world, CFG, 80))
    goal = jnp.array([-3.0, 5.0])  # behind-left: it must turn around
    res = run(jnp.zeros(5), goal)
    assert bool(res.reached[-1])
    assert float(jnp.linalg.norm(res.states[-1, :2] - goal)) <= CFG.goal_tolerance_m
    assert not bool(res.blocked.any())
    # Every executed command respects the robot's limits and its acceleration bounds.
    acts = np.asarray(res.actions)[~np.asarray(res.reached)]
    assert acts[:, 0].min() >= robot.v_min - 1e-6 and acts[:, 0].max() <= robot.v_max + 1e-6
    assert np.abs(acts[:, 1]).max() <= robot.w_max + 1e-6
    dv = np.diff(np.concatenate([[[0.0, 0.0]], acts]), axis=0)
    assert np.abs(dv[:, 0]).max() <= robot.acc_v * CFG.control_dt + 1e-5
    assert np.abs(dv[:, 1]).max() <= robot.acc_w * CFG.control_dt + 1e-5


@pytest.mark.parametrize("offset", [0.0, 0.15])
def test_avoids_obstacle_straight_ahead(offset):
    centers, radii = np.array([[3.0, offset]]), np.array([0.5])
    world = circle_world_scan(centers, radii, ANGLES, 10.0)
    run = jax.jit(make_closed_loop(make_dwa(CFG, JACKAL, ANGLES), world, CFG, 80))
    res = run(jnp.zeros(5), jnp.array([7.0, 0.0]))
    assert bool(res.reached[-1])  # it got past, to the goal behind the obstacle
    clear = fine_clearance(res.states, res.actions, circle_world_clearance(centers, radii), CFG.control_dt)
    assert clear > JACKAL.half_width_m  # never touched it
    assert np.abs(np.asarray(res.states[:, 1])).max() > 0.5  # it went round, not through


def test_single_step_swerves_when_straight_collides(dwa_step):
    # Cruising at 1.5 m/s, a disc 1.8 m ahead: holding course collides within the 1 s horizon.
    state = jnp.array([0, 0, 0, 1.5, 0.0])
    ranges = circle_world_scan([[1.8, 0.0]], [0.3], ANGLES, 10.0)(state[:3])
    action, info = dwa_step(state, ranges, jnp.array([6.0, 0.0]))
    straight = int(np.argmin(np.abs(np.asarray(info["candidates"]) - [1.5, 0.0]).sum(1)))
    assert np.isinf(info["costs"][straight])
    assert not bool(info["blocked"]) and np.isfinite(info["costs"][int(info["index"])])


def test_closed_loop_matches_a_python_loop_of_steps():
    centers, radii = np.array([[2.5, 0.3]]), np.array([0.4])
    world = circle_world_scan(centers, radii, ANGLES, 10.0)
    step = make_dwa(CFG, JACKAL, ANGLES)
    res = jax.jit(make_closed_loop(step, world, CFG, 12))(jnp.zeros(5), jnp.array([6.0, 0.0]))
    jstep, jworld = jax.jit(step), jax.jit(world)
    state = jnp.zeros(5)
    for k in range(12):
        action, _ = jstep(state, jworld(state[:3]), jnp.array([6.0, 0.0]))
        np.testing.assert_allclose(res.actions[k], action, atol=1e-5)
        state = jnp.concatenate([advance_pose(state[:3], action, CFG.control_dt), action])
        np.testing.assert_allclose(res.states[k + 1], state, atol=1e-4)


# ---------------------------------------------------------------- HALO + DWA

def left_reward(observation, actions):
    """A hand-made HALO stand-in: prefers turning left, scaled by the observation."""
    return observation * actions[:, 1]


def test_halo_dwa_turns_left_where_dwa_does_not(dwa_step):
    state = jnp.array([0, 0, 0, 1.0, 0.0])
    goal = jnp.array([6.0, 0.0])  # dead ahead: plain DWA goes straight
    empty = jnp.full((360,), jnp.inf)
    a_dwa, _ = dwa_step(state, empty, goal)
    assert float(a_dwa[1]) == pytest.approx(0.0, abs=1e-6)
    halo = jax.jit(make_halo_dwa(CFG, JACKAL, left_reward))
    a_halo, info = halo(state, jnp.float32(10.0), goal)
    assert float(a_halo[1]) > 0.1
    # The costs are J_DWA (no obstacle) - lambda_halo R, per candidate, as the reference computes them.
    cands = np.asarray(info["candidates"])
    for i in range(len(cands)):
        ref, _ = ref_candidate_cost(np.asarray(state), cands[i], np.asarray(goal), None, JACKAL, CFG,
                                    reward=10.0 * cands[i, 1])
        np.testing.assert_allclose(info["costs"][i], ref, rtol=1e-4, atol=1e-5)
    # With a neutral reward HALO+DWA goes straight too.
    a0, _ = halo(state, jnp.float32(0.0), goal)
    assert float(a0[1]) == pytest.approx(0.0, abs=1e-6)
    # Closed loop: the left preference bends the whole path to the left.
    run = jax.jit(make_closed_loop(make_halo_dwa(CFG, JACKAL, lambda o, a: 10.0 * a[:, 1]),
                                   lambda pose: jnp.float32(0.0), CFG, 10))
    res = run(state, goal)
    assert float(res.states[-1, 1]) > 0.3


def test_halo_nan_reward_is_never_chosen():
    def reward(obs, actions):
        return jnp.where(actions[:, 1] > 0.5, jnp.nan, 0.0)  # NaN on the sharpest left turns
    halo = jax.jit(make_halo_dwa(DWAConfig(), JACKAL, lambda o, a: reward(o, a) + 100.0 * a[:, 1]))
    action, info = halo(jnp.array([0, 0, 0, 1.0, 0.0]), jnp.float32(0.0), jnp.array([6.0, 0.0]))
    assert float(action[1]) <= 0.5 and np.isfinite(float(info["costs"][int(info["index"])]))


# ---------------------------------------------------------------- compilation and inputs

def test_aot_step_equals_jit_and_does_not_retrace():
    traces = []
    step = make_dwa(CFG, JACKAL, ANGLES)

    def counted(*a):
        traces.append(1)
        return step(*a)

    jitted = jax.jit(counted)
    state, ranges, goal = random_state_scene(3)
    compiled = compile_step(step, state, ranges, goal)
    for seed in range(4):
        state, ranges, goal = random_state_scene(seed)
        a1, i1 = jitted(jnp.asarray(state), jnp.asarray(ranges), jnp.asarray(goal))
        a2, i2 = compiled(jnp.asarray(state), jnp.asarray(ranges), jnp.asarray(goal))
        np.testing.assert_array_equal(a1, a2)
        assert int(i1["index"]) == int(i2["index"])
    assert len(traces) == 1


def test_bad_inputs_raise():
    step = make_dwa(CFG, JACKAL, ANGLES)
    with pytest.raises(ValueError, match="scan_ranges"):
        step(jnp.zeros(5), jnp.ones(10), jnp.zeros(2))
    with pytest.raises(ValueError, match="state"):
        step(jnp.zeros(3), jnp.ones(360), jnp.zeros(2))
    with pytest.raises(ValueError, match="reward_fn"):
        make_halo_dwa(CFG, JACKAL, lambda o, a: jnp.zeros(3))(jnp.zeros(5), None, jnp.zeros(2))
    with pytest.raises(ValueError, match="n_v"):
        DWAConfig(n_v=0)
    with pytest.raises(ValueError, match="unknown robot preset"):
        RobotConfig.preset("turtlebot")
    with pytest.raises(ValueError, match="v_max"):
        RobotConfig("x", 1.0, 0.5, 1.0, 1.0, 1.0, 0.4, 0.5, "jackal")


def test_robot_presets():
    j, s, h = RobotConfig.jackal(), RobotConfig.spot(), RobotConfig.husky()
    assert (j.v_max, s.v_max, h.v_max) == (2.0, 1.6, 1.0)
    assert j.camera == "jackal" and s.camera == "spot"
    assert RobotConfig.preset("husky") == h and h.half_width_m == pytest.approx(0.335)
