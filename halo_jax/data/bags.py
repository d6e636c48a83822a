"""Read ROS 1 / ROS 2 bags with `rosbags` (no ROS installation) and decode SCAND's messages.

`open_bag` wraps `rosbags.highlevel.AnyReader`: type definitions come from the bag itself (ROS 1
bags and ROS 2 bags from Iron on embed them), else from the ROS 2 Humble or ROS 1 Noetic
typestore. Every failure to read a bag (empty, truncated, not a bag, corrupt messages) becomes
one `InputError` line naming the bag.

The decoders turn deserialised messages into plain numbers:

- `image_stamp` / `image_jpeg`: sensor_msgs/CompressedImage -> header stamp s (the record time
  when the header is zero), JPEG bytes (PNG frames are re-encoded as JPEG); `raw_image_rgb`:
  raw sensor_msgs/Image (RAW_ENCODINGS) -> RGB, stored as JPEG by extraction.
- `decode_odometry`: nav_msgs/Odometry -> (stamp, x, y, yaw, v, omega) with the twist rotated
  into the body frame when the topic publishes it in the world frame (SCAND's Spot).
- `laser_to_beams` / `cloud_to_beams`: sensor_msgs/LaserScan or PointCloud2 -> ranges on a
  fixed ring of B beams (min range per beam; a cloud keeps points in a height band).
- `decode_joy`: sensor_msgs/Joy -> (stamp, axes, buttons).
"""

from __future__ import annotations

import math
import sqlite3
import struct
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from halo_jax.errors import InputError

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
RAW_IMAGE_TYPE = "sensor_msgs/msg/Image"

# Raw sensor_msgs/Image encodings read: channels and bytes per channel. Bayer patterns map to
# OpenCV's names shifted by one row, as cv_bridge maps them (OpenCV names the pattern of the
# second row's first two pixels).
RAW_ENCODINGS = {"rgb8": (3, 1), "bgr8": (3, 1), "rgba8": (4, 1), "bgra8": (4, 1), "mono8": (1, 1),
                 "mono16": (1, 2), "bayer_rggb8": (1, 1), "bayer_bggr8": (1, 1), "bayer_gbrg8": (1, 1),
                 "bayer_grbg8": (1, 1)}
_BAYER_TO_CV = {"bayer_rggb8": "COLOR_BayerBG2RGB", "bayer_bggr8": "COLOR_BayerRG2RGB",
                "bayer_gbrg8": "COLOR_BayerGR2RGB", "bayer_grbg8": "COLOR_BayerGB2RGB"}
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
LASER_TYPE = "sensor_msgs/msg/LaserScan"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
JOY_TYPE = "sensor_msgs/msg/Joy"

_READ_ERRORS: tuple[type[BaseException], ...] = (
    OSError, EOFError, sqlite3.Error, struct.error, ValueError, KeyError, IndexError,
    UnicodeDecodeError, AssertionError,
)


def _rosbags_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    return (AnyReaderError, ReaderError1, ReaderError2, SerdeError, TypesysError) + _READ_ERRORS


def _reason(err: BaseException) -> str:
    text = " ".join(str(a) for a in err.args) if err.args else ""
    text = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return text[:200]


def is_ros2_bag_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bag_stem(path) -> str:
    """The bag's name without `.bag` (ROS 1) or its directory name (ROS 2)."""
    path = Path(path)
    return path.stem if path.suffix == ".bag" else path.name


def bag_size(path) -> int:
    """Bytes on disk: the file (ROS 1) or the sum of the directory's files (ROS 2)."""
    path = Path(path)
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


