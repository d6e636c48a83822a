"""`halo-jax drive` with a VANP bundle, without ROS: the controller crops the robot's frames as
the training frames were cropped, keeps VANP's image history between ticks, restarts it when
driving resumes after a stop, and matches the closed loop's policy tick for tick; bundles it
cannot check are refused before any ROS connection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import CameraConfig
from halo_jax.robot.controller import build_controller, crop_resized
from halo_jax.robot.core import DriveCore, NodeConfig
from halo_jax.robot.presets import node_preset
from halo_jax.sim.loop import Observation
from halo_jax.vanp.bundle import export_vanp, load_vanp, make_vanp_policy, vanp_initial_carry
from halo_jax.vanp.model import FrameEncoder, VANPConfig, VANPPolicyNet

CROP = 56
TINY = VANPConfig(image_hw=(16, 16), history=3, history_stride=1, pred_len=4, cnn_channels=(8, 16), feature_size=16,
                  num_layers=1, num_heads=2, mlp_dim=32, n_registers=2, action_d_model=8, action_layers=1,
                  projector_dims=(32, 32), goal_hidden=(8,), controller_hidden=(16,), track_steps=2)


def _params(seed: int):
    h, w = TINY.image_hw
    enc = jax.jit(FrameEncoder(TINY).init)(jax.random.key(seed), jnp.zeros((1, h, w, 3), jnp.uint8))["params"]
    pol = jax.jit(VANPPolicyNet(TINY).init)(jax.random.key(seed + 1), jnp.zeros((1, TINY.history, TINY.feature_size)),
                                            jnp.zeros((1, 2)))["params"]
    return enc, pol


@pytest.fixture(scope="module")
def vanp_bundles(tmp_path_factory):
    d = tmp_path_factory.mktemp("vanp_drive")
    enc, pol = _params(0)
    view = CameraConfig.preset("jackal").encoder_view(CROP)
    good = export_vanp(d / "vanp.msgpack", enc, pol, TINY, camera=view)
    blind = export_vanp(d / "blind.msgpack", enc, pol, TINY)
    return good, blind


def _frames(n: int, seed: int = 0):
    """n distinct camera frames at the Jackal camera's aspect (RGB arrays, as a raw Image gives)."""
    cam = CameraConfig.preset("jackal")
    h = 72
    w = int(round(h * cam.width / cam.height))
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _reference_actions(bundle, frames, goals, control_dt_s=0.2):
    """The closed loop's VANP policy on the same crops, step by step from a fresh carry:
    the actions and the final carry."""
    b = load_vanp(bundle)
    policy = make_vanp_policy(b, control_dt_s=control_dt_s)
    carry = vanp_initial_carry(b, control_dt_s=control_dt_s)
    out = []
    for f, g in zip(frames, goals):
        obs = Observation(image=jnp.asarray(crop_resized(f, CROP)), scan=jnp.zeros(1), pose=jnp.zeros(3),
                          velocity=jnp.zeros(2), goal=jnp.asarray(g, jnp.float32), privileged=None)
        a, carry = policy(obs, carry)
        out.append(np.asarray(a, np.float64))
    return out, carry


def test_vanp_controller_matches_the_closed_loop_policy_tick_for_tick(vanp_bundles):
    good, _ = vanp_bundles
    c = build_controller(preset=node_preset("jackal"), bundle=str(good))
    assert c.method == "vanp" and c.needs_camera and not c.needs_scan and c.image_size == CROP
    c.warmup()
    frames = _frames(5)
    goals = [(4.0, 1.0), (3.8, 0.9), (3.5, 0.5), (3.0, -0.2), (2.6, -0.8)]
    want, carry = _reference_actions(good, frames, goals)
    got = [c.tick(f, None, (0.0, 0.0), g)[0] for f, g in zip(frames, goals)]
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, c.clamp(w), rtol=1e-4, atol=1e-5)
    # The history the controller holds is the closed loop's: the last three crops, oldest first.
    np.testing.assert_array_equal(np.asarray(c._carry["frames"]), np.asarray(carry["frames"]))
    first = np.asarray(carry["frames"])
    assert not np.array_equal(first[0], first[-1])
    # After a reset the history is the next frame alone, repeated (as a trial's first step).
    c.reset()
    alone = c.tick(frames[-1], None, (0.0, 0.0), goals[-1])[0]
    want1, carry1 = _reference_actions(good, frames[-1:], goals[-1:])
    np.testing.assert_allclose(alone, c.clamp(want1[0]), rtol=1e-4, atol=1e-5)
    held = np.asarray(c._carry["frames"])
    np.testing.assert_array_equal(held, np.asarray(carry1["frames"]))
    assert all(np.array_equal(held[0], h) for h in held)


def test_drive_core_restarts_the_history_after_a_stop(vanp_bundles):
    good, _ = vanp_bundles
    c = build_controller(preset=node_preset("jackal"), bundle=str(good))
    core = DriveCore(c, NodeConfig(camera_timeout_s=0.5, odom_timeout_s=0.5))
    core.set_goal(5.0, 0.0)
    frames = _frames(4, seed=1)
    for t, f in enumerate(frames[:3]):
        core.on_odom(t * 0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
        core.on_image(t * 0.2, f)
        assert core.tick(t * 0.2).reason == "drive"
    # The camera goes stale: a stop; when frames come back, the history starts from them.
    core.on_odom(2.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert core.tick(2.0).reason == "stale camera"
    core.on_image(2.0, frames[3])
    after = core.tick(2.0)
    assert after.reason == "drive"
    want, carry = _reference_actions(good, frames[3:], [(5.0, 0.0)])
    np.testing.assert_allclose(after.command, c.clamp(want[0]), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(c._carry["frames"]), np.asarray(carry["frames"]))


BAD = [
    (["--bundle", "{blind}"], r"blind\.msgpack: camera: this VANP bundle does not record the view"),
    (["--bundle", "{good}", "--robot", "spot"], r"vanp\.msgpack: camera: .*height 0\.76"),
    (["--bundle", "{good}", "--encoder", "patchproj"], r"--encoder/--weights: .*VANP bundle"),
]


@pytest.mark.parametrize("argv,match", BAD, ids=[str(i) for i in range(len(BAD))])
def test_drive_refuses_vanp_bundles_it_cannot_check(vanp_bundles, bad_input, argv, match, monkeypatch):
    import halo_jax.robot.drive_node as drive_node
    import halo_jax.robot.rosenv as rosenv

    def touched(*a, **k):
        pytest.fail("ROS touched before the input was checked")

    monkeypatch.setattr(rosenv, "import_ros", touched)
    monkeypatch.setattr(drive_node, "run_drive", touched)
    good, blind = vanp_bundles
    subs = {"{good}": str(good), "{blind}": str(blind)}
    bad_input.check(["drive", *(subs.get(a, a) for a in argv)], inputs=[good, blind], match=match)
