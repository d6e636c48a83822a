"""Bag writing and reading (ROS 1 and ROS 2), message decoders, topic maps."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from halo_jax.data import bags as bagio
from halo_jax.data.bagwrite import DRIVE_EPOCH_S, scand_like_drive, write_bag, write_scand_like_bag
from halo_jax.data.topics import JACKAL, SPOT, TopicMap, guess_robot, load_topic_map
from halo_jax.errors import InputError


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    out = {}
    for robot in ("jackal", "spot"):
        for ros in (1, 2):
            name = f"t_{robot}" + (".bag" if ros == 1 else "_ros2")
            out[robot, ros] = write_scand_like_bag(d / name, robot=robot, ros_version=ros,
                                                   seconds=3.0, image_gap=(9, 9), clouds=True,
                                                   beams=90)
    return out


@pytest.mark.parametrize("robot", ["jackal", "spot"])
@pytest.mark.parametrize("ros", [1, 2])
def test_written_bags_have_scand_topics_and_types(small_bags, robot, ros):
    tmap = JACKAL if robot == "jackal" else SPOT
    drive = scand_like_drive(seconds=3.0, image_gap=(9, 9), clouds=True, beams=90)
    with bagio.open_bag(small_bags[robot, ros]) as bag:
        info = bag.info
        assert info.ros_version == ros
        assert info.topics == {
            tmap.image: ("sensor_msgs/msg/CompressedImage", len(drive["image_stamps"])),
            tmap.odom: ("nav_msgs/msg/Odometry", len(drive["odom_stamps"])),
            tmap.scan: ("sensor_msgs/msg/LaserScan", len(drive["scan_stamps"])),
            tmap.points: ("sensor_msgs/msg/PointCloud2", len(drive["cloud_stamps"])),
            tmap.joy: ("sensor_msgs/msg/Joy", len(drive["joy_stamps"])),
        }
        odo = [(rec, m) for _, rec, m in bag.messages([tmap.odom])]
        imgs = [(rec, m) for _, rec, m in bag.messages([tmap.image])]
    # Record time = header stamp + the default 10 ms delay; headers carry the stamps.
    rec, m = odo[7]
    assert rec == round((drive["odom_stamps"][7] + 0.01) * 1e9)
    assert bagio.stamp_seconds(m.header, rec) == pytest.approx(drive["odom_stamps"][7], abs=1e-6)
    x, y, yaw = drive["poses"][7]
    v, w = drive["body_twists"][7]
    assert m.pose.pose.position.x == pytest.approx(x) and m.pose.pose.position.y == pytest.approx(y)
    lin = m.twist.twist.linear
    if robot == "spot":  # SCAND's Spot publishes its twist in the world frame
        assert (lin.x, lin.y) == pytest.approx((v * math.cos(yaw), v * math.sin(yaw)))
    else:
        assert (lin.x, lin.y) == pytest.approx((v, 0.0))
    s, x2, y2, yaw2, v2, w2 = bagio.decode_odometry(m, rec, tmap.twist_frame)
    assert (x2, y2, yaw2, v2, w2) == pytest.approx((x, y, yaw, v, w), abs=1e-9)
    assert m.twist.twist.angular.z == pytest.approx(w)
    # Frames are the JPEGs we wrote (stored byte for byte).
    rec, im = imgs[3]
    data = bagio.image_jpeg(im, "x")
    assert data[:3] == b"\xff\xd8\xff"
    assert bagio.image_stamp(im, rec) == pytest.approx(drive["image_stamps"][3], abs=1e-6)


def test_zero_image_header_falls_back_to_record_time(tmp_path):
    p = write_scand_like_bag(tmp_path / "z.bag", seconds=2.0, zero_image_stamps=True,
                             record_delay_s=0.05)
    drive = scand_like_drive(seconds=2.0)
    with bagio.open_bag(p) as bag:
        got = [bagio.image_stamp(m, rec) for _, rec, m in bag.messages([JACKAL.image])]
    np.testing.assert_allclose(got, drive["image_stamps"] + 0.05, atol=1e-6)


def test_yaw_from_quaternion_hand_values():
    for yaw in [0.0, 0.5, -1.2, 3.1, -3.1]:
        assert bagio.yaw_from_quaternion(0, 0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw)


def test_laser_full_ring_identity_and_min_binning():
    b = 8
    centres = bagio.beam_angles(b)
    np.testing.assert_allclose(centres, [-np.pi + k * np.pi / 4 for k in range(8)], atol=1e-6)
    r = np.arange(1, 9, dtype=np.float32)
    out = bagio.laser_to_beams(r, -np.pi, np.pi / 4, 0.1, 30.0, b)
    np.testing.assert_array_equal(out, r)
    # 16 input beams -> 8 bins of two: each bin takes the smaller range; invalid -> inf.
    r16 = np.array([5, 3, 2, 4, 9, 9, np.nan, 1, 6, 6, 40, 7, 0.05, 8, np.inf, np.inf], np.float32)
    out = bagio.laser_to_beams(r16, -np.pi - np.pi / 16, np.pi / 8, 0.1, 30.0, b)
    # Bins pair (0,1), (2,3), ...: NaN and >range_max are no return, 0.05 < range_min -> 0.1.
    np.testing.assert_allclose(out, [3, 2, 9, 1, 6, 7, 0.1, np.inf], atol=1e-6)


def test_laser_partial_fov_and_sparse_input():
    # 90-degree scan, 3 beams at -45, 0, 45 deg, onto 8 beams (45 deg apart).
    out = bagio.laser_to_beams([1.0, 2.0, 3.0], -np.pi / 4, np.pi / 4, 0.1, 30.0, 8)
    expect = np.full(8, np.nan)
    expect[3], expect[4], expect[5] = 1.0, 2.0, 3.0  # -45, 0, +45 degrees
    np.testing.assert_array_equal(out, expect.astype(np.float32))
    # Sparser than the ring: in-between beams take the nearest input beam; a clockwise scan
    # (negative increment) gives the same result.
    out = bagio.laser_to_beams([1.0, 3.0], -np.pi / 4, np.pi / 2, 0.1, 30.0, 8)
    assert out[3] == 1.0 and out[5] == 3.0 and out[4] in (1.0, 3.0) and np.isnan(out[0])
    rev = bagio.laser_to_beams([3.0, 1.0], np.pi / 4, -np.pi / 2, 0.1, 30.0, 8)
    np.testing.assert_array_equal(rev[[3, 5]], out[[3, 5]])


def test_cloud_parsing_and_height_band(tmp_path):
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.1], [0.5, 0.0, -0.6],  # ground: rejected
                    [np.nan, 0, 0], [-3.0, 0.0, 0.4], [0.1, 0.0, 0.0]], np.float32)  # self-hit
    p = write_bag(tmp_path / "c.bag", robot="jackal", image_stamps=[1.0], images=[np.zeros((8, 8, 3), np.uint8)],
                  odom_stamps=[1.0], poses=[[0, 0, 0]], body_twists=[[0, 0]],
                  cloud_stamps=[1.0], clouds=[pts])
    with bagio.open_bag(p) as bag:
        (_, _, msg), = list(bag.messages([JACKAL.points]))
    assert msg.point_step == 22  # Velodyne-style layout: x y z intensity ring
    got = bagio.cloud_points(msg)
    np.testing.assert_allclose(got, pts[[0, 1, 2, 4, 5]], atol=1e-6)
    scan = bagio.cloud_to_beams(got, 4, (-0.3, 0.5), range_min=0.3)
    # Beams at -180, -90, 0, 90 deg: back 3 m, right none, front 1 m (ground at 0.5 m out of band).
    np.testing.assert_allclose(scan, [3.0, np.inf, 1.0, 2.0], atol=1e-6)
    # The fast path used by extraction (band first) agrees.
    np.testing.assert_array_equal(bagio.cloud_msg_to_beams(msg, 4, (-0.3, 0.5), 0.3), scan)


def test_decode_odometry_world_twist_rotated_into_body_frame():
    class O:  # a minimal stand-in with the Odometry field layout
        pass

    m = O()
    m.header = O(); m.header.stamp = O(); m.header.stamp.sec = 5; m.header.stamp.nanosec = 500_000_000
    m.pose = O(); m.pose.pose = O(); m.pose.pose.position = O(); m.pose.pose.orientation = O()
    m.pose.pose.position.x, m.pose.pose.position.y = 1.0, 2.0
    q = m.pose.pose.orientation
    q.x, q.y, q.z, q.w = 0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)  # yaw 90 deg
    m.twist = O(); m.twist.twist = O(); m.twist.twist.linear = O(); m.twist.twist.angular = O()
    m.twist.twist.linear.x, m.twist.twist.linear.y = 0.0, 1.5  # moving along world +y
    m.twist.twist.angular.z = 0.3
    st, x, y, yaw, v, w = bagio.decode_odometry(m, 0, "world")
    assert (st, x, y, yaw, v, w) == pytest.approx((5.5, 1.0, 2.0, math.pi / 2, 1.5, 0.3))
    assert bagio.decode_odometry(m, 0, "body")[4] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("content, match", [
    (b"", "empty"),
    (b"this is not a bag\n" * 50, "not a readable ROS bag"),
])
def test_open_bag_rejects_non_bags(tmp_path, content, match):
    p = tmp_path / "bad.bag"
    p.write_bytes(content)
    with pytest.raises(InputError, match=match) as e:
        with bagio.open_bag(p):
            pass
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_open_bag_rejects_truncated_ros1_and_ros2(small_bags, tmp_path):
    data = small_bags["jackal", 1].read_bytes()
    p = tmp_path / "cut.bag"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.bag"):
        with bagio.open_bag(p) as bag:
            list(bag.messages(bag.info.topics))
    src = small_bags["spot", 2]
    dst = tmp_path / "cut_ros2"
    dst.mkdir()
    (dst / "metadata.yaml").write_text((src / "metadata.yaml").read_text())
    db = next(src.glob("*.db3"))
    (dst / db.name).write_bytes(db.read_bytes()[:20000])
    with pytest.raises(InputError, match="cut_ros2"):
        with bagio.open_bag(dst) as bag:
            list(bag.messages(bag.info.topics))


def test_find_bags(tmp_path, small_bags):
    import shutil

    (tmp_path / "a").mkdir()
    shutil.copy(small_bags["jackal", 1], tmp_path / "a" / "one.bag")
    shutil.copytree(small_bags["spot", 2], tmp_path / "a" / "two")
    (tmp_path / "a" / ".hidden").mkdir()
    shutil.copy(small_bags["jackal", 1], tmp_path / "a" / ".hidden" / "x.bag")
    (tmp_path / "a" / "notes.txt").write_text("hi")
    assert bagio.find_bags(tmp_path / "a") == [tmp_path / "a" / "one.bag", tmp_path / "a" / "two"]
    assert bagio.find_bags(tmp_path / "a" / "two") == [tmp_path / "a" / "two"]
    assert bagio.bag_stem(tmp_path / "a" / "one.bag") == "one"
    assert bagio.bag_stem(tmp_path / "a" / "two") == "two"
    with pytest.raises(InputError, match="notes.txt: not a bag"):
        bagio.find_bags(tmp_path / "a" / "notes.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no ROS 1"):
        bagio.find_bags(tmp_path / "empty")
    with pytest.raises(InputError, match="no such file"):
        bagio.find_bags(tmp_path / "missing")


def test_topic_maps_yaml_json_and_errors(tmp_path):
    y = tmp_path / "robot.yaml"
    y.write_text("image: /cam/compressed\nodom: /odom\ntwist_frame: world\nscan: /scan\n"
                 "points_z_band: [-0.1, 0.2]\n")
    m = load_topic_map(y)
    assert m == TopicMap(robot="robot", image="/cam/compressed", odom="/odom", twist_frame="world",
                         scan="/scan", points_z_band=(-0.1, 0.2))
    j = tmp_path / "r.json"
    j.write_text(json.dumps({"robot": "r", "image": "/i", "odom": "/o"}))
    assert load_topic_map(j).twist_frame == "body"
    for text, match in [("image: /i\n", "odom"), ("image: /i\nodom: /o\ncolour: red\n", "unknown field"),
                        ("image: /i\nodom: /o\ntwist_frame: up\n", "twist_frame"),
                        ("image: [/i\n", "not valid YAML"), ("- a\n- b\n", "mapping")]:
        y.write_text(text)
        with pytest.raises(InputError, match=match) as e:
            load_topic_map(y)
        assert str(y) in str(e.value)


def test_guess_robot():
    assert guess_robot("A_Jackal_Speedway_Sat_Nov_13_82", set()) is JACKAL
    assert guess_robot("A_Spot_Library_Fountain_Tue_Nov_9_35", set()) is SPOT
    assert guess_robot("drive3", {SPOT.image, SPOT.odom, "/tf"}) is SPOT
    assert guess_robot("drive3", {JACKAL.image, JACKAL.odom}) is JACKAL
    with pytest.raises(InputError, match="cannot tell the robot"):
        guess_robot("drive3", {"/camera/image"})


def test_drive_epoch_is_float64_exact_enough():
    # Stamps near 1.6e9 s must keep sub-microsecond resolution in float64.
    assert np.spacing(DRIVE_EPOCH_S) < 1e-6


def test_ros2_mcap_storage(tmp_path):
    p = write_scand_like_bag(tmp_path / "m_Spot", robot="spot", ros_version=2, storage="mcap", seconds=1.5)
    assert next(p.glob("*.mcap"))
    with bagio.open_bag(p) as bag:
        assert bag.info.ros_version == 2
        assert bag.info.topics[SPOT.odom][0] == "nav_msgs/msg/Odometry"
        assert len(list(bag.messages([SPOT.image]))) == bag.info.topics[SPOT.image][1] > 0


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "bayer_rggb8",
                                      "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"])
def test_raw_images_extract_like_compressed(tmp_path, encoding):
    """Raw sensor_msgs/Image frames of every supported encoding, written by our bag writer, come out
    of extraction as the frames that went in (JPEG-stored; mono as luma; Bayer demosaiced)."""
    import json

    from halo_jax.data import read_episode
    from halo_jax.data.bagwrite import mono, scand_like_drive, write_bag
    from halo_jax.data.extract import extract_bag

    d = scand_like_drive(seconds=2.0, image_gap=(9, 9))
    # Smooth colour ramps with distinct R, G and B, so a channel swap or a wrong Bayer phase shows.
    yy, xx = np.mgrid[0:48, 0:64]
    frame = np.stack([xx * 4, yy * 5, 255 - xx * 3], -1).clip(0, 255).astype(np.uint8)
    d["images"] = [frame] * len(d["images"])
    for k in [k for k in d if k.startswith(("scan_", "joy_"))]:
        d.pop(k)
    topics = tmp_path / "raw.json"
    topics.write_text(json.dumps({"robot": "rawcam", "image": "/cam/image_raw", "odom": "/odom",
                                  "camera": "jackal"}))
    from halo_jax.data.topics import load_topic_map

    bag = write_bag(tmp_path / "raw.bag", robot=load_topic_map(topics), image_encoding=encoding, **d)
    res = extract_bag(bag, tmp_path / "eps", topics_file=topics)
    assert res.status == "done" and res.kept > 0 and res.undecodable == 0
    got = read_episode(tmp_path / "eps" / res.episodes[0]).image(0).astype(float)
    want = np.repeat(mono(frame)[..., None], 3, -1) if encoding.startswith("mono") else frame
    tol = 12.0 if encoding.startswith("bayer") else 3.0  # demosaicing blurs; JPEG q90 otherwise
    assert np.abs(got - want).mean() < tol, np.abs(got - want).mean()
    # The channels are in order: red grows left to right, green top to bottom.
    if not encoding.startswith("mono"):
        assert got[:, -8:, 0].mean() > got[:, :8, 0].mean() + 100
        assert got[-8:, :, 1].mean() > got[:8, :, 1].mean() + 100


def test_raw_image_bad_encoding_and_short_data():
    from types import SimpleNamespace

    from halo_jax.data.bags import raw_image_rgb

    msg = SimpleNamespace(encoding="yuv422", height=2, width=2, step=4, is_bigendian=0, data=np.zeros(8, np.uint8))
    with pytest.raises(InputError, match=r"cam: raw image encoding 'yuv422' is not supported; supported: rgb8"):
        raw_image_rgb(msg, "cam")
    short = SimpleNamespace(encoding="rgb8", height=2, width=2, step=6, is_bigendian=0, data=np.zeros(11, np.uint8))
    assert raw_image_rgb(short) is None
    big = SimpleNamespace(encoding="mono16", height=1, width=2, step=4, is_bigendian=1,
                          data=np.array([0x12, 0x34, 0xff, 0x00], np.uint8))
    np.testing.assert_array_equal(raw_image_rgb(big)[0, :, 0], [0x12, 0xff])
