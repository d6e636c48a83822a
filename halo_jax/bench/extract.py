"""Benchmark workload of bag extraction: `halo-jax bench extract` (bag MB/s, one process)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from halo_jax.bench import median, workload


def _velodyne_cloud(rings: int = 16, per_ring: int = 1800) -> np.ndarray:
    """A VLP-16-sized cloud (28,800 points): rings from -15 to +15 degrees around a room of
    radius 2 + cos(azimuth); points below z = -0.4 m hit the ground instead."""
    az = -np.pi + 2 * np.pi * np.arange(per_ring) / per_ring
    el = np.deg2rad(np.linspace(-15, 15, rings))
    r = 2.0 + np.cos(az)[None, :] + 0 * el[:, None]
    z = r * np.tan(el)[:, None]
    ground = z < -0.4
    scale = np.where(ground, -0.4 / np.where(z == 0, 1, z), 1.0)
    pts = np.stack([r * np.cos(az) * scale, r * np.sin(az) * scale, z * scale], -1)
    return pts.reshape(-1, 3).astype(np.float32)


@workload("extract")
def bench_extract(seconds: float = 8.0, repeats: int = 3) -> dict:
    """Extract a ROS 1 Jackal bag (320x240 JPEG 15 Hz, 50 Hz odometry, VLP-16 PointCloud2 10 Hz) -> bag MB/s."""
    from halo_jax.data.bagwrite import scand_like_drive, write_bag
    from halo_jax.data.bags import bag_size
    from halo_jax.data.extract import extract_bag

    with tempfile.TemporaryDirectory(prefix="halo-bench-extract-") as d:
        drive = scand_like_drive(seconds=seconds, image_size=(320, 240), image_gap=(1e9, 1e9),
                                 clouds=True, beams=720)
        del drive["scan_stamps"], drive["scan_ranges"], drive["scan_angles"]  # scan from the cloud
        cloud = _velodyne_cloud()
        drive["clouds"] = [cloud] * len(drive["cloud_stamps"])
        bag = write_bag(Path(d) / "bench_Jackal.bag", robot="jackal", ros_version=1, **drive)
        size = bag_size(bag)
        times = []
        res = None
        for i in range(repeats + 1):  # first run warms caches (imports, page cache)
            t0 = time.perf_counter()
            res = extract_bag(bag, Path(d) / "out", force=True)
            if i:
                times.append(time.perf_counter() - t0)
        mb = size / 1e6
        return {
            "value": mb / median(times),
            "unit": "MB/s",
            "shapes": {"bag_mb": round(mb, 1), "seconds_of_drive": seconds,
                       "image": [240, 320, 3], "cloud_points": int(cloud.shape[0]),
                       "frames_kept": res.kept},
            "median_s": median(times),
            "frames_in_bag_per_s": res.frames_in_bag / median(times),
        }
