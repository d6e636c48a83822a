"""Camera model, ground homography, unicycle rollouts and trajectory masks.

Conventions (ours): robot frame x forward, y left, z up, theta counter-clockwise;
actions are (v m/s, omega rad/s) with omega > 0 turning left. Camera frame is OpenCV's:
x right, y down, z along the optical axis. Nothing here imports the rest of the package.
Public functions check their inputs' ranks and dtypes with chex (at trace time: free under jit);
a float input of any width is computed in float32, an integer where a float is documented is
refused rather than cast.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "CameraConfig",
    "encoder_resize",
    "ground_homography",
    "rollout_unicycle",
    "rollout_from_pose",
    "project_ground",
    "project_trajectories",
    "trajectory_mask",
    "trajectory_masks",
    "cell_ground_points",
]

# Below this |omega| (rad/s) the arc is treated as a straight segment; the arc formulas
# are only used away from it so no division by a tiny omega ever happens.
_STRAIGHT_OMEGA = 1e-4


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera on the robot.

    Attributes:
      fx, fy: focal lengths in pixels.
      cx, cy: principal point in pixels.
      width, height: image size in pixels.
      height_m: height of the optical centre above the ground (m).
      pitch_rad: downward tilt of the optical axis (rad, positive = looking down).
      x_m: forward offset of the optical centre from the robot origin (m, default 0.0: ours).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    height_m: float
    pitch_rad: float
    x_m: float = 0.0

    @classmethod
    def scand_jackal(cls) -> "CameraConfig":
        """SCAND Jackal: 1280x720, fx 640, fy 637, 0.40 m high, pitched 12.5 deg down (ours: the
        paper gives no calibration)."""
        return cls(640.0, 637.0, 640.0, 360.0, 1280, 720, 0.40, math.radians(12.5))

    @classmethod
    def scand_spot(cls) -> "CameraConfig":
        """SCAND Spot: same intrinsics as the Jackal, 0.76 m high, level (ours, as for the Jackal)."""
        return cls(640.0, 637.0, 640.0, 360.0, 1280, 720, 0.76, 0.0)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float, *, height_m: float,
                 pitch_rad: float, x_m: float = 0.0) -> "CameraConfig":
        """A pinhole camera from its field of view at a stream size, principal point at the centre:
        fx = (width / 2) / tan(hfov / 2), fy = (height / 2) / tan(vfov / 2)."""
        fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(fx, fy, 0.5 * width, 0.5 * height, int(width), int(height), height_m, pitch_rad, x_m)

    @classmethod
    def d435i(cls) -> "CameraConfig":
        """Intel RealSense D435i colour stream at 1280x720 (the paper's Husky camera).

        Intrinsics: Intel's D400-series datasheet gives the colour sensor's field of view as
        69.4 x 42.5 deg (H x V) for its 16:9 streams (the product page rounds it to 69 x 42); at
        the 1280x720 stream that is fx 924.3, fy 925.7 px, principal point at the centre (ours:
        the paper gives neither the stream size nor a calibration; 1280x720 is SCAND's size, so
        the encoder's resize is the same as in training). Mounting: 0.60 m high, pitched 10 deg
        down, 0.30 m ahead of the base's centre: all ours (the paper gives no mount; a bracket on
        the Husky's 0.39 m high top plate near its front)."""
        return cls.from_fov(1280, 720, 69.4, 42.5, height_m=0.60, pitch_rad=math.radians(10.0), x_m=0.30)

    @classmethod
    def preset(cls, name: str) -> "CameraConfig":
        """Camera preset by name: 'jackal', 'spot' or 'd435i'.

        'scand_jackal' / 'scand_spot' name the same presets: episodes extracted before the names
        were unified record those in meta.json, and they keep loading."""
        presets = {"jackal": cls.scand_jackal, "spot": cls.scand_spot, "d435i": cls.d435i}
        key = {"scand_jackal": "jackal", "scand_spot": "spot"}.get(name, name) if isinstance(name, str) else None
        if key not in presets:
            raise ValueError(f"unknown camera preset {name!r}; expected one of {sorted(presets)}")
        return presets[key]()

    def resized(self, width: int, height: int) -> "CameraConfig":
        """The same camera with its image scaled to (width, height) (intrinsics scale with it)."""
        sx, sy = width / self.width, height / self.height
        return dataclasses.replace(
            self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
            width=int(width), height=int(height))

    def center_cropped(self, size: int, resize: int | None = None) -> "CameraConfig":
        """The camera of the image after resizing its short side to `resize` (default `size`) and
        cropping the centre `size` x `size`, with torchvision's rounding (long side truncated,
        crop offsets rounded), i.e. the geometry of DINOv2's eval transform for resize=256, size=224."""
        resize = size if resize is None else int(resize)
        if self.height <= self.width:
            h, w = resize, int(resize * self.width / self.height)
        else:
            h, w = int(resize * self.height / self.width), resize
        scaled = self.resized(w, h)
        top, left = int(round((h - size) / 2.0)), int(round((w - size) / 2.0))
        return dataclasses.replace(scaled, cx=scaled.cx - left, cy=scaled.cy - top, width=size, height=size)

    def encoder_view(self, size: int = 224, resize: int | None = None) -> "CameraConfig":
        """The camera of the encoder's input: DINOv2's eval transform (resize 256, centre crop 224)
        applied to this camera's image. Features, masks and simulator renders all use this view.
        `resize` defaults to `encoder_resize(size)`, the same ratio for a smaller crop."""
        return self.center_cropped(size, encoder_resize(size) if resize is None else resize)


def encoder_resize(size: int) -> int:
    """The short side before DINOv2's centre crop of `size` px: 256 for 224, the same ratio otherwise
    (128 for 112, 64 for 56)."""
    return int(round(size * 256 / 224))


def _ground_to_camera(camera: CameraConfig) -> np.ndarray:
    """(3,3) map from the ground point (x, y, 1) to camera coordinates (Xc, Yc, Zc)."""
    s, c = math.sin(camera.pitch_rad), math.cos(camera.pitch_rad)
    h, x0 = camera.height_m, camera.x_m
    # Camera axes in the robot frame: right = -y, down = (-sin p, 0, -cos p), forward = (cos p, 0, -sin p);
    # the ground point relative to the optical centre is (x - x0, y, -h).
    return np.array(
        [[0.0, -1.0, 0.0],
         [-s, 0.0, s * x0 + h * c],
         [c, 0.0, -c * x0 + h * s]],
        dtype=np.float64,
    )


def _intrinsics(camera: CameraConfig) -> np.ndarray:
    return np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])


