"""The drive node without ROS: the safety logic of each tick (hand-made inputs), the controller's
bundle / encoder / camera checks, the topic-map presets, and the commands' bad-input refusals
(all before any ROS connection, so these run where ROS is not installed)."""

import math

import numpy as np
import pytest

from halo_jax.robot.core import DriveCore, NodeConfig


@pytest.fixture(scope="module")
def bundles(tmp_path_factory, drive_bundles):
    d = tmp_path_factory.mktemp("bundles")
    return drive_bundles.policy(d / "p.msgpack"), drive_bundles.reward(d / "r.msgpack")


class FakeController:
    """Counts calls; returns a fixed command (to test DriveCore's decisions alone)."""

    needs_camera, needs_scan, beams = True, False, 360

    def __init__(self, cmd=(0.7, 0.2)):
        self.cmd, self.calls = cmd, []

    def tick(self, payload, scan, velocity, goal_xy):
        self.calls.append(goal_xy)
        return np.asarray(self.cmd), {"decode_s": 0.001, "encode_s": 0.002, "act_s": 0.003}


def test_core_stops_without_goal_stale_sensors_and_at_goal():
    ctl = FakeController()
    core = DriveCore(ctl, NodeConfig(camera_timeout_s=0.5, odom_timeout_s=0.3, goal_tolerance_m=0.3))
    core.on_odom(10.0, 1.0, 2.0, math.pi / 2, 0.0, 0.0)
    core.on_image(10.0, b"jpeg")
    assert core.tick(10.1).reason == "no goal"
    core.set_goal(1.0, 5.0)
    t = core.tick(10.1)
    assert t.reason == "drive" and t.command == (0.7, 0.2)
    # Robot at (1, 2) facing +y; goal (1, 5) is 3 m straight ahead in the robot frame.
    np.testing.assert_allclose(ctl.calls[-1], (3.0, 0.0), atol=1e-9)
    assert core.tick(10.31).reason == "stale odometry"           # odom 0.31 s old > 0.3
    core.on_odom(10.6, 1.0, 2.0, math.pi / 2, 0.0, 0.0)
    assert core.tick(10.6).reason == "stale camera"              # image 0.6 s old > 0.5
    core.on_image(10.6, b"jpeg")
    core.on_odom(10.6, 1.0, 4.8, math.pi / 2, 0.5, 0.0)         # 0.2 m from the goal
    t = core.tick(10.6)
    assert t.reason == "goal reached" and t.command == (0.0, 0.0) and core.goal is None
    assert core.tick(10.6).reason == "no goal"                    # the reached goal is cleared
    s = core.stats.summary()
    assert s["ticks"] == 6 and s["reasons"]["drive"] == 1 and s["decode_ms"]["p50"] == 1.0


def test_core_scan_timeout_when_the_planner_reads_the_scan():
    ctl = FakeController()
    ctl.needs_camera, ctl.needs_scan = False, True
    core = DriveCore(ctl, NodeConfig(scan_timeout_s=0.2))
    core.set_goal(5.0, 0.0)
    core.on_odom(1.0, 0, 0, 0, 0, 0)
    assert core.tick(1.0).reason == "stale scan"
    core.on_scan(0.9, np.ones(360))
    assert core.tick(1.0).reason == "drive"
    assert core.tick(1.15).reason == "stale scan"
    core.on_scan(1.15, np.ones(360))
    core.on_odom(1.15, 0, 0, 0, 0, 0)
    assert core.tick(0.5).reason == "stale odometry"  # the clock jumped back: future stamps are not fresh


