"""Extraction: sync/resample/segment logic, recovery of a known drive from Jackal and Spot bags
(ROS 1 and ROS 2), re-runs, and the CLI's bad-input behaviour."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from halo_jax.cli import main
from halo_jax.data import read_episode
from halo_jax.data.bagwrite import (DRIVE_EPOCH_S, integrate_drive, scand_like_drive, true_ranges,
                                    true_twist, write_bag, write_scand_like_bag)
from halo_jax.data.bags import beam_angles
from halo_jax.data.extract import (ExtractConfig, extract_bag, extract_bags, interpolate_odometry,
                                   nearest_match, select_frames, split_segments)
from halo_jax.errors import InputError

# ------------------------------------------------------------------------- pure pieces


def test_select_frames_hand_case():
    # 20 Hz camera -> 5 Hz: slots every 0.2 s from the first frame; per slot the nearest frame.
    stamps = np.array([0.0, 0.05, 0.10, 0.15, 0.21, 0.25, 0.30, 0.41, 0.45])
    idx, run = select_frames(stamps, rate_hz=5.0, gap_s=0.5)
    # slot 0: {0.0, 0.05}; slot 1 (0.2): {0.10?, 0.15, 0.21, 0.25}: round(0.1/0.2)=0 or 1...
    # 0.10 -> round(0.5) = 0 (banker's) -> slot 0; 0.15 -> 1; 0.21 -> 1 (nearest); 0.25 -> 1;
    # 0.30 -> round(1.5) = 2; 0.41 -> 2 (nearest to 0.4); 0.45 -> 2.
    np.testing.assert_array_equal(idx, [0, 4, 7])
    np.testing.assert_array_equal(run, [0, 0, 0])
    # A gap > 0.5 s starts a new run whose slots are anchored at its first frame.
    idx, run = select_frames([0.0, 0.2, 1.03, 1.13, 1.23], 5.0, 0.5)
    np.testing.assert_array_equal(idx, [0, 1, 2, 4])
    np.testing.assert_array_equal(run, [0, 0, 1, 1])
    # Out-of-order and duplicate stamps are dropped.
    idx, _ = select_frames([0.0, 0.2, 0.2, 0.1, 0.4], 5.0, 0.5)
    np.testing.assert_array_equal(idx, [0, 1, 4])


def test_interpolate_odometry_unwraps_yaw_and_marks_coverage():
    odom_t = np.array([0.0, 1.0, 2.0, 3.0, 5.0])
    yaw = np.array([3.0, -3.0, -2.9, -2.8, -2.7])  # crosses +pi -> -pi between 0 and 1 s
    pose = np.stack([np.arange(5.0), np.zeros(5), yaw], -1)
    v = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    frame_t = np.array([-0.1, 0.5, 1.5, 3.9, 5.2])
    p, fv, fw, why = interpolate_odometry(frame_t, odom_t, pose, v, v * 0, gap_s=1.5)
    # Halfway from 3.0 to -3.0 the short way is through pi (3.0 + 0.5 * (2 pi - 6) = 3.1416).
    assert p[1, 2] == pytest.approx(np.mod(3.0 + 0.5 * (2 * np.pi - 6.0) + np.pi, 2 * np.pi) - np.pi)
    assert abs(p[1, 2]) == pytest.approx(np.pi, abs=1e-3)
    assert p[2, 2] == pytest.approx(-2.95) and fv[2] == pytest.approx(1.5) and p[2, 0] == pytest.approx(1.5)
    assert list(why) == ["outside odometry", None, None, "in an odometry gap", "outside odometry"]


def test_nearest_match_and_segments():
    src = np.array([0.0, 0.1, 0.2, 0.6])
    j = nearest_match(np.array([0.04, 0.06, 0.35, 0.45, 0.52, 0.8]), src, 0.1)
    np.testing.assert_array_equal(j, [0, 1, -1, -1, 3, -1])
    t = np.array([0.0, 0.2, 0.4, 1.0, 1.2, 1.4, 1.6])
    segs = split_segments(t, np.array([0, 0, 0, 0, 0, 1, 1]), np.array([0.0, 0.5, 1.3, 1.4, 1.7]), 0.5)
    # Breaks: 0.4 -> 1.0 (frame gap 0.6), 1.2 -> 1.4 (new image run); odometry 0.5 -> 1.3
    # is a 0.8 s gap lying between 0.4 and 1.0 (already broken) -> 3 segments.
    assert [s.tolist() for s in segs] == [[0, 1, 2], [3, 4], [5, 6]]
    # Odometry 0.05 -> 0.39 is a gap (> 0.3 s) that ends between frames 1 and 2.
    segs = split_segments(np.array([0.0, 0.2, 0.4]), np.zeros(3, int), np.array([0.0, 0.05, 0.39, 0.4]), 0.3)
    assert [s.tolist() for s in segs] == [[0, 1], [2]]


# ------------------------------------------------------------- known drive, four bags


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("drives")
    out = {}
    for robot, name in (("jackal", "Jackal"), ("spot", "Spot")):
        out[robot, 1] = write_scand_like_bag(d / f"drive_{name}.bag", robot=robot, ros_version=1)
        out[robot, 2] = write_scand_like_bag(d / f"drive_{name}_ros2", robot=robot, ros_version=2)
    return out


@pytest.mark.parametrize("robot", ["jackal", "spot"])
@pytest.mark.parametrize("ros", [1, 2])
def test_extraction_recovers_known_drive(bags, tmp_path, robot, ros):
    """The extraction's accuracy requirement: (v, omega) within 0.05 m/s and 0.02 rad/s, for all four bags."""
    res = extract_bag(bags[robot, ros], tmp_path)
    drive = scand_like_drive()
    assert res.status == "done" and res.robot == robot  # auto: from the bag's name
    assert res.episodes == [f"{bags[robot, ros].name.removesuffix('.bag')}_seg0{i}" for i in range(2)]
    assert res.frames_in_bag == len(drive["image_stamps"])
    # Camera from 0.2 s, odometry from 0.5 s: the frames before are dropped, not extrapolated.
    assert res.dropped["outside odometry"] == 2
    assert res.kept + sum(res.dropped.values()) == res.frames_in_bag
    eps = [read_episode(tmp_path / e) for e in res.episodes]
    t_all = []
    for ep in eps:
        t = ep.stamps - DRIVE_EPOCH_S
        t_all.append(t)
        v, w = true_twist(t)
        assert np.max(np.abs(ep.v - v)) <= 0.05
        assert np.max(np.abs(ep.omega - w)) <= 0.02
        pose = integrate_drive(t)
        np.testing.assert_allclose(ep.pose[:, :2], pose[:, :2], atol=0.01)
        dyaw = np.mod(ep.pose[:, 2] - pose[:, 2] + np.pi, 2 * np.pi) - np.pi
        assert np.max(np.abs(dyaw)) < 0.01
        # 5 Hz: frames 0.2 s apart (camera jitter +-3 ms, camera period 1/15 s).
        assert np.all(np.abs(np.diff(t) - 0.2) < 1 / 30 + 0.01)
        # Frames are the recorded JPEGs at their header stamps, byte for byte.
        from halo_jax.data.episode import encode_jpeg
        for i in (0, len(ep) - 1):
            k = int(np.argmin(np.abs(drive["image_stamps"] - ep.stamps[i])))
            assert abs(drive["image_stamps"][k] - ep.stamps[i]) < 1e-6
            assert ep.jpeg(i) == encode_jpeg(drive["images"][k], quality=90)
        assert ep.image(0).shape == (48, 64, 3)
        assert ep.meta["robot"] == robot and ep.meta["ros_version"] == ros
        assert ep.meta["camera"] == robot and ep.meta["rate_hz"] == 5.0
    # Two segments, split at the camera gap (2.5 s .. 3.5 s); the heading crossed +-pi.
    assert t_all[0][-1] < 2.5 and t_all[1][0] >= 3.5
    assert np.ptp(np.concatenate([e.pose[:, 2] for e in eps])) > np.pi
    # Scans: the known ring on 360 beams; frames in the scan dropout (4.2 .. 4.8 s) have NaN rows.
    scan = np.concatenate([e.scan for e in eps])
    tt = np.concatenate(t_all)
    missing = np.all(np.isnan(scan), axis=1)
    np.testing.assert_array_equal(missing, (tt > 4.3) & (tt < 4.7))
    assert res.scan_missing == missing.sum() > 0
    np.testing.assert_allclose(scan[~missing], np.tile(true_ranges(beam_angles(360)), (int((~missing).sum()), 1)),
                               atol=0.02)
    # Joystick matched nearest: axis 1 = v / 2.
    joy = np.concatenate([e.extra("joy")["axes"] for e in eps])
    np.testing.assert_allclose(joy[:, 1], true_twist(tt)[0] / 2, atol=0.03)