def ground_homography(camera: CameraConfig) -> jnp.ndarray:
    """Homography from the ground plane to the image.

    Args:
      camera: the camera.
    Returns:
      (3,3) float32 H with (u, v, 1) ~ H @ (x, y, 1) for a ground point (x forward, y left, m)
      in the robot frame and its pixel (u right, v down). Points behind the camera also map
      (with a negative last coordinate); callers test the sign.
    """
    return jnp.asarray(_intrinsics(camera) @ _ground_to_camera(camera), dtype=jnp.float32)


def rollout_unicycle(action: jnp.ndarray, horizon_s: float = 3.0, dt: float = 0.1) -> jnp.ndarray:
    """Poses of a unicycle holding `action` from the origin.

    Exact arcs: x = v sin(wt)/w, y = v (1 - cos wt)/w, theta = wt, written with sinc so that
    they are exact and smooth as omega -> 0 (gradients included).

    Args:
      action: (2,) float (v m/s, omega rad/s).
      horizon_s: duration (s, static).
      dt: step (s, static).
    Returns:
      (T+1, 3) float32 poses (x, y, theta) at t = 0, dt, ..., T*dt with T = round(horizon_s/dt).
    """
    action = jnp.asarray(action)
    chex.assert_shape(action, (2,))
    chex.assert_type(action, float)
    steps = int(round(horizon_s / dt))
    t = jnp.arange(steps + 1, dtype=jnp.float32) * dt
    action = action.astype(jnp.float32)
    v, w = action[0], action[1]
    theta = w * t
    # sin(wt)/w = t sinc(wt/pi); (1 - cos wt)/w = t sin(wt/2) sinc(wt/(2 pi)).
    x = v * t * jnp.sinc(theta / jnp.pi)
    y = v * t * jnp.sin(theta / 2) * jnp.sinc(theta / (2 * jnp.pi))
    return jnp.stack([x, y, theta], axis=-1)


def rollout_from_pose(pose, action, horizon_s: float, dt: float) -> jnp.ndarray:
    """Poses (T, 3) at t = dt, 2 dt, ..., T dt (T = round(horizon_s / dt)) holding `action` (2,)
    float from the world pose (3,) float (x, y, theta): `rollout_unicycle` without its t = 0 row, moved to `pose`."""
    pose = jnp.asarray(pose)
    chex.assert_shape(pose, (3,))
    chex.assert_type(pose, float)
    local = rollout_unicycle(action, horizon_s, dt)[1:]
    pose = pose.astype(jnp.float32)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    fwd, side = local[:, 0], local[:, 1]
    return jnp.stack([pose[0] + c * fwd - s * side, pose[1] + s * fwd + c * side, pose[2] + local[:, 2]], -1)


