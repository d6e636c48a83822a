"""Self-contained parameter bundles and their loaders.

A reward bundle is ONE msgpack file::

    {"format": "halo-jax/reward-bundle", "version": 1,
     "model": RewardModelConfig as a dict, "camera": CameraConfig as a dict (the feature grid's
     camera, already centre-cropped), "grid": ActionGridConfig as a dict,
     "meta": {...free-form: source checkpoint, step, validation loss...},
     "params": {nested module names: {"kernel": {"dtype": "float32", "shape": [...], "data": bytes}}}}

`load_reward(path)` rebuilds the model from the bundle alone and returns a jitted
`score(features, actions) -> rewards`.

A bundle is a file from outside: before anything is built from it, every config field is
checked against its declared type (a positive integer for a size, a finite number, a string, a
tuple of the right length) and every parameter against the tree the config implies (same
names, same shapes, a float dtype, finite values). Any damage is one `InputError` naming the
file and the field. This module imports only NumPy, msgpack and (inside the
loader) JAX and the model module: no training code, no orbax, so a robot can score actions with
the bundle and the inference dependencies only. Policy bundles and the GeomNet encoder's
bundles (`export_encoder`, `load_encoder_bundle`) are written and checked the same way.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_bytes, read_input_bytes

__all__ = ["REWARD_FORMAT", "export_reward", "read_reward_bundle", "load_reward", "RewardScorer"]

REWARD_FORMAT = "halo-jax/reward-bundle"
REWARD_VERSION = 1


def _pack_tree(tree) -> Any:
    if isinstance(tree, dict):
        return {str(k): _pack_tree(v) for k, v in tree.items()}
    a = np.asarray(tree)
    return {"dtype": str(a.dtype), "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


#: dtypes a stored parameter may have (the float types JAX trains in).
_PARAM_DTYPES = ("float16", "bfloat16", "float32", "float64")
#: Deepest parameter tree accepted (ours: Flax trees here are 4 levels deep).
_MAX_TREE_DEPTH = 16


def _unpack_tree(tree, where: str, depth: int = 0) -> Any:
    if depth > _MAX_TREE_DEPTH:
        raise InputError(f"{where}: parameter tree nested too deeply")
    if isinstance(tree, dict) and set(tree) == {"dtype", "shape", "data"}:
        dtype, shape, data = tree["dtype"], tree["shape"], tree["data"]
        if not isinstance(dtype, str) or dtype not in _PARAM_DTYPES:
            raise InputError(f"{where}: dtype: expected one of {', '.join(_PARAM_DTYPES)}, got {str(dtype)[:40]!r}")
        if (not isinstance(shape, list) or len(shape) > 8
                or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2**31 for n in shape)):
            raise InputError(f"{where}: shape: expected a list of non-negative integers, got {str(shape)[:60]}")
        if not isinstance(data, bytes):
            raise InputError(f"{where}: data: expected bytes, got {type(data).__name__}")
        if dtype == "bfloat16":
            import ml_dtypes  # JAX's own dependency; NumPy has no bfloat16

            dt = np.dtype(ml_dtypes.bfloat16)
        else:
            dt = np.dtype(dtype)
        if len(data) != math.prod(shape) * dt.itemsize:
            raise InputError(f"{where}: data: {len(data)} bytes for shape {tuple(shape)} of {dtype} "
                             f"(expected {math.prod(shape) * dt.itemsize})")
        a = np.frombuffer(data, dtype=dt).reshape(shape).copy()
        if not np.isfinite(a.astype(np.float32)).all():
            raise InputError(f"{where}: {int((~np.isfinite(a.astype(np.float32))).sum())} non-finite value(s) (NaN or inf)")
        return a
    if not isinstance(tree, dict) or not tree:
        raise InputError(f"{where}: corrupt parameter tree (expected a mapping of names to arrays)")
    for k in tree:
        if not isinstance(k, str):
            raise InputError(f"{where}: corrupt parameter tree (a name that is not a string)")
    return {k: _unpack_tree(v, f"{where}/{k}", depth + 1) for k, v in tree.items()}


def _check_params(params, expected, where: str) -> None:
    """`params` (nested dict of arrays) has exactly `expected`'s names and shapes."""
    if isinstance(expected, dict) or hasattr(expected, "items"):
        if not isinstance(params, dict):
            raise InputError(f"{where}: expected a group of parameters, got an array")
        missing = sorted(set(expected) - set(params))
        extra = sorted(set(params) - set(expected))
        if missing:
            raise InputError(f"{where}/{missing[0]}: missing (the config implies it)")
        if extra:
            raise InputError(f"{where}/{extra[0]}: not a parameter of this model")
        for k in expected:
            _check_params(params[k], expected[k], f"{where}/{k}")
        return
    if isinstance(params, dict):
        raise InputError(f"{where}: expected an array, got a group")
    if tuple(params.shape) != tuple(expected.shape):
        raise InputError(f"{where}: shape {tuple(params.shape)}, the config implies {tuple(expected.shape)}")


