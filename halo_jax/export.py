"""Self-contained parameter bundles and their loaders.

A reward bundle is ONE msgpack file::

    {"format": "halo-jax/reward-bundle", "version": 1,
     "model": RewardModelConfig as a dict, "camera": CameraConfig as a dict (the feature grid's
     camera, already centre-cropped), "grid": ActionGridConfig as a dict,
     "meta": {...free-form: source checkpoint, step, validation loss...},
     "params": {nested module names: {"kernel": {"dtype": "float32", "shape": [...], "data": bytes}}}}

`load_reward(path)` rebuilds the model from the bundle alone and returns a jitted
`score(features, actions) -> rewards`. This module imports only NumPy, msgpack and (inside the
loader) JAX and the model module: no training code, no orbax, so a robot can score actions with
the bundle and the inference dependencies only. (A policy bundle will live here too.)
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_bytes

__all__ = ["REWARD_FORMAT", "export_reward", "read_reward_bundle", "load_reward", "RewardScorer"]

REWARD_FORMAT = "halo-jax/reward-bundle"
REWARD_VERSION = 1


def _pack_tree(tree) -> Any:
    if isinstance(tree, dict):
        return {str(k): _pack_tree(v) for k, v in tree.items()}
    a = np.asarray(tree)
    return {"dtype": str(a.dtype), "shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}


def _unpack_tree(tree, where: str) -> Any:
    if isinstance(tree, dict) and set(tree) == {"dtype", "shape", "data"}:
        try:
            return np.frombuffer(tree["data"], dtype=np.dtype(tree["dtype"])).reshape(tree["shape"]).copy()
        except (TypeError, ValueError) as err:
            raise InputError(f"{where}: corrupt array ({err})") from None
    if not isinstance(tree, dict):
        raise InputError(f"{where}: corrupt parameter tree")
    return {k: _unpack_tree(v, f"{where}/{k}") for k, v in tree.items()}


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
    path = Path(path)
    atomic_write_bytes(path, msgpack.packb(bundle, use_bin_type=True), fsync=True)
    return path


def jax_to_numpy(tree):
    if isinstance(tree, dict) or hasattr(tree, "items"):
        return {str(k): jax_to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def _read_bundle(path: Path, kind: str, fmt: str, version: int) -> dict:
    """The raw msgpack dict of a `kind` bundle, its format tag and version checked."""
    try:
        raw = msgpack.unpackb(path.read_bytes(), raw=False)
    except FileNotFoundError:
        raise InputError(f"{path}: no such bundle") from None
    except (OSError, ValueError, msgpack.UnpackException) as err:
        raise InputError(f"{path}: not a msgpack {kind} bundle ({err})") from None
    if not isinstance(raw, dict) or raw.get("format") != fmt:
        raise InputError(f"{path}: not a {fmt} file")
    if int(raw.get("version", -1)) > version:
        raise InputError(f"{path}: bundle version {raw.get('version')} is newer than this halo-jax reads")
    return raw


def read_reward_bundle(path) -> dict:
    """The bundle's fields: model (RewardModelConfig), camera (CameraConfig), grid, meta, params."""
    from halo_jax.geometry import CameraConfig
    from halo_jax.nn.reward_model import ActionGridConfig, RewardModelConfig

    path = Path(path)
    raw = _read_bundle(path, "reward", REWARD_FORMAT, REWARD_VERSION)
    try:
        model = RewardModelConfig.from_dict(raw["model"])
        camera = CameraConfig(**raw["camera"])
        grid = ActionGridConfig.from_dict(raw["grid"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: bad config fields ({err})") from None
    return {"model": model, "camera": camera, "grid": grid, "meta": raw.get("meta", {}),
            "params": _unpack_tree(raw.get("params"), f"{path}:params")}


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
    path = Path(path)
    atomic_write_bytes(path, msgpack.packb(bundle, use_bin_type=True), fsync=True)
    return path


def read_policy_bundle(path) -> dict:
    """The bundle's fields: network (NetworkConfig), meta, params."""
    from halo_jax.nn.policy import NetworkConfig

    path = Path(path)
    raw = _read_bundle(path, "policy", POLICY_FORMAT, POLICY_VERSION)
    try:
        network = NetworkConfig.from_dict(raw["network"])
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: bad network fields ({err})") from None
    return {"network": network, "meta": raw.get("meta", {}), "params": _unpack_tree(raw.get("params"), f"{path}:params")}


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