def project_ground(points, camera: CameraConfig):
    """Pixels of ground points seen by `camera` (the one ground-to-pixel projection of the package).

    Args:
      points: (..., 2) float32 ground (x forward, y left, m) in the robot frame.
      camera: the camera (static).
    Returns:
      uv: (..., 2) float32 pixels (u right, v down); meaningless where depth <= 0.
      depth: (..., ) float32 camera depth Zc (m) along the optical axis; <= 0 behind the camera.
        Callers choose their own threshold (drawing drops points closer than a few cm).
    """
    points = jnp.asarray(points)
    chex.assert_axis_dimension(points, -1, 2)
    chex.assert_type(points, float)
    points = points.astype(jnp.float32)
    ground = jnp.concatenate([points, jnp.ones_like(points[..., :1])], axis=-1)
    # The third row of K @ [R|t] is the camera-frame depth, since K's third row is (0, 0, 1).
    uvw = ground @ ground_homography(camera).T
    depth = uvw[..., 2]
    safe = jnp.where(jnp.abs(depth) > 1e-9, depth, 1.0)
    return uvw[..., :2] / safe[..., None], depth


def project_trajectories(actions, camera: CameraConfig, *, horizon_s: float = 3.0, dt: float = 0.1):
    """Pixels of the arcs swept by holding each of `actions` from the robot's origin.

    Args:
      actions: (A, 2) float32 (v m/s, omega rad/s).
      camera: the camera (static).
      horizon_s, dt: the rollout (s, static; default 3.0 s: the paper's 3-second trajectories,
        0.1 s: ours).
    Returns:
      uv: (A, T+1, 2) float32 pixels; depth: (A, T+1) float32 camera depth (m), as `project_ground`.
    """
    actions = jnp.asarray(actions)
    chex.assert_rank(actions, 2)
    chex.assert_axis_dimension(actions, -1, 2)
    chex.assert_type(actions, float)
    poses = jax.vmap(lambda a: rollout_unicycle(a, horizon_s, dt))(actions)
    return project_ground(poses[..., :2], camera)


@functools.lru_cache(maxsize=64)
def _cell_ground_points_np(camera: CameraConfig, mask_hw: tuple[int, int]):
    mh, mw = mask_hw
    u = (np.arange(mw) + 0.5) * camera.width / mw
    v = (np.arange(mh) + 0.5) * camera.height / mh
    uu, vv = np.meshgrid(u, v)  # (h, w)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    h_inv = np.linalg.inv(_intrinsics(camera) @ _ground_to_camera(camera))
    g = pix @ h_inv.T
    denom = g[..., 2]
    safe = np.where(np.abs(denom) > 1e-12, denom, 1.0)
    xy = g[..., :2] / safe[..., None]
    cam = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1) @ _ground_to_camera(camera).T
    valid = (np.abs(denom) > 1e-12) & (cam[..., 2] > 1e-6)
    xy = np.where(valid[..., None], xy, 0.0).astype(np.float32)
    xy.flags.writeable = False
    valid.flags.writeable = False
    return xy, valid


def cell_ground_points(camera: CameraConfig, mask_hw: tuple[int, int] = (32, 32)):
    """Ground point seen at the centre of each mask cell.

    The mask grid covers the whole image: cell (i, j) spans rows [i*H/h, (i+1)*H/h) and
    columns [j*W/w, (j+1)*W/w).

    Returns:
      points: (h, w, 2) float32 ground (x, y) in metres (0 where invalid);
      valid: (h, w) bool, False for cells whose centre ray does not hit the ground in
      front of the camera (at or above the horizon).
    """
    xy, valid = _cell_ground_points_np(camera, tuple(mask_hw))
    return jnp.asarray(xy), jnp.asarray(valid)


