"""Write ROS 1 / ROS 2 bags with SCAND's topics and message types from plain arrays.

Used to make test bags with a known trajectory (`data_tools/make_scand_like_bags.py`) and by
the simulator to record its drives as bags that go through the same `halo-jax extract` path as
a user's real SCAND bags. No ROS installation is needed (`rosbags` serialises the messages).

Example (a ROS 1 Jackal bag with 10 Hz frames and 50 Hz odometry)::

    from halo_jax.data.bagwrite import write_bag
    write_bag("drive_Jackal.bag", robot="jackal", ros_version=1,
              image_stamps=t_img, images=frames,              # (N,), N x (H,W,3) uint8 RGB
              odom_stamps=t_odo, poses=xy_yaw, body_twists=v_omega,   # (M,), (M,3), (M,2)
              scan_stamps=t_scan, scan_ranges=ranges, scan_angles=angles)  # (K,), (K,B), (B,)
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from halo_jax.data.topics import PRESETS, TopicMap
from halo_jax.errors import InputError

#: Frame ids written into the headers (SCAND-like; they are not interpreted on reading).
FRAME_IDS = {"image": "camera", "odom": "odom", "base": "base_link", "scan": "velodyne",
             "points": "velodyne", "joy": ""}

# sensor_msgs/PointField datatype codes.
_FLOAT32, _UINT16 = 7, 4


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


def _check_stamps(name: str, stamps, n: int | None = None) -> np.ndarray:
    s = np.asarray(stamps, dtype=np.float64)
    if s.ndim != 1 or (n is not None and s.shape[0] != n):
        raise InputError(f"{name}: expected ({n if n is not None else 'N'},) seconds, got {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InputError(f"{name}: must be finite, non-negative seconds")
    return s


class _Msgs:
    """Builds messages of one typestore (ROS 1 Noetic or ROS 2 Humble definitions)."""

    def __init__(self, ros_version: int):
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros_version == 1
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.T = self.ts.types
        self.seq: dict[str, int] = {}

    def serialize(self, msg, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))

    def header(self, stamp_ns: int, frame_id: str, stream: str):
        time = self.T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                                      nanosec=int(stamp_ns % 1_000_000_000))
        hdr = self.T["std_msgs/msg/Header"]
        if self.ros1:
            seq = self.seq.get(stream, 0)
            self.seq[stream] = seq + 1
            return hdr(seq=seq, stamp=time, frame_id=frame_id)
        return hdr(stamp=time, frame_id=frame_id)

    def compressed_image(self, stamp_ns: int, jpeg: bytes):
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, FRAME_IDS["image"], "image"), format="jpeg",
            data=np.frombuffer(jpeg, dtype=np.uint8).copy())

    def raw_image(self, stamp_ns: int, rgb: np.ndarray, encoding: str):
        data, step = raw_image_bytes(rgb, encoding)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, FRAME_IDS["image"], "image"), height=rgb.shape[0],
            width=rgb.shape[1], encoding=encoding, is_bigendian=0, step=step,
            data=np.frombuffer(data, np.uint8).copy())

    def odometry(self, stamp_ns: int, pose, twist_xy_w):
        T = self.T
        x, y, yaw = (float(p) for p in pose)
        vx, vy, wz = (float(t) for t in twist_xy_w)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, FRAME_IDS["odom"], "odom"),
            child_frame_id=FRAME_IDS["base"],
            pose=T["geometry_msgs/msg/PoseWithCovariance"](
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](
                        x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))),
                covariance=np.zeros(36, np.float64)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=vx, y=vy, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=wz)),
                covariance=np.zeros(36, np.float64)))

    def laser_scan(self, stamp_ns: int, ranges, angle_min: float, angle_inc: float,
                   range_min: float, range_max: float):
        ranges = np.asarray(ranges, np.float32)
        return self.T["sensor_msgs/msg/LaserScan"](
            header=self.header(stamp_ns, FRAME_IDS["scan"], "scan"),
            angle_min=float(angle_min), angle_max=float(angle_min + angle_inc * (ranges.size - 1)),
            angle_increment=float(angle_inc), time_increment=0.0, scan_time=0.1,
            range_min=float(range_min), range_max=float(range_max), ranges=ranges,
            intensities=np.zeros(0, np.float32))

    def point_cloud(self, stamp_ns: int, points):
        """Velodyne-style cloud: x, y, z, intensity float32 and ring uint16 (22-byte points)."""
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        rec = np.zeros(pts.shape[0], dtype=np.dtype({
            "names": ["x", "y", "z", "intensity", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
            "offsets": [0, 4, 8, 12, 16], "itemsize": 22}))
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        rec["intensity"] = 100.0
        field = self.T["sensor_msgs/msg/PointField"]
        fields = [field(name=n, offset=o, datatype=d, count=1) for n, o, d in
                  [("x", 0, _FLOAT32), ("y", 4, _FLOAT32), ("z", 8, _FLOAT32),
                   ("intensity", 12, _FLOAT32), ("ring", 16, _UINT16)]]
        return self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, FRAME_IDS["points"], "points"), height=1,
            width=pts.shape[0], fields=fields, is_bigendian=False, point_step=22,
            row_step=22 * pts.shape[0], data=rec.view(np.uint8).reshape(-1).copy(), is_dense=False)

    def twist(self, v: float, w: float):
        T = self.T
        return T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=float(v), y=0.0, z=0.0),
                                            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(w)))

    def joy(self, stamp_ns: int, axes, buttons):
        return self.T["sensor_msgs/msg/Joy"](
            header=self.header(stamp_ns, FRAME_IDS["joy"], "joy"),
            axes=np.asarray(axes, np.float32), buttons=np.asarray(buttons, np.int32))


#: Raw encodings `write_bag(image_encoding=...)` writes (all those extraction reads).
RAW_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "bayer_rggb8", "bayer_bggr8",
                 "bayer_gbrg8", "bayer_grbg8")


def mono(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) uint8 luma (ITU-R BT.601 weights, as OpenCV's RGB2GRAY)."""
    y = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return np.clip(np.rint(y), 0, 255).astype(np.uint8)


