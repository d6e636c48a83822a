"""`halo-jax drive` on ROS 1: the rospy wiring around `DriveCore` (see halo_jax.robot.core).

Subscribes to the preset's camera (CompressedImage or Image), odometry, the LaserScan when the
planner reads it, and `geometry_msgs/PoseStamped` goals (RViz's `/move_base_simple/goal`; in the
odometry frame); publishes `geometry_msgs/Twist` on the command topic at the control rate, and
per tick on `~latency` (std_msgs/Float32MultiArray: decode, encode, act, total in ms) and
`~status` (std_msgs/String: 'drive' or why the command is zero). Time is the node's ROS clock,
so under `use_sim_time` everything (rate, staleness) runs on the simulator's `/clock`.
On shutdown a zero command is sent and one summary line printed.
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

from halo_jax.robot.core import DriveCore, NodeConfig
from halo_jax.robot.rosenv import import_ros

__all__ = ["run_drive", "Recorder"]


class Recorder:
    """What the node saw and sent, written at exit as a ROS 1 bag by `halo_jax.data.bagwrite.write_bag`
    (SCAND's topics of the preset, plus the commands as Twist). Held in memory until then."""

    def __init__(self, path, preset):
        self.path, self.preset = path, preset
        self.images: list[tuple[float, object]] = []
        self.odom: list[tuple[float, float, float, float, float, float]] = []
        self.scans: list[tuple[float, np.ndarray]] = []
        self.cmds: list[tuple[float, float, float]] = []

    def write(self):
        from halo_jax.data.bags import beam_angles
        from halo_jax.data.bagwrite import write_bag
        from halo_jax.data.episode import encode_jpeg

        if not self.images or not self.odom:
            return None
        jpegs = [p if isinstance(p, (bytes, bytearray)) else encode_jpeg(np.asarray(p)) for _, p in self.images]
        odom = np.asarray(self.odom, np.float64)
        kw = {}
        if self.scans and self.preset.topics.scan is not None:
            ranges = np.stack([r for _, r in self.scans]).astype(np.float32)
            kw = dict(scan_stamps=[t for t, _ in self.scans], scan_ranges=np.where(np.isnan(ranges), np.inf, ranges),
                      scan_angles=beam_angles(ranges.shape[1]))
        if self.cmds:
            cmds = np.asarray(self.cmds, np.float64)
            kw.update(cmd_stamps=cmds[:, 0], cmd_twists=cmds[:, 1:], cmd_topic=self.preset.cmd_vel_topic)
        return write_bag(self.path, robot=self.preset.topics, ros_version=1, image_stamps=[t for t, _ in self.images],
                         jpeg_frames=jpegs, odom_stamps=odom[:, 0], poses=odom[:, 1:4], body_twists=odom[:, 4:6], **kw)


def _stamp(rospy, header) -> float:
    s = header.stamp.to_sec()
    return s if s > 0 else rospy.get_time()


def run_drive(controller, preset, config: NodeConfig = NodeConfig(), *, dry_run: bool = False, record=None,
              node_name: str = "halo_drive", log=print) -> dict:
    """Run the node until ROS shuts it down (Ctrl-C, `rosnode kill`, roscore gone). Returns the summary."""
    rospy = import_ros()
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CompressedImage, Image, LaserScan
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension, MultiArrayLayout, String

    from halo_jax.data.bags import laser_to_beams, yaw_from_quaternion
    from halo_jax.robot.controller import image_from_raw

    core = DriveCore(controller, config)
    rec = Recorder(record, preset) if record is not None else None
    odom_frame = {"id": ""}

    rospy.init_node(node_name, anonymous=False)

    def on_image(msg):
        t = _stamp(rospy, msg.header)
        if preset.image_type == "CompressedImage":
            payload = bytes(msg.data)
        else:
            try:
                payload = image_from_raw(bytes(msg.data), msg.height, msg.width, msg.encoding, msg.step)
            except ValueError as err:
                rospy.logwarn_throttle(5.0, f"camera: {err}")
                return
        core.on_image(t, payload)
        if rec is not None:
            rec.images.append((t, payload))

    def on_odom(msg):
        t = _stamp(rospy, msg.header)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw = yaw_from_quaternion(q.x, q.y, q.z, q.w)
        lin = msg.twist.twist.linear
        v = math.cos(yaw) * lin.x + math.sin(yaw) * lin.y if preset.topics.twist_frame == "world" else lin.x
        odom_frame["id"] = msg.header.frame_id
        core.on_odom(t, p.x, p.y, yaw, v, msg.twist.twist.angular.z)
        if rec is not None:
            rec.odom.append((t, p.x, p.y, yaw, v, msg.twist.twist.angular.z))

    def on_scan(msg):
        t = _stamp(rospy, msg.header)
        ranges = laser_to_beams(msg.ranges, msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max,
                                controller.beams)
        core.on_scan(t, ranges)
        if rec is not None:
            rec.scans.append((t, ranges))

    def on_goal(msg):
        frame = msg.header.frame_id.lstrip("/")
        if frame and odom_frame["id"] and frame != odom_frame["id"].lstrip("/"):
            rospy.logwarn(f"goal in frame {frame!r} ignored: goals must be in the odometry frame {odom_frame['id']!r}")
            return
        core.set_goal(msg.pose.position.x, msg.pose.position.y)
        rospy.loginfo(f"goal set: ({msg.pose.position.x:.2f}, {msg.pose.position.y:.2f}) m")

    image_cls = CompressedImage if preset.image_type == "CompressedImage" else Image
    rospy.Subscriber(preset.topics.image, image_cls, on_image, queue_size=1, buff_size=2 ** 24)
    rospy.Subscriber(preset.topics.odom, Odometry, on_odom, queue_size=5)
    if controller.needs_scan:
        rospy.Subscriber(preset.topics.scan, LaserScan, on_scan, queue_size=1, buff_size=2 ** 22)
    rospy.Subscriber(preset.goal_topic, PoseStamped, on_goal, queue_size=1)
    cmd_pub = None if dry_run else rospy.Publisher(preset.cmd_vel_topic, Twist, queue_size=1)
    lat_pub = rospy.Publisher("~latency", Float32MultiArray, queue_size=5)
    status_pub = rospy.Publisher("~status", String, queue_size=5)
    layout_dim = [MultiArrayDimension(label="decode_ms,encode_ms,act_ms,total_ms", size=4, stride=4)]

    def send(v: float, w: float) -> None:
        if cmd_pub is not None:
            msg = Twist()
            msg.linear.x, msg.angular.z = v, w
            cmd_pub.publish(msg)

    def stop_on_shutdown():
        send(0.0, 0.0)
        time.sleep(0.1)  # let the last zero command leave before the connection closes

    rospy.on_shutdown(stop_on_shutdown)
    rospy.loginfo(f"driving with {controller.describe} at {config.control_hz} Hz"
                  f"{' (dry run: commands logged, not published)' if dry_run else ''}")
    rate = rospy.Rate(config.control_hz)
    last_reason = None
    while not rospy.is_shutdown():
        now = rospy.get_time()
        if now > 0:  # under use_sim_time, 0 until the first /clock
            tick = core.tick(now)
            v, w = tick.command
            send(v, w)
            if rec is not None and not dry_run:
                rec.cmds.append((now, v, w))
            ms = [1e3 * tick.times.get(k, 0.0) for k in ("decode_s", "encode_s", "act_s", "total_s")]
            lat_pub.publish(Float32MultiArray(layout=MultiArrayLayout(dim=layout_dim, data_offset=0), data=ms))
            status_pub.publish(String(data=tick.reason))
            text = (f"{tick.reason}: v {v:+.3f} m/s, omega {w:+.3f} rad/s; decode {ms[0]:.1f} ms, "
                    f"encode {ms[1]:.1f} ms, act {ms[2]:.1f} ms, total {ms[3]:.1f} ms")
            if tick.reason != last_reason:
                rospy.loginfo(text)
            else:  # every tick at debug level, one line in 5 s at info
                rospy.logdebug(text)
                rospy.loginfo_throttle(5.0, text)
            last_reason = tick.reason
        try:
            rate.sleep()
        except rospy.ROSTimeMovedBackwardsException:  # e.g. the simulator restarted: keep going
            rate = rospy.Rate(config.control_hz)
        except rospy.ROSInterruptException:
            break
    summary = core.stats.summary()
    summary["dry_run"] = bool(dry_run)
    if rec is not None:
        written = rec.write()
        summary["record"] = str(written) if written is not None else None
    log("halo-jax drive: " + json.dumps(summary, separators=(",", ":")))
    sys.stdout.flush()
    return summary
