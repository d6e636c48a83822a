import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import CameraConfig
from halo_jax.robots import RobotConfig
from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.dynamics import (HIT_KINDS, RobotState, collision_kind, footprint_clearance, in_collision,
                                   initial_robot_state, step_pedestrians, step_robot)
from halo_jax.sim.loop import SimConfig, SimState, goal_in_robot_frame, make_episode, observe
from halo_jax.viz.sim import save_episode_gif, save_map_png

ROBOT = RobotConfig.jackal()


def _empty(build=lambda b: None, start=(2.0, 5.0, 0.0), goal=(8.0, 5.0)):
    b = F.WorldBuilder(W.WorldShape(raster_hw=(40, 40), cell_m=0.25, max_boxes=2, max_cylinders=2, max_pedestrians=2),
                   np.random.default_rng(0), background=W.SIDEWALK)
    build(b)
    return b.build(start=start, goal=goal, family="sidewalk")


def test_step_robot_respects_limits_and_integrates_arcs():
    s = RobotState(pose=jnp.zeros(3), vel=jnp.zeros(2))
    s1 = step_robot(s, jnp.asarray([5.0, -9.0]), ROBOT, 0.1)
    np.testing.assert_allclose(np.asarray(s1.vel), [ROBOT.acc_v * 0.1, -ROBOT.acc_w * 0.1], rtol=1e-6)
    for _ in range(40):
        s1 = step_robot(s1, jnp.asarray([5.0, -9.0]), ROBOT, 0.1)
    np.testing.assert_allclose(np.asarray(s1.vel), [ROBOT.v_max, -ROBOT.w_max], rtol=1e-6)
    # Holding (v, w) from rest-free state: exact circle of radius v / w.
    s = RobotState(pose=jnp.zeros(3), vel=jnp.asarray([1.0, 0.5]))
    for _ in range(10):
        s = step_robot(s, jnp.asarray([1.0, 0.5]), ROBOT, 0.1)
    th = 0.5
    np.testing.assert_allclose(np.asarray(s.pose), [2.0 * math.sin(th), 2.0 * (1 - math.cos(th)), th], atol=1e-5)


def test_footprint_collision_against_boxes_circles_and_pedestrians():
    half_len = 0.5 * ROBOT.length_m
    w = _empty(lambda b: (b.box(4.0, 5.0, 0.5, 0.5, 1.0, (1, 1, 1), yaw=math.pi / 4), b.cyl(2.0, 6.0, 0.3, 1.0, (1, 1, 1))))
    # Box corner towards the robot at x = 4 - 0.5 * sqrt(2).
    corner = 4.0 - 0.5 * math.sqrt(2)
    gap = float(footprint_clearance(jnp.asarray([2.0, 5.0, 0.0]), w, ROBOT))
    np.testing.assert_allclose(gap, min(corner - (2.0 + half_len), 1.0 - 0.3 - 0.5 * ROBOT.width_m), atol=1e-5)
    assert not bool(in_collision(jnp.asarray([2.0, 5.0, 0.0]), w, ROBOT))
    assert bool(in_collision(jnp.asarray([corner - half_len + 0.01, 5.0, 0.0]), w, ROBOT))
    assert bool(in_collision(jnp.asarray([2.0, 5.6, 0.0]), w, ROBOT))        # into the cylinder
    wp = _empty(lambda b: b.ped(5.0, 5.0, 0.0, 0.0))
    r = float(wp.ped_radius[0])
    assert bool(in_collision(jnp.asarray([5.0 - r - half_len + 0.01, 5.0, 0.0]), wp, ROBOT))
    assert not bool(in_collision(jnp.asarray([5.0 - r - half_len + 0.01, 5.0, 0.0]), wp, ROBOT, pedestrians=False))



