"""Write small SCAND-like bags (Jackal and Spot, ROS 1 and ROS 2) with a known trajectory.

    .venv/bin/python data_tools/make_scand_like_bags.py OUT_DIR [--seconds 6] [--clouds]

Writes OUT_DIR/scand_like_Jackal.bag, OUT_DIR/scand_like_Spot.bag (ROS 1) and the ROS 2 bag
directories OUT_DIR/scand_like_Jackal_ros2, OUT_DIR/scand_like_Spot_ros2, with SCAND's exact
topics and message types (see halo_jax/data/topics.py). The drive is
`halo_jax.data.bagwrite.scand_like_drive`: v(t) = 0.8 + 0.3 sin(0.7 t) m/s,
omega(t) = 0.4 sin(0.9 t) + 0.1 rad/s, a 1 s camera gap (two segments) and a scan dropout.
"""

from __future__ import annotations

import sys
from pathlib import Path

from halo_jax.data.bagwrite import write_scand_like_bag
from halo_jax.errors import InputError, OneLineParser


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="output folder (created)")
    p.add_argument("--seconds", type=float, default=6.0, help="drive length, s (default 6)")
    p.add_argument("--clouds", action="store_true", help="also write /velodyne_points (PointCloud2)")
    p.add_argument("--width", type=int, default=64, help="frame width, px (default 64)")
    p.add_argument("--height", type=int, default=48, help="frame height, px (default 48)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        for robot in ("Jackal", "Spot"):
            for ros, name in ((1, f"scand_like_{robot}.bag"), (2, f"scand_like_{robot}_ros2")):
                path = write_scand_like_bag(args.out / name, robot=robot.lower(), ros_version=ros,
                                            seconds=args.seconds, clouds=args.clouds,
                                            image_size=(args.width, args.height))
                print(path)
    except InputError as err:
        print(f"make_scand_like_bags: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