def find_bags(path) -> list[Path]:
    """The bags named by `path`: a `.bag` file, a ROS 2 bag directory (with metadata.yaml), or a
    folder searched recursively for both (hidden folders skipped). Sorted by path.

    Raises InputError for a missing path, a file that is not a `.bag`, or a folder without bags.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_file():
        if path.suffix != ".bag":
            raise InputError(f"{path}: not a bag (expected a ROS 1 .bag file, a ROS 2 bag "
                             f"directory, or a folder of them)")
        return [path]
    if is_ros2_bag_dir(path):
        return [path]
    if not path.is_dir():
        raise InputError(f"{path}: not a bag file or a folder (expected a ROS 1 .bag file, a ROS 2 "
                         f"bag directory, or a folder of them)")
    found: list[Path] = []

    def walk(d: Path):
        try:
            children = sorted(d.iterdir())
        except OSError as err:
            raise InputError(f"{d}: cannot list ({err.strerror or err})") from None
        for child in children:
            if child.name.startswith("."):
                continue
            if child.is_dir():
                if is_ros2_bag_dir(child):
                    found.append(child)
                else:
                    walk(child)
            elif child.suffix == ".bag":
                found.append(child)

    walk(path)
    if not found:
        raise InputError(f"{path}: no ROS 1 .bag files or ROS 2 bag directories found")
    return found


@dataclass
class BagInfo:
    """What a bag holds. `topics` maps topic name -> (message type, message count)."""

    path: Path
    ros_version: int
    topics: dict[str, tuple[str, int]]
    start_ns: int
    end_ns: int
    size_bytes: int


class Bag:
    """An open bag: `info`, and `messages(topics)` yielding (topic, record time ns, message)."""

    def __init__(self, reader, path: Path):
        self._reader = reader
        self.path = path
        topics = {name: (info.msgtype or "?", int(info.msgcount))
                  for name, info in reader.topics.items()}
        count = sum(c for _, c in topics.values())
        self.info = BagInfo(
            path=path, ros_version=2 if reader.is2 else 1, topics=topics,
            start_ns=int(reader.start_time) if count else 0,
            end_ns=int(reader.end_time) if count else 0, size_bytes=bag_size(path))

    def messages(self, topics) -> Iterator[tuple[str, int, object]]:
        """Messages of `topics` in record-time order, deserialised."""
        errors = _rosbags_errors()
        conns = [c for c in self._reader.connections if c.topic in set(topics)]
        if not conns:
            return
        it = self._reader.messages(connections=conns)
        while True:
            try:
                conn, stamp_ns, raw = next(it)
                msg = self._reader.deserialize(raw, conn.msgtype)
            except StopIteration:
                return
            except errors as err:
                raise InputError(f"{self.path}: damaged while reading ({_reason(err)})") from None
            yield conn.topic, int(stamp_ns), msg


@contextmanager
def open_bag(path) -> Iterator[Bag]:
    """Open a ROS 1 `.bag` or a ROS 2 bag directory; InputError (naming it) if unreadable."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    errors = _rosbags_errors()
    if path.is_file() and path.stat().st_size == 0:
        raise InputError(f"{path}: empty file, not a bag")
    if path.is_dir() and not is_ros2_bag_dir(path):
        raise InputError(f"{path}: not a ROS 2 bag (no metadata.yaml)")
    if path.is_file() and path.suffix != ".bag":
        raise InputError(f"{path}: not a bag (expected a ROS 1 .bag file or a ROS 2 bag directory)")
    store = Stores.ROS2_HUMBLE if path.is_dir() else Stores.ROS1_NOETIC
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except errors as err:
        raise InputError(f"{path}: not a readable ROS bag ({_reason(err)})") from None
    try:
        yield Bag(reader, path)
    finally:
        try:
            reader.close()
        except errors:
            pass


# ---------------------------------------------------------------------------- decoders


def stamp_seconds(header, record_ns: int) -> float:
    """A header stamp in s; the record time when the stamp is zero (unset by the driver)."""
    sec, nsec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec == 0 and nsec == 0:
        return record_ns * 1e-9
    return sec + nsec * 1e-9


def image_stamp(msg, record_ns: int) -> float:
    return stamp_seconds(msg.header, record_ns)


def image_jpeg(msg, where: str) -> bytes:
    """CompressedImage -> JPEG bytes (as recorded; other formats such as PNG re-encoded)."""
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if data[:3] == b"\xff\xd8\xff":
        return data
    from halo_jax.data.episode import decode_jpeg, encode_jpeg

    return encode_jpeg(decode_jpeg(data, where=where))