def test_collision_kind_names_what_the_footprint_touches():
    """Opaque box, cylinder, glass pane and pedestrian, each touched alone at a hand-computed pose
    (the robot's front 0.01 m into it); nothing touched is 'none' exactly where in_collision is
    False; with two touched the deeper one is named."""
    half_len, half_w = 0.5 * ROBOT.length_m, 0.5 * ROBOT.width_m

    def build(b):
        b.box(4.0, 5.0, 0.5, 0.5, 1.0, (1, 1, 1))              # opaque, faces x = 3.5
        b.box(4.0, 9.0, 0.5, 0.5, 1.0, (1, 1, 1), glass=True)  # glass, faces x = 3.5
        b.cyl(8.0, 2.0, 0.3, 1.0, (1, 1, 1))                   # faces x = 7.7 at y = 2
        b.ped(8.0, 7.0, 0.0, 0.0)
    w = _empty(build)
    r = float(w.ped_radius[0])
    kind = lambda x, y: HIT_KINDS[int(collision_kind(jnp.asarray([x, y, 0.0]), w, ROBOT))]  # noqa: E731
    front = lambda face: face - half_len + 0.01  # noqa: E731
    assert kind(front(3.5), 5.0) == "obstacle"
    assert kind(front(3.5), 9.0) == "glass"
    assert kind(front(7.7), 2.0) == "obstacle"
    assert kind(front(8.0 - r), 7.0) == "pedestrian"
    for x, y in ((front(3.5) - 0.02, 5.0), (front(3.5) - 0.02, 9.0), (2.0, 7.0)):
        assert kind(x, y) == "none" and not bool(in_collision(jnp.asarray([x, y, 0.0]), w, ROBOT))
    # Between an opaque box (top face y = 5.5) and a glass pane whose face is 0.04 m less than the
    # robot's width above it: the robot touches both, a + g = 0.04 m deep; the deeper is named.
    gap = 2 * half_w - 0.04
    both = _empty(lambda b: (b.box(4.0, 5.0, 0.5, 0.5, 1.0, (1, 1, 1)),
                             b.box(4.0, 5.5 + gap + 0.5, 0.5, 0.5, 1.0, (1, 1, 1), glass=True)))
    for a, expected in ((0.01, "glass"), (0.03, "obstacle")):
        pose = jnp.asarray([4.0, 5.5 - a + half_w, 0.0])
        np.testing.assert_allclose(float(footprint_clearance(pose, both, ROBOT)), -max(a, 0.04 - a), atol=1e-5)
        assert HIT_KINDS[int(collision_kind(pose, both, ROBOT))] == expected


def test_pedestrian_walking_at_a_standing_robot_never_touches_it():
    w = _empty(lambda b: b.ped(6.0, 5.0, -1.2, 0.0))
    pose = jnp.asarray([2.0, 5.0, 0.0])
    step = jax.jit(lambda w: step_pedestrians(w, pose, ROBOT, 0.1))
    for _ in range(80):
        w = step(w)
        assert not bool(in_collision(pose, w, ROBOT))
    # ... and it got past the robot.
    assert float(w.ped_pos[0, 0]) < 2.0


def test_scan_episode_matches_a_python_loop_and_freezes_when_done():
    w = _empty(lambda b: b.box(6.0, 5.0, 0.2, 2.0, 1.0, (200, 0, 0)))
    cfg = SimConfig(camera=CameraConfig.scand_jackal().resized(16, 12), max_steps=40, record_images=True)

    def policy(obs, carry):  # drive ahead, slowly speeding up
        return jnp.stack([0.5 + 0.05 * carry, 0.1]), carry + 1.0

    final, trace, pc = jax.jit(make_episode(policy, cfg))(w, jnp.float32(0.0), jax.random.key(3))
    # Reference: the same steps in a Python loop.
    state = SimState(world=w, robot=initial_robot_state(w), step=jnp.int32(0), done=jnp.bool_(False),
                     reached=jnp.bool_(False), collided=jnp.bool_(False))
    carry = jnp.float32(0.0)
    keys = jax.random.split(jax.random.key(3), cfg.max_steps)
    obs_fn = jax.jit(lambda st, k: observe(st, cfg, k))
    peds_fn = jax.jit(lambda wd, p: step_pedestrians(wd, p, ROBOT, cfg.dt))
    robot_fn = jax.jit(lambda r, a: step_robot(r, a, ROBOT, cfg.dt))
    coll_fn = jax.jit(lambda p, wd: in_collision(p, wd, ROBOT))
    for t in range(cfg.max_steps):
        if bool(state.done):
            break
        obs = obs_fn(state, jax.random.split(keys[t], 1)[0])
        np.testing.assert_allclose(np.asarray(trace.pose[t]), np.asarray(state.robot.pose), atol=1e-5)
        np.testing.assert_allclose(np.asarray(trace.scan[t]), np.asarray(obs.scan), atol=1e-4)
        assert np.mean(np.abs(np.asarray(trace.image[t], int) - np.asarray(obs.image, int)) > 1) < 0.02
        np.testing.assert_allclose(np.asarray(obs.goal), np.asarray(goal_in_robot_frame(state.robot.pose, w.goal)), atol=1e-5)
        action, carry = policy(obs, carry)
        wn = peds_fn(state.world, state.robot.pose)
        robot = robot_fn(state.robot, action)
        col = bool(coll_fn(robot.pose, wn))
        state = SimState(world=wn, robot=robot, step=state.step + 1, done=jnp.bool_(col or t + 1 >= cfg.max_steps),
                         reached=jnp.bool_(False), collided=jnp.bool_(col))
    assert bool(final.collided) and bool(state.collided)
    n_active = int(np.asarray(trace.active).sum())
    assert n_active == int(final.step) < cfg.max_steps
    np.testing.assert_allclose(np.asarray(final.robot.pose), np.asarray(state.robot.pose), atol=1e-5)
    # Frozen after the end: the pose no longer changes.
    assert np.allclose(np.asarray(trace.pose[n_active:]), np.asarray(final.robot.pose))
    assert float(pc) == n_active


