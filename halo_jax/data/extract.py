"""Bags -> episodes: synchronisation, resampling, segmentation, atomic writes, parallel bags.

For each bag:

1. Pick the topic map (`--robot auto|jackal|spot` or `--topics FILE`, see `topics.py`); the
   image and odometry topics must be present with the right types.
2. Stream the messages once. Frames are placed at their image header stamps (the record time
   when a header is zero) and resampled on the fly to `rate_hz`: a grid of slots 1/rate apart,
   anchored at the first frame of each run of frames (a new run starts after a gap > `gap_s`),
   keeps per slot the frame nearest to the slot time. Kept JPEGs are spilled to a temporary
   file, so memory does not grow with the bag.
3. Odometry is sorted by stamp; x, y, v, omega are linearly interpolated at each frame time
   and yaw too after unwrapping (so -pi/pi crossings interpolate the short way). Frames
   before the first or after the last odometry message, or inside an odometry gap > `gap_s`,
   are dropped (never extrapolated).
4. The scan (LaserScan, else a PointCloud2 projected through a height band) on a fixed ring of
   `scan_beams` beams is matched nearest to each frame within `scan_tolerance_s`; frames
   without one keep a NaN row and are counted. The joystick, when recorded, is matched the same
   way.
5. Frames split into segments wherever consecutive kept frames are more than `gap_s` apart
   or an odometry gap lies between them; each segment of at least `min_frames` frames becomes
   its own episode `<bag stem>_segNN`.
6. Episodes are written atomically; a bag is finished when its record
   `<out>/.halo-extract/<stem>.json` is written (last). Re-runs skip finished bags unless
   `force`. A bag that fails is rolled back: none of its episodes remain.

`extract_bags` runs many bags in worker processes with one progress bar (MB/s, ETA) and one
summary line per bag.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from halo_jax.data import bags as bagio
from halo_jax.data.episode import write_episode
from halo_jax.data.topics import TopicMap, guess_robot, load_topic_map, preset
from halo_jax.errors import InputError
from halo_jax.io import Busy, atomic_write_text, locked, remove_stale_temporaries

RECORD_DIR = ".halo-extract"
#: The highest --rate accepted, Hz (ours: far above any camera; keeps slot arithmetic finite).
MAX_RATE_HZ = 1000.0


@dataclass(frozen=True)
class ExtractConfig:
    """Extraction settings.

    Attributes:
      rate_hz: frames per second kept, Hz (default 5: ours; HALO annotates scenes at
        a few Hz, a higher rate only repeats near-identical frames).
      gap_s: a gap between frames, or in odometry, longer than this splits segments, s (default 0.5: ours).
      scan_tolerance_s: the nearest scan must be this close to a frame, s (ours: one period of
        a 10 Hz LiDAR).
      joy_tolerance_s: the same for the joystick, s (ours).
      scan_beams: beams of the fixed scan ring over [-pi, pi), count (ours: 1 degree).
      cloud_range_min_m: cloud points nearer than this are self-hits and ignored, m (ours).
      min_frames: shorter segments are dropped, frames (ours).
      clock_tolerance_s: camera and odometry header stamps whose offsets from the bag's record
        time differ by more than this are on different clocks; the bag is then synchronised on
        record time, s (ours: far above a driver's receive delay, far below a clock mix-up).
      max_undecodable_fraction: a bag fails when more than this share of the frames it would
        keep do not decode; below it they are dropped and counted (ours).
    """

    rate_hz: float = 5.0
    gap_s: float = 0.5
    scan_tolerance_s: float = 0.1
    joy_tolerance_s: float = 0.2
    scan_beams: int = 360
    cloud_range_min_m: float = 0.3
    min_frames: int = 2
    clock_tolerance_s: float = 1.0
    max_undecodable_fraction: float = 0.2

    def __post_init__(self):
        if not (0 < self.rate_hz <= MAX_RATE_HZ):
            raise InputError(f"--rate: must be a number of Hz in (0, {MAX_RATE_HZ:g}], got {self.rate_hz}")
        if not self.gap_s > 0:
            raise InputError(f"gap_s: must be positive, got {self.gap_s}")
        if self.gap_s < 1.0 / self.rate_hz:
            raise InputError(f"--rate: {self.rate_hz} Hz puts frames {1 / self.rate_hz:.2f} s apart, "
                             f"more than the {self.gap_s} s segment gap; use a rate >= {1 / self.gap_s:g} Hz")
        if self.scan_beams < 1 or self.min_frames < 1:
            raise InputError("scan_beams and min_frames must be >= 1")
        if not self.clock_tolerance_s > 0:
            raise InputError(f"clock_tolerance_s: must be positive, got {self.clock_tolerance_s}")
        if not 0 <= self.max_undecodable_fraction < 1:
            raise InputError(f"max_undecodable_fraction: must be in [0, 1), got {self.max_undecodable_fraction}")


@dataclass
class BagResult:
    """The outcome of one bag (also the record `<out>/.halo-extract/<stem>.json`)."""

    bag: str
    stem: str
    status: str  # "done" | "skipped" | "error"
    episodes: list[str] = field(default_factory=list)
    robot: str | None = None
    frames_in_bag: int = 0
    kept: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    scan_missing: int = 0
    scan_topic: str | None = None
    odom_invalid: int = 0  # odometry messages with NaN/inf fields, ignored
    undecodable: int = 0  # frames that would have been kept but do not decode, dropped
    clock: str = "header"  # "header": header stamps (record time where zero); "record": record time
    clock_note: str = ""  # why the record clock was used
    size_bytes: int = 0
    seconds: float = 0.0
    error: str | None = None

    def summary_line(self) -> str:
        if self.status == "error":
            return f"{self.bag}: error: {self.error}"
        if self.status == "skipped":
            return (f"{self.bag}: already extracted ({len(self.episodes)} episode(s), "
                    f"{self.kept} frames); --force redoes it")
        drops = ", ".join(f"{n} {why}" for why, n in sorted(self.dropped.items()) if n) or "none"
        scan = (f"; {self.scan_missing} kept frame(s) without a scan within tolerance"
                if self.scan_topic else "; no scan topic")
        odo = f"; {self.odom_invalid} non-finite odometry message(s) ignored" if self.odom_invalid else ""
        clock = f"; clock: record time ({self.clock_note})" if self.clock == "record" else ""
        return (f"{self.bag}: {self.robot}, {len(self.episodes)} episode(s), {self.kept} of "
                f"{self.frames_in_bag} frames kept; dropped: {drops}{scan}{odo}{clock}")


# ------------------------------------------------------------------------------ pure logic


class FrameSelector:
    """Streaming resampler of image stamps to `rate_hz` (see the module docstring, step 2).

    Feed frames in record order with `push(stamp, payload)`; `finish()` returns the kept
    (stamp, run id, payload) triples in order and `dropped` counts why others were not kept.
    """

    def __init__(self, rate_hz: float, gap_s: float, keep: Callable[[float, object], object] = lambda s, p: p):
        self.period = 1.0 / rate_hz
        self.gap = gap_s
        self.keep = keep  # called once per kept frame: its return value is stored
        self.kept: list[tuple[float, int, object]] = []
        self.dropped: Counter = Counter()
        self._anchor = None
        self._run = -1
        self._last = None
        self._slot = None
        self._cand = None  # (distance, stamp, payload)

    def _flush(self):
        if self._cand is not None:
            _, stamp, payload = self._cand
            self.kept.append((stamp, self._run, self.keep(stamp, payload)))
            self._cand = None

    def push(self, stamp: float, payload) -> None:
        if self._last is not None and stamp <= self._last:
            self.dropped["out-of-order/duplicate stamp"] += 1
            return
        if self._last is None or stamp - self._last > self.gap:
            self._flush()
            self._anchor, self._run, self._slot = stamp, self._run + 1, None
        self._last = stamp
        slot = int(round((stamp - self._anchor) / self.period))
        dist = abs(stamp - (self._anchor + slot * self.period))
        if slot != self._slot:
            self._flush()
            self._slot, self._cand = slot, (dist, stamp, payload)
        elif dist < self._cand[0]:
            self.dropped[f"resampled to {1 / self.period:g} Hz"] += 1
            self._cand = (dist, stamp, payload)
        else:
            self.dropped[f"resampled to {1 / self.period:g} Hz"] += 1

    def finish(self) -> list[tuple[float, int, object]]:
        self._flush()
        return self.kept


def select_frames(stamps: Sequence[float], rate_hz: float, gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the frames kept by `FrameSelector` and their run ids: ((K,), (K,)) int."""
    sel = FrameSelector(rate_hz, gap_s)
    for i, s in enumerate(stamps):
        sel.push(float(s), i)
    kept = sel.finish()
    return (np.array([k[2] for k in kept], np.int64), np.array([k[1] for k in kept], np.int64))


def sort_unique(stamps: np.ndarray, *arrays: np.ndarray):
    """Sort by stamp and drop repeated stamps (the first message with a stamp wins)."""
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    keep = np.ones(s.shape[0], bool)
    keep[1:] = np.diff(s) > 0
    return (s[keep],) + tuple(a[order][keep] for a in arrays)


def interpolate_odometry(frame_t: np.ndarray, odom_t: np.ndarray, pose: np.ndarray,
                         v: np.ndarray, omega: np.ndarray, gap_s: float):
    """Pose and (v, omega) at frame times, plus which frames odometry covers.

    Args:
      frame_t: (K,) s. odom_t: (M,) s, strictly increasing. pose: (M, 3) x, y, yaw. v, omega: (M,).
      gap_s: odometry intervals longer than this are not interpolated across.
    Returns:
      pose (K, 3) with yaw wrapped to [-pi, pi), v (K,), omega (K,), reason (K,) object array:
      None where covered, else "outside odometry" or "in an odometry gap".
    """
    k = frame_t.shape[0]
    reason = np.full(k, None, dtype=object)
    if odom_t.shape[0] == 0:
        reason[:] = "outside odometry"
        return np.full((k, 3), np.nan), np.full(k, np.nan), np.full(k, np.nan), reason
    outside = (frame_t < odom_t[0]) | (frame_t > odom_t[-1])
    reason[outside] = "outside odometry"
    idx = np.clip(np.searchsorted(odom_t, frame_t, side="right"), 1, max(odom_t.shape[0] - 1, 1))
    if odom_t.shape[0] > 1:
        span = odom_t[idx] - odom_t[idx - 1]
        exact = np.isin(frame_t, odom_t)
        in_gap = (span > gap_s) & ~outside & ~exact
        reason[in_gap] = "in an odometry gap"
    yaw = np.unwrap(pose[:, 2])
    out = np.stack([np.interp(frame_t, odom_t, pose[:, 0]), np.interp(frame_t, odom_t, pose[:, 1]),
                    np.interp(frame_t, odom_t, yaw)], -1)
    out[:, 2] = np.mod(out[:, 2] + np.pi, 2 * np.pi) - np.pi
    return out, np.interp(frame_t, odom_t, v), np.interp(frame_t, odom_t, omega), reason


def nearest_match(frame_t: np.ndarray, src_t: np.ndarray, tolerance_s: float) -> np.ndarray:
    """(K,) index of the nearest `src_t` stamp (sorted) to each frame, -1 if none within tolerance."""
    if src_t.shape[0] == 0:
        return np.full(frame_t.shape[0], -1, np.int64)
    j = np.clip(np.searchsorted(src_t, frame_t), 1, src_t.shape[0] - 1) if src_t.shape[0] > 1 \
        else np.zeros(frame_t.shape[0], np.int64)
    if src_t.shape[0] > 1:
        left_closer = np.abs(frame_t - src_t[j - 1]) <= np.abs(src_t[j] - frame_t)
        j = np.where(left_closer, j - 1, j)
    ok = np.abs(src_t[j] - frame_t) <= tolerance_s
    return np.where(ok, j, -1).astype(np.int64)


def split_segments(frame_t: np.ndarray, run: np.ndarray, odom_t: np.ndarray, gap_s: float) -> list[np.ndarray]:
    """Split kept frames (sorted stamps) into segments: indices arrays, in order.

    A new segment starts where consecutive frames are more than `gap_s` apart, belong to
    different runs of images, or have an odometry interval longer than `gap_s` between them.
    """
    k = frame_t.shape[0]
    if k == 0:
        return []
    brk = np.zeros(k, bool)
    brk[1:] = (np.diff(frame_t) > gap_s) | (np.diff(run) != 0)
    if odom_t.shape[0] > 1 and k > 1:
        gaps = np.concatenate([[0], np.cumsum(np.diff(odom_t) > gap_s)])  # gaps before odom i
        pos = np.searchsorted(odom_t, frame_t, side="right")  # odom stamps <= frame
        brk[1:] |= gaps[np.clip(pos[1:] - 1, 0, None)] != gaps[np.clip(pos[:-1] - 1, 0, None)]
    starts = np.flatnonzero(brk | (np.arange(k) == 0))
    return np.split(np.arange(k), starts[1:])


# ------------------------------------------------------------------------------ one bag


class _Spill:
    """Kept JPEGs in a temporary file; a lazy sequence of bytes for `write_episode`."""

    def __init__(self, directory: Path):
        self.f = tempfile.TemporaryFile(dir=directory, prefix=".halo-spill-")
        self.where: list[tuple[int, int]] = []

    def add(self, _stamp, data: bytes) -> int:
        off = self.f.seek(0, os.SEEK_END)
        self.f.write(data)
        self.where.append((off, len(data)))
        return len(self.where) - 1

    def view(self, ids: Sequence[int]):
        spill = self

        class _View:
            def __len__(self):
                return len(ids)

            def __getitem__(self, i):
                off, n = spill.where[ids[i]]
                spill.f.seek(off)
                return spill.f.read(n)

        return _View()

    def close(self):
        self.f.close()


def resolve_topics(bag_path: Path, topics_present: set[str], robot: str = "auto",
                   topics_file=None) -> TopicMap:
    if topics_file is not None:
        return load_topic_map(topics_file)
    if robot == "auto":
        stem = bagio.bag_stem(bag_path)
        try:
            return guess_robot(stem, topics_present)
        except InputError as err:  # name the bag by its path, once
            raise InputError(f"{bag_path}: {str(err).removeprefix(f'{stem}: ')}") from None
    return preset(robot)


def _record_path(out: Path, stem: str) -> Path:
    return out / RECORD_DIR / f"{stem}.json"


def _existing_segments(out: Path, stem: str) -> list[Path]:
    pat = re.compile(re.escape(stem) + r"_seg\d+")
    return sorted(p for p in out.iterdir() if p.is_dir() and pat.fullmatch(p.name)) if out.is_dir() else []


def finished_result(bag_path: Path, out: Path) -> BagResult | None:
    """The recorded result of an already-extracted bag whose episodes are all present, or None."""
    rec = _record_path(out, bagio.bag_stem(bag_path))
    try:
        data = json.loads(rec.read_text())
        res = BagResult(**data)
    except (OSError, ValueError, TypeError):
        return None
    if res.status != "done" or not all((out / e / "meta.json").exists() for e in res.episodes):
        return None
    res.status = "skipped"
    return res


def _header_offsets(bag, topics: Sequence[str], samples: int = 30, max_messages: int = 2000) -> dict:
    """Per topic: median (header stamp - record time) s over its first `samples` messages, or
    None when their header stamps are zero (the reader then uses the record time)."""
    seen: dict[str, list[float]] = {t: [] for t in topics}
    zero: Counter = Counter()
    for n, (topic, rec_ns, msg) in enumerate(bag.messages(topics)):
        st = msg.header.stamp
        if int(st.sec) == 0 and int(st.nanosec) == 0:
            zero[topic] += 1
        else:
            seen[topic].append(int(st.sec) + int(st.nanosec) * 1e-9 - rec_ns * 1e-9)
        if all(len(seen[t]) + zero[t] >= samples for t in topics) or n >= max_messages:
            break
    return {t: (float(np.median(seen[t])) if seen[t] else None) for t in topics}


def choose_clock(offsets: dict, image: str, odom: str, tolerance_s: float) -> tuple[str, str]:
    """("header" | "record", why): record time when the camera's and odometry's stamps sit on
    clocks more than `tolerance_s` apart (a topic with zero header stamps is on record time)."""
    a, b = offsets.get(image), offsets.get(odom)
    off_a, off_b = a or 0.0, b or 0.0
    if abs(off_a - off_b) <= tolerance_s:
        return "header", ""

    def says(topic, off):
        return (f"{topic} header stamps are zero" if off is None
                else f"{topic} header stamps are {off:+.3f} s off it")

    return "record", f"{says(image, a)}, {says(odom, b)}: offset {off_a - off_b:+.3f} s"


def extract_bag(bag_path, out, config: ExtractConfig = ExtractConfig(), *, robot: str = "auto",
                topics_file=None, force: bool = False,
                progress: Callable[[int], None] | None = None) -> BagResult:
    """Extract one bag into episodes under `out` (see the module docstring).

    Takes no lock: `extract_bags` (the command) holds the lock on `out` for all its bags.

    Args:
      progress: called with the number of bag bytes processed since the last call.
    Returns:
      the BagResult ("done", or "skipped" when already finished and not `force`).
    Raises:
      InputError naming the bag when it cannot be read or lacks the image/odometry topic;
      no episode of this bag is left behind then.
    """
    t_start = time.perf_counter()
    bag_path, out = Path(bag_path), Path(out)
    stem = bagio.bag_stem(bag_path)
    if not force:
        done = finished_result(bag_path, out)
        if done is not None:
            if progress:
                progress(done.size_bytes)
            return done
    out.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda n: None)

    with bagio.open_bag(bag_path) as bag:
        info = bag.info
        present = set(info.topics)
        tmap = resolve_topics(bag_path, present, robot, topics_file)
        for role, topic, types in (("image", tmap.image, bagio.IMAGE_TYPES),
                                   ("odometry", tmap.odom, bagio.ODOM_TYPES)):
            if topic not in present:
                raise InputError(f"{bag_path}: no {role} topic {topic} ({tmap.robot} topics; the bag has "
                                 f"{', '.join(sorted(present)) or 'no topics'})")
            if info.topics[topic][0] not in types:
                raise InputError(f"{bag_path}: {role} topic {topic} has type {info.topics[topic][0]}, "
                                 f"expected {' or '.join(types)}")
            if info.topics[topic][1] == 0:
                raise InputError(f"{bag_path}: {role} topic {topic} has no messages")
        scan_topic = next((t for t in (tmap.scan, tmap.points) if t and t in present
                           and info.topics[t][0] in (bagio.LASER_TYPE, bagio.CLOUD_TYPE)), None)
        joy_topic = tmap.joy if tmap.joy in present and info.topics[tmap.joy][0] == bagio.JOY_TYPE else None
        wanted = [t for t in (tmap.image, tmap.odom, scan_topic, joy_topic) if t]

        clock, clock_note = choose_clock(_header_offsets(bag, [tmap.image, tmap.odom]), tmap.image,
                                         tmap.odom, config.clock_tolerance_s)
        if clock == "record":
            def stamp_of(header, rec_ns):
                return rec_ns * 1e-9
        else:
            stamp_of = bagio.stamp_seconds

        spill = _Spill(out)
        try:
            where_img = f"{bag_path} {tmap.image}"

            def keep(st, m):
                data = bagio.image_jpeg_or_none(m, where_img)
                return None if data is None else spill.add(st, data)

            sel = FrameSelector(config.rate_hz, config.gap_s, keep=keep)
            odo: list[tuple] = []
            scan_t, scan_rows, joy_t, joy_axes, joy_buttons = [], [], [], [], []
            n_images = 0
            span = max(info.end_ns - info.start_ns, 1)
            reported, last_report = 0, time.perf_counter()
            for topic, rec_ns, msg in bag.messages(wanted):
                if topic == tmap.image:
                    n_images += 1
                    sel.push(stamp_of(msg.header, rec_ns), msg)
                elif topic == tmap.odom:
                    odo.append((stamp_of(msg.header, rec_ns),)
                               + bagio.decode_odometry(msg, rec_ns, tmap.twist_frame)[1:])
                elif topic == scan_topic:
                    scan_t.append(stamp_of(msg.header, rec_ns))
                    if info.topics[topic][0] == bagio.LASER_TYPE:
                        scan_rows.append(bagio.laser_to_beams(
                            msg.ranges, msg.angle_min, msg.angle_increment, msg.range_min,
                            msg.range_max, config.scan_beams))
                    else:
                        scan_rows.append(bagio.cloud_msg_to_beams(
                            msg, config.scan_beams, tmap.points_z_band, config.cloud_range_min_m,
                            where=f"{bag_path} {topic}"))
                elif topic == joy_topic:
                    _, ax, bt = bagio.decode_joy(msg, rec_ns)
                    joy_t.append(stamp_of(msg.header, rec_ns))
                    joy_axes.append(ax)
                    joy_buttons.append(bt)
                now = time.perf_counter()
                if now - last_report > 0.2:
                    done_bytes = int(info.size_bytes * min(1.0, (rec_ns - info.start_ns) / span))
                    report(done_bytes - reported)
                    reported, last_report = done_bytes, now
            kept = sel.finish()
            report(info.size_bytes - reported)

            dropped = Counter(sel.dropped)
            undecodable = sum(k[2] is None for k in kept)
            if undecodable:
                if undecodable > config.max_undecodable_fraction * len(kept):
                    raise InputError(f"{bag_path}: {tmap.image}: {undecodable} of {len(kept)} frames to keep "
                                     f"do not decode (more than {config.max_undecodable_fraction:.0%}); "
                                     f"first at {next(k[0] for k in kept if k[2] is None):.3f} s")
                dropped["undecodable"] += undecodable
                kept = [k for k in kept if k[2] is not None]
            frame_t = np.array([k[0] for k in kept], np.float64)
            run = np.array([k[1] for k in kept], np.int64)
            spill_ids = np.array([k[2] for k in kept], np.int64)

            odo_arr = np.array(odo, np.float64).reshape(-1, 6)
            bad_odo = ~np.all(np.isfinite(odo_arr), axis=1)
            odo_arr = odo_arr[~bad_odo]  # NaN odometry (some drivers' start-up) is not data
            odom_t, pose, v, omega = sort_unique(odo_arr[:, 0], odo_arr[:, 1:4], odo_arr[:, 4], odo_arr[:, 5])
            f_pose, f_v, f_w, why = interpolate_odometry(frame_t, odom_t, pose, v, omega, config.gap_s)
            for r in why[why != None]:  # noqa: E711 - object array comparison
                dropped[r] += 1
            good = why == None  # noqa: E711
            frame_t, run, spill_ids = frame_t[good], run[good], spill_ids[good]
            f_pose, f_v, f_w = f_pose[good], f_v[good], f_w[good]

            beams = bagio.beam_angles(config.scan_beams)
            scan_arr = None
            scan_missing = 0
            if scan_topic:
                st = np.array(scan_t, np.float64)
                rows = np.array(scan_rows, np.float32).reshape(-1, config.scan_beams)
                st, rows = sort_unique(st, rows)
                j = nearest_match(frame_t, st, config.scan_tolerance_s)
                scan_arr = np.full((frame_t.shape[0], config.scan_beams), np.nan, np.float32)
                scan_arr[j >= 0] = rows[j[j >= 0]]
            joy_arr = None
            if joy_topic and joy_t:
                a_w = max(len(a) for a in joy_axes)
                b_w = max(len(b) for b in joy_buttons)
                ja = np.full((len(joy_t), a_w), np.nan, np.float32)
                jb = np.full((len(joy_t), b_w), -1, np.int32)
                for i, (a, b) in enumerate(zip(joy_axes, joy_buttons)):
                    ja[i, : len(a)] = a
                    jb[i, : len(b)] = b
                jt, ja, jb = sort_unique(np.array(joy_t), ja, jb)
                jj = nearest_match(frame_t, jt, config.joy_tolerance_s)
                joy_arr = (np.where((jj >= 0)[:, None], ja[np.clip(jj, 0, None)], np.nan).astype(np.float32),
                           np.where((jj >= 0)[:, None], jb[np.clip(jj, 0, None)], -1).astype(np.int32))

            segments = split_segments(frame_t, run, odom_t, config.gap_s)
            long_enough = [s for s in segments if s.size >= config.min_frames]
            short = sum(s.size for s in segments if s.size < config.min_frames)
            if short:
                dropped[f"in segments shorter than {config.min_frames} frames"] += short

            if not long_enough:
                drops = ", ".join(f"{n} {why}" for why, n in sorted(dropped.items()) if n) or "none"
                hint = ""
                if clock == "header" and dropped.get("outside odometry"):
                    hint = "; are the camera and odometry stamps on one clock?"
                raise InputError(f"{bag_path}: no episode: 0 of {n_images} frames of {tmap.image} kept "
                                 f"(dropped: {drops}){hint}")
            result = BagResult(bag=str(bag_path), stem=stem, status="done", robot=tmap.robot,
                               frames_in_bag=n_images, dropped=dict(dropped), scan_topic=scan_topic,
                               size_bytes=info.size_bytes, odom_invalid=int(bad_odo.sum()),
                               undecodable=int(undecodable), clock=clock, clock_note=clock_note)
            base_meta = {
                "source": str(bag_path.resolve()), "source_name": bag_path.name,
                "ros_version": info.ros_version, "robot": tmap.robot, "camera": tmap.camera,
                "topics": {**tmap.to_dict(), "scan_used": scan_topic,
                           "scan_type": info.topics[scan_topic][0] if scan_topic else None,
                           "joy_used": joy_topic},
                "rate_hz": config.rate_hz, "extract": asdict(config),
                "bag_counts": {"frames_in_bag": n_images, "dropped": dict(dropped),
                               "undecodable": int(undecodable)},
                "clock": {"used": clock, "why": clock_note},
            }
            # Roll back partial output of an earlier, interrupted run of this bag, then write.
            for old in _existing_segments(out, stem):
                shutil.rmtree(old)
            rec = _record_path(out, stem)
            if rec.exists():
                rec.unlink()
            written: list[Path] = []
            try:
                for si, idx in enumerate(long_enough):
                    name = f"{stem}_seg{si:02d}"
                    missing = int(np.sum(np.all(np.isnan(scan_arr[idx]), axis=1))) if scan_arr is not None else 0
                    scan_missing += missing
                    meta = dict(base_meta, segment=si, episode=name, counts={
                        "frames": int(idx.size), "scan_missing": missing,
                        "start_stamp": float(frame_t[idx[0]]), "end_stamp": float(frame_t[idx[-1]])})
                    extras = None
                    if joy_arr is not None:
                        extras = {"joy": {"axes": joy_arr[0][idx], "buttons": joy_arr[1][idx]}}
                    written.append(out / name)
                    write_episode(out / name, stamps=frame_t[idx], pose=f_pose[idx], v=f_v[idx],
                                  omega=f_w[idx], jpeg_bytes=spill.view(spill_ids[idx].tolist()),
                                  scan=None if scan_arr is None else scan_arr[idx],
                                  scan_angles=None if scan_arr is None else beams,
                                  meta=meta, extras=extras, overwrite=True)
                result.episodes = [p.name for p in written]
                result.kept = int(sum(s.size for s in long_enough))
                result.scan_missing = scan_missing
                result.seconds = time.perf_counter() - t_start
                _write_record(rec, result)
            except BaseException:
                for p in written:
                    shutil.rmtree(p, ignore_errors=True)
                raise
        finally:
            spill.close()
    return result