def raw_image_rgb(msg, where: str = "Image") -> np.ndarray | None:
    """sensor_msgs/Image -> (H, W, 3) uint8 RGB; None when the data is shorter than its header
    says (a damaged frame). An encoding not in RAW_ENCODINGS raises InputError naming `where`.

    rgba8/bgra8 lose alpha; mono8 is repeated into three channels; mono16 keeps its high byte
    (value / 256, big- or little-endian as the message says); Bayer 8-bit patterns are
    demosaiced with OpenCV's bilinear method."""
    enc = str(msg.encoding).strip().lower()
    if enc not in RAW_ENCODINGS:
        raise InputError(f"{where}: raw image encoding {msg.encoding!r} is not supported; supported: "
                         f"{', '.join(RAW_ENCODINGS)}")
    ch, nbytes = RAW_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    row = w * ch * nbytes
    if h < 1 or w < 1 or step < row or data.size < h * step:
        return None
    rows = data[: h * step].reshape(h, step)[:, :row]
    if nbytes == 2:
        px = rows.copy().view(">u2" if msg.is_bigendian else "<u2").reshape(h, w)
        rgb = np.repeat((px >> 8).astype(np.uint8)[..., None], 3, axis=-1)
    else:
        px = rows.reshape(h, w, ch)
        if enc in ("rgb8", "rgba8"):
            rgb = px[..., :3]
        elif enc in ("bgr8", "bgra8"):
            rgb = px[..., 2::-1]
        elif enc == "mono8":
            rgb = np.repeat(px, 3, axis=-1)
        else:
            import cv2

            rgb = cv2.cvtColor(np.ascontiguousarray(px[..., 0]), getattr(cv2, _BAYER_TO_CV[enc]))
    return np.ascontiguousarray(rgb)


