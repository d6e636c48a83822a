"""`halo-jax sim-ros`: the shipped simulator as a ROS 1 node, on the simulator's own clock.

Every physics step (`dt`) the node advances `/clock` and publishes odometry (nav_msgs/Odometry,
frame 'odom' = the world frame, child 'base_link'); the camera (CompressedImage JPEG, or Image
rgb8) and the LaserScan at the preset's rates, all stamped with sim time and on the preset's
topics (SCAND's, so `rosbag record` gives a bag `halo-jax extract` reads). It drives by the
newest `geometry_msgs/Twist` on the command topic (zero when none came within
`cmd_timeout_s`, as robot base controllers do), with the robot's acceleration limits
(`halo_jax.sim.dynamics.step_robot`); pedestrians move as in the closed loop. It sets
`/use_sim_time` true on the master, so nodes started after it run on its clock.

The simulation runs at `real_time_factor` x wall time when the computer keeps up, slower when
it does not (sim time then stretches; every node still sees consistent time). It ends after
`max_time_s` of sim time, at shutdown, or (`stop_on_done`) when the robot reaches the goal or
collides, and can write a JSON record of the run (`result`): poses, commands, outcome.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time

import numpy as np

from halo_jax.robot.rosenv import import_ros

__all__ = ["SimNodeConfig", "SimPhysics", "run_sim"]


@dataclasses.dataclass(frozen=True)
class SimNodeConfig:
    """sim-ros settings.

    Attributes:
      dt: physics step and /clock period (s; default 0.05: ours, 20 Hz odometry).
      image_height: height of the published camera frames (px; default 256: ours, the short side
        of DINOv2's eval transform, so the drive node's resize is a no-op; the width keeps the
        preset camera's aspect ratio).
      real_time_factor: sim seconds per wall second at most (default 1.0).
      cmd_timeout_s: the robot stops when no command came within this (s of sim time; default
        0.5: ours).
      goal_radius_m: arrival radius (m; default 0.5: `SimConfig.goal_radius_m`).
      max_time_s: sim time after which the node ends (s; default 0 = never).
      stop_on_done: end 1 s after the goal is reached or the robot collides (default False).
      camera_drop_after_s: stop publishing the camera after this much sim time (s; default 0 =
        never): a sensor failure for testing the drive node's stale-camera stop.
      wait_for_driver: hold the clock at 0 (sensors still published) until a node publishes on
        the command topic, so a driver that takes a while to compile starts at t = 0 (default
        False).
      seed: sensor-noise seed.
    """

    dt: float = 0.05
    image_height: int = 256
    real_time_factor: float = 1.0
    cmd_timeout_s: float = 0.5
    goal_radius_m: float = 0.5
    max_time_s: float = 0.0
    stop_on_done: bool = False
    camera_drop_after_s: float = 0.0
    wait_for_driver: bool = False
    seed: int = 0


def sim_camera(preset, image_height: int):
    """The preset camera scaled to `image_height` rows (width truncated, as `center_cropped` does)."""
    cam = preset.camera
    return cam.resized(int(image_height * cam.width / cam.height), int(image_height))


class SimPhysics:
    """The jitted pieces: one physics step, the camera and the LiDAR (no ROS)."""

    def __init__(self, world, preset, config: SimNodeConfig):
        import jax
        import jax.numpy as jnp

        from halo_jax.sim.dynamics import in_collision, initial_robot_state, step_pedestrians, step_robot
        from halo_jax.sim.lidar import LidarConfig, lidar_scan
        from halo_jax.sim.render import RenderConfig, render

        robot, dt = preset.robot, float(config.dt)
        self.camera = sim_camera(preset, config.image_height)
        self.lidar = LidarConfig()
        camera, lidar = self.camera, self.lidar

        @jax.jit
        def step(world, state, command):
            world = step_pedestrians(world, state.pose, robot, dt)
            state = step_robot(state, command, robot, dt)
            return world, state, in_collision(state.pose, world, robot)

        self.step = step
        self.render = jax.jit(lambda world, pose, key: render(world, pose, camera, key, RenderConfig()))
        self.scan = jax.jit(lambda world, pose, key: lidar_scan(world, pose, lidar, key))
        self.world = world
        self.state = initial_robot_state(world)
        self.key = jax.random.key(config.seed)
        self._jnp = jnp

    def warmup(self):
        import jax

        w, s, _ = self.step(self.world, self.state, self._jnp.zeros(2, self._jnp.float32))
        jax.block_until_ready((w, s, self.render(self.world, self.state.pose, self.key),
                               self.scan(self.world, self.state.pose, self.key)))


def run_sim(world, preset, config: SimNodeConfig = SimNodeConfig(), *, publish_goal: bool = False, raw_image=False,
            result=None, node_name: str = "halo_sim", log=functools.partial(print, flush=True)) -> dict:
    """Run the simulator node until it ends (see the module docstring); returns the run's record."""
    import jax

    from halo_jax.data.episode import encode_jpeg
    from halo_jax.sim.lidar import scan_angles
    from halo_jax.sim.record import EPOCH_S

    phys = SimPhysics(world, preset, config)
    phys.warmup()  # compile before the clock starts
    rospy = import_ros()
    from geometry_msgs.msg import PoseStamped, Twist
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import CompressedImage, Image, LaserScan

    rospy.init_node(node_name, anonymous=False)
    rospy.set_param("/use_sim_time", True)
    topics = preset.topics
    clock_pub = rospy.Publisher("/clock", Clock, queue_size=10)
    odom_pub = rospy.Publisher(topics.odom, Odometry, queue_size=10)
    cam_pub = rospy.Publisher(topics.image, Image if raw_image else CompressedImage, queue_size=2)
    scan_pub = rospy.Publisher(topics.scan, LaserScan, queue_size=2) if topics.scan else None
    latest = {"cmd": (0.0, 0.0), "t": -math.inf}
    sim_t = {"now": EPOCH_S}

    def on_cmd(msg):
        latest["cmd"], latest["t"] = (float(msg.linear.x), float(msg.angular.z)), sim_t["now"]

    cmd_sub = rospy.Subscriber(preset.cmd_vel_topic, Twist, on_cmd, queue_size=1)
    goal = np.asarray(world.goal, np.float64)
    if publish_goal:
        goal_pub = rospy.Publisher(preset.goal_topic, PoseStamped, queue_size=1, latch=True)

    angles = scan_angles(phys.lidar)
    every = {name: max(1, int(round(1.0 / (hz * config.dt)))) for name, hz in
             (("odom", preset.odom_hz), ("camera", preset.camera_hz), ("scan", preset.scan_hz))}
    poses, commands, times = [], [], []
    outcome = {"reached": False, "collided": False, "time_s": None}
    done_at = None
    wall0, k, seq = time.perf_counter(), 0, 0
    wall_render = []
    waiting = config.wait_for_driver
    log(f"halo-jax sim-ros: {world_name(world)} on {topics.image}, {topics.odom}, {topics.scan}; "
        f"dt {config.dt} s, camera {phys.camera.width}x{phys.camera.height}"
        f"{'; waiting for a driver on ' + preset.cmd_vel_topic if waiting else ''}")
    while not rospy.is_shutdown():
        if waiting and cmd_sub.get_num_connections() > 0:
            waiting = False
            log("halo-jax sim-ros: a driver is connected; the clock runs")
            wall0 = time.perf_counter() - k * config.dt / config.real_time_factor
        t = k * config.dt
        sim_t["now"] = EPOCH_S + t
        stamp = rospy.Time.from_sec(EPOCH_S + t)
        clock_pub.publish(Clock(clock=stamp))
        if publish_goal and k == 0:  # latched: a drive node started later still gets it
            g = PoseStamped()
            g.header.stamp, g.header.frame_id = stamp, "odom"
            g.pose.position.x, g.pose.position.y, g.pose.orientation.w = float(goal[0]), float(goal[1]), 1.0
            goal_pub.publish(g)
        pose = np.asarray(phys.state.pose, np.float64)
        vel = np.asarray(phys.state.vel, np.float64)
        phys.key, k_img, k_scan = jax.random.split(phys.key, 3)
        if k % every["odom"] == 0:
            odom_pub.publish(_odometry(stamp, pose, vel, topics.twist_frame, seq))
        if k % every["camera"] == 0 and not (0 < config.camera_drop_after_s <= t):
            w0 = time.perf_counter()
            frame = np.asarray(phys.render(phys.world, phys.state.pose, k_img))
            wall_render.append(time.perf_counter() - w0)
            cam_pub.publish(_raw_image(stamp, frame, seq) if raw_image else _compressed(stamp, encode_jpeg(frame), seq))
        if scan_pub is not None and k % every["scan"] == 0:
            ranges = np.asarray(phys.scan(phys.world, phys.state.pose, k_scan))
            scan_pub.publish(_laser(stamp, ranges, angles, phys.lidar, seq))
        seq += 1
        if waiting:  # the same instant again, until a driver is there
            time.sleep(0.2)
            continue
        fresh = sim_t["now"] - latest["t"] <= config.cmd_timeout_s
        cmd = latest["cmd"] if fresh and done_at is None else (0.0, 0.0)
        poses.append(pose.tolist())
        commands.append(list(cmd))
        times.append(t)
        if done_at is None:
            phys.world, phys.state, collided = phys.step(phys.world, phys.state, np.asarray(cmd, np.float32))
            p = np.asarray(phys.state.pose, np.float64)
            reached = math.hypot(p[0] - goal[0], p[1] - goal[1]) <= config.goal_radius_m
            if bool(collided) or reached:
                outcome.update(reached=bool(reached and not collided), collided=bool(collided), time_s=t + config.dt)
                done_at = t
                log(f"halo-jax sim-ros: {'goal reached' if outcome['reached'] else 'collision'} at t = {t + config.dt:.2f} s")
        k += 1
        if config.max_time_s > 0 and t >= config.max_time_s:
            break
        if config.stop_on_done and done_at is not None and t - done_at >= 1.0:
            break
        # Real-time pacing: never ahead of wall time x factor (behind is fine: sim time stretches).
        ahead = wall0 + k * config.dt / config.real_time_factor - time.perf_counter()
        if ahead > 0:
            time.sleep(ahead)
    poses.append(np.asarray(phys.state.pose, np.float64).tolist())
    record = {"poses": poses, "commands": commands, "times": times, "dt": config.dt, "goal": goal.tolist(),
              "start": np.asarray(world.start, np.float64).tolist(), **outcome,
              "sim_time_s": k * config.dt, "wall_time_s": time.perf_counter() - wall0,
              "render_ms_p50": 1e3 * float(np.median(wall_render)) if wall_render else None}
    if result is not None:
        from halo_jax.io import atomic_write_text

        atomic_write_text(result, json.dumps(record))
    log("halo-jax sim-ros: " + json.dumps({k_: record[k_] for k_ in ("reached", "collided", "time_s", "sim_time_s",
                                                                      "wall_time_s", "render_ms_p50")}))
    return record


def world_name(world) -> str:
    from halo_jax.sim.world import FAMILIES

    return f"world '{FAMILIES[int(np.asarray(world.family))]}'"


@functools.lru_cache(maxsize=1)
def _msgs():
    from geometry_msgs.msg import Quaternion
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CompressedImage, Image, LaserScan

    return Odometry, CompressedImage, Image, LaserScan, Quaternion


def _odometry(stamp, pose, vel, twist_frame: str, seq: int):
    Odometry = _msgs()[0]
    m = Odometry()
    m.header.seq, m.header.stamp, m.header.frame_id, m.child_frame_id = seq, stamp, "odom", "base_link"
    m.pose.pose.position.x, m.pose.pose.position.y = float(pose[0]), float(pose[1])
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(pose[2] / 2), math.cos(pose[2] / 2)
    v, w = float(vel[0]), float(vel[1])
    if twist_frame == "world":
        m.twist.twist.linear.x, m.twist.twist.linear.y = v * math.cos(pose[2]), v * math.sin(pose[2])
    else:
        m.twist.twist.linear.x = v
    m.twist.twist.angular.z = w
    return m


def _compressed(stamp, jpeg: bytes, seq: int):
    m = _msgs()[1]()
    m.header.seq, m.header.stamp, m.header.frame_id, m.format, m.data = seq, stamp, "camera", "jpeg", jpeg
    return m


def _raw_image(stamp, frame: np.ndarray, seq: int):
    m = _msgs()[2]()
    m.header.seq, m.header.stamp, m.header.frame_id = seq, stamp, "camera"
    m.height, m.width, m.encoding, m.is_bigendian, m.step = frame.shape[0], frame.shape[1], "rgb8", 0, 3 * frame.shape[1]
    m.data = np.ascontiguousarray(frame).tobytes()
    return m


def _laser(stamp, ranges, angles, lidar, seq: int):
    m = _msgs()[3]()
    m.header.seq, m.header.stamp, m.header.frame_id = seq, stamp, "velodyne"
    inc = float(angles[1] - angles[0])
    m.angle_min, m.angle_max, m.angle_increment = float(angles[0]), float(angles[-1]), inc
    m.scan_time, m.range_min, m.range_max = 0.1, float(lidar.range_min_m), float(lidar.range_max_m)
    m.ranges = np.asarray(ranges, np.float32).tolist()
    return m
