"""VANP: VICReg against a NumPy reference, the samples, the arc steering, the pre-training step,
and the whole run (pre-training, downstream policy, bundle, closed loop) on tiny shapes."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.nn.policy import ActionScale
from halo_jax.vanp.bundle import (export_vanp, load_vanp, make_vanp_policy, read_vanp_bundle, vanp_initial_carry,
                                  waypoint_twist)
from halo_jax.vanp.data import build_vanp_data, load_vanp_data
from halo_jax.vanp.losses import VICRegCoefficients, downstream_loss, pretext_loss, vicreg_loss, vicreg_terms
from halo_jax.vanp.model import VANPConfig
from halo_jax.vanp.train import VANPDeviceData, VANPTrainConfig, fit_vanp, make_vanp_functions

TINY = VANPConfig(image_hw=(16, 16), history=3, history_stride=1, pred_len=4, cnn_channels=(8, 16), feature_size=16,
                  num_layers=1, num_heads=2, mlp_dim=32, n_registers=2, action_d_model=8, action_layers=1,
                  projector_dims=(32, 32), goal_hidden=(8,), controller_hidden=(16,), track_steps=2)

# The same loops in both training tests, so their compiled steps are shared. A checkpoint (and
# its curves.png) at each phase's end only, beside the interruption hook's.
TRAIN = VANPTrainConfig(batch_size=16, learning_rate=2e-3, steps_per_call=10, pretrain_steps=20, policy_steps=40,
                        eval_every=20, checkpoint_every=40)


# --- VICReg vs a NumPy reference -------------------------------------------------------------


def _np_vicreg(z1, z2):
    """Term by term, with explicit loops for the covariance's off-diagonal sum."""
    z1, z2 = np.asarray(z1, np.float64), np.asarray(z2, np.float64)
    n, d = z1.shape
    inv = np.mean((z1 - z2) ** 2)
    var = sum(np.mean(np.maximum(0.0, 1.0 - np.sqrt(z.var(axis=0, ddof=1) + 1e-4))) for z in (z1, z2))
    cov = 0.0
    for z in (z1, z2):
        c = np.cov(z, rowvar=False)  # (D, D), ddof 1
        cov += sum(c[i, j] ** 2 for i in range(d) for j in range(d) if i != j) / d
    return inv, var, cov