_ANN_TUPLE = re.compile(r"^tuple\[(.*)\]$")


def _check_value(value, ann: str, default, where: str):
    """`value` from a bundle against a field annotation ('int', 'float', 'tuple[int, ...]', ...)."""
    ann = ann.replace(" ", "")
    if ann == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {str(value)[:40]!r}")
        return value
    if ann == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise InputError(f"{where}: expected an integer, got {str(value)[:40]!r}")
        # Every integer field of these configs is a size or count: a positive one (0 heads,
        # 0 patches ... divide by zero or build an empty model).
        lo = 1 if not isinstance(default, int) or default > 0 else default
        if not lo <= value < 2**31:
            raise InputError(f"{where}: expected an integer >= {lo}, got {value}")
        return value
    if ann == "float":
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise InputError(f"{where}: expected a number, got {str(value)[:40]!r}")
        if not math.isfinite(float(value)):
            raise InputError(f"{where}: expected a finite number, got {value}")
        if "dropout" in where.rsplit(".", 1)[-1] and not 0.0 <= value < 1.0:
            raise InputError(f"{where}: expected a rate in [0, 1), got {value}")
        return float(value)
    if ann == "str":
        if not isinstance(value, str) or len(value) > 200:
            raise InputError(f"{where}: expected a name (a string), got {str(value)[:40]!r}")
        return value
    m = _ANN_TUPLE.match(ann)
    if m:
        parts = m.group(1).split(",")
        if not isinstance(value, (list, tuple)) or len(value) > 64:
            raise InputError(f"{where}: expected a list, got {str(value)[:40]!r}")
        if parts[-1] == "...":
            types = [parts[0]] * len(value)
        else:
            types = parts
            if len(value) != len(types):
                raise InputError(f"{where}: expected {len(types)} values, got {len(value)}")
        return tuple(_check_value(v, t, None, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, types)))
    return value  # a type this checker does not know: left to the config's own checks