def test_spot_world_twist_must_be_rotated(bags, tmp_path):
    """Reading Spot's world-frame twist as if it were body-frame gives a wrong v: the rotation matters."""
    topics = tmp_path / "spot_as_body.yaml"
    topics.write_text("robot: spot\nimage: /image_raw/compressed\nodom: /odom\ntwist_frame: body\n")
    res = extract_bag(bags["spot", 1], tmp_path / "out", topics_file=topics)
    ep = read_episode(tmp_path / "out" / res.episodes[0])
    assert ep.scan is None and res.scan_topic is None
    v, _ = true_twist(ep.stamps - DRIVE_EPOCH_S)
    assert np.max(np.abs(ep.v - v)) > 0.3


def test_zero_header_stamps_rate_and_point_clouds(tmp_path):
    """Image headers of zero fall back to the record time; a bag with only /velodyne_points
    gets its scan by projecting the cloud through the height band; --rate changes spacing."""
    d = scand_like_drive(seconds=3.0, image_gap=(9, 9), clouds=True, beams=360)
    del d["scan_stamps"], d["scan_ranges"], d["scan_angles"]
    bag = write_bag(tmp_path / "pc_Jackal.bag", robot="jackal", zero_image_stamps=True,
                    record_delay_s=0.03, **d)
    res = extract_bag(bag, tmp_path / "out", ExtractConfig(rate_hz=2.0))
    assert res.scan_topic == "/velodyne_points"
    ep = read_episode(tmp_path / "out" / res.episodes[0])
    rec = d["image_stamps"] + 0.03
    assert all(np.min(np.abs(rec - s)) < 1e-6 for s in ep.stamps)
    assert np.all(np.abs(np.diff(ep.stamps) - 0.5) < 0.05)
    # The ground decoys at 0.8 m (z = -0.6) are outside the band: the ring at 2 + cos wins.
    np.testing.assert_allclose(ep.scan, np.tile(true_ranges(beam_angles(360)), (len(ep), 1)), atol=0.01)
    assert ep.meta["topics"]["scan_type"] == "sensor_msgs/msg/PointCloud2"