def _write_record(path: Path, result: BagResult) -> None:
    atomic_write_text(path, json.dumps(asdict(result), indent=2) + "\n", fsync=True)


# ------------------------------------------------------------------------------ many bags

_QUEUE = None


def _init_worker(queue) -> None:
    global _QUEUE
    _QUEUE = queue


def _worker(bag: str, out: str, config: ExtractConfig, robot: str, topics_file, force: bool) -> BagResult:
    def progress(n: int):
        if n:
            _QUEUE.put(n)

    return _run_one(bag, out, config, robot, topics_file, force, progress)


def _run_one(bag, out, config, robot, topics_file, force, progress) -> BagResult:
    try:
        return extract_bag(bag, out, config, robot=robot, topics_file=topics_file, force=force,
                           progress=progress)
    except InputError as err:
        # The summary line and the CLI's error line put the bag in front: keep it out of the reason.
        reason = str(err)
        for prefix in (f"{bag}: ", f"{Path(bag)}: "):
            reason = reason.removeprefix(prefix)
        return BagResult(bag=str(bag), stem=bagio.bag_stem(bag), status="error", error=reason)


def extract_bags(bags: Sequence[Path], out, config: ExtractConfig = ExtractConfig(), *,
                 robot: str = "auto", topics_file=None, force: bool = False, workers: int | None = None,
                 show_progress: bool = True, print_line: Callable[[str], None] = print) -> list[BagResult]:
    """Extract `bags` into `out`, `workers` bags at a time (default: min(bags, CPUs, 4)).

    Prints one summary line per bag as it finishes (through `print_line`) and shows one
    progress bar over all bags' bytes. Returns the results in the order of `bags`; failed bags
    have status "error" and their one-line message (the others still run). Holds the lock on
    `out` throughout (a second caller gets InputError) and first removes temporaries of killed runs.
    """
    bags = [Path(b) for b in bags]
    out = Path(out)
    stems = Counter(bagio.bag_stem(b) for b in bags)
    dup = [s for s, n in stems.items() if n > 1]
    if dup:
        raise InputError(f"{dup[0]}: two bags share this name; their episodes would collide")
    if topics_file is not None:
        load_topic_map(topics_file)  # fail once, up front, on a bad map
    sizes = {}
    for b in bags:
        try:
            sizes[b] = bagio.bag_size(b)
        except OSError:
            sizes[b] = 0
    out.mkdir(parents=True, exist_ok=True)
    try:
        with locked(out):
            # Under the lock no other extract writes here: temporaries of killed runs can go.
            for d in (out, out / RECORD_DIR):
                remove_stale_temporaries(d)
            return _extract_locked(bags, out, config, sizes, robot=robot, topics_file=topics_file,
                                   force=force, workers=workers, show_progress=show_progress,
                                   print_line=print_line)
    except Busy:
        raise InputError(f"--out: {out} is in use by another `halo-jax extract`; wait for it to "
                         f"finish (or use another --out)") from None


