import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.robots import RobotConfig
from halo_jax.sim import families as F
from halo_jax.sim import world as W
from halo_jax.sim.oracle import OracleConfig, annotate_episode, frame_answers, hold_answers

ROBOT = RobotConfig.jackal()
CFG = OracleConfig()
_answer = jax.jit(lambda w, p, a, pp, pv: frame_answers(w, p, a, pp, pv, ROBOT, CFG))


def _scene(build):
    b = F.WorldBuilder(W.WorldShape(raster_hw=(80, 80), cell_m=0.25, max_boxes=3, max_cylinders=2, max_pedestrians=2),
                   np.random.default_rng(0), background=W.SIDEWALK)
    build(b)
    # Robot at (5, 10) facing +x in every scene.
    return b.build(start=(5.0, 10.0, 0.0), goal=(15.0, 10.0), family="sidewalk")


def _ask(world, action, ped_vel=None):
    pv = world.ped_vel if ped_vel is None else ped_vel
    ans, corr, ttc = _answer(world, world.start, jnp.asarray(action, jnp.float32), world.ped_pos, pv)
    return dict(zip(["left", "right", "slower", "faster", "danger"], np.asarray(ans).tolist())), np.asarray(corr), float(ttc)


def test_wall_on_the_left_means_cannot_turn_left():
    w = _scene(lambda b: b.box(8.0, 10.6, 4.0, 0.1, 1.0, (200, 200, 200)))  # face at y = +0.5
    a, corr, ttc = _ask(w, (0.8, 0.0))
    assert a == dict(left=False, right=True, slower=True, faster=True, danger=False)
    assert np.all(np.isnan(corr)) and np.isinf(ttc)


def test_wall_ahead_is_danger_with_a_slower_sharper_corrective():
    w = _scene(lambda b: b.box(6.85, 10.0, 0.1, 3.0, 1.0, (200, 200, 200)))  # face at x = 6.75
    a, corr, ttc = _ask(w, (1.0, 0.0))
    # Front bumper at 5 + 0.254: reaches 6.75 after ~1.5 s of 1 m/s.
    assert 1.3 <= ttc <= 1.5 and a["danger"]
    assert not a["faster"] and not a["slower"] and not a["left"] and not a["right"]
    assert np.all(np.isfinite(corr)) and corr[0] < 1.0 and abs(corr[1]) >= 0.5 * ROBOT.w_max
    # The corrective action's own arc is free.
    a2, _, ttc2 = _ask(w, corr)
    assert np.isinf(ttc2)
    # Far enough away the same action is no danger, but speeding up still hits within 3 s.
    w_far = _scene(lambda b: b.box(8.6, 10.0, 0.1, 3.0, 1.0, (200, 200, 200)))  # 3.25 m to the bumper
    a, corr, ttc = _ask(w_far, (1.0, 0.0))
    assert not a["danger"] and np.isinf(ttc)
    assert a["slower"] and not a["faster"]


def test_limits_and_forbidden_terrain():
    w = _scene(lambda b: None)
    a, _, _ = _ask(w, (ROBOT.v_max, 0.0))
    assert a == dict(left=True, right=True, slower=True, faster=False, danger=False)
    a, _, _ = _ask(w, (0.0, 0.0))
    assert not a["slower"] and a["faster"]
    a, _, _ = _ask(w, (0.8, ROBOT.w_max))
    assert not a["left"] and a["right"]
    # Road beyond y < 9.4 on the right: turning right runs onto it.
    road = _scene(lambda b: b.paint(W.ROAD, 0.0, 0.0, 20.0, 9.4))
    a, _, _ = _ask(road, (0.8, 0.0))
    assert a["left"] and not a["right"] and not a["danger"]


def test_pedestrians_are_predicted_at_constant_velocity():
    w = _scene(lambda b: b.ped(7.5, 10.0, -1.0, 0.0))
    a, _, ttc = _ask(w, (0.5, 0.0))
    # Gap 2.5 - r_ped - 0.254 closes at 1.5 m/s.
    expect = (2.5 - float(w.ped_radius[0]) - 0.254) / 1.5
    assert abs(ttc - expect) <= 0.1 + 1e-6 and a["danger"]
    _, _, ttc_static = _ask(w, (0.5, 0.0), ped_vel=jnp.zeros_like(w.ped_vel))
    assert ttc_static > 1.5


def test_hold_answers_reuses_until_a_change_persists():
    T = 12
    raw = np.tile(np.array([1, 1, 1, 1, 0], bool), (T, 1))
    raw[3, 0] = False                 # one-frame flicker: ignored
    raw[6:, 1] = False                # lasting change: taken up at frame 6
    raw[9, 4] = True                  # danger: at once (and gone at once)
    corr = np.full((T, 2), np.nan, np.float32)
    corr[9] = [0.3, 1.6]
    held, c, changed = hold_answers(raw, corr, min_hold_frames=3)
    assert held[3, 0] and held[5, 1] and not held[6, 1]
    assert held[9, 4] and not held[10, 4]
    assert np.flatnonzero(changed).tolist() == [0, 6, 9, 10]
    np.testing.assert_allclose(c[9], [0.3, 1.6])
    assert np.all(np.isnan(c[:9])) and np.all(np.isnan(c[10:]))


def test_annotate_episode_writes_the_answers_format(tmp_path):
    from halo_jax.data.answers import read_answers

    w = _scene(lambda b: b.box(8.0, 10.6, 4.0, 0.1, 1.0, (200, 200, 200)))
    T = 5
    poses = np.tile(np.asarray(w.start), (T, 1))
    poses[:, 0] += np.arange(T) * 0.1
    actions = np.tile([0.8, 0.0], (T, 1))
    pp = np.tile(np.asarray(w.ped_pos), (T, 1, 1))
    pv = np.tile(np.asarray(w.ped_vel), (T, 1, 1))
    ans = annotate_episode(tmp_path, w, poses, actions, pp, pv, ROBOT)
    back = read_answers(tmp_path, num_frames=T)
    np.testing.assert_array_equal(back.answers, ans.answers)
    assert back.answered.all() and not back.answers[:, 0].any() and back.answers[:, 1].all()
