"""The VANP bundle, its loader and the closed-loop policy it drives.

A VANP bundle is ONE msgpack file::

    {"format": "halo-jax/vanp-bundle", "version": 1,
     "model": VANPConfig as a dict (sizes, frame period, steered waypoint, the robot's limits),
     "camera": CameraConfig as a dict, or absent: the view the training frames were cropped to
               (the feature stage's eval transform) before they were resized to `image_hw`;
               `halo-jax drive` needs it to check the robot's camera and crop its frames,
     "meta": {...free-form: steps, seed, validation errors...},
     "params": {"encoder": the pre-trained FrameEncoder's tree, "policy": VANPPolicyNet's tree}}

It is a bundle kind of its own, not a policy bundle: VANP's policy reads an image history
(its own encoder's embeddings), not one frame's patch features. A bundle is a file from
outside and is checked like the other kinds (`halo_jax.export`): every config field against its
type, every parameter against the tree the config implies (names, shapes, float dtype, finite
values); any damage is one `InputError` naming the file and the field.

`make_vanp_policy(bundle)` gives the closed loop's `(obs, carry) -> (action, carry)`
(`halo_jax.sim.loop`): the carry holds the recent camera images at the model's size, the policy
predicts the waypoints and steers along the constant-twist arc through the `track_steps`-th
(`waypoint_twist`), clipped to the robot's limits. `vanp_initial_carry` gives the carries to
start trials with.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

from halo_jax.errors import InputError

__all__ = ["VANP_FORMAT", "VANP_VERSION", "VANPBundle", "export_vanp", "read_vanp_bundle", "load_vanp",
           "waypoint_twist", "make_vanp_policy", "vanp_policy_factory", "vanp_initial_carry"]

VANP_FORMAT = "halo-jax/vanp-bundle"
VANP_VERSION = 1


def export_vanp(path, encoder_params, policy_params, config, *, meta: dict | None = None, camera=None) -> Path:
    """Write a VANP bundle (atomically) and return its path.

    camera: the `CameraConfig` of the training frames' crop (None: not recorded; such a bundle
    drives the simulator's closed loop but not `halo-jax drive`, which checks the robot's camera
    against it)."""
    import dataclasses

    from halo_jax.export import _pack_tree, _write_bundle, jax_to_numpy

    bundle = {"format": VANP_FORMAT, "version": VANP_VERSION, "model": config.to_dict(), "meta": dict(meta or {}),
              "params": {"encoder": _pack_tree(jax_to_numpy(encoder_params)),
                         "policy": _pack_tree(jax_to_numpy(policy_params))}}
    if camera is not None:
        bundle["camera"] = dataclasses.asdict(camera)
    return _write_bundle(path, bundle)


def _param_shapes(config, where: str) -> dict:
    import jax
    import jax.numpy as jnp

    from halo_jax.vanp.model import FrameEncoder, VANPPolicyNet

    h, w = config.image_hw
    f = jax.ShapeDtypeStruct((1, h, w, 3), jnp.uint8)
    t = jax.ShapeDtypeStruct((1, config.history, config.feature_size), jnp.float32)
    g = jax.ShapeDtypeStruct((1, 2), jnp.float32)
    try:
        enc = jax.eval_shape(lambda x: FrameEncoder(config).init(jax.random.key(0), x), f)["params"]
        pol = jax.eval_shape(lambda x, y: VANPPolicyNet(config).init(jax.random.key(0), x, y), t, g)["params"]
    except Exception as err:  # noqa: BLE001 - a config no network can be built from is bad input
        raise InputError(f"{where}: no VANP model can be built from this config ({type(err).__name__})") from None
    return {"encoder": enc, "policy": pol}


def read_vanp_bundle(path) -> dict:
    """The bundle's fields, checked: model (VANPConfig), camera (CameraConfig or None), meta,
    params {"encoder", "policy"}."""
    from halo_jax.export import _check_params, _config, _read_bundle, _unpack_tree
    from halo_jax.geometry import CameraConfig
    from halo_jax.vanp.model import VANPConfig

    path = Path(path)
    raw = _read_bundle(path, "VANP", VANP_FORMAT, VANP_VERSION)
    for key in ("model", "params"):
        if key not in raw:
            raise InputError(f"{path}: {key}: missing")
    config = _config(VANPConfig, raw["model"], f"{path}: model")
    params = _unpack_tree(raw["params"], f"{path}: params")
    _check_params(params, _param_shapes(config, f"{path}: model"), f"{path}: params")
    camera = None if raw.get("camera") is None else _config(CameraConfig, raw["camera"], f"{path}: camera")
    if camera is not None and camera.width != camera.height:
        raise InputError(f"{path}: camera: the frames' crop must be square, got {camera.width}x{camera.height}")
    return {"model": config, "camera": camera, "meta": raw.get("meta", {}), "params": params}


@dataclasses.dataclass(frozen=True)
class VANPBundle:
    """A loaded VANP bundle.

    `plan(frames (B, H, h, w, 3) uint8, goal (B, 2) (distance m, bearing rad))` -> (waypoints
    (B, P, 2) m, temporal distance (B,)), jitted; `act(frames, goal)` -> physical (v, omega) (B, 2).
    """

    config: Any
    encoder: Any
    policy: Any
    meta: dict
    plan: Callable
    act: Callable
    camera: Any = None


def waypoint_twist(waypoint, t_s: float, scale):
    """The constant (v, omega) whose arc from the origin (heading +x) passes through `waypoint`
    (2,) m after `t_s` seconds, clipped to `scale`'s limits; a waypoint behind the robot
    (|bearing| >= pi / 2) gives v = 0 and turns toward it.

    Chord d, bearing a: the arc turns by 2a, its length is d a / sin a; so omega = 2a / t and
    v = d / (t sinc(a)) (sinc keeps the straight case exact).
    """
    import jax.numpy as jnp

    x, y = waypoint[..., 0], waypoint[..., 1]
    d = jnp.hypot(x, y)
    a = jnp.arctan2(y, x)
    ahead = jnp.abs(a) < 0.5 * jnp.pi
    a_arc = jnp.where(ahead, a, 0.0)
    v = jnp.where(ahead, d / (t_s * jnp.sinc(a_arc / jnp.pi)), 0.0)
    w = 2.0 * a / t_s
    lo, hi = jnp.asarray(scale.low, jnp.float32), jnp.asarray(scale.high, jnp.float32)
    return jnp.clip(jnp.stack([v, w], -1), lo, hi)


def load_vanp(path) -> VANPBundle:
    """Load and check a VANP bundle (see `VANPBundle`)."""
    import jax
    import jax.numpy as jnp

    from halo_jax.vanp.model import FrameEncoder, VANPPolicyNet

    b = read_vanp_bundle(path)
    c = b["model"]
    enc_p = jax.tree.map(jnp.asarray, b["params"]["encoder"])
    pol_p = jax.tree.map(jnp.asarray, b["params"]["policy"])
    encoder, net = FrameEncoder(c), VANPPolicyNet(c)

    def plan_fn(enc_params, pol_params, frames, goal):
        feats = encoder.apply({"params": enc_params}, frames)
        return net.apply({"params": pol_params}, feats, goal)

    def act_fn(enc_params, pol_params, frames, goal):
        wp, _ = plan_fn(enc_params, pol_params, frames, goal)
        return waypoint_twist(wp[:, c.track_steps - 1], c.track_steps * c.frame_dt_s, c.action_scale)

    plan_j, act_j = jax.jit(plan_fn), jax.jit(act_fn)
    return VANPBundle(config=c, encoder=enc_p, policy=pol_p, meta=b["meta"], camera=b["camera"],
                      plan=lambda f, g: plan_j(enc_p, pol_p, f, g), act=lambda f, g: act_j(enc_p, pol_p, f, g))


def _loaded(bundle) -> VANPBundle:
    return bundle if isinstance(bundle, VANPBundle) else load_vanp(bundle)


def _steps_per_frame(config, control_dt_s: float | None) -> int:
    if control_dt_s is None:
        return 1
    k = config.frame_dt_s / float(control_dt_s)
    if not (k >= 1.0 - 1e-6 and abs(k - round(k)) < 1e-6):
        raise InputError(f"control_dt_s: the VANP bundle's frames are {config.frame_dt_s:g} s apart, not a whole "
                         f"number of {control_dt_s:g} s control steps")
    return int(round(k))


def vanp_initial_carry(bundle, n: int | None = None, *, control_dt_s: float | None = None) -> dict:
    """The carry a trial starts with: {"frames": (S, h, w, 3) uint8 zeros, "started": False}
    (S the image buffer length), stacked on a leading axis n when n is given."""
    import jax.numpy as jnp

    c = _loaded(bundle).config
    s = (c.span - 1) * _steps_per_frame(c, control_dt_s) + 1
    h, w = c.image_hw
    lead = () if n is None else (int(n),)
    return {"frames": jnp.zeros(lead + (s, h, w, 3), jnp.uint8), "started": jnp.zeros(lead, bool)}


def vanp_policy_factory(config, *, control_dt_s: float | None = None) -> Callable:
    """`factory(params) -> policy(obs, carry)`: the closed-loop policy of `make_vanp_policy` with
    its parameters {"encoder": FrameEncoder's, "policy": VANPPolicyNet's} passed in, not closed
    over, so one compiled loop serves every seed's parameters (vmapped) of one config."""
    import jax.numpy as jnp

    from halo_jax.vanp.data import resize_frames
    from halo_jax.vanp.model import FrameEncoder, VANPPolicyNet

    c = config
    gap = c.history_stride * _steps_per_frame(c, control_dt_s)
    encoder, net = FrameEncoder(c), VANPPolicyNet(c)

    def factory(params):
        def vanp_policy(obs, carry):
            img = resize_frames(obs.image, c.image_hw)
            buf = carry["frames"]
            pushed = jnp.concatenate([buf[1:], img[None]], axis=0)
            buf = jnp.where(carry["started"], pushed, jnp.broadcast_to(img[None], buf.shape))
            frames = buf[::gap][-c.history:]
            goal_xy = obs.goal.astype(jnp.float32)
            goal = jnp.stack([jnp.hypot(goal_xy[0], goal_xy[1]), jnp.arctan2(goal_xy[1], goal_xy[0])])
            feats = encoder.apply({"params": params["encoder"]}, frames[None])
            wp, _ = net.apply({"params": params["policy"]}, feats, goal[None])
            action = waypoint_twist(wp[0, c.track_steps - 1], c.track_steps * c.frame_dt_s, c.action_scale)
            return action, {"frames": buf, "started": jnp.ones_like(carry["started"])}

        return vanp_policy

    return factory


def make_vanp_policy(bundle, *, control_dt_s: float | None = None) -> Callable:
    """The closed-loop policy `(obs, carry) -> (action, carry)` of a VANP bundle (or its path).

    obs.image (any size, uint8) is resized to the model's (`halo_jax.vanp.data.resize_frames`),
    pushed into the carry's image buffer (on a trial's first step the buffer is filled with it,
    as the training samples repeat an episode's first frame), and the history is every
    (history_stride x frame period)-th image of it. control_dt_s: the loop's step (s); the frame
    period must be a whole number of steps (default: equal).
    """
    b = _loaded(bundle)
    return vanp_policy_factory(b.config, control_dt_s=control_dt_s)({"encoder": b.encoder, "policy": b.policy})
