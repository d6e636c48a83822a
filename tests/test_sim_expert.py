import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.robots import RobotConfig
from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.expert import (ExpertConfig, cost_to_go, cut_danger_trace, danger_init, make_danger_policy, run_expert,
                                 steer_perturbation)
from halo_jax.sim.loop import SimConfig, make_episode
from halo_jax.sim.oracle import time_to_collision

ROBOT = RobotConfig.jackal()
# Hundreds of simulated steps per world: running dominates, so XLA's passes pay (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("xla_optimized")


def _dijkstra(cost, goal):
    """Plain heap Dijkstra with the wavefront's edge weights |d| (c(x) + c(n)) / 2."""
    import heapq

    h, w = cost.shape
    dist = np.full((h, w), np.inf)
    dist[goal] = 0.0
    heap = [(0.0, goal)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                ni, nj = i + di, j + dj
                if (di or dj) and 0 <= ni < h and 0 <= nj < w:
                    nd = d + math.hypot(di, dj) * 0.5 * (cost[i, j] + cost[ni, nj])
                    if nd < dist[ni, nj]:
                        dist[ni, nj] = nd
                        heapq.heappush(heap, (nd, (ni, nj)))
    return dist


def test_wavefront_equals_dijkstra():
    rng = np.random.default_rng(0)
    cost = rng.uniform(1.0, 5.0, size=(9, 13)).astype(np.float32)
    cost[3:7, 5] = 500.0  # a wall
    goal = (2, 10)
    got = np.asarray(jax.jit(lambda c: cost_to_go(c, jnp.asarray(goal), 500))(jnp.asarray(cost)))
    np.testing.assert_allclose(got, _dijkstra(cost.astype(np.float64), goal), rtol=1e-5)


def test_expert_reaches_the_goal_without_collision_in_every_training_family():
    seeds = range(4)
    worlds = [F.make_world(f, s) for f in W.TRAIN_FAMILIES for s in seeds]
    ws = W.stack_worlds(worlds)
    cfg = SimConfig(camera=None, max_steps=420)
    final, trace = run_expert(ws, jax.random.key(0), ROBOT, cfg)
    reached = np.asarray(final.reached)
    collided = np.asarray(final.collided)
    assert reached.all(), [(w_, bool(r)) for w_, r in zip([f"{f}/{s}" for f in W.TRAIN_FAMILIES for s in seeds], reached)]
    assert not collided.any()
    # Velocity and acceleration limits hold along every recorded drive.
    vel = np.asarray(trace.velocity)
    active = np.asarray(trace.active)
    assert np.all(vel[..., 0] <= ROBOT.v_max + 1e-5) and np.all(np.abs(vel[..., 1]) <= ROBOT.w_max + 1e-5)
    dv = np.abs(np.diff(vel[..., 0], axis=1))[active[:, 1:]]
    assert np.all(dv <= ROBOT.acc_v * cfg.dt + 1e-5)
    # On the street the expert keeps off the road except on the crosswalk (a little corner cutting allowed).
    poses = np.asarray(trace.pose)
    for k, w in enumerate(worlds):
        if int(w.family) != W.FAMILIES.index("street"):
            continue
        p = poses[k][active[k]]
        cell = float(w.cell_m)
        t = np.asarray(w.terrain)[(p[:, 1] / cell).astype(int).clip(0, 191), (p[:, 0] / cell).astype(int).clip(0, 191)]
        assert np.mean(t == W.ROAD) < 0.1
        assert np.any(t == W.CROSSWALK)


def test_steer_perturbation_is_an_ar1_process_of_the_asked_std_and_correlation():
    """5000 steps from eps = 0: by hand, eps' = rho eps + sqrt(1 - rho^2) sigma n with rho =
    exp(-dt / tau); its std is sigma and its lag-1 autocorrelation rho (sampling tolerances)."""
    cfg = ExpertConfig(steer_noise=0.5, steer_noise_tau_s=1.0)

    def step(c, _):
        key, eps = steer_perturbation(*c, cfg, 0.2)
        return (key, eps), eps

    _, eps = jax.lax.scan(step, (jax.random.key(3), jnp.float32(0.0)), None, length=5000)
    eps = np.asarray(eps, np.float64)[200:]  # past the start from 0
    rho = math.exp(-0.2 / 1.0)
    assert abs(eps.std() - 0.5) < 0.05
    assert abs(np.corrcoef(eps[:-1], eps[1:])[0, 1] - rho) < 0.03
    # One step by hand from the same key.
    key, e1 = steer_perturbation(jax.random.key(5), jnp.float32(0.3), cfg, 0.2)
    n = float(jax.random.normal(jax.random.split(jax.random.key(5))[1], ()))
    np.testing.assert_allclose(float(e1), rho * 0.3 + math.sqrt(1 - rho ** 2) * 0.5 * n, rtol=1e-6)


def test_unsteady_expert_wanders_steers_back_and_still_arrives():
    """With `steer_noise` the expert's commands differ from the steady expert's in every family,
    its path strays from the steady one (by less than 2 m anywhere), and every drive still reaches
    the goal without collision; the same key drives the same way, `steer_noise` 0 is the steady expert."""
    ws = W.stack_worlds([F.make_world(f, 7) for f in W.TRAIN_FAMILIES])
    cfg = SimConfig(camera=None, dt=0.2, max_steps=200)
    _, steady = run_expert(ws, jax.random.key(0), ROBOT, cfg)
    final, trace = run_expert(ws, jax.random.key(0), ROBOT, cfg, ExpertConfig(steer_noise=0.5))
    assert np.asarray(final.reached).all() and not np.asarray(final.collided).any()
    _, again = run_expert(ws, jax.random.key(0), ROBOT, cfg, ExpertConfig(steer_noise=0.5))
    np.testing.assert_array_equal(np.asarray(again.action), np.asarray(trace.action))
    act, act0 = np.asarray(trace.active), np.asarray(steady.active)
    for k in range(len(W.TRAIN_FAMILIES)):
        n = min(act[k].sum(), act0[k].sum())
        dw = np.abs(np.asarray(trace.action)[k, :n, 1] - np.asarray(steady.action)[k, :n, 1])
        assert dw.mean() > 0.05
        a, b = np.asarray(trace.pose)[k, act[k], :2], np.asarray(steady.pose)[k, act0[k], :2]
        stray = np.min(np.linalg.norm(a[:, None] - b[None], axis=-1), axis=1)
        assert 0.05 < stray.max() < 2.0, stray.max()
    assert ExpertConfig(steer_noise=0.0) == ExpertConfig()  # the same runner: the steady expert
    for bad in (dict(steer_noise=-0.1), dict(steer_noise=float("nan")), dict(steer_noise_tau_s=0.0)):
        with pytest.raises(ValueError, match="steer_noise"):
            ExpertConfig(**bad)


def test_danger_run_is_cut_before_the_collision():
    b = F.WorldBuilder(W.WorldShape(raster_hw=(64, 96), cell_m=0.25, max_boxes=2, max_cylinders=2, max_pedestrians=2),
                   np.random.default_rng(0), background=W.SIDEWALK)
    b.box(9.0, 10.0, 0.3, 1.0, 1.0, (200, 50, 50))
    w = b.build(start=(3.0, 10.0, 0.0), goal=(20.0, 10.0), family="sidewalk")
    cfg = SimConfig(camera=None, max_steps=80)
    carry = danger_init(w, jax.random.key(0), ROBOT)
    np.testing.assert_allclose(np.asarray(carry.target), [9.0, 10.0])
    final, trace, _ = jax.jit(make_episode(make_danger_policy(ROBOT), cfg))(w, carry, jax.random.key(1))
    assert bool(final.collided)  # left alone, the careless driver crashes
    ttc = jax.jit(jax.vmap(lambda p, a, pp, pv: time_to_collision(w, p, a, pp, pv, ROBOT)))(
        trace.pose, trace.action, trace.ped_pos, trace.ped_vel)
    n = cut_danger_trace(np.asarray(ttc), np.asarray(trace.active), keep_s=1.0)
    assert 1 <= n < int(np.asarray(trace.active).sum())
    assert float(ttc[n - 1]) <= 1.0 and np.all(np.asarray(ttc[: n - 1]) > 1.0)


def test_run_danger_batches_cut_runs():
    from halo_jax.sim.expert import run_danger

    b = F.WorldBuilder(W.WorldShape(raster_hw=(64, 96), cell_m=0.25, max_boxes=2, max_cylinders=2, max_pedestrians=2),
                   np.random.default_rng(0), background=W.SIDEWALK)
    b.cyl(8.0, 10.3, 0.5, 1.0, (0, 120, 0))
    w = b.build(start=(3.0, 10.0, 0.0), goal=(20.0, 10.0), family="sidewalk")
    trace, n_keep = run_danger(W.stack_worlds([w, w.replace(start=jnp.asarray([2.0, 10.0, 0.0]))]), jax.random.key(0),
                               ROBOT, SimConfig(camera=None, max_steps=80))
    active = np.asarray(trace.active).sum(1)
    assert np.all(n_keep >= 1) and np.all(n_keep < active)
    assert n_keep[1] > n_keep[0]  # starting farther away, the run lasts longer