def test_rerun_skips_force_redoes_and_rolls_back_stale(bags, tmp_path):
    bag = bags["jackal", 1]
    first = extract_bag(bag, tmp_path)
    mtime = (tmp_path / first.episodes[0] / "meta.json").stat().st_mtime_ns
    again = extract_bag(bag, tmp_path)
    assert again.status == "skipped" and again.episodes == first.episodes
    assert (tmp_path / first.episodes[0] / "meta.json").stat().st_mtime_ns == mtime
    # A stale segment of an interrupted earlier run, with no finished record: redone and removed.
    (tmp_path / ".halo-extract" / "drive_Jackal.json").unlink()
    shutil.copytree(tmp_path / first.episodes[0], tmp_path / "drive_Jackal_seg07")
    redo = extract_bag(bag, tmp_path)
    assert redo.status == "done" and not (tmp_path / "drive_Jackal_seg07").exists()
    forced = extract_bag(bag, tmp_path, force=True)
    assert forced.status == "done"
    assert (tmp_path / first.episodes[0] / "meta.json").stat().st_mtime_ns != mtime
    assert sorted(p.name for p in tmp_path.iterdir()) == [".halo-extract"] + first.episodes


def test_config_rejects_bad_rate():
    with pytest.raises(InputError, match="--rate"):
        ExtractConfig(rate_hz=0)
    with pytest.raises(InputError, match="--rate"):
        ExtractConfig(rate_hz=1.0)  # frames 1 s apart would all be segment gaps


# ------------------------------------------------------------------------------- CLI


