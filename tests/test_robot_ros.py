"""`sim-ros` + `drive` over a real roscore (started per module on a free port, 127.0.0.1 only).

An exported policy bundle and HALO+DWA each drive the simulated Jackal to the goal of an easy
world (no obstacles, goal 4 m away), with the same outcome as the in-process closed loop
(`halo_jax.sim.loop.run_trials` with `evaluate.make_policy`) on the same world: both reach the
goal, arrival times within ARRIVAL_TOL_S and paths within FRECHET_TOL_M (docs/robot.md says why
they differ at all). A camera that stops publishing makes the node command zero within its
timeout; `rosbag record` on the simulator and the node's own `--record` both give bags that
`halo-jax extract` reads, with the simulator's poses. Skipped, with the reason, without ROS 1.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import encoder_resize
from halo_jax.robot.rosenv import ros_missing

pytestmark = pytest.mark.skipif(ros_missing() is not None, reason=str(ros_missing()))

ARRIVAL_TOL_S = 0.6   # |t_ros - t_in_process|: sim step 0.05 s vs 0.2 s, up to one control tick of delay
FRECHET_TOL_M = 0.25  # discrete Frechet distance between the two paths
EPOCH_S = 1_630_000_000.0
CLI = [sys.executable, "-m", "halo_jax.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc, sig=signal.SIGINT, timeout=20.0):
    """Signal a process group we started, wait, and kill it if it lingers."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        except ProcessLookupError:
            pass


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    """A roscore of our own: free port, ROS_HOME in tmp, loopback only, /use_sim_time set."""
    home = tmp_path_factory.mktemp("roshome")
    port = _free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOME=str(home), ROS_IP="127.0.0.1",
               ROS_LOG_DIR=str(home / "log"), PYTHONPATH=str(Path(__file__).resolve().parents[1]),
               PYTHONUNBUFFERED="1")
    env.pop("ROS_HOSTNAME", None)
    core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            r = subprocess.run(["rosparam", "set", "/use_sim_time", "true"], env=env, capture_output=True, timeout=20)
            if r.returncode == 0:
                break
            if time.monotonic() > deadline or core.poll() is not None:
                pytest.fail(f"roscore on port {port} did not start")
            time.sleep(0.5)
        yield env
    finally:
        _stop(core)


@pytest.fixture(scope="module")
def easy(tmp_path_factory, drive_bundles):
    """An obstacle-free world (the plaza's ground, nothing standing) with the goal 4 m away, the
    hand-made bundles (conftest's `drive_bundles`) and their encoder input size."""
    from halo_jax.sim.families import make_world
    from halo_jax.sim.world import save_world

    d = tmp_path_factory.mktemp("easy")
    w = make_world("plaza", 0)
    w = w.replace(box_valid=jnp.zeros_like(w.box_valid), cyl_valid=jnp.zeros_like(w.cyl_valid),
                  ped_valid=jnp.zeros_like(w.ped_valid), ped_pos=jnp.full_like(w.ped_pos, 1e4),
                  start=jnp.array([8.0, 12.0, 0.3], jnp.float32), goal=jnp.array([12.0, 12.0], jnp.float32))
    save_world(d / "world.npz", w)
    return {"dir": d, "world": w, "policy": drive_bundles.policy(d / "p.msgpack"),
            "reward": drive_bundles.reward(d / "r.msgpack"), "image": drive_bundles.image}


def _closed_loop(env, tmp, easy, drive_args, sim_args=(), record_topics=None, max_time=12.0):
    """Run sim-ros and drive (and `rosbag record`) together in `easy`'s world until the simulator ends."""
    result = tmp / "sim.json"
    procs = {}
    logs = {name: open(tmp / f"{name}.log", "w") for name in ("sim", "drive", "rosbag")}
    try:
        procs["sim"] = subprocess.Popen(
            [*CLI, "sim-ros", "--world", str(easy["dir"] / "world.npz"), "--publish-goal", "--wait-for-driver",
             "--stop-on-done", "--max-time", str(max_time), "--image-height", str(encoder_resize(easy["image"])),
             "--result", str(result), *sim_args],
            env=env, stdout=logs["sim"], stderr=subprocess.STDOUT, start_new_session=True)
        procs["drive"] = subprocess.Popen([*CLI, "drive", *drive_args], env=env, stdout=logs["drive"],
                                          stderr=subprocess.STDOUT, start_new_session=True)
        if record_topics:
            procs["rosbag"] = subprocess.Popen(["rosbag", "record", "-O", str(tmp / "sim_Jackal.bag"), *record_topics],
                                               env=env, stdout=logs["rosbag"], stderr=subprocess.STDOUT,
                                               start_new_session=True)
        procs["sim"].wait(timeout=240)
    finally:
        for name in ("drive", "rosbag", "sim"):
            if name in procs:
                _stop(procs[name])
        for f in logs.values():
            f.close()
    drive_log = (tmp / "drive.log").read_text()
    assert procs["sim"].returncode == 0, (tmp / "sim.log").read_text()[-3000:]
    assert procs["drive"].returncode == 0, drive_log[-3000:]
    summary = json.loads(drive_log.strip().splitlines()[-1].split("halo-jax drive: ", 1)[1])
    return json.loads(result.read_text()), summary