def _corridor_membership(points, valid, action, horizon_s, robot_width_m):
    """1.0 where a ground point lies in the corridor swept by holding `action` for `horizon_s`.

    The corridor is the region swept by the robot's width-`robot_width_m` axle segment, i.e.
    for an arc of radius R the annulus sector R +- w/2 over the swept angle, and for a
    straight line the rectangle 0 <= x <= vT, |y| <= w/2. Written without atan2, hypot or
    square roots (sector tests by cross products, radii compared in squares relative to R^2),
    because this runs for every cell of every candidate of every frame.
    """
    v, w = action[0], action[1]
    px, py = points[..., 0], points[..., 1]
    # Reversing v is a point reflection of the whole path: map the point instead.
    flip = jnp.where(v < 0, -1.0, 1.0)
    px = px * flip
    py = py * flip
    v = jnp.abs(v)
    # A right turn is the mirror image of a left turn.
    py = py * jnp.where(w < 0, -1.0, 1.0)
    w = jnp.abs(w)
    half = 0.5 * robot_width_m
    length = v * horizon_s

    straight = w < _STRAIGHT_OMEGA
    in_straight = (px >= 0.0) & (px <= length) & (jnp.abs(py) <= half)

    w_safe = jnp.where(straight, 1.0, w)
    radius = v / w_safe
    # Turning centre c = (0, R); with q = p - c, |q|^2 - R^2 = px^2 + py^2 - 2 R py.
    rel = px * px + py * py - 2.0 * radius * py
    upper = 2.0 * radius * half + half * half
    lower = jnp.where(radius >= half, half * half - 2.0 * radius * half, -jnp.inf)
    in_ring = (rel <= upper) & (rel >= lower)
    # Angle of q counter-clockwise from the start direction (0, -1) must lie in [0, wT]:
    # q is within pi ccw of the start iff qx >= 0; the end direction e = (sin wT, -cos wT) is
    # within pi ccw of q iff cross(q, e) >= 0. Sectors wider than pi are unions of the two.
    swept = w_safe * horizon_s
    qx, qy = px, py - radius
    after_start = qx >= 0.0
    before_end = (-qx * jnp.cos(swept) - qy * jnp.sin(swept)) >= 0.0
    in_sector = jnp.where(swept <= jnp.pi, after_start & before_end, after_start | before_end)
    in_sector = in_sector | (swept >= 2 * jnp.pi)
    in_arc = in_ring & in_sector

    inside = jnp.where(straight, in_straight, in_arc) & valid & (v > 0)
    return inside.astype(jnp.float32)


def _visible_rows(valid) -> int:
    """First mask row from which every cell sees the ground, if the invisible cells are exactly
    the rows above it (a level or downward-pitched camera); otherwise 0."""
    valid = np.asarray(valid)
    rows = valid.all(axis=1)
    first = int(np.argmax(rows)) if rows.any() else valid.shape[0]
    if rows[first:].all() and not valid[:first].any():
        return first
    return 0


def _masks(actions, camera, mask_hw, horizon_s, robot_width_m):
    """(N, 2) -> (N, h, w): computes only the rows below the horizon, pads the rest with 0."""
    points, valid = _cell_ground_points_np(camera, tuple(mask_hw))
    top = _visible_rows(valid)
    points, valid = points[top:], valid[top:]
    masks = jax.vmap(lambda a: _corridor_membership(points, valid, a, horizon_s, robot_width_m))(actions)
    return jnp.pad(masks, ((0, 0), (top, 0), (0, 0)))


def trajectory_mask(action, camera: CameraConfig, *, mask_hw=(32, 32), horizon_s: float = 3.0,
                    robot_width_m: float = 0.6) -> jnp.ndarray:
    """Binary image-space mask of the ground the robot would cover holding `action`.

    Args:
      action: (2,) float (v m/s, omega rad/s).
      camera: the camera (static).
      mask_hw: mask size (static, default 32 x 32 from the paper's appendix).
      horizon_s: how long the action is held (s, default 3.0: the paper's 3-second trajectories).
      robot_width_m: corridor width (m, default 0.6: ours, about a Jackal/Spot body).
    Returns:
      (h, w) float32 in {0, 1}: cell (i, j) is 1 where the ground seen at the cell's centre lies
      in the corridor; cells at or above the horizon are 0.
    """
    action = jnp.asarray(action)
    chex.assert_shape(action, (2,))
    chex.assert_type(action, float)
    action = action.astype(jnp.float32)
    return _masks(action[None], camera, mask_hw, horizon_s, robot_width_m)[0]


def trajectory_masks(actions, camera: CameraConfig, *, mask_hw=(32, 32), horizon_s: float = 3.0,
                     robot_width_m: float = 0.6) -> jnp.ndarray:
    """Vectorised `trajectory_mask`: actions (..., 2) float -> masks (..., h, w) float32."""
    actions = jnp.asarray(actions)
    chex.assert_axis_dimension(actions, -1, 2)
    chex.assert_type(actions, float)
    actions = actions.astype(jnp.float32)
    masks = _masks(actions.reshape(-1, 2), camera, mask_hw, horizon_s, robot_width_m)
    return masks.reshape(actions.shape[:-1] + tuple(mask_hw))