def test_controller_policy_command_matches_the_hand_made_policy(bundles, drive_bundles):
    from halo_jax.robot.controller import build_controller
    from halo_jax.robot.presets import node_preset

    ctl = build_controller(preset=node_preset("jackal"), bundle=str(bundles[0]))
    assert ctl.method == "policy" and ctl.image_size == drive_bundles.image and ctl.encoder_name == "patchproj"
    frame = np.random.default_rng(0).integers(0, 256, (64, 113, 3), dtype=np.uint8)
    for goal_xy in [(3.0, 0.0), (2.0, 2.0), (1.0, -3.0)]:
        cmd, times = ctl.tick(frame, None, (0.0, 0.0), goal_xy)
        b = math.atan2(goal_xy[1], goal_xy[0])
        # v: the mean's bias gives 0.8 m/s; omega = w_max tanh(tanh(1.5 sin b)) (tanh-squashed mean).
        np.testing.assert_allclose(cmd, (0.8, 2.0 * math.tanh(1.5 * math.sin(b))), atol=1e-4)
        assert set(times) == {"decode_s", "encode_s", "act_s"}
    with pytest.raises(ValueError, match="aspect ratio"):
        ctl.tick(np.zeros((64, 64, 3), np.uint8), None, (0.0, 0.0), (1.0, 0.0))


def test_controller_clamps_to_the_robot_preset(bundles):
    from halo_jax.robot.controller import build_controller
    from halo_jax.robot.presets import node_preset

    ctl = build_controller(preset=node_preset("jackal"), bundle=str(bundles[0]))
    np.testing.assert_allclose(ctl.clamp((5.0, -9.0)), (2.0, -2.0))
    np.testing.assert_allclose(ctl.clamp((-1.0, 0.5)), (0.0, 0.5))
    np.testing.assert_allclose(ctl.clamp((float("nan"), 0.5)), (0.0, 0.0))


def test_halo_dwa_controller_scores_with_the_bundle(bundles):
    from halo_jax.robot.controller import build_controller
    from halo_jax.robot.presets import node_preset

    ctl = build_controller(preset=node_preset("jackal"), reward=str(bundles[1]), dwa=True)
    frame = np.full((64, 113, 3), 128, np.uint8)
    cmd, _ = ctl.tick(frame, None, (0.0, 0.0), (4.0, 0.0))
    # From rest the dynamic window allows at most acc_v / control_hz = 0.4 m/s; heading straight on.
    assert 0.0 < cmd[0] <= 0.4 + 1e-6 and abs(cmd[1]) <= 3.0 / 5.0 + 1e-6


def test_raw_image_decoding():
    from halo_jax.robot.controller import image_from_raw

    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    np.testing.assert_array_equal(image_from_raw(rgb.tobytes(), 2, 3, "rgb8", 9), rgb)
    np.testing.assert_array_equal(image_from_raw(rgb[..., ::-1].tobytes(), 2, 3, "bgr8", 9), rgb)
    padded = np.concatenate([rgb.reshape(2, 9), np.zeros((2, 3), np.uint8)], 1)  # step 12 > 9
    np.testing.assert_array_equal(image_from_raw(padded.tobytes(), 2, 3, "rgb8", 12), rgb)
    with pytest.raises(ValueError, match="encoding"):
        image_from_raw(b"\0" * 12, 2, 3, "yuv422", 6)


def test_topic_map_yaml(tmp_path):
    from halo_jax.robot.presets import load_node_topics

    f = tmp_path / "bot.yaml"
    f.write_text("image: /cam/raw\nodom: /odom\nscan: /scan\nimage_type: sensor_msgs/Image\nbase: husky\n"
                 "cmd_vel: /base/cmd_vel\n")
    p = load_node_topics(f)
    assert (p.name, p.image_type, p.robot.name, p.cmd_vel_topic, p.topics.image) == (
        "bot", "Image", "husky", "/base/cmd_vel", "/cam/raw")