def _in_process(easy, method, *, act=None, score=None):
    """The same drive in `easy`'s world in the in-process closed loop (as the benchmark's evaluation
    runs it)."""
    from halo_jax.benchmark.evaluate import make_policy
    from halo_jax.geometry import CameraConfig
    from halo_jax.nn.encoders import PatchProjConfig, PatchProjEncoder
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.loop import SimConfig, run_trials
    from halo_jax.sim.world import stack_worlds

    robot, image = RobotConfig.jackal(), easy["image"]
    enc = PatchProjEncoder(PatchProjConfig(image_size=image))
    policy, _ = make_policy(method, robot=robot, encoder=enc, act=act, score=score)
    cfg = SimConfig(robot=robot, camera=CameraConfig.scand_jackal().encoder_view(image),
                    dt=0.2, max_steps=40, goal_radius_m=0.5)
    final, trace, _ = run_trials(policy, stack_worlds([easy["world"]]), jnp.zeros(1), jax.random.key(0), cfg)
    steps = int(final.step[0])
    path = np.concatenate([np.asarray(trace.pose[0, :steps, :2]), np.asarray(final.robot.pose[:, :2])])
    return bool(final.reached[0]), steps * cfg.dt, path


def _compare(ros, ref):
    from halo_jax.metrics import discrete_frechet

    reached, t_ref, path_ref = ref
    assert ros["reached"] and not ros["collided"] and reached
    assert abs(ros["time_s"] - t_ref) <= ARRIVAL_TOL_S, (ros["time_s"], t_ref)
    n = int(round(ros["time_s"] / ros["dt"])) + 1
    path = np.asarray(ros["poses"], np.float64)[:n, :2]
    # The reference sampled as densely as the ROS run (0.05 s), so the discrete distance measures
    # how far the paths are apart, not half the 0.2 s sample spacing (0.2 m at 2 m/s).
    up = int(round(0.2 / ros["dt"]))
    s = np.arange((len(path_ref) - 1) * up + 1) / up
    dense = np.stack([np.interp(s, np.arange(len(path_ref)), path_ref[:, i]) for i in range(2)], -1)
    fr = float(discrete_frechet(path, dense))
    assert fr <= FRECHET_TOL_M, (fr, ros["time_s"], t_ref)


def test_policy_bundle_reaches_the_goal_and_bags_extract(ros_env, easy, tmp_path):
    from halo_jax.cli import main
    from halo_jax.data.episode import read_episode
    from halo_jax.data.topics import JACKAL
    from halo_jax.export import load_policy

    drive_bag = tmp_path / "drive.bag"
    ros, summary = _closed_loop(ros_env, tmp_path, easy, ["--bundle", str(easy["policy"]), "--record", str(drive_bag)],
                                record_topics=[JACKAL.image, JACKAL.odom, JACKAL.scan, "/cmd_vel"])
    _compare(ros, _in_process(easy, "policy", act=load_policy(easy["policy"]).mean_fn))
    assert summary["reasons"]["drive"] >= 10 and summary["record"] == str(drive_bag)
    assert summary["total_ms"]["p50"] > 0
    # Both bags go through extract; the frames' poses are the simulator's at their stamps.
    poses = np.asarray(ros["poses"], np.float64)
    times = EPOCH_S + np.asarray(ros["times"])
    for bag in (tmp_path / "sim_Jackal.bag", drive_bag):
        out = tmp_path / f"ep_{bag.stem}"
        assert main(["extract", str(bag), "--out", str(out), "--robot", "jackal", "--no-progress", "--workers", "1"]) == 0
        (ep_dir,) = sorted(out.glob("*_seg*"))
        ep = read_episode(ep_dir)
        assert len(ep) >= 10 and ep.image_hw == (64, 113)
        k = np.searchsorted(times, np.asarray(ep.stamps) - 1e-6)
        np.testing.assert_allclose(np.asarray(ep.pose)[:, :2], poses[k, :2], atol=2e-3)


def test_halo_dwa_reaches_the_goal(ros_env, easy, tmp_path):
    from halo_jax.export import load_reward

    ros, summary = _closed_loop(ros_env, tmp_path, easy, ["--reward", str(easy["reward"]), "--dwa"])
    _compare(ros, _in_process(easy, "halo_dwa", score=load_reward(easy["reward"]).score))
    assert summary["reasons"]["drive"] >= 10


def test_stale_camera_stops_the_robot(ros_env, easy, tmp_path):
    drop = 1.5
    ros, summary = _closed_loop(ros_env, tmp_path, easy, ["--bundle", str(easy["policy"])],
                                sim_args=["--drop-camera-after", str(drop)], max_time=4.0)
    assert not ros["reached"]
    t = np.asarray(ros["times"])
    v = np.asarray(ros["commands"])[:, 0]
    assert np.any(v[t < drop] > 0.5)                       # it drove while the camera was there
    # Last frame at or before `drop`; stale 0.5 s later; one control tick (0.2 s) and one sim step to act.
    assert np.all(v[t > drop + 0.5 + 0.2 + 0.1] == 0.0)
    assert summary["reasons"]["stale camera"] >= 5