def raw_image_bytes(rgb: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """(H, W, 3) uint8 RGB -> (data, step) of a sensor_msgs/Image in `encoding` (little-endian).

    mono8/mono16 store the luma (mono16: luma * 257, the full 16-bit range); bayer_XXXX8 keep, per
    pixel, the channel the 2x2 pattern XXXX names (row-major: rggb = R G / G B)."""
    rgb = np.asarray(rgb, np.uint8)
    h, w, _ = rgb.shape
    if encoding == "rgb8":
        px = rgb
    elif encoding == "bgr8":
        px = rgb[..., ::-1]
    elif encoding in ("rgba8", "bgra8"):
        px = np.concatenate([rgb if encoding == "rgba8" else rgb[..., ::-1], np.full((h, w, 1), 255, np.uint8)], -1)
    elif encoding == "mono8":
        px = mono(rgb)
    elif encoding == "mono16":
        px = (mono(rgb).astype("<u2") * 257).astype("<u2")
    elif encoding.startswith("bayer_") and encoding[6:10] in ("rggb", "bggr", "gbrg", "grbg"):
        pattern = encoding[6:10]
        idx = np.array(["rgb".index(c) for c in pattern]).reshape(2, 2)
        yy, xx = np.mgrid[0:h, 0:w]
        px = np.take_along_axis(rgb, idx[yy % 2, xx % 2][..., None], axis=-1)[..., 0]
    else:
        raise InputError(f"image_encoding: {encoding!r} not one of {', '.join(RAW_ENCODINGS)}")
    px = np.ascontiguousarray(px)
    return px.tobytes(), px.nbytes // h


def write_bag(
    path,
    *,
    robot: str | TopicMap = "jackal",
    ros_version: int = 1,
    image_stamps,
    images: Sequence[np.ndarray] | None = None,
    jpeg_frames: Sequence[bytes] | None = None,
    odom_stamps,
    poses,
    body_twists,
    scan_stamps=None,
    scan_ranges=None,
    scan_angles=None,
    scan_range_min: float = 0.1,
    scan_range_max: float = 30.0,
    cloud_stamps=None,
    clouds: Sequence[np.ndarray] | None = None,
    joy_stamps=None,
    joy_axes=None,
    joy_buttons=None,
    cmd_stamps=None,
    cmd_twists=None,
    cmd_topic: str = "/cmd_vel",
    zero_image_stamps: bool = False,
    odom_header_offset_s: float = 0.0,
    record_delay_s: float = 0.0,
    storage: str = "sqlite3",
    jpeg_quality: int = 90,
    image_encoding: str | None = None,
) -> Path:
    """Write a bag with a robot's SCAND topics and return its path.

    All stamps are seconds (float; e.g. simulated time plus an epoch offset). Each message's
    header carries its stamp; it is recorded at `stamp + record_delay_s` (bag receive time).

    Args:
      path: the bag to create: a `.bag` file for ROS 1, a directory for ROS 2. Must not exist.
        Written atomically (a temporary name beside it, renamed when complete).
      robot: "jackal" or "spot" (the SCAND presets of `halo_jax.data.topics`), or a TopicMap.
      ros_version: 1 (ROS 1 Noetic message definitions, as SCAND) or 2 (ROS 2 Humble, CDR).
      image_stamps: (N,) camera header stamps.
      images: N frames (H, W, 3) uint8 RGB, JPEG-encoded at `jpeg_quality`; or
      jpeg_frames: N JPEG byte strings written as they are. Exactly one of the two.
      odom_stamps: (M,) odometry header stamps.
      poses: (M, 3) x m, y m, yaw rad in the odometry frame.
      body_twists: (M, 2) forward speed v m/s and yaw rate omega rad/s in the robot frame.
        For a map whose `twist_frame` is "world" (SCAND's Spot) the linear twist is written
        rotated into the odometry frame, as that robot publishes it.
      scan_stamps, scan_ranges, scan_angles: optional (K,), (K, B) m (inf = no return) and
        (B,) evenly spaced rad: sensor_msgs/LaserScan on the map's `scan` topic.
      scan_range_min, scan_range_max: the LaserScan's valid range, m.
      cloud_stamps, clouds: optional (L,) and L arrays (P_i, 3) of x, y, z in m:
        Velodyne-style sensor_msgs/PointCloud2 on the map's `points` topic.
      joy_stamps, joy_axes, joy_buttons: optional (J,), (J, A) float and (J, NB) int:
        sensor_msgs/Joy on the map's `joy` topic.
      cmd_stamps, cmd_twists, cmd_topic: optional (C,) record times and (C, 2) (v m/s, omega
        rad/s): geometry_msgs/Twist commands (no header) on `cmd_topic`.
      zero_image_stamps: write the images' header stamps as 0 (some drivers do; the reader
        then falls back to the record time).
      odom_header_offset_s: added to the odometry's header stamps only (not to its record
        time), s: odometry on another clock than the camera, as some robots record it.
      record_delay_s: receive delay added to every header stamp to give its record time, s.
      storage: ROS 2 storage plugin, "sqlite3" or "mcap".
      image_encoding: write `images` as raw sensor_msgs/Image in this encoding (RAW_ENCODINGS)
        instead of CompressedImage JPEGs; the map's image topic carries them.
    """
    from rosbags.rosbag2 import StoragePlugin

    path = Path(path)
    tmap = PRESETS[robot.lower()] if isinstance(robot, str) else robot
    if isinstance(robot, str) and robot.lower() not in PRESETS:
        raise InputError(f"robot: unknown preset {robot!r}")
    if ros_version not in (1, 2):
        raise InputError(f"ros_version: must be 1 or 2, got {ros_version}")
    if path.exists():
        raise InputError(f"{path}: already exists")
    if (path.suffix == ".bag") != (ros_version == 1):
        raise InputError(f"{path}: a ROS 1 bag is a '.bag' file, a ROS 2 bag a directory "
                         f"without that suffix")

    image_stamps = _check_stamps("image_stamps", image_stamps)
    n = image_stamps.shape[0]
    if (images is None) == (jpeg_frames is None):
        raise InputError("write_bag: pass exactly one of images= or jpeg_frames=")
    if image_encoding is not None:
        if images is None:
            raise InputError("image_encoding: raw images need images=, not jpeg_frames=")
        if image_encoding not in RAW_ENCODINGS:
            raise InputError(f"image_encoding: {image_encoding!r} not one of {', '.join(RAW_ENCODINGS)}")
        jpeg_frames = list(images)  # raw frames, encoded per message below
    elif images is not None:
        from halo_jax.data.episode import encode_jpeg

        jpeg_frames = [encode_jpeg(im, quality=jpeg_quality) for im in images]
    if len(jpeg_frames) != n:
        raise InputError(f"jpeg_frames/images: expected {n} frames, got {len(jpeg_frames)}")

    odom_stamps = _check_stamps("odom_stamps", odom_stamps)
    m = odom_stamps.shape[0]
    poses = np.asarray(poses, np.float64)
    body_twists = np.asarray(body_twists, np.float64)
    if poses.shape != (m, 3) or body_twists.shape != (m, 2):
        raise InputError(f"poses/body_twists: expected ({m}, 3) and ({m}, 2), got "
                         f"{poses.shape} and {body_twists.shape}")
    yaw = poses[:, 2]
    v, w = body_twists[:, 0], body_twists[:, 1]
    if tmap.twist_frame == "world":
        twist = np.stack([v * np.cos(yaw), v * np.sin(yaw), w], -1)
    else:
        twist = np.stack([v, np.zeros_like(v), w], -1)

    # (record time ns, topic, msgtype, message builder args)
    msgs = _Msgs(ros_version)
    delay = float(record_delay_s)
    events: list[tuple[int, str, str, object]] = []

    def add(stamp: float, topic: str, msgtype: str, build):
        events.append((_ns(stamp + delay), topic, msgtype, build))

    for t, jpg in zip(image_stamps, jpeg_frames):
        hdr = 0 if zero_image_stamps else _ns(t)
        if image_encoding is not None:
            add(t, tmap.image, "sensor_msgs/msg/Image",
                lambda hdr=hdr, im=jpg: msgs.raw_image(hdr, np.asarray(im, np.uint8), image_encoding))
        else:
            add(t, tmap.image, "sensor_msgs/msg/CompressedImage",
                lambda hdr=hdr, jpg=jpg: msgs.compressed_image(hdr, bytes(jpg)))
    for i, t in enumerate(odom_stamps):
        add(t, tmap.odom, "nav_msgs/msg/Odometry",
            lambda i=i, t=t: msgs.odometry(_ns(t + odom_header_offset_s), poses[i], twist[i]))

    if scan_stamps is not None:
        if tmap.scan is None:
            raise InputError(f"scan_stamps: the {tmap.robot} topic map has no scan topic")
        scan_stamps = _check_stamps("scan_stamps", scan_stamps)
        ranges = np.asarray(scan_ranges, np.float32)
        angles = np.asarray(scan_angles, np.float64)
        if angles.ndim != 1 or angles.size < 2 or ranges.shape != (scan_stamps.size, angles.size):
            raise InputError(f"scan_ranges/scan_angles: expected ({scan_stamps.size}, B) and (B,), "
                             f"got {ranges.shape} and {angles.shape}")
        inc = float(np.mean(np.diff(angles)))
        if not np.allclose(np.diff(angles), inc, atol=1e-6):
            raise InputError("scan_angles: must be evenly spaced")
        for i, t in enumerate(scan_stamps):
            add(t, tmap.scan, "sensor_msgs/msg/LaserScan",
                lambda i=i, t=t: msgs.laser_scan(_ns(t), ranges[i], angles[0], inc,
                                                 scan_range_min, scan_range_max))
    if cloud_stamps is not None:
        if tmap.points is None:
            raise InputError(f"cloud_stamps: the {tmap.robot} topic map has no points topic")
        cloud_stamps = _check_stamps("cloud_stamps", cloud_stamps)
        if clouds is None or len(clouds) != cloud_stamps.size:
            raise InputError(f"clouds: expected {cloud_stamps.size} point arrays")
        for i, t in enumerate(cloud_stamps):
            add(t, tmap.points, "sensor_msgs/msg/PointCloud2",
                lambda i=i, t=t: msgs.point_cloud(_ns(t), clouds[i]))
    if joy_stamps is not None:
        if tmap.joy is None:
            raise InputError(f"joy_stamps: the {tmap.robot} topic map has no joy topic")
        joy_stamps = _check_stamps("joy_stamps", joy_stamps)
        axes = np.asarray(joy_axes, np.float32).reshape(joy_stamps.size, -1)
        buttons = (np.zeros((joy_stamps.size, 0), np.int32) if joy_buttons is None
                   else np.asarray(joy_buttons, np.int32).reshape(joy_stamps.size, -1))
        for i, t in enumerate(joy_stamps):
            add(t, tmap.joy, "sensor_msgs/msg/Joy",
                lambda i=i, t=t: msgs.joy(_ns(t), axes[i], buttons[i]))

    if cmd_stamps is not None:
        cmd_stamps = _check_stamps("cmd_stamps", cmd_stamps)
        cmds = np.asarray(cmd_twists, np.float64).reshape(cmd_stamps.size, 2)
        for i, t in enumerate(cmd_stamps):
            add(t, cmd_topic, "geometry_msgs/msg/Twist", lambda i=i: msgs.twist(cmds[i, 0], cmds[i, 1]))

    events.sort(key=lambda e: e[0])
    from halo_jax.io import temp_dir_beside

    tmp_parent = temp_dir_beside(path, "tmp")
    tmp = tmp_parent / path.name
    try:
        if ros_version == 1:
            from rosbags.rosbag1 import Writer as Writer1

            writer = Writer1(tmp)
        else:
            from rosbags.rosbag2 import Writer as Writer2

            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}.get(storage)
            if plugin is None:
                raise InputError(f"storage: must be 'sqlite3' or 'mcap', got {storage!r}")
            writer = Writer2(tmp, version=8, storage_plugin=plugin)
        writer.open()
        try:
            conns = {}
            for _, topic, msgtype, _ in events:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=msgs.ts)
            for stamp_ns, topic, msgtype, build in events:
                writer.write(conns[topic], stamp_ns, msgs.serialize(build(), msgtype))
        finally:
            writer.close()
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return path