def test_cli_folder_parallel_workers(bags, tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(bags["jackal", 1], src / "drive_Jackal.bag")
    shutil.copytree(bags["spot", 2], src / "drive_Spot_ros2")
    rc = main(["extract", str(src), "--out", str(tmp_path / "eps"), "--workers", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 3 and "2 of 2 bag(s) extracted, 4 episode(s)" in lines[-1]
    assert any("drive_Jackal.bag: jackal, 2 episode(s)" in line and "outside odometry" in line for line in lines)
    assert sorted(p.name for p in (tmp_path / "eps").iterdir() if not p.name.startswith(".")) == [
        "drive_Jackal_seg00", "drive_Jackal_seg01", "drive_Spot_ros2_seg00", "drive_Spot_ros2_seg01"]
    rc = main(["extract", str(src), "--out", str(tmp_path / "eps"), "--workers", "1"])
    assert rc == 0 and capsys.readouterr().out.count("already extracted") == 2


def _bad_inputs(tmp, good_bag):
    data = good_bag.read_bytes()
    (tmp / "truncated_Jackal.bag").write_bytes(data[: len(data) // 3])
    (tmp / "empty_Jackal.bag").write_bytes(b"")
    (tmp / "notes_Jackal.bag").write_text("these are my notes, not a bag\n" * 20)
    d = scand_like_drive(seconds=2.0)
    noimg = tmp / "noimage_Jackal.bag"
    # A bag with only odometry: write one with images then strip is not possible; instead
    # record the images on a topic the Jackal preset does not read.
    from halo_jax.data.topics import TopicMap
    other = TopicMap(robot="jackal", image="/front_camera/compressed", odom="/jackal_velocity_controller/odom")
    write_bag(noimg, robot=other, image_stamps=d["image_stamps"], images=d["images"],
              odom_stamps=d["odom_stamps"], poses=d["poses"], body_twists=d["body_twists"])
    return {"truncated_Jackal.bag": "not a readable ROS bag", "empty_Jackal.bag": "empty",
            "notes_Jackal.bag": "not a readable ROS bag",
            "noimage_Jackal.bag": "no image topic /camera/rgb/image_raw/compressed"}


def test_cli_bad_inputs_exit_2_one_line_nothing_left(bags, tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    expect = _bad_inputs(src, bags["jackal", 1])
    out = tmp_path / "eps"
    for name, problem in expect.items():
        rc = main(["extract", str(src / name), "--out", str(out)])
        cap = capsys.readouterr()
        err_lines = cap.err.strip().splitlines()
        assert rc == 2, name
        assert len(err_lines) == 1 and name in err_lines[0] and problem in err_lines[0], cap.err
        assert "Traceback" not in cap.err
        assert [p.name for p in out.iterdir() if not p.name.startswith(".halo-extract")] == []
        assert not (out / ".halo-extract").exists() or not any((out / ".halo-extract").iterdir())
    # A non-bag file by extension, and a whole folder of bad bags plus one good one: the good one
    # is extracted, each bad one gets its line, exit code 2.
    (src / "readme.txt").write_text("hi")
    rc = main(["extract", str(src / "readme.txt"), "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 2 and cap.err.count("\n") == 1 and "readme.txt: not a bag" in cap.err
    shutil.copy(bags["spot", 1], src / "good_Spot.bag")
    rc = main(["extract", str(src), "--out", str(out), "--workers", "1"])
    cap = capsys.readouterr()
    assert rc == 2
    assert sorted(line.split(":")[2].strip().split("/")[-1] for line in cap.err.strip().splitlines()) == sorted(expect)
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "good_Spot_seg00", "good_Spot_seg01"]
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name or "spill" in p.name]


def test_cli_topics_file_errors_name_the_file(bags, tmp_path, capsys):
    t = tmp_path / "map.json"
    t.write_text("{not json")
    rc = main(["extract", str(bags["jackal", 1]), "--out", str(tmp_path / "o"), "--topics", str(t)])
    cap = capsys.readouterr()
    assert rc == 2 and cap.err.count("\n") == 1 and "map.json: not valid JSON" in cap.err
    t.write_text(json.dumps({"image": "/camera/rgb/image_raw/compressed",
                             "odom": "/jackal_velocity_controller/odom", "robot": "myjackal"}))
    rc = main(["extract", str(bags["jackal", 1]), "--out", str(tmp_path / "o"), "--topics", str(t),
               "--rate", "10"])
    assert rc == 0 and "myjackal, 2 episode(s)" in capsys.readouterr().out
    ep = read_episode(tmp_path / "o" / "drive_Jackal_seg00")
    assert ep.meta["robot"] == "myjackal" and np.all(np.abs(np.diff(ep.stamps) - 0.1) < 0.04)


def test_extract_bags_rejects_duplicate_names(bags, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shutil.copy(bags["jackal", 1], tmp_path / "a" / "x.bag")
    shutil.copy(bags["jackal", 1], tmp_path / "b" / "x.bag")
    with pytest.raises(InputError, match="two bags share"):
        extract_bags([tmp_path / "a" / "x.bag", tmp_path / "b" / "x.bag"], tmp_path / "o", show_progress=False)


def test_extract_bench_smoke():
    from halo_jax.bench.extract import bench_extract

    r = bench_extract(seconds=1.0, repeats=1)
    assert r["unit"] == "MB/s" and r["value"] > 0 and r["shapes"]["cloud_points"] == 28800


def test_nonfinite_odometry_messages_are_ignored(tmp_path):
    d = scand_like_drive(seconds=2.0, image_gap=(9, 9))
    d["poses"][10] = np.nan
    d["body_twists"][20, 0] = np.inf
    bag = write_bag(tmp_path / "nan_Jackal.bag", robot="jackal", **d)
    res = extract_bag(bag, tmp_path / "out")
    assert res.odom_invalid == 2 and "2 non-finite odometry" in res.summary_line()
    ep = read_episode(tmp_path / "out" / res.episodes[0])
    v, w = true_twist(ep.stamps - DRIVE_EPOCH_S)
    assert np.max(np.abs(ep.v - v)) < 0.05 and np.max(np.abs(ep.omega - w)) < 0.02


def test_extracted_episode_camera_is_a_preset_annotate_reads(bags, tmp_path):
    # extract used to record 'scand_jackal', which the annotation tool refused.
    from halo_jax.annotate.trajectories import camera_for_episode
    from halo_jax.geometry import CameraConfig

    out = tmp_path / "eps"
    res = extract_bag(bags[("jackal", 1)], out)
    ep = read_episode(out / res.episodes[0])
    camera, name, note = camera_for_episode(ep.meta, ep.image_hw)
    assert name == "jackal" and note == "" and camera.width == ep.image_hw[1]
    # An episode written before the rename keeps loading, with the same camera.
    meta = json.loads((ep.path / "meta.json").read_text())
    (ep.path / "meta.json").write_text(json.dumps({**meta, "camera": "scand_jackal"}))
    assert read_episode(ep.path).meta["camera"] == "scand_jackal"
    assert CameraConfig.preset("scand_jackal") == CameraConfig.preset("jackal")
    assert CameraConfig.preset("scand_spot") == CameraConfig.preset("spot")
    from halo_jax.data.episode import CAMERA_NAMES

    for name in CAMERA_NAMES:  # the names episodes may hold are the presets the geometry takes
        CameraConfig.preset(name)
    # An unknown camera is refused when the episode is read, naming the file.
    (ep.path / "meta.json").write_text(json.dumps({**meta, "camera": "husky-cam"}))
    with pytest.raises(InputError, match=r"meta\.json: camera: unknown camera preset 'husky-cam'"):
        read_episode(ep.path)
    assert str(ep.path) in str(pytest.raises(InputError, read_episode, ep.path).value)


def test_camera_and_odometry_on_different_clocks_use_record_time(tmp_path, capsys):
    # Camera header stamps zero (record time), odometry stamped on a clock 1000 s behind: on
    # header stamps no frame overlaps odometry. Record time is one clock for both.
    bag = write_scand_like_bag(tmp_path / "clocks_Jackal.bag", zero_image_stamps=True, seconds=3.0,
                               image_gap=(9, 9), odom_header_offset_s=-1000.0, record_delay_s=0.01)
    res = extract_bag(bag, tmp_path / "eps")
    assert res.clock == "record" and res.episodes
    assert "/camera/rgb/image_raw/compressed header stamps are zero" in res.clock_note
    assert "/jackal_velocity_controller/odom header stamps are -1000.010 s off it" in res.clock_note
    assert "clock: record time (" in res.summary_line()
    ep = read_episode(tmp_path / "eps" / res.episodes[0])
    assert ep.meta["clock"]["used"] == "record"
    # Stamps are record times: drive time + epoch + the 10 ms receive delay.
    drive_t = ep.stamps - DRIVE_EPOCH_S - 0.01
    v, w = true_twist(drive_t)
    np.testing.assert_allclose(ep.v, v, atol=0.05)
    np.testing.assert_allclose(ep.omega, w, atol=0.02)
    # Both on header clocks that agree: the header clock stays.
    same = write_scand_like_bag(tmp_path / "same_Jackal.bag", seconds=3.0, image_gap=(9, 9))
    assert extract_bag(same, tmp_path / "eps2").clock == "header"


def test_bag_without_episode_is_an_error_not_done(tmp_path, capsys):
    # Odometry that ends before the camera starts: every frame is outside odometry.
    d = scand_like_drive(seconds=3.0, image_gap=(9, 9))
    keep = d["odom_stamps"] < DRIVE_EPOCH_S + 0.6
    d.update(odom_stamps=d["odom_stamps"][keep][:3], poses=d["poses"][keep][:3],
             body_twists=d["body_twists"][keep][:3])
    d["image_stamps"] = d["image_stamps"] + 10.0
    bag = write_bag(tmp_path / "none_Jackal.bag", robot="jackal", **d)
    out = tmp_path / "eps"
    assert main(["extract", str(bag), "--out", str(out), "--no-progress"]) == 2
    cap = capsys.readouterr()
    assert "0 of 1 bag(s) extracted, 0 episode(s)" in cap.out
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith(f"halo-jax extract: error: {bag}: no episode: 0 of ")
    assert err[0].count(str(bag)) == 1 and "outside odometry" in err[0]
    assert not (out / ".halo-extract" / "none_Jackal.json").exists()  # not marked done: a rerun retries
    assert main(["extract", str(bag), "--out", str(out), "--no-progress"]) == 2


def test_corrupt_frames_dropped_counted_and_quiet(tmp_path, capfd):
    from halo_jax.data.episode import encode_jpeg

    d = scand_like_drive(seconds=3.0, image_gap=(9, 9))
    jpegs = [encode_jpeg(im) for im in d.pop("images")]
    bad = {5, 11}
    frames = [j[: len(j) // 3] + b"\x00" * 50 if i in bad else j for i, j in enumerate(jpegs)]
    bag = write_bag(tmp_path / "corrupt_Jackal.bag", robot="jackal", jpeg_frames=frames, **d)
    capfd.readouterr()
    res = extract_bag(bag, tmp_path / "eps", ExtractConfig(rate_hz=15.0))
    err = capfd.readouterr().err
    assert err == ""  # libjpeg's "Corrupt JPEG data" warnings kept off the terminal
    assert res.undecodable == 2 and res.dropped["undecodable"] == 2
    assert "2 undecodable" in res.summary_line()
    for name in res.episodes:
        ep = read_episode(tmp_path / "eps" / name)
        assert ep.meta["bag_counts"]["undecodable"] == 2
        for i in range(len(ep)):
            assert ep.image(i).shape == (48, 64, 3)
    assert sum(len(read_episode(tmp_path / "eps" / n)) for n in res.episodes) == res.kept == len(frames) - 2 - \
        res.dropped.get("outside odometry", 0) - res.dropped.get("in segments shorter than 2 frames", 0)
    # Past the documented fraction the bag fails, with bag, topic and time, and nothing is kept.
    many = [j[:40] if i % 2 else j for i, j in enumerate(jpegs)]
    bag2 = write_bag(tmp_path / "broken_Jackal.bag", robot="jackal", jpeg_frames=many, **d)
    with pytest.raises(InputError, match=r"broken_Jackal\.bag: /camera/rgb/image_raw/compressed: \d+ of \d+ "
                                         r"frames to keep do not decode \(more than 20%\); first at"):
        extract_bag(bag2, tmp_path / "eps2", ExtractConfig(rate_hz=15.0))
    assert not list((tmp_path / "eps2").glob("broken*"))


def test_auto_detect_error_lists_topics_and_yaml_error_has_line(tmp_path):
    from halo_jax.data.topics import guess_robot, load_topic_map

    with pytest.raises(InputError, match=r"the bag has /a, /b\); pass --robot"):
        guess_robot("mystery", {"/b", "/a"})
    bad = tmp_path / "map.yaml"
    bad.write_text("image: /cam\nodom: /odom\n  scan: [\n")
    with pytest.raises(InputError, match=r"map\.yaml: not valid YAML \(line 3, column"):
        load_topic_map(bad)
    badj = tmp_path / "map.json"
    badj.write_text('{"image": "/cam",\n "odom": }')
    with pytest.raises(InputError, match=r"map\.json: not valid JSON \(line 2, column"):
        load_topic_map(badj)


def test_unknown_robot_error_names_bag_once_and_lists_topics(tmp_path, capsys):
    from halo_jax.data.topics import TopicMap

    tmap = TopicMap(robot="mine", image="/cam/compressed", odom="/wheel_odom")
    d = scand_like_drive(seconds=1.5, image_gap=(9, 9))
    for k in [k for k in d if k.startswith(("scan_", "joy_"))]:
        d.pop(k)
    bag = write_bag(tmp_path / "mystery.bag", robot=tmap, **d)
    assert main(["extract", str(bag), "--out", str(tmp_path / "eps"), "--no-progress"]) == 2
    cap = capsys.readouterr()
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].count(str(bag)) == 1 and "mystery:" not in err[0]
    assert "the bag has /cam/compressed, /wheel_odom" in err[0]
    assert f"{bag}: error: cannot tell the robot" in cap.out  # the summary line: the path once too