BAD = [
    # (files to write, argv after 'drive', error regex)
    ({}, ["--bundle", "{r}"], r"p?r\.msgpack: not a halo-jax/policy-bundle file"),
    ({}, ["--reward", "{p}", "--dwa"], r"p\.msgpack: not a halo-jax/reward-bundle file"),
    ({}, ["--reward", "{r}"], r"--reward: .*add --dwa"),
    ({}, ["--bundle", "{p}", "--robot", "spot"], r"p\.msgpack: camera: .*height 0\.76"),
    ({}, ["--bundle", "{p}", "--camera-size", "640x480"], r"p\.msgpack: camera: the robot's 640x480 camera"),
    ({}, ["--bundle", "{p}", "--encoder", "dinov2_vits14"], r"--weights: encoder dinov2_vits14 needs"),
    ({"t.yaml": "image: /c\nodom: /o\nimage_type: sensor_msgs/Foo\n"}, ["--bundle", "{p}", "--topics", "{t.yaml}"],
     r"t\.yaml: field image_type: unknown camera message type 'Foo'"),
    ({"t.yaml": "image: /c\nodom: /o\nscan_type: PointCloud2\n"}, ["--dwa", "--topics", "{t.yaml}"],
     r"t\.yaml: field scan_type: unknown scan message type"),
    ({"t.yaml": "image: /c\nodom: /o\nimage_tpye: Image\n"}, ["--bundle", "{p}", "--topics", "{t.yaml}"],
     r"t\.yaml: unknown field\(s\) image_tpye"),
    ({}, ["--bundle", "{p}", "--record", "{out.bag}", "--camera-timeout", "0"], r"camera_timeout_s: must be > 0"),
    ({}, ["--bundle", "{p}", "--record", "{x.txt}"], r"--record: .*x\.txt: a ROS 1 bag must end in \.bag"),
    ({}, ["--bundle", "{missing.msgpack}"], r"--bundle: .*missing\.msgpack: no such file"),
]


@pytest.mark.parametrize("files,argv,match", BAD, ids=[str(i) for i in range(len(BAD))])
def test_drive_refuses_bad_input_before_ros(tmp_path, bad_input, bundles, files, argv, match, monkeypatch):
    import halo_jax.robot.rosenv as rosenv

    # Any ROS use would be a failure: the checks must come first.
    import halo_jax.robot.drive_node as drive_node

    def touched(*a, **k):
        pytest.fail("ROS touched before the input was checked")

    monkeypatch.setattr(rosenv, "import_ros", touched)
    monkeypatch.setattr(drive_node, "run_drive", touched)
    p, r = bundles
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    subs = {"p": str(p), "r": str(r)}
    args = []
    for a in argv:
        if a.startswith("{") and a.endswith("}"):
            key = a[1:-1]
            a = subs.get(key, str(tmp_path / key))
        args.append(a)
    bad_input.check(["drive", *args], inputs=[p, r, *(tmp_path / n for n in files)],
                    outputs=[tmp_path / "out.bag", tmp_path / "x.txt"], match=match)


def test_sim_ros_refuses_bad_worlds(tmp_path, bad_input):
    bad = tmp_path / "w.npz"
    np.savez(bad, start=np.zeros(3))
    bad_input.check(["sim-ros", "--world", str(bad)], inputs=[bad], match=r"w\.npz: world file lacks fields")
    bad_input.check(["sim-ros", "--scenario", "moon"], match=r"unknown world family 'moon'")
    bad_input.check(["sim-ros", "--scenario", "plaza", "--dt", "0"], match=r"--dt: bad value 0")


@pytest.mark.parametrize("hw,size", [((720, 1280), 224), ((720, 1280), 56), ((480, 640), 224), ((64, 113), 56),
                                     ((1280, 720), 224)])
def test_crop_resized_is_the_feature_stage_transform(hw, size):
    """The node's box resample against the feature stage's full resize + crop (eval_transform)."""
    from halo_jax.data.features import EvalTransform, eval_transform
    from halo_jax.geometry import encoder_resize
    from halo_jax.robot.controller import crop_resized

    img = np.random.default_rng(hw[0]).integers(0, 256, (*hw, 3), dtype=np.uint8)
    want = eval_transform(img, EvalTransform(resize_short=encoder_resize(size), crop=size)).astype(int)
    got = crop_resized(img, size).astype(int)
    assert got.shape == want.shape == (size, size, 3)
    diff = np.abs(got - want)
    assert diff.max() <= 2
    if hw[0] < hw[1]:  # landscape cameras (every preset): all but a few values are identical
        assert np.mean(diff > 0) < 1e-3