# --------------------------------------------------------------- SCAND-like test drives

#: Bag time of a drive's t = 0 (SCAND was recorded in 2021; any epoch works).
DRIVE_EPOCH_S = 1_630_000_000.0


def true_twist(t):
    """The known body twist of `scand_like_drive` at drive time t s: (v m/s, omega rad/s)."""
    t = np.asarray(t, np.float64)
    return 0.8 + 0.3 * np.sin(0.7 * t), 0.4 * np.sin(0.9 * t) + 0.1


def true_ranges(angles):
    """The known 2-D scan of `scand_like_drive`, any time: range m at angle rad (2 + cos)."""
    return 2.0 + np.cos(np.asarray(angles, np.float64))


def integrate_drive(t, yaw0: float = 3.0, dt: float = 1e-3):
    """Pose (len(t), 3) of the unicycle driven by `true_twist` from (0, 0, yaw0) at t = 0,
    integrated with the midpoint rule at `dt` s; yaw wrapped to [-pi, pi)."""
    t = np.asarray(t, np.float64)
    grid = np.arange(0.0, float(t.max()) + 2 * dt, dt)
    mid = grid[:-1] + dt / 2
    v, w = true_twist(mid)
    yaw = np.concatenate([[yaw0], yaw0 + np.cumsum(w * dt)])
    yaw_mid = (yaw[:-1] + yaw[1:]) / 2
    x = np.concatenate([[0.0], np.cumsum(v * np.cos(yaw_mid) * dt)])
    y = np.concatenate([[0.0], np.cumsum(v * np.sin(yaw_mid) * dt)])
    pose = np.stack([np.interp(t, grid, x), np.interp(t, grid, y), np.interp(t, grid, yaw)], -1)
    pose[:, 2] = np.mod(pose[:, 2] + np.pi, 2 * np.pi) - np.pi
    return pose