def _extract_locked(bags, out, config, sizes, *, robot, topics_file, force, workers, show_progress,
                    print_line) -> list[BagResult]:
    from rich.console import Console
    from rich.progress import (BarColumn, DownloadColumn, Progress, TextColumn,
                               TimeRemainingColumn, TransferSpeedColumn)

    workers = workers or min(len(bags), os.cpu_count() or 1, 4)
    workers = max(1, min(workers, len(bags)))
    results: dict[Path, BagResult] = {}
    console = Console(stderr=True)
    progress = Progress(TextColumn("[bold]extract[/] {task.description}"), BarColumn(),
                        DownloadColumn(), TransferSpeedColumn(), TimeRemainingColumn(),
                        console=console, disable=not show_progress, transient=False)
    with progress:
        task = progress.add_task(f"0/{len(bags)} bags", total=max(sum(sizes.values()), 1))

        def finished(b: Path, res: BagResult):
            results[b] = res
            progress.update(task, description=f"{len(results)}/{len(bags)} bags")
            print_line(res.summary_line())

        if workers == 1:
            for b in bags:
                res = _run_one(b, out, config, robot, topics_file, force,
                               lambda n: progress.advance(task, n))
                finished(b, res)
        else:
            import multiprocessing as mp
            import queue as queue_mod
            from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                     initargs=(q,)) as pool:
                futs = {pool.submit(_worker, str(b), str(out), config, robot, topics_file, force): b
                        for b in bags}
                pending = set(futs)
                while pending:
                    done, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
                    while True:
                        try:
                            progress.advance(task, q.get_nowait())
                        except queue_mod.Empty:
                            break
                    for f in done:
                        finished(futs[f], f.result())
            progress.update(task, completed=progress.tasks[0].total)
    return [results[b] for b in bags]