def _config(cls, raw, where: str):
    """Build dataclass `cls` from a bundle's dict: every known field type-checked, nested
    dataclass fields recursively; the config's own checks (and any error) become one line."""
    if not isinstance(raw, dict):
        raise InputError(f"{where}: expected a mapping of fields, got {type(raw).__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in raw:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise InputError(f"{where}.{f.name}: missing")
            continue
        default = None if f.default is dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[f.name] = _config(type(default), raw[f.name], f"{where}.{f.name}")
        else:
            ann = f.type.__name__ if isinstance(f.type, type) else str(f.type)
            kwargs[f.name] = _check_value(raw[f.name], ann, default, f"{where}.{f.name}")
    try:
        return cls(**kwargs)
    except Exception as err:  # noqa: BLE001 - a config's own check, whatever it raises, is bad input
        raise InputError(f"{where}: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None


def export_reward(path, params, model_config, *, camera=None, grid=None, meta: dict | None = None) -> Path:
    """Write a reward bundle (atomically) and return its path.

    Args:
      path: output file (conventionally `*.msgpack`).
      params: the model's parameter tree (the 'params' collection; arrays of any kind).
      model_config: its `RewardModelConfig`.
      camera: the feature grid's `CameraConfig` (default: `model_camera(model_config)`).
      grid: the `ActionGridConfig` the model was trained on (default: ActionGridConfig()).
      meta: JSON-like extra fields (source, step, validation metrics ...).
    """
    from halo_jax.nn.reward_model import ActionGridConfig, model_camera

    camera = model_camera(model_config) if camera is None else camera
    grid = ActionGridConfig() if grid is None else grid
    bundle = {
        "format": REWARD_FORMAT, "version": REWARD_VERSION,
        "model": model_config.to_dict(), "camera": dataclasses.asdict(camera), "grid": grid.to_dict(),
        "meta": dict(meta or {}), "params": _pack_tree(jax_to_numpy(params)),
    }
    return _write_bundle(path, bundle)


def _write_bundle(path, bundle: dict) -> Path:
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory; expected the bundle file to write")
    atomic_write_bytes(path, msgpack.packb(bundle, use_bin_type=True), fsync=True)
    return path


def jax_to_numpy(tree):
    if isinstance(tree, dict) or hasattr(tree, "items"):
        return {str(k): jax_to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def _read_bundle(path: Path, kind: str, fmt: str, version: int) -> dict:
    """The raw msgpack dict of a `kind` bundle, its format tag and version checked."""
    data = read_input_bytes(path, f"a {kind} bundle file", missing="no such bundle")
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as err:  # noqa: BLE001 - truncated, extra data, too deep: whatever the decoder says
        why = (str(err).splitlines() or [type(err).__name__])[0][:80]
        raise InputError(f"{path}: not a msgpack {kind} bundle ({why})") from None
    if not isinstance(raw, dict) or raw.get("format") != fmt:
        raise InputError(f"{path}: not a {fmt} file")
    v = raw.get("version")
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise InputError(f"{path}: version: expected a positive integer, got {str(v)[:40]!r}")
    if v > version:
        raise InputError(f"{path}: bundle version {v} is newer than this halo-jax reads")
    meta = raw.get("meta", {})
    if not isinstance(meta, dict):
        raise InputError(f"{path}: meta: expected a mapping, got {type(meta).__name__}")
    return raw


def read_reward_bundle(path) -> dict:
    """The bundle's fields: model (RewardModelConfig), camera (CameraConfig), grid, meta, params."""
    from halo_jax.geometry import CameraConfig
    from halo_jax.nn.reward_model import ActionGridConfig, RewardModelConfig

    path = Path(path)
    raw = _read_bundle(path, "reward", REWARD_FORMAT, REWARD_VERSION)
    for key in ("model", "camera", "grid", "params"):
        if key not in raw:
            raise InputError(f"{path}: {key}: missing")
    model = _config(RewardModelConfig, raw["model"], f"{path}: model")
    camera = _config(CameraConfig, raw["camera"], f"{path}: camera")
    grid = _config(ActionGridConfig, raw["grid"], f"{path}: grid")
    params = _unpack_tree(raw["params"], f"{path}: params")
    _check_params(params, _reward_param_shapes(model, camera, f"{path}: model"), f"{path}: params")
    return {"model": model, "camera": camera, "grid": grid, "meta": raw.get("meta", {}), "params": params}


def _reward_param_shapes(model_config, camera, where: str):
    """The parameter tree (shapes only, nothing computed) `RewardModel(model_config)` has."""
    import jax
    import jax.numpy as jnp

    from halo_jax.nn.reward_model import RewardModel

    model = RewardModel(model_config, camera=camera)
    f = jax.ShapeDtypeStruct((1, model_config.num_patches, model_config.feature_dim), jnp.float32)
    a = jax.ShapeDtypeStruct((1, 25, 2), jnp.float32)
    try:
        return jax.eval_shape(lambda f, a: model.init(jax.random.key(0), f, a), f, a)["params"]
    except Exception as err:  # noqa: BLE001 - a config no model can be built from is bad input
        raise InputError(f"{where}: no model can be built from this config ({type(err).__name__}: "
                         f"{str(err).splitlines()[0][:100] if str(err) else ''})") from None


@dataclasses.dataclass(frozen=True)
class RewardScorer:
    """A loaded reward model. Call it: `scorer(features, actions) -> rewards`.

    features (B, 256, 384) or (256, 384); actions (B, A, 2) or (A, 2); rewards (B, A) or (A,).
    `score` is the jitted (B, ...) function itself; `grid(reference)` gives the candidate grid.
    """

    score: Callable
    model: Any
    camera: Any
    grid: Any
    meta: dict

    def __call__(self, features, actions):
        import jax.numpy as jnp

        features = jnp.asarray(features)
        actions = jnp.asarray(actions, jnp.float32)
        if features.ndim == 2:
            return self.score(features[None], actions[None] if actions.ndim == 2 else actions)[0]
        return self.score(features, actions)


def load_reward(path) -> RewardScorer:
    """Load a reward bundle: a `RewardScorer` whose `.score(features, actions) -> rewards` is jitted.

    Rewards equal the training code's jitted `RewardModel.apply(params, ..., train=False)` exactly.
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.nn.reward_model import RewardModel

    b = read_reward_bundle(path)
    model = RewardModel(b["model"], camera=b["camera"])
    params = jax.tree.map(jnp.asarray, b["params"])

    @jax.jit
    def apply(params, features, actions):
        return model.apply({"params": params}, features, actions, train=False)

    # Parameters are an argument, not closed-over constants: the compiled program is the same one
    # the training code's jitted eval runs, so rewards agree bit for bit.
    score = functools.partial(apply, params)

    return RewardScorer(score=score, model=b["model"], camera=b["camera"], grid=b["grid"], meta=b["meta"])


# --- Policy bundles (offline RL, halo_jax.rl) ------------------------------------------------
#
# ONE msgpack file: {"format": "halo-jax/policy-bundle", "version": 1, "network": NetworkConfig
# as a dict (action scale included), "meta": {...algo, reward, seed, step...}, "params": the
# GaussianPolicy's parameter tree}. `load_policy` needs JAX and `halo_jax.nn.policy` only.

POLICY_FORMAT = "halo-jax/policy-bundle"
POLICY_VERSION = 1
__all__ += ["POLICY_FORMAT", "export_policy", "read_policy_bundle", "load_policy", "PolicyActor"]


def export_policy(path, params, network_config, *, meta: dict | None = None) -> Path:
    """Write a policy bundle (atomically): `params` of `GaussianPolicy(network_config)`."""
    bundle = {"format": POLICY_FORMAT, "version": POLICY_VERSION, "network": network_config.to_dict(),
              "meta": dict(meta or {}), "params": _pack_tree(jax_to_numpy(params))}
    return _write_bundle(path, bundle)


def read_policy_bundle(path) -> dict:
    """The bundle's fields: network (NetworkConfig), meta, params."""
    from halo_jax.nn.policy import NetworkConfig

    path = Path(path)
    raw = _read_bundle(path, "policy", POLICY_FORMAT, POLICY_VERSION)
    for key in ("network", "params"):
        if key not in raw:
            raise InputError(f"{path}: {key}: missing")
    if isinstance(raw["network"], dict) and "goal_clip_m" not in raw["network"]:
        # Written before the field: those networks read the goal's distance unclipped.
        raw["network"] = {**raw["network"], "goal_clip_m": 0.0}
    network = _config(NetworkConfig, raw["network"], f"{path}: network")
    params = _unpack_tree(raw["params"], f"{path}: params")
    _check_params(params, _policy_param_shapes(network, f"{path}: network"), f"{path}: params")
    return {"network": network, "meta": raw.get("meta", {}), "params": params}


def _policy_param_shapes(network, where: str):
    """The variables tree (shapes only) `GaussianPolicy(network)` has."""
    import jax
    import jax.numpy as jnp

    from halo_jax.nn.policy import GaussianPolicy

    t = network.trunk
    f = jax.ShapeDtypeStruct((1, t.num_patches, t.feature_dim), jnp.float32)
    g = jax.ShapeDtypeStruct((1, 2), jnp.float32)
    try:
        return jax.eval_shape(lambda f, g: GaussianPolicy(network).init(jax.random.key(0), f, g), f, g)
    except Exception as err:  # noqa: BLE001 - a config no network can be built from is bad input
        raise InputError(f"{where}: no policy can be built from this config ({type(err).__name__})") from None


@dataclasses.dataclass(frozen=True)
class PolicyActor:
    """A loaded policy. `act(features (B, P, d) or (P, d), goal (B, 2) or (2,) as (distance m,
    bearing rad), key=None)` -> physical (v m/s, omega rad/s) actions (B, 2) or (2,): the mean
    action when key is None, else a sample of the Gaussian (clipped to [-1, 1] before scaling)."""

    mean_fn: Callable
    sample_fn: Callable
    network: Any
    meta: dict

    def act(self, features, goal, key=None):
        import jax.numpy as jnp

        features = jnp.asarray(features)
        goal = jnp.asarray(goal, jnp.float32)
        single = features.ndim == 2
        if single:
            features, goal = features[None], goal[None]
        out = self.mean_fn(features, goal) if key is None else self.sample_fn(features, goal, key)
        return out[0] if single else out

    __call__ = act


def load_policy(path) -> PolicyActor:
    """Load a policy bundle: a `PolicyActor` whose mean / sampling functions are jitted."""
    import jax
    import jax.numpy as jnp

    from halo_jax.nn.policy import GaussianPolicy

    b = read_policy_bundle(path)
    net = b["network"]
    policy = GaussianPolicy(net)
    params = jax.tree.map(jnp.asarray, b["params"])

    @jax.jit
    def mean_fn(features, goal):
        mean, _ = policy.apply(params, features, goal)
        return net.action_scale.denormalize(mean)

    @jax.jit
    def sample_fn(features, goal, key):
        mean, log_std = policy.apply(params, features, goal)
        a = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return net.action_scale.denormalize(jnp.clip(a, -1.0, 1.0))

    return PolicyActor(mean_fn=mean_fn, sample_fn=sample_fn, network=net, meta=b["meta"])


# ----------------------------------------------------------------------------- encoder bundles

ENCODER_FORMAT = "halo-jax/encoder-bundle"
ENCODER_VERSION = 1
__all__ += ["ENCODER_FORMAT", "export_encoder", "read_encoder_bundle", "load_encoder_bundle"]


def export_encoder(path, params, config, *, meta: dict | None = None) -> Path:
    """Write a trained GeomNet encoder's bundle (atomically): `params` of `GeomNet(config)`."""
    bundle = {"format": ENCODER_FORMAT, "version": ENCODER_VERSION, "encoder": "geomnet",
              "config": dataclasses.asdict(config), "meta": dict(meta or {}), "params": _pack_tree(jax_to_numpy(params))}
    return _write_bundle(path, bundle)


def read_encoder_bundle(path) -> dict:
    """The bundle's fields: config (GeomNetConfig), meta, params; every field and parameter checked."""
    import jax
    import jax.numpy as jnp

    from halo_jax.nn.geomnet import GeomNet, GeomNetConfig

    path = Path(path)
    raw = _read_bundle(path, "encoder", ENCODER_FORMAT, ENCODER_VERSION)
    for key in ("encoder", "config", "params"):
        if key not in raw:
            raise InputError(f"{path}: {key}: missing")
    if raw["encoder"] != "geomnet":
        raise InputError(f"{path}: encoder: expected 'geomnet', got {str(raw['encoder'])[:40]!r}")
    config = _config(GeomNetConfig, raw["config"], f"{path}: config")
    params = _unpack_tree(raw["params"], f"{path}: params")
    s = config.image_size
    try:
        shapes = jax.eval_shape(lambda x: GeomNet(config).init(jax.random.key(0), x),
                                jax.ShapeDtypeStruct((1, s, s, 3), jnp.uint8))["params"]
    except Exception as err:  # noqa: BLE001 - a config no network can be built from is bad input
        raise InputError(f"{path}: config: no encoder can be built from it ({type(err).__name__})") from None
    _check_params(params, shapes, f"{path}: params")
    return {"config": config, "meta": raw.get("meta", {}), "params": params}


def load_encoder_bundle(path):
    """A `halo_jax.nn.geomnet.GeomNetEncoder` from its bundle (`export_encoder`)."""
    from halo_jax.nn.geomnet import GeomNetEncoder

    b = read_encoder_bundle(path)
    return GeomNetEncoder(b["params"], b["config"], weights_file=str(path))