def _drive_frame(i: int, t: float, size: tuple[int, int]) -> np.ndarray:
    """A small synthetic camera frame: sky, a horizon and a road whose colour moves with t."""
    w, h = size
    im = np.zeros((h, w, 3), np.uint8)
    im[: h // 3] = (135, 180, 235)
    im[h // 3:] = (90, 120, 70)
    cols = np.arange(w)
    road = np.abs(cols - w / 2 - 6 * np.sin(t)) < (w / 6)
    im[h // 3:, road] = (100 + (i * 7) % 100, 100, 100)
    return im


def scand_like_drive(*, seconds: float = 6.0, image_hz: float = 15.0, odom_hz: float = 50.0,
                     scan_hz: float = 10.0, joy_hz: float = 20.0, image_size=(64, 48),
                     image_gap=(2.5, 3.5), scan_dropout=(4.2, 4.8), beams: int = 720,
                     clouds: bool = False, seed: int = 0) -> dict:
    """Arrays of a short SCAND-like drive with a known trajectory, ready for `write_bag(**d)`.

    Drive time t (s) maps to bag time DRIVE_EPOCH_S + t. The robot follows `true_twist` from
    (0, 0, yaw 3.0 rad) so its heading crosses +-pi. Streams (all drive time):

    - camera at `image_hz` with +-3 ms jitter from 0.2 s to seconds - 0.2, none inside
      `image_gap` (two segments); frames before 0.5 s precede odometry (dropped on extraction);
    - odometry at `odom_hz` from 0.5 s to the end;
    - LaserScan at `scan_hz`, `beams` beams over [-pi, pi), ranges `true_ranges`, none inside
      `scan_dropout` (frames there have no scan within 0.1 s);
    - with `clouds`, a PointCloud2 per scan: the same ring at z = 0 plus ground points at
      z = -0.6 m, 0.8 m away, that a height band must reject;
    - joystick at `joy_hz`: axes [omega / 1 rad/s, v / 2 m/s, 0, 0], buttons [1, 0, 0, 0].

    Returns the keyword arguments of `write_bag` (without path/robot/ros_version).
    """
    rng = np.random.default_rng(seed)
    t_img = np.arange(0.2, seconds - 0.2, 1.0 / image_hz)
    t_img = t_img + rng.uniform(-0.003, 0.003, t_img.shape)
    t_img = t_img[(t_img < image_gap[0]) | (t_img >= image_gap[1])]
    t_odo = np.arange(0.5, seconds + 1e-9, 1.0 / odom_hz)
    t_scan = np.arange(0.0, seconds + 1e-9, 1.0 / scan_hz)
    t_scan = t_scan[(t_scan < scan_dropout[0]) | (t_scan >= scan_dropout[1])]
    t_joy = np.arange(0.0, seconds + 1e-9, 1.0 / joy_hz)
    v, w = true_twist(t_odo)
    angles = -np.pi + 2 * np.pi * np.arange(beams) / beams
    ranges = np.tile(true_ranges(angles).astype(np.float32), (t_scan.size, 1))
    jv, jw = true_twist(t_joy)
    out = dict(
        image_stamps=DRIVE_EPOCH_S + t_img,
        images=[_drive_frame(i, t, image_size) for i, t in enumerate(t_img)],
        odom_stamps=DRIVE_EPOCH_S + t_odo, poses=integrate_drive(t_odo),
        body_twists=np.stack([v, w], -1),
        scan_stamps=DRIVE_EPOCH_S + t_scan, scan_ranges=ranges, scan_angles=angles,
        joy_stamps=DRIVE_EPOCH_S + t_joy,
        joy_axes=np.stack([jw / 1.0, jv / 2.0, 0 * jv, 0 * jv], -1),
        joy_buttons=np.tile([1, 0, 0, 0], (t_joy.size, 1)),
    )
    if clouds:
        ring = np.stack([true_ranges(angles) * np.cos(angles), true_ranges(angles) * np.sin(angles),
                         np.zeros(beams)], -1)
        ground = np.stack([0.8 * np.cos(angles[::4]), 0.8 * np.sin(angles[::4]),
                           np.full(angles[::4].size, -0.6)], -1)
        nan = np.full((3, 3), np.nan)
        cloud = np.concatenate([ring, ground, nan]).astype(np.float32)
        out["cloud_stamps"] = out["scan_stamps"]
        out["clouds"] = [cloud] * t_scan.size
    return out


def write_scand_like_bag(path, *, robot: str = "jackal", ros_version: int = 1,
                         zero_image_stamps: bool = False, record_delay_s: float = 0.01,
                         odom_header_offset_s: float = 0.0, storage: str = "sqlite3", **drive_kw) -> Path:
    """`write_bag` of a `scand_like_drive(**drive_kw)` for `robot` as ROS `ros_version`."""
    return write_bag(path, robot=robot, ros_version=ros_version, zero_image_stamps=zero_image_stamps,
                     record_delay_s=record_delay_s, odom_header_offset_s=odom_header_offset_s,
                     storage=storage, **scand_like_drive(**drive_kw))