def image_jpeg_or_none(msg, where: str = "Image") -> bytes | None:
    """`image_jpeg`, or None when the frame does not decode (counted and dropped by extraction).

    Every kept frame is decoded once here, as `halo-jax features` will decode it, so that no
    frame it would refuse is kept."""
    from halo_jax.data.episode import encode_jpeg, quiet_decode

    if hasattr(msg, "encoding"):  # raw sensor_msgs/Image: stored as JPEG, like compressed frames
        rgb = raw_image_rgb(msg, where)
        return None if rgb is None else encode_jpeg(rgb)
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if data[:3] == b"\xff\xd8\xff":
        ok = quiet_decode(data) is not None
        return data if ok else None
    im = quiet_decode(data)
    return None if im is None else encode_jpeg(im)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rotation about z) of a quaternion, rad in (-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_odometry(msg, record_ns: int, twist_frame: str) -> tuple[float, float, float, float, float, float]:
    """Odometry -> (stamp s, x m, y m, yaw rad, v m/s, omega rad/s), v and omega in the body frame.

    With `twist_frame == "world"` the linear twist (vx, vy) is in the odometry frame and is
    rotated by -yaw: v = cos(yaw) vx + sin(yaw) vy. The yaw rate is the same in both frames.
    """
    p = msg.pose.pose
    yaw = yaw_from_quaternion(p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    if twist_frame == "world":
        v = math.cos(yaw) * lin.x + math.sin(yaw) * lin.y
    else:
        v = lin.x
    return (stamp_seconds(msg.header, record_ns), float(p.position.x), float(p.position.y),
            yaw, float(v), float(ang.z))


def beam_angles(beams: int) -> np.ndarray:
    """(B,) float32 centre angles of the fixed scan ring: -pi + 2 pi k / B (0 = forward)."""
    return (-np.pi + 2 * np.pi * np.arange(beams) / beams).astype(np.float32)


def _bin(angles: np.ndarray, beams: int) -> np.ndarray:
    width = 2 * np.pi / beams
    return np.floor((angles + np.pi) / width + 0.5).astype(np.int64) % beams


def laser_to_beams(ranges, angle_min: float, angle_increment: float, range_min: float,
                   range_max: float, beams: int) -> np.ndarray:
    """A LaserScan's ranges on the fixed ring of `beams` beams: (B,) float32 m.

    Each output beam takes the minimum valid range of the input beams that fall in it (the
    nearest obstacle); output beams between sparser input beams take the nearest input beam.
    Invalid input ranges (NaN, +inf, beyond range_max) mean no return (inf); below range_min or
    -inf (too close, REP 117) count as range_min. Output beams outside the sensor's field of
    view are NaN (not observed).
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    n = r.size
    out = np.full(beams, np.nan, np.float32)
    if n == 0 or not math.isfinite(angle_increment) or not math.isfinite(angle_min):
        return out
    inc = float(angle_increment)
    a0 = float(angle_min)
    if inc < 0:  # a scan listed clockwise: flip to counter-clockwise
        r, a0, inc = r[::-1], a0 + inc * (n - 1), -inc
    eff = np.where(np.isfinite(r) & (r <= range_max), r, np.inf)
    eff = np.where((r < range_min) | (r == -np.inf), range_min, eff)
    two_pi = 2 * np.pi
    if inc == 0:
        inc = two_pi / max(n, 1)
    # Coverage and nearest input beam for each output beam centre.
    centres = beam_angles(beams).astype(np.float64)
    rel = np.mod(centres - a0 + inc / 2, two_pi) - inc / 2
    j = np.rint(rel / inc).astype(np.int64)
    if n * inc >= two_pi - 1e-6:  # a full ring: every direction seen, nearest beam wraps
        covered = np.ones(beams, bool)
        j = np.mod(j, n)
    else:
        covered = (j >= 0) & (j <= n - 1) & (rel <= (n - 0.5) * inc)
    nearest = np.where(covered, eff[np.clip(j, 0, n - 1)], np.nan)
    # Minimum over the input beams falling in each output beam.
    binned = np.full(beams, np.inf)
    np.minimum.at(binned, _bin(a0 + inc * np.arange(n), beams), eff)
    out[:] = np.where(covered, np.minimum(nearest, binned), np.nan)
    return out


_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def cloud_columns(msg, where: str = "PointCloud2") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PointCloud2 -> x, y, z (N,) views into the message data (NaN points included)."""
    names = {f.name: f for f in msg.fields}
    if not all(k in names for k in "xyz"):
        raise InputError(f"{where}: PointCloud2 without x, y, z fields")
    end = ">" if msg.is_bigendian else "<"
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    try:
        dtype = np.dtype({"names": list("xyz"),
                          "formats": [end + _PF_DTYPES[int(names[k].datatype)] for k in "xyz"],
                          "offsets": [int(names[k].offset) for k in "xyz"], "itemsize": step})
    except (KeyError, ValueError):
        raise InputError(f"{where}: unsupported PointCloud2 field layout") from None
    data = np.asarray(msg.data, dtype=np.uint8)
    row = int(msg.row_step)
    if height * row > data.size or width * step > row:
        raise InputError(f"{where}: PointCloud2 data shorter than height x row_step")
    if width == 0 or height == 0:
        empty = np.zeros(0, np.float32)
        return empty, empty, empty
    if row == width * step:
        rec = data[: height * row].view(dtype)
    else:  # padded rows: drop the padding
        rec = np.ascontiguousarray(data[: height * row].reshape(height, row)[:, : width * step]).reshape(-1).view(dtype)
    return rec["x"], rec["y"], rec["z"]


def cloud_points(msg, where: str = "PointCloud2") -> np.ndarray:
    """PointCloud2 -> (N, 3) float64 x, y, z (NaN points removed)."""
    pts = np.stack(cloud_columns(msg, where), -1).astype(np.float64)
    return pts[np.all(np.isfinite(pts), axis=1)]


def cloud_msg_to_beams(msg, beams: int, z_band: tuple[float, float], range_min: float = 0.3,
                       where: str = "PointCloud2") -> np.ndarray:
    """`cloud_to_beams` straight from a PointCloud2 message: the height band is applied first,
    so only the few points in it are converted (NaN points fail the band test)."""
    x, y, z = cloud_columns(msg, where)
    keep = (z >= z_band[0]) & (z <= z_band[1])
    pts = np.stack([x[keep], y[keep], z[keep]], -1)
    pts = pts[np.isfinite(pts[:, 0]) & np.isfinite(pts[:, 1])]
    return cloud_to_beams(pts, beams, z_band, range_min)


def cloud_to_beams(points: np.ndarray, beams: int, z_band: tuple[float, float],
                   range_min: float = 0.3) -> np.ndarray:
    """Project a point cloud to a 2-D scan: (B,) float32 m, the nearest horizontal range per beam
    among points with z_min <= z <= z_max and range >= range_min (self-hits); inf = no point.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = (pts[:, 2] >= z_band[0]) & (pts[:, 2] <= z_band[1]) & (r >= range_min)
    out = np.full(beams, np.inf)
    np.minimum.at(out, _bin(np.arctan2(pts[keep, 1], pts[keep, 0]), beams), r[keep])
    return out.astype(np.float32)


def decode_joy(msg, record_ns: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Joy -> (stamp s, axes (A,) float32, buttons (NB,) int32)."""
    return (stamp_seconds(msg.header, record_ns), np.asarray(msg.axes, np.float32).copy(),
            np.asarray(msg.buttons, np.int32).copy())