def test_visuals_write_png_and_gif(tmp_path):
    w = F.make_world("eval_crosswalk", 0)
    poses = np.stack([np.linspace(4, 10, 6), np.full(6, 7.0), np.zeros(6)], -1)
    peds = np.repeat(np.asarray(w.ped_pos)[None], 6, 0)
    save_map_png(tmp_path / "map.png", w, ped_tracks=peds, trajectories={"expert": poses, "dwa": poses + 0.5},
                 robot_width_m=0.43, title="scenario 1")
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    frames = np.zeros((6, 24, 24, 3), np.uint8)
    save_episode_gif(tmp_path / "ep.gif", w, frames, poses, ped_tracks=peds, every=2)
    assert (tmp_path / "ep.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_run_trials_compiles_once_per_policy_and_config():
    from halo_jax.sim.loop import run_trials

    traces = []

    def policy(obs, carry):
        traces.append(1)  # runs at trace time only
        return jnp.stack([0.5, 0.0]), carry

    cfg = SimConfig(camera=None, max_steps=5)
    ws = W.stack_worlds([_empty(), _empty(start=(3.0, 5.0, 0.0))])
    a = run_trials(policy, ws, jnp.zeros(2), jax.random.key(0), cfg)
    b = run_trials(policy, ws, jnp.zeros(2), jax.random.key(1), cfg)
    assert len(traces) == 1
    np.testing.assert_allclose(np.asarray(a[0].robot.pose), np.asarray(b[0].robot.pose))
    assert np.asarray(a[0].robot.pose)[1, 0] > 3.0


def test_batched_episodes_equal_vmapped_episodes_and_each_seeds_own_run():
    """One scan of the vmapped step gives what vmap(make_episode) gives (the same camera frames,
    noise, pedestrians and policy carries), unseeded and for every seed. Two programs: floats to
    rounding (1e-6; a wrong key or step order moves them far more, 4e-4 for reversed keys), the rest
    exactly."""
    from halo_jax.sim.loop import batched_episodes

    def policy_of(p):  # a camera policy with a carry, its gain a parameter
        def policy(obs, carry):
            bright = jnp.mean(obs.image.astype(jnp.float32)) / 255.0
            return jnp.stack([p * (0.4 + bright), 0.3 * jnp.sin(carry)]), carry + 1.0
        return policy

    cam = CameraConfig(fx=10.0, fy=10.0, cx=8.0, cy=6.0, width=16, height=12, height_m=0.5, pitch_rad=0.2)
    cfg = SimConfig(camera=cam, max_steps=6)
    # Two evaluation worlds with sensor noise (every step's key shows in its frame) and pedestrians.
    ws = W.stack_worlds([F.make_world("eval_lowlight", 0), F.make_world("eval_crosswalk", 1)])
    carries = jnp.asarray([0.0, 2.0])
    keys = jax.random.split(jax.random.key(5), 2)
    want = jax.jit(jax.vmap(make_episode(policy_of(jnp.float32(1.0)), cfg)))(ws, carries, keys)
    got = jax.jit(batched_episodes(policy_of, cfg))(ws, carries, jnp.float32(1.0), keys)
    def same(a, b):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(b, a)

    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
        same(a, b)
    gains = jnp.asarray([0.5, 1.5])
    seeded = jax.jit(batched_episodes(policy_of, cfg, seeded=True))(ws, carries, gains, keys)
    for s in range(2):
        own = jax.jit(jax.vmap(make_episode(policy_of(gains[s]), cfg)))(ws, carries, keys)
        for a, b in zip(jax.tree.leaves(own), jax.tree.leaves(seeded)):
            same(a, np.asarray(b)[s])
    # The seeds drove differently, and the trace's time axis is after (S, N).
    assert seeded[1].pose.shape == (2, 2, 6, 3)
    assert not np.allclose(np.asarray(seeded[0].robot.pose[0]), np.asarray(seeded[0].robot.pose[1]))
