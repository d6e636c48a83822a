import jax
import numpy as np
import pytest

from halo_jax.data.answers import read_answers
from halo_jax.data.episode import read_episode
from halo_jax.data.extract import ExtractConfig, extract_bag
from halo_jax.errors import InputError
from halo_jax.robots import RobotConfig
from halo_jax.sim import families as F
from halo_jax.sim.expert import expert_init, make_expert_policy
from halo_jax.sim.loop import SimConfig, make_episode
from halo_jax.sim.record import annotate_extracted, record_drive, render_trace
from halo_jax.sim.render import default_camera

ROBOT = RobotConfig.jackal()


def test_recorded_drive_extracts_and_annotates_round_trip(tmp_path):
    world = F.make_world("sidewalk", 2)
    cfg = SimConfig(camera=None, max_steps=30)
    final, trace, _ = jax.jit(make_episode(make_expert_policy(ROBOT), cfg))(world, expert_init(world, ROBOT),
                                                                            jax.random.key(0))
    n = int(np.asarray(trace.active).sum())
    cam = default_camera(size=64)
    bag = record_drive(tmp_path / "sim_Jackal.bag", world, trace, n, cam, ROBOT, dt=cfg.dt)
    assert bag.exists() and (tmp_path / "sim_Jackal.bag.sim.npz").exists()
    result = extract_bag(bag, tmp_path / "episodes", ExtractConfig(rate_hz=5.0), robot="jackal")
    assert result.status == "done" and len(result.episodes) == 1
    ep_dir = tmp_path / "episodes" / result.episodes[0]
    ep = read_episode(ep_dir)
    # 30 steps at 10 Hz resampled to 5 Hz: about every other step, each frame exactly one step.
    k = np.rint((ep.stamps - ep.stamps[0]) / cfg.dt).astype(int)
    np.testing.assert_allclose((ep.stamps - ep.stamps[0]) / cfg.dt, k, atol=1e-3)
    assert 14 <= len(ep) <= 16 and np.all(np.diff(k) >= 1) and k[-1] < 30 and k[0] == 0
    np.testing.assert_allclose(ep.pose[:, :2], np.asarray(trace.pose)[k, :2], atol=1e-4)
    np.testing.assert_allclose(ep.v, np.asarray(trace.velocity)[k, 0], atol=1e-4)
    np.testing.assert_allclose(ep.omega, np.asarray(trace.velocity)[k, 1], atol=1e-4)
    finite = np.isfinite(np.asarray(trace.scan)[k])
    np.testing.assert_array_equal(np.isfinite(ep.scan), finite)
    np.testing.assert_allclose(ep.scan[finite], np.asarray(trace.scan)[k][finite], atol=1e-4)
    # Frames are the renders, through JPEG.
    frames = render_trace(world, np.asarray(trace.pose)[k], np.asarray(trace.ped_pos)[k], cam)
    assert ep.image(3).shape == (64, 64, 3)
    assert np.mean(np.abs(ep.image(3).astype(int) - frames[3].astype(int))) < 6.0
    # The oracle answers the extracted episode.
    ans = annotate_extracted(ep_dir, bag, ROBOT)
    back = read_answers(ep_dir, num_frames=len(ep))
    assert back.answered.all()
    np.testing.assert_array_equal(back.answers, ans.answers)
    assert not back.answers[:, 4].any()  # the expert's drive is never in danger


def test_record_refuses_bad_paths(tmp_path):
    world = F.make_world("plaza", 0)
    with pytest.raises(InputError, match="bag"):
        record_drive(tmp_path / "x.mcap", world, None, 10, default_camera(size=32))
    with pytest.raises(InputError, match="sidecar"):
        annotate_extracted(tmp_path, tmp_path / "missing.bag")