@pytest.mark.parametrize("n,d,scale", [(7, 5, 1.0), (16, 3, 0.2), (4, 6, 3.0)])
def test_vicreg_terms_match_numpy(n, d, scale):
    rng = np.random.default_rng(n * d)
    z1 = (rng.normal(size=(n, d)) * scale).astype(np.float32)
    z2 = (z1 + rng.normal(size=(n, d)) * 0.5).astype(np.float32)
    t = vicreg_terms(jnp.asarray(z1), jnp.asarray(z2))
    inv, var, cov = _np_vicreg(z1, z2)
    np.testing.assert_allclose(float(t["invariance"]), inv, rtol=1e-5)
    np.testing.assert_allclose(float(t["variance"]), var, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(float(t["covariance"]), cov, rtol=1e-4)
    loss, _ = vicreg_loss(jnp.asarray(z1), jnp.asarray(z2))
    np.testing.assert_allclose(float(loss), 25 * inv + 25 * var + cov, rtol=1e-4)


def test_vicreg_terms_with_a_mask_are_those_of_the_marked_rows():
    rng = np.random.default_rng(1)
    z1, z2 = (rng.normal(size=(6, 4)).astype(np.float32) for _ in range(2))
    junk = rng.normal(size=(5, 4)).astype(np.float32) * 100.0  # padding rows must not count
    mask = jnp.asarray(np.arange(11) < 6)
    got = vicreg_terms(jnp.asarray(np.concatenate([z1, junk])), jnp.asarray(np.concatenate([z2, -junk])), mask)
    inv, var, cov = _np_vicreg(z1, z2)
    np.testing.assert_allclose([float(got[k]) for k in ("invariance", "variance", "covariance")], [inv, var, cov],
                               rtol=1e-4, atol=1e-7)


def test_vicreg_hand_cases_and_finite_gradients():
    z = jnp.ones((5, 3))
    t = vicreg_terms(z, z)
    # Identical constant embeddings: no invariance or covariance term, variance 2 (1 - sqrt(1e-4)).
    assert float(t["invariance"]) == 0.0 and float(t["covariance"]) == 0.0
    np.testing.assert_allclose(float(t["variance"]), 2 * (1 - 0.01), rtol=1e-6)
    # Unit-variance uncorrelated columns: variance term 0 (every std >= 1).
    z = jnp.asarray([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]) * math.sqrt(3 / 4) * 1.01
    t = vicreg_terms(z, z)
    assert float(t["variance"]) == 0.0 and float(t["covariance"]) < 1e-12
    g = jax.jit(jax.grad(lambda a: vicreg_loss(a, a + 1.0)[0]))(jnp.ones((4, 3)))
    assert np.isfinite(np.asarray(g)).all()


def test_pretext_and_downstream_losses_weigh_their_terms():
    rng = np.random.default_rng(0)
    zv, za, zg = (jnp.asarray(rng.normal(size=(6, 4)), jnp.float32) for _ in range(3))
    coef = VICRegCoefficients()
    loss, info = pretext_loss(zv, za, zg, coef)
    lg, _ = vicreg_loss(zv, zg)
    la, _ = vicreg_loss(zv, za)
    np.testing.assert_allclose(float(loss), 0.7 * float(lg) + 0.3 * float(la), rtol=1e-6)
    wp, tw = jnp.ones((2, 3, 2)), jnp.zeros((2, 3, 2))
    loss, info = downstream_loss(wp, tw, jnp.asarray([1.0, 3.0]), jnp.asarray([0.0, 0.0]))
    np.testing.assert_allclose(float(loss), 0.7 * 1.0 + 0.3 * 5.0, rtol=1e-6)


# --- steering along the arc --------------------------------------------------------------------


@pytest.mark.parametrize("v,w", [(1.0, 0.0), (0.8, 0.6), (1.5, -1.2), (0.3, 1.9)])
def test_waypoint_twist_inverts_the_unicycle_arc(v, w):
    from halo_jax.geometry import rollout_unicycle

    t = 0.4
    end = rollout_unicycle(jnp.asarray([v, w]), t, 0.1)[-1, :2]
    got = waypoint_twist(end, t, ActionScale())
    np.testing.assert_allclose(np.asarray(got), [v, w], atol=1e-4)


def test_waypoint_twist_clips_and_turns_toward_a_point_behind():
    scale = ActionScale()
    np.testing.assert_allclose(np.asarray(waypoint_twist(jnp.asarray([10.0, 0.0]), 0.4, scale)), [2.0, 0.0])
    behind = np.asarray(waypoint_twist(jnp.asarray([-1.0, 0.2]), 0.4, scale))
    assert behind[0] == 0.0 and behind[1] == 2.0


# --- samples from episodes ----------------------------------------------------------------------


def _write_drive(root, name, t=14, *, seed=0, dt=0.2, hw=(20, 24)):
    """An episode of a curved drive whose frames brighten with x (so images track the motion)."""
    from halo_jax.data.episode import write_episode

    rng = np.random.default_rng(seed)
    v, w = rng.uniform(0.6, 1.2), rng.uniform(-0.4, 0.4)
    yaw = w * dt * np.arange(t)
    x = np.cumsum(np.concatenate([[0.0], v * dt * np.cos(yaw[:-1])]))
    y = np.cumsum(np.concatenate([[0.0], v * dt * np.sin(yaw[:-1])]))
    images = []
    for i in range(t):
        img = np.zeros(hw + (3,), np.uint8)
        img[..., 0] = np.uint8(min(255, 20 * i))
        img[: hw[0] // 2, ..., 1] = np.uint8(128 + 100 * np.sign(w))
        img[..., 2] = rng.integers(0, 40, hw, dtype=np.uint8)
        images.append(img)
    write_episode(root / name, stamps=np.arange(t) * dt, pose=np.stack([x, y, yaw], -1), v=np.full(t, v),
                  omega=np.full(t, w), images=images, meta={"source": "test"})
    return root / name


def test_samples_history_waypoints_goal_frame_and_temporal_by_hand(tmp_path):
    from halo_jax.data.episode import read_episode
    from halo_jax.rl.transitions import TransitionConfig

    ep = read_episode(_write_drive(tmp_path, "e0", t=10))
    ep1 = read_episode(_write_drive(tmp_path, "e1", t=9, seed=1))
    tc = TransitionConfig(val_fraction=0.0, hold_frames=(3, 3))
    data = build_vanp_data([ep, ep1], TINY, tc)
    tr = data.train
    p = TINY.pred_len
    assert data.frames.shape == (19, 16, 16, 3)
    assert len(tr["history"]) == (10 - p) + (9 - p) and len(data.val["history"]) == 0
    np.testing.assert_array_equal(tr["history"][:3], [[0, 0, 0], [0, 0, 1], [0, 1, 2]])
    np.testing.assert_array_equal(tr["history"][10 - p], [10, 10, 10])  # the second episode starts at row 10
    np.testing.assert_array_equal(tr["goal_frame"][:2], [p, p + 1])
    # Waypoints: positions of frames t+1..t+P in the frame of t, by hand.
    pose = np.asarray(ep.pose)
    t = 2
    c, s = math.cos(pose[t, 2]), math.sin(pose[t, 2])
    d = pose[t + 1:t + 1 + p, :2] - pose[t, :2]
    np.testing.assert_allclose(tr["waypoints"][t], np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1),
                               atol=1e-5)
    # Temporal distance: brute force over the frames after t.
    from halo_jax.rl.goals import hindsight_goals

    goals, _ = hindsight_goals(pose, tc, np.random.default_rng(tc.seed))
    for t in range(10 - p):
        g = goals[t]
        dists = [math.hypot(*(pose[k, :2] - g)) for k in range(t + 1, 10)]
        hits = [k for k, dd in zip(range(t + 1, 10), dists) if dd <= tc.goal_tolerance_m]
        k = hits[0] if hits else t + 1 + int(np.argmin(dists))
        np.testing.assert_allclose(tr["temporal"][t], (k - t) * 0.2 / TINY.temporal_scale_s, rtol=1e-5)
    # The frame bank is the resized frames.
    from halo_jax.vanp.data import resize_frames

    # One frame resized alone and in the bank's batch are two programs: their float sums may
    # round to neighbouring uint8 values, nothing more.
    one = np.asarray(resize_frames(ep.image(3), (16, 16)))
    assert data.frames[3].dtype == one.dtype == np.uint8
    np.testing.assert_allclose(data.frames[3].astype(np.int16), one.astype(np.int16), rtol=0, atol=1)


def test_samples_refuse_a_frame_period_that_is_not_the_models(tmp_path):
    from halo_jax.data.episode import read_episode

    ep = read_episode(_write_drive(tmp_path, "e0", t=8, dt=0.1))
    with pytest.raises(InputError, match=r"e0: frames are 0.1 s apart.*frame_dt_s is 0.2"):
        build_vanp_data([ep], TINY)
    short = read_episode(_write_drive(tmp_path, "e1", t=3))
    with pytest.raises(InputError, match="no VANP sample"):
        build_vanp_data([short], TINY)


# --- training -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("vanp_drives")
    return [_write_drive(root, f"e{i}", t=14, seed=i) for i in range(5)]


@pytest.fixture(scope="module")
def vanp_data(drives):
    """The samples of the training tests (a fifth of the drives held out for validation)."""
    from halo_jax.rl.transitions import TransitionConfig

    return load_vanp_data(drives, TINY, TransitionConfig(val_fraction=0.2))


def test_pretrain_step_reduces_the_loss_on_a_tiny_set(vanp_data):
    tc = TRAIN
    fns = make_vanp_functions(TINY, tc)
    dd = VANPDeviceData.from_data(vanp_data, tc.val_max)
    # Evaluate on the training samples themselves: the same fixed set before and after. (The
    # padded training set has the validation set's shapes, and the calls are jitted as fit_vanp
    # jits them, so this test and the fitted run share their compiled programs.)
    dd_eval = dd.replace(val=dd.train)
    assert jax.tree.map(jnp.shape, dd_eval.val) == jax.tree.map(jnp.shape, dd.val)
    state = jax.jit(fns.pretrain_init)(jax.random.key(0))
    before = float(jax.jit(fns.pretrain_eval)(state.params, dd_eval)["val/pretext_loss"])
    call = jax.jit(fns.pretrain_call, donate_argnums=0)
    infos = []
    for _ in range(3):
        state, info = call(state, dd)
        infos.append(float(info["pretext/loss"]))
    after = float(jax.jit(fns.pretrain_eval)(state.params, dd_eval)["val/pretext_loss"])
    assert np.isfinite(infos).all()
    assert after < 0.9 * before, (before, after)


@pytest.fixture(scope="module")
def fitted(vanp_data, tmp_path_factory):
    """One whole tiny run (both phases and the bundle), shared by the tests that read it."""
    run = tmp_path_factory.mktemp("vanp_fit") / "run"
    return vanp_data, run, fit_vanp(vanp_data, run, TINY, TRAIN, progress=False, meta={"preset": "test"})


@pytest.fixture(scope="module")
def fitted_loop(fitted):
    """The fitted bundle's closed loop in the test worlds (`run_trials` of its `make_vanp_policy`):
    (bundle, initial carry, final state, trace, final carry), read by the closed-loop checks and
    by the seeds-in-one-program check as seed 0's own loop."""
    from halo_jax.sim.loop import run_trials

    bundle_path = fitted[2]["bundle"]
    b = load_vanp(bundle_path)
    worlds, cfg = _loop_worlds_and_config()
    policy = make_vanp_policy(bundle_path, control_dt_s=cfg.dt)
    carry0 = vanp_initial_carry(b, 2, control_dt_s=cfg.dt)
    final, trace, carry = run_trials(policy, worlds, carry0, jax.random.key(LOOP_SEED), cfg)
    return b, carry0, final, trace, carry


def test_fit_vanp_trains_exports_a_bundle_that_round_trips_and_drives(fitted, fitted_loop):
    from halo_jax.vanp.model import FrameEncoder, VANPPolicyNet

    data, run, out = fitted
    assert len(data.val["history"]) > 0
    tc = TRAIN
    pol = out["policy"]
    assert pol[-1]["policy/loss"] < pol[0]["policy/loss"]
    assert "val/ade" in pol[-1] and "val/pretext_loss" in out["pretrain"][-1]
    for phase in ("pretrain", "policy"):
        assert (run / phase / "curves.png").stat().st_size > 0
        rows = [json.loads(x) for x in (run / phase / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [h["step"] for h in out[phase]]
    # The device data is padded to fixed row counts; the validation metrics count the real
    # samples only: the same numbers as on the unpadded validation set.
    dd = VANPDeviceData.from_data(data, tc.val_max)
    n_val = len(data.val["history"])
    assert dd.frames.shape[0] % 256 == 0 and dd.val["history"].shape[0] % 256 == 0
    assert int(dd.val["valid"].sum()) == n_val and int(dd.train["valid"].sum()) == len(data.train["history"])
    bare = dd.replace(val={k: jnp.asarray(v) for k, v in data.val.items()})
    fns = make_vanp_functions(TINY, tc)
    params = jax.jit(fns.pretrain_init)(jax.random.key(5)).params  # the projector's BatchNorm too
    for ev, args in ((fns.pretrain_eval, (params,)), (fns.policy_eval, (out["state"].params,))):
        if ev is fns.policy_eval:
            bank = jax.jit(fns.encode_bank)(out["state"].encoder, dd.frames)
            args_p, args_b = args + (dd, bank), args + (bare, bank)
        else:
            args_p, args_b = args + (dd,), args + (bare,)
        got = {k: float(v) for k, v in jax.jit(ev)(*args_p).items()}
        want = {k: float(v) for k, v in jax.jit(ev)(*args_b).items()}
        assert got == pytest.approx(want, rel=1e-4, abs=1e-6), ev
    assert got == pytest.approx({k: pol[-1][k] for k in got}, rel=1e-6)  # what the run logged
    bundle_path = out["bundle"]
    blob = bundle_path.read_bytes()
    # Round trip: the loaded networks give exactly what the trained parameters give.
    b = load_vanp(bundle_path)
    assert b.config == TINY and b.meta["preset"] == "test"
    frames = jnp.asarray(data.frames[data.val["history"][:3]])
    goal = jnp.asarray(data.val["goal"][:3])
    feats = FrameEncoder(TINY).apply({"params": out["state"].encoder}, frames)
    want, _ = VANPPolicyNet(TINY).apply({"params": out["state"].params}, feats, goal)
    got, _ = b.plan(frames, goal)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    # A second fit in the same directory resumes at the end: no update, the same bundle.
    again = fit_vanp(data, run, TINY, tc, progress=False, meta={"preset": "test"})
    assert again["step"] == 60 and [h["step"] for h in again["policy"]] == [h["step"] for h in pol]
    assert again["bundle"].read_bytes() == blob
    # ... and another configuration in it is refused.
    with pytest.raises(InputError, match="config.json"):
        fit_vanp(data, run, TINY, dataclasses.replace(tc, learning_rate=1e-3), progress=False,
                 meta={"preset": "test"})
    _drives_the_closed_loop(fitted_loop)


def test_an_interrupted_vanp_run_resumes_to_the_same_numbers(fitted, tmp_path):
    data, _, ref = fitted
    stop_at = {10, 30}  # mid pre-training, then mid downstream (global update counts)
    kw = dict(progress=False, meta={"preset": "test"})
    first = fit_vanp(data, tmp_path / "b", TINY, TRAIN, on_step=lambda s: s in stop_at, **kw)
    assert first["bundle"] is None and first["step"] == 10 and first["policy"] == []
    second = fit_vanp(data, tmp_path / "b", TINY, TRAIN, on_step=lambda s: s in stop_at, **kw)
    assert second["bundle"] is None and [h["step"] for h in second["policy"]] == [10]
    third = fit_vanp(data, tmp_path / "b", TINY, TRAIN, **kw)
    assert third["pretrain"] == ref["pretrain"] and third["policy"] == ref["policy"]
    assert third["bundle"].read_bytes() == ref["bundle"].read_bytes()


def _loop_worlds_and_config():
    from halo_jax.sim import families as F
    from halo_jax.sim import world as W
    from halo_jax.sim.loop import SimConfig
    from halo_jax.sim.render import default_camera

    def world(seed):
        wb = F.WorldBuilder(W.WorldShape(raster_hw=(40, 40), cell_m=0.25, max_boxes=2, max_cylinders=2,
                                         max_pedestrians=2), np.random.default_rng(seed), background=W.SIDEWALK)
        wb.box(8.0, 6.5, 0.5, 0.5, 1.0, (0.8, 0.2, 0.2))
        return wb.build(start=(2.0, 5.0, 0.0), goal=(8.0, 5.0), family="sidewalk")

    return W.stack_worlds([world(0), world(1)]), SimConfig(camera=default_camera(size=24), dt=0.1, max_steps=4,
                                                           record_images=True)


LOOP_SEED = 0  # the key of the closed-loop tests' trials


def _drives_the_closed_loop(fitted_loop):
    b, carry0, final, trace, carry = fitted_loop
    assert carry0["frames"].shape == (2, (TINY.span - 1) * 2 + 1, 16, 16, 3)
    acts = np.asarray(trace.action)
    assert acts.shape == (2, 4, 2) and np.isfinite(acts).all()
    assert (acts[..., 0] >= 0).all() and (acts[..., 0] <= 2.0).all() and (np.abs(acts[..., 1]) <= 2.0).all()
    assert np.asarray(carry["started"]).all()
    from halo_jax.vanp.data import resize_frames

    imgs = np.asarray(resize_frames(trace.image, TINY.image_hw))  # (2, T, 16, 16, 3) what the policy saw
    # The buffer holds the last images seen, newest last (one every control step).
    np.testing.assert_array_equal(np.asarray(carry["frames"][:, -4:]), imgs)
    # The first action is the bundle's own act on the first image repeated H times, the goal
    # 6 m ahead; the fourth on the images of steps 3, 1 and (filled at the start) 0 ... two steps apart.
    goal = jnp.asarray([[6.0, 0.0], [6.0, 0.0]])
    hist0 = jnp.broadcast_to(jnp.asarray(imgs[:, :1]), (2, TINY.history) + imgs.shape[2:])
    np.testing.assert_allclose(acts[:, 0], np.asarray(b.act(hist0, goal)), rtol=1e-4, atol=1e-5)
    hist3 = jnp.asarray(imgs[:, [0, 1, 3]])  # buffer of 5: [0, 0, 1, 2, 3][::2] = images 0, 1, 3
    pose = np.asarray(trace.pose[:, 3])
    d = np.asarray([8.0, 5.0]) - pose[:, :2]
    gx = np.cos(pose[:, 2]) * d[:, 0] + np.sin(pose[:, 2]) * d[:, 1]
    gy = -np.sin(pose[:, 2]) * d[:, 0] + np.cos(pose[:, 2]) * d[:, 1]
    goal3 = jnp.asarray(np.stack([np.hypot(gx, gy), np.arctan2(gy, gx)], -1), jnp.float32)
    np.testing.assert_allclose(acts[:, 3], np.asarray(b.act(hist3, goal3)), rtol=1e-3, atol=1e-4)


def test_every_seed_in_one_closed_loop_program_equals_each_seeds_own_loop(fitted_loop, good_bundle):
    """The benchmark's VANP evaluation (`run_vanp_seeds`: seeds x trials, one program) drives each
    seed's bundle exactly as that bundle's own `run_trials` does in the same trials (the fitted
    bundle's own loop is `fitted_loop`'s, in the same worlds with the same config and key)."""
    from halo_jax.benchmark.vanp_stage import run_vanp_seeds
    from halo_jax.sim.loop import run_trials

    worlds, cfg = _loop_worlds_and_config()
    bundles = [fitted_loop[0], load_vanp(good_bundle)]
    key = jax.random.key(LOOP_SEED)
    final, trace = run_vanp_seeds(bundles, worlds, key, cfg)
    assert trace.action.shape == (2, 2, 4, 2)
    for s, b in enumerate(bundles):
        if s == 0:
            f1, t1 = fitted_loop[2], fitted_loop[3]
        else:
            f1, t1, _ = run_trials(make_vanp_policy(b, control_dt_s=cfg.dt), worlds,
                                   vanp_initial_carry(b, 2, control_dt_s=cfg.dt), key, cfg)
        np.testing.assert_allclose(np.asarray(trace.action[s]), np.asarray(t1.action), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(final.robot.pose[s]), np.asarray(f1.robot.pose), rtol=1e-5, atol=1e-5)
    assert not np.allclose(np.asarray(trace.action[0]), np.asarray(trace.action[1]))


# --- hostile bundles ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_bundle(tmp_path_factory):
    from halo_jax.vanp.model import FrameEncoder, VANPPolicyNet

    h, w = TINY.image_hw
    enc = jax.jit(FrameEncoder(TINY).init)(jax.random.key(0), jnp.zeros((1, h, w, 3), jnp.uint8))["params"]
    pol = jax.jit(VANPPolicyNet(TINY).init)(jax.random.key(1), jnp.zeros((1, TINY.history, TINY.feature_size)),
                                            jnp.zeros((1, 2)))["params"]
    path = export_vanp(tmp_path_factory.mktemp("vanp_bundle") / "ok.msgpack", enc, pol, TINY, meta={"seed": 0})
    read_vanp_bundle(path)  # the good one loads
    return path


def _edit(raw, what):
    if what == "format":
        raw["format"] = "halo-jax/policy-bundle"
    elif what == "version":
        raw["version"] = 99
    elif what == "history_type":
        raw["model"]["history"] = "4"
    elif what == "zero_size":
        raw["model"]["feature_size"] = 0
    elif what == "track_steps":
        raw["model"]["track_steps"] = 9
    elif what == "missing_param":
        del raw["params"]["policy"]["controller_out"]
    elif what == "shape":
        raw["model"]["feature_size"] = 32
    elif what == "nan":
        leaf = raw["params"]["encoder"]["compressor"]["bias"]
        a = np.frombuffer(leaf["data"], np.float32).copy()
        a[0] = np.nan
        leaf["data"] = a.tobytes()
    elif what == "no_params":
        del raw["params"]
    return raw


@pytest.mark.parametrize("what,match", [
    ("format", r"not a halo-jax/vanp-bundle file"),
    ("version", r"version 99 is newer"),
    ("history_type", r"model\.history: expected an integer"),
    ("zero_size", r"model\.feature_size: expected an integer >= 1"),
    ("track_steps", r"model: track_steps"),
    ("missing_param", r"params/policy/controller_out: missing"),
    ("shape", r"params/.*shape"),
    ("nan", r"params/encoder/compressor/bias: 1 non-finite"),
    ("no_params", r"params: missing"),
    ("truncated", r"not a msgpack VANP bundle"),
])
def test_bad_vanp_bundles_are_refused_in_one_line(good_bundle, tmp_path, what, match):
    path = good_bundle
    bad = tmp_path / "bad.msgpack"
    if what == "truncated":
        bad.write_bytes(path.read_bytes()[:-40])
    else:
        raw = msgpack.unpackb(path.read_bytes(), raw=False)
        bad.write_bytes(msgpack.packb(_edit(raw, what), use_bin_type=True))
    before = bad.read_bytes()
    with pytest.raises(InputError) as err:
        load_vanp(bad)
    msg = str(err.value)
    assert "\n" not in msg and str(bad) in msg
    assert __import__("re").search(match, msg), msg
    assert bad.read_bytes() == before


def test_presets_build_and_take_the_robot_and_frame_period():
    from halo_jax.vanp.presets import VANP_PRESET_NAMES, vanp_preset

    for name in VANP_PRESET_NAMES:
        mc, tc = vanp_preset(name)
        assert mc.track_steps <= mc.pred_len and tc.pretrain_steps % tc.steps_per_call == 0
    mc, _ = vanp_preset("demo", action_scale=ActionScale((0.0, -1.0), (1.0, 1.0)), frame_dt_s=0.1)
    assert mc.action_scale.high == (1.0, 1.0) and mc.frame_dt_s == 0.1
    assert vanp_preset("paper")[0].history == 6 and vanp_preset("paper")[0].pred_len == 20
    with pytest.raises(InputError, match="unknown 'huge'"):
        vanp_preset("huge")
    # Each benchmark preset names its VANP sizes; an unknown name is refused when the preset is made.
    from halo_jax.benchmark.presets import get_preset

    assert {n: get_preset(n).vanp for n in ("tiny", "demo", "standard", "paper")} == {
        "tiny": "tiny", "demo": "demo", "standard": "demo", "paper": "paper"}
    assert "vanp" in get_preset("demo").eval.methods
    with pytest.raises(InputError, match="vanp: unknown VANP preset 'huge'"):
        dataclasses.replace(get_preset("tiny"), vanp="huge")
