"""One control tick, without ROS: decode the camera frame, resize and crop it, encode it, score / act.

`build_controller(...)` loads a policy bundle (`--bundle`; a VANP bundle too), or a reward bundle
for HALO+DWA (`--reward --dwa`), or nothing for the LiDAR DWA (`--dwa` alone), checks it against the
encoder and the robot's camera, and returns a `Controller` whose stages are the same code as the
in-process closed loop: `halo_jax.benchmark.evaluate.make_policy` builds the policy from
`halo_jax.export.load_policy` / `load_reward` and `halo_jax.planning`. The encoder runs as its
own jitted stage (so its latency is measured apart); the policy is handed the features in place
of the image with an identity encoder, which is what `make_policy` then feeds its networks.
A VANP bundle reads an image history instead of one frame's features: its "encode" stage is the
crop itself and its policy (`halo_jax.vanp.make_vanp_policy`, the closed loop's) keeps the
history in a carry the controller holds between ticks, started afresh whenever driving resumes.

Image path (the feature stage's, `halo_jax.data.features.eval_transform`): JPEG (or PNG)
decoded by OpenCV, short side resized bicubically to the bundle's resize size (256 for a 224
crop), centre crop. The bundle's feature camera must be the robot camera's encoder view, so a
bundle trained for another camera (mounting, intrinsics or aspect ratio) is refused.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

import numpy as np

from halo_jax.errors import InputError
from halo_jax.geometry import encoder_resize

__all__ = ["Controller", "build_controller", "image_from_raw", "feature_camera_check", "crop_resized"]

_RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}


def image_from_raw(data: bytes, height: int, width: int, encoding: str, step: int) -> np.ndarray:
    """A sensor_msgs/Image's bytes -> (H, W, 3) uint8 RGB. ValueError for an encoding we do not read."""
    ch = _RAW_ENCODINGS.get(encoding)
    if ch is None:
        raise ValueError(f"Image encoding {encoding!r} not read; expected one of {', '.join(_RAW_ENCODINGS)}")
    buf = np.frombuffer(data, np.uint8)
    if step < width * ch or buf.size < step * height:
        raise ValueError(f"Image of {width}x{height} {encoding}: {buf.size} bytes, step {step}")
    img = buf[: step * height].reshape(height, step)[:, : width * ch].reshape(height, width, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    if encoding.startswith("bgr"):
        img = img[..., 2::-1]
    return np.ascontiguousarray(img[..., :3])


def crop_resized(image: np.ndarray, size: int) -> np.ndarray:
    """`eval_transform(image)`'s crop (short side -> encoder_resize(size), bicubic; centre `size` crop)
    at about half the cost: PIL resamples only the source box that maps onto the crop. PIL places
    output pixel i of a box at box_0 + (i + 1/2) * scale with the filter window clipped to the
    whole image, so the crop's pixels get the taps of the full resize up to float rounding of the
    box: a few values differ by one level (tests bound it; docs/robot.md gives the figures)."""
    from PIL import Image

    from halo_jax.data.features import EvalTransform

    g = EvalTransform(resize_short=encoder_resize(size), crop=size).geometry(image.shape[0], image.shape[1])
    rh, rw = g["resized_hw"]
    t, l = g["crop_top"], g["crop_left"]
    if (rh, rw) == image.shape[:2]:
        return np.ascontiguousarray(image[t:t + size, l:l + size])
    sy, sx = image.shape[0] / rh, image.shape[1] / rw
    box = (l * sx, t * sy, (l + size) * sx, (t + size) * sy)
    return np.asarray(Image.fromarray(image).resize((size, size), Image.Resampling.BICUBIC, box=box))


def _close(a, b) -> bool:
    return abs(float(a) - float(b)) <= 1e-3 * max(1.0, abs(float(a)), abs(float(b)))


def feature_camera_check(robot_camera, bundle_camera, size: int, where: str) -> None:
    """InputError unless `robot_camera`'s encoder view at crop `size` is the bundle's feature camera."""
    view = robot_camera.encoder_view(size)
    mismatch = [f.name for f in dataclasses.fields(view)
                if not _close(getattr(view, f.name), getattr(bundle_camera, f.name))]
    if mismatch:
        raise InputError(
            f"{where}: the robot's {robot_camera.width}x{robot_camera.height} camera (height {robot_camera.height_m} m, "
            f"pitch {robot_camera.pitch_rad:.3f} rad) does not give the bundle's feature camera "
            f"({', '.join(f'{m} {getattr(view, m):.4g} vs {getattr(bundle_camera, m):.4g}' for m in mismatch)})")


def _make_encoder(name: str, weights: str | None, size: int, out_shape: tuple[int, int], pos_interp: str):
    from halo_jax.nn import encoders

    if name in encoders.PATCHPROJ_ENCODERS:
        if weights is not None:
            raise InputError(f"--weights: encoder {name} has no weights (got {weights})")
        enc = encoders.PatchProjEncoder(encoders.patchproj_config(name, size))
    else:
        enc = encoders.load(name, weights, pos_interp=pos_interp)
    if enc.image_size != size or tuple(enc.out_shape) != tuple(out_shape):
        raise InputError(f"--encoder: {name} encodes {enc.image_size} px images to {tuple(enc.out_shape)} "
                         f"features; the bundle expects {size} px and {tuple(out_shape)}")
    return enc


@dataclasses.dataclass
class Controller:
    """The compiled stages of one tick. `method`: 'policy', 'halo_dwa' or 'dwa' (LiDAR only).

    `decode(payload) -> crop` (host), `encode(crop) -> features` (jitted), `act(features, scan,
    velocity, goal_xy) -> (v, omega)` (jitted); `tick(...)` runs all three and times them.
    """

    method: str
    robot: Any
    camera: Any                    # the robot camera (full resolution) the bundle was checked against
    image_size: int                # side of the encoder's crop (px); 0 for the LiDAR DWA
    needs_camera: bool
    needs_scan: bool
    encoder_name: str
    beams: int
    _encode: Callable | None
    _act: Callable
    describe: str = ""
    _initial_carry: Any = None     # stateful policies (VANP): the carry a drive starts with
    _carry: Any = None

    def reset(self) -> None:
        """Forget the image history of a stateful policy (a new drive starts from the next frame)."""
        self._carry = self._initial_carry

    def decode(self, payload) -> np.ndarray:
        """bytes (JPEG / PNG) or an (H, W, 3) uint8 RGB array -> (S, S, 3) uint8 encoder crop."""
        from halo_jax.data.episode import decode_jpeg

        image = decode_jpeg(payload, where="camera frame") if isinstance(payload, (bytes, bytearray, memoryview)) \
            else np.asarray(payload)
        h, w = image.shape[:2]
        aspect = self.camera.width / self.camera.height
        if abs(w / h - aspect) > 0.01 * aspect:
            raise ValueError(f"camera frame {w}x{h}: aspect ratio differs from the {self.camera.width}x"
                             f"{self.camera.height} camera the bundle was trained for")
        return crop_resized(image, self.image_size)

    def encode(self, crop):
        return self._encode(crop)

    def act(self, features, scan, velocity, goal_xy) -> np.ndarray:
        args = (features, np.asarray(scan, np.float32), np.asarray(velocity, np.float32),
                np.asarray(goal_xy, np.float32))
        if self._initial_carry is None:
            return np.asarray(self._act(*args), np.float64)
        action, self._carry = self._act(*args, self._carry)
        return np.asarray(action, np.float64)

    def tick(self, payload, scan, velocity, goal_xy) -> tuple[np.ndarray, dict]:
        """One tick: the clamped command (2,) and its stage times {decode_s, encode_s, act_s}."""
        import jax

        t0 = time.perf_counter()
        feats = None
        if self.needs_camera:
            crop = self.decode(payload)
            t1 = time.perf_counter()
            feats = jax.block_until_ready(self.encode(crop))
        else:
            t1 = t0
        t2 = time.perf_counter()
        cmd = self.act(feats, scan if scan is not None else np.full(self.beams, np.inf, np.float32), velocity, goal_xy)
        t3 = time.perf_counter()
        return self.clamp(cmd), {"decode_s": t1 - t0, "encode_s": t2 - t1, "act_s": t3 - t2}

    def clamp(self, cmd) -> np.ndarray:
        """The robot preset's speed clamps (and no NaN ever leaves the node)."""
        v, w = float(cmd[0]), float(cmd[1])
        if not (math.isfinite(v) and math.isfinite(w)):
            return np.zeros(2)
        return np.array([min(max(v, self.robot.v_min), self.robot.v_max), min(max(w, -self.robot.w_max), self.robot.w_max)])

    def warmup(self) -> None:
        """Compile every stage once (before the first command is sent)."""
        feats = None
        if self.needs_camera:  # the decoder's first call is slow too (codec and resampler set-up)
            from halo_jax.data.episode import encode_jpeg

            h = max(self.image_size, encoder_resize(self.image_size))
            frame = np.zeros((h, int(h * self.camera.width / self.camera.height), 3), np.uint8)
            feats = self.encode(self.decode(encode_jpeg(frame)))
        self.act(feats, np.full(self.beams, np.inf, np.float32), np.zeros(2), np.array([1.0, 0.0]))
        self.reset()  # the warm-up frame is not part of any drive's history


def _bundle_format(path) -> str | None:
    """The format tag of a msgpack bundle, or None if it cannot be read (the loader says why)."""
    import msgpack

    from halo_jax.io import read_input_bytes

    try:
        raw = msgpack.unpackb(read_input_bytes(path, "a bundle file"), raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - the bundle's own loader reports the damage in one line
        return None
    return raw.get("format") if isinstance(raw, dict) and isinstance(raw.get("format"), str) else None


def _vanp_controller(bundle: str, preset, camera, robot, control_dt_s: float, beams: int) -> Controller:
    """A controller for a VANP bundle: the crop is the "features", the policy holds the history."""
    import jax
    import jax.numpy as jnp

    from halo_jax.sim.loop import Observation
    from halo_jax.vanp.bundle import load_vanp, make_vanp_policy, vanp_initial_carry

    b = load_vanp(bundle)
    if b.camera is None:
        raise InputError(f"{bundle}: camera: this VANP bundle does not record the view its frames were cropped to, "
                         f"which the robot's camera is checked against; export it with its camera")
    size = int(b.camera.width)
    feature_camera_check(camera, b.camera, size, f"{bundle}: camera")
    policy = make_vanp_policy(b, control_dt_s=control_dt_s)
    origin = jnp.zeros(3, jnp.float32)

    @jax.jit
    def act(crop, scan, velocity, goal_xy, carry):
        obs = Observation(image=crop, scan=scan, pose=origin, velocity=velocity, goal=goal_xy, privileged=None)
        return policy(obs, carry)

    carry = vanp_initial_carry(b, control_dt_s=control_dt_s)
    return Controller(method="vanp", robot=robot, camera=camera, image_size=size, needs_camera=True, needs_scan=False,
                      encoder_name="vanp", beams=beams, _encode=jnp.asarray, _act=act,
                      describe=f"VANP {bundle}", _initial_carry=carry, _carry=carry)


def build_controller(*, preset, bundle: str | None = None, reward: str | None = None, dwa: bool = False,
                     encoder: str | None = None, weights: str | None = None, pos_interp: str = "auto",
                     camera_size: tuple[int, int] | None = None, dwa_config=None, encoder_fn=None) -> Controller:
    """Load and check everything a drive needs (InputError naming the bad file or flag).

    Args:
      preset: a `NodePreset` (robot clamps, camera, topics).
      bundle: a policy bundle (`--bundle`), or
      reward: a reward bundle used by HALO+DWA (`--reward`, needs `dwa=True`), or neither with
        `dwa=True`: the LiDAR DWA.
      encoder, weights, pos_interp: the frozen encoder the bundle's features came from (encoder
        None: the one the bundle's model config names).
      camera_size: (width, height) of the robot's camera if not the preset's (the camera is the
        preset's scaled to it).
      dwa_config: the planners' `DWAConfig` (default: DWAConfig()).
      encoder_fn: an encoder object to use instead of loading `encoder` by name (benchmarks:
        ViT-S/14 with random weights); its image size and output shape are checked the same way.
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.benchmark.evaluate import make_policy
    from halo_jax.planning.dwa import DWAConfig
    from halo_jax.sim.lidar import LidarConfig
    from halo_jax.sim.loop import Observation

    dwa_config = dwa_config or DWAConfig()
    if bundle is not None and reward is not None:
        raise InputError("--bundle and --reward: pass one (a policy bundle, or a reward bundle with --dwa)")
    if reward is not None and not dwa:
        raise InputError("--reward: a reward bundle drives through the planner; add --dwa")
    if bundle is not None and dwa:
        raise InputError("--dwa: a policy bundle acts by itself; --dwa goes with --reward or alone (LiDAR DWA)")
    if bundle is None and reward is None and not dwa:
        raise InputError("drive: pass --bundle POLICY.msgpack, --reward REWARD.msgpack --dwa, or --dwa")
    camera = preset.camera
    if camera_size is not None:
        w, h = camera_size
        if w < 1 or h < 1:
            raise InputError(f"--camera-size: {w}x{h} is not an image size")
        camera = camera.resized(w, h)
    robot = preset.robot
    beams = LidarConfig().beams
    act_fn = score_fn = None
    if bundle is not None:
        from halo_jax.vanp.bundle import VANP_FORMAT

        if _bundle_format(bundle) == VANP_FORMAT:
            if encoder is not None or weights is not None:
                raise InputError(f"--encoder/--weights: {bundle} is a VANP bundle, which carries its own encoder")
            return _vanp_controller(bundle, preset, camera, robot, dwa_config.control_dt, beams)
    if bundle is not None:
        from halo_jax.export import load_policy, read_policy_bundle
        from halo_jax.nn.reward_model import model_camera

        net = read_policy_bundle(bundle)["network"]
        trunk = net.trunk
        feature_camera, size, shape = model_camera(trunk), trunk.image_size, (trunk.num_patches, trunk.feature_dim)
        encoder = encoder or trunk.encoder
        method, where = "policy", f"{bundle}"
        lo, hi = net.action_scale.low, net.action_scale.high
        if hi[0] > robot.v_max + 1e-6 or -lo[1] > robot.w_max + 1e-6:
            # Not an error: the clamps hold. Said once so a user knows why commands saturate.
            describe_scale = f" (bundle's action range v <= {hi[0]}, |omega| <= {hi[1]}; clamped to the robot's)"
        else:
            describe_scale = ""
    elif reward is not None:
        from halo_jax.export import load_reward, read_reward_bundle

        b = read_reward_bundle(reward)
        feature_camera, size, shape = b["camera"], b["model"].image_size, (b["model"].num_patches, b["model"].feature_dim)
        encoder = encoder or b["model"].encoder
        method, where, describe_scale = "halo_dwa", f"{reward}", ""
    else:
        method, size, where, describe_scale = "dwa", 0, "--dwa", ""
    enc = None
    if method != "dwa":
        feature_camera_check(camera, feature_camera, size, f"{where}: camera")
        if encoder_fn is not None:
            enc = encoder_fn
            if enc.image_size != size or tuple(enc.out_shape) != tuple(shape):
                raise InputError(f"encoder_fn: {enc.name} does not give the bundle's {size} px -> {tuple(shape)}")
            encoder = enc.name
        else:
            enc = _make_encoder(encoder, weights, size, shape, pos_interp)
        if method == "policy":
            act_fn = load_policy(bundle).mean_fn
        else:
            score_fn = load_reward(reward).score
    if preset.topics.scan is None and method == "dwa":
        raise InputError(f"--dwa: the {preset.name} topic map has no scan topic, which the LiDAR DWA needs")

    # Features go where make_policy expects the image; its encoder is then the identity.
    policy, _ = make_policy(method, robot=robot, dwa_config=dwa_config, dt=dwa_config.control_dt,
                            encoder=(lambda f: f), act=act_fn, score=score_fn)
    origin = jnp.zeros(3, jnp.float32)

    @jax.jit
    def act(features, scan, velocity, goal_xy):
        obs = Observation(image=features, scan=jnp.where(jnp.isnan(scan), jnp.inf, scan), pose=origin,
                          velocity=velocity, goal=goal_xy, privileged=None)
        action, _ = policy(obs, ())
        return action

    encode = None
    if enc is not None:
        encode = jax.jit(lambda crop: enc(crop[None])[0]) if enc.name.startswith("patchproj") else (lambda crop: enc(crop[None])[0])
    name = {"policy": f"policy {bundle}", "halo_dwa": f"HALO+DWA {reward}", "dwa": "LiDAR DWA"}[method]
    return Controller(method=method, robot=robot, camera=camera, image_size=int(size), needs_camera=method != "dwa",
                      needs_scan=method == "dwa", encoder_name=encoder if enc is not None else "none", beams=beams,
                      _encode=encode, _act=act, describe=name + describe_scale)
