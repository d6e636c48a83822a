"""VANP's two trainings as pure steps, and the host runs that drive them.

    make_vanp_functions(model_config, train_config) -> VANPFunctions with
      pretrain_init(key) -> VANPPretrainState
      pretrain_step(state, data) -> (state, info)      one AdamW update of the pre-training
      pretrain_call(state, data) -> (state, info)      K of them (one lax.scan), info their means
      pretrain_eval(params, data) -> val metrics        the pre-training loss on validation samples
      encode_bank(encoder_params, frames) -> (F, L)     the frozen encoder over a frame bank
      policy_init(key, encoder_params) -> VANPPolicyState
      policy_step / policy_call / policy_eval           the same for the downstream policy

Pre-training updates every network of `VANPPretext` on VANP's VICReg objective; the downstream
policy then trains only its own head, on the pre-trained frame encoder's embeddings, frozen as
in VANP (so the bank of frame embeddings is computed once, not per step: the same numbers).

`fit_vanp` runs both phases on the shared harness (`halo_jax.training.run`): each phase is a run
directory (`OUT/pretrain`, `OUT/policy`) with config.json, metrics.jsonl, curves.png and orbax
checkpoints under the common resume rule, with a progress bar (rate and ETA); at the end it
exports the VANP bundle `OUT/vanp.msgpack` (`halo_jax.vanp.bundle`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.vanp.losses import VICRegCoefficients, downstream_loss, pretext_loss
from halo_jax.vanp.model import FrameEncoder, VANPConfig, VANPPolicyNet, VANPPretext

__all__ = ["VANPTrainConfig", "VANPDeviceData", "VANPPretrainState", "VANPPolicyState", "VANPFunctions",
           "make_vanp_functions", "fit_vanp", "fit_vanp_episodes", "waypoint_metrics"]


@dataclasses.dataclass(frozen=True)
class VANPTrainConfig:
    """Both phases' loops and optimiser (static).

    Attributes:
      pretrain_steps: pre-training updates (VANP: 200 epochs of its data; ours: 2000).
      policy_steps: downstream updates (VANP: 10 epochs per 10 pre-training epochs; ours: 2000).
      batch_size: samples per update (VANP: 128; ours: 64).
      learning_rate: AdamW step size of both phases (VANP: 5e-4).
      weight_decay: AdamW weight decay (VANP: 0).
      steps_per_call: K, updates per jitted call (one lax.scan; ours: 50). Every step count
        below must be a multiple of it.
      eval_every: updates between validations (ours: 500).
      checkpoint_every: updates between checkpoints (ours: 1000); one is always written at the end.
      keep_checkpoints: checkpoints orbax keeps per phase (ours: 2).
      val_max: validation samples evaluated, the first ones (ours: 512).
      seed: seed of the initialisation and of the batches (ours: 0).
      coefficients: the losses' weights (VANP's, `VICRegCoefficients`).
    """

    pretrain_steps: int = 2000
    policy_steps: int = 2000
    batch_size: int = 64
    learning_rate: float = 5e-4
    weight_decay: float = 0.0
    steps_per_call: int = 50
    eval_every: int = 500
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    val_max: int = 512
    seed: int = 0
    coefficients: VICRegCoefficients = VICRegCoefficients()

    def __post_init__(self):
        k = self.steps_per_call
        if k < 1:
            raise InputError(f"vanp.steps_per_call: must be >= 1, got {k}")
        if self.batch_size < 2:
            raise InputError(f"vanp.batch_size: VICReg needs >= 2 samples, got {self.batch_size}")
        for name in ("pretrain_steps", "policy_steps", "eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if v <= 0 or v % k:
                raise InputError(f"vanp.{name}: must be a positive multiple of steps_per_call ({k}), got {v}")
        if not self.learning_rate > 0:
            raise InputError(f"vanp.learning_rate: must be > 0, got {self.learning_rate}")


PAD_ROWS = 256  # frame banks and sample sets are padded to a multiple of this many rows


def _padded(a, rows: int):
    a = np.asarray(a)
    return np.concatenate([a, np.zeros((rows - a.shape[0],) + a.shape[1:], a.dtype)]) if rows > a.shape[0] else a


def _rows(n: int) -> int:
    return max(PAD_ROWS, -(-int(n) // PAD_ROWS) * PAD_ROWS)


class VANPDeviceData(struct.PyTreeNode):
    """The device arrays the steps read: the frame bank and the train / validation samples.

    `from_data` pads the frame bank and both sample sets with zero rows to a multiple of
    `PAD_ROWS` and marks the real samples in `valid` (bool): the compiled steps depend on the
    data's shapes, so runs on different episodes (the benchmark's, the tests') share them. The
    steps draw batches from the valid rows only (they come first) and the validation metrics
    count them only, so padding changes no number. Sample sets without `valid` are all valid.
    """

    frames: jnp.ndarray
    train: dict
    val: dict | None = None

    @classmethod
    def from_data(cls, data, val_max: int) -> "VANPDeviceData":
        n_train = len(data.train["history"])
        if n_train < 2:
            raise InputError("episodes: fewer than 2 VANP training samples (every episode went to validation?)")

        def padded(part, n):
            rows = _rows(n)
            out = {k: jnp.asarray(_padded(v[:n], rows)) for k, v in part.items()}
            out["valid"] = jnp.asarray(np.arange(rows) < n)
            return out

        n_val = min(len(data.val["history"]), val_max)
        val = padded(data.val, n_val) if n_val >= 2 else None
        return cls(frames=jnp.asarray(_padded(data.frames, _rows(len(data.frames)))),
                   train=padded(data.train, n_train), val=val)


def _count(part: dict):
    """The number of valid samples of a (padded) sample set: they are its first rows."""
    return jnp.sum(part["valid"]) if "valid" in part else part["history"].shape[0]


class VANPPretrainState(struct.PyTreeNode):
    params: Any
    opt_state: Any
    key: jnp.ndarray  # raw key data the next call's keys are split from


class VANPPolicyState(struct.PyTreeNode):
    encoder: Any  # the pre-trained FrameEncoder's parameters (frozen)
    params: Any
    opt_state: Any
    key: jnp.ndarray


class VANPFunctions(NamedTuple):
    pretrain_init: Callable
    pretrain_step: Callable
    pretrain_call: Callable
    pretrain_eval: Callable
    encode_bank: Callable
    policy_init: Callable
    policy_step: Callable
    policy_call: Callable
    policy_eval: Callable
    model_config: VANPConfig
    train_config: VANPTrainConfig


def waypoint_metrics(pred, target, mask=None) -> dict:
    """Mean squared error (m^2), average and final displacement errors (m) of (B, P, 2) waypoints
    (mask: (B,) bool, the samples that count; None: all)."""
    d = jnp.sqrt(jnp.sum((pred - target) ** 2, axis=-1))
    if mask is None:
        return {"waypoint_mse": jnp.mean((pred - target) ** 2), "ade": jnp.mean(d), "fde": jnp.mean(d[:, -1])}
    w = mask.astype(jnp.float32)
    n = jnp.sum(w)
    return {"waypoint_mse": jnp.sum(w[:, None, None] * (pred - target) ** 2) / (n * pred[0].size),
            "ade": jnp.sum(w[:, None] * d) / (n * d.shape[1]), "fde": jnp.sum(w * d[:, -1]) / n}


def _mean_info(info):
    return jax.tree.map(lambda v: jnp.mean(v, axis=0), info)


def make_vanp_functions(model_config: VANPConfig, train_config: VANPTrainConfig) -> VANPFunctions:
    """The pure pieces of both phases (cached: equal configs give the same functions, so their
    jitted versions compile once per process; the seed only chooses the key a run starts from, so
    configs that differ in it alone share the functions too)."""
    fns = _vanp_functions(model_config, dataclasses.replace(train_config, seed=0))
    return fns._replace(train_config=train_config)


@functools.lru_cache(maxsize=8)
def _vanp_functions(model_config: VANPConfig, train_config: VANPTrainConfig) -> VANPFunctions:
    import optax

    mc, tc = model_config, train_config
    coef = tc.coefficients
    pretext, policy_net, encoder = VANPPretext(mc), VANPPolicyNet(mc), FrameEncoder(mc)
    opt = optax.adamw(tc.learning_rate, weight_decay=tc.weight_decay)
    h, (ih, iw), p, b = mc.history, mc.image_hw, mc.pred_len, tc.batch_size

    def pretrain_init(key):
        k_init, k_drop, k_loop = jax.random.split(key, 3)
        frames = jnp.zeros((2, h, ih, iw, 3), jnp.uint8)
        params = pretext.init({"params": k_init, "dropout": k_drop}, frames, frames[:, 0],
                              jnp.zeros((2, p, 2), jnp.float32))["params"]
        return VANPPretrainState(params=params, opt_state=opt.init(params), key=jax.random.key_data(k_loop))

    def pretext_batch(data, idx):
        t = data.train
        return data.frames[t["history"][idx]], data.frames[t["goal_frame"][idx]], t["waypoints"][idx]

    def pretrain_step(state, data, key):
        k_idx, k_drop = jax.random.split(key)
        idx = jax.random.randint(k_idx, (b,), 0, _count(data.train))
        frames, goal_frame, wps = pretext_batch(data, idx)

        def loss_fn(params):
            zv, za, zg = pretext.apply({"params": params}, frames, goal_frame, wps, train=True,
                                       rngs={"dropout": k_drop})
            return pretext_loss(zv, za, zg, coef)

        (_, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        info["pretext/grad_norm"] = optax.tree.norm(grads)
        return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state), info

    def pretrain_call(state, data):
        loop_key, call_key = jax.random.split(jax.random.wrap_key_data(state.key))
        keys = jax.random.split(call_key, tc.steps_per_call)
        state, info = jax.lax.scan(lambda s, k: pretrain_step(s, data, k), state, keys)
        return state.replace(key=jax.random.key_data(loop_key)), _mean_info(info)

    def pretrain_eval(params, data):
        v = data.val
        mask = v.get("valid")
        zv, za, zg = pretext.apply({"params": params}, data.frames[v["history"]], data.frames[v["goal_frame"]],
                                   v["waypoints"], train=False, mask=mask)
        loss, info = pretext_loss(zv, za, zg, coef, mask)
        return {"val/pretext_loss": loss, "val/goal_loss": info["pretext/goal_loss"],
                "val/action_loss": info["pretext/action_loss"]}

    def encode_bank(encoder_params, frames):
        # Chunks of 256 frames in one lax.map: the bank's activations never all live at once.
        n = frames.shape[0]
        pad = (-n) % 256
        chunks = jnp.concatenate([frames, jnp.zeros((pad,) + frames.shape[1:], frames.dtype)]).reshape(
            (-1, 256) + frames.shape[1:])
        out = jax.lax.map(lambda c: encoder.apply({"params": encoder_params}, c), chunks)
        return out.reshape(-1, mc.feature_size)[:n]

    def policy_init(key, encoder_params):
        k_init, k_drop, k_loop = jax.random.split(key, 3)
        params = policy_net.init({"params": k_init, "dropout": k_drop}, jnp.zeros((2, h, mc.feature_size)),
                                 jnp.zeros((2, 2)))["params"]
        return VANPPolicyState(encoder=encoder_params, params=params, opt_state=opt.init(params),
                               key=jax.random.key_data(k_loop))

    def policy_step(state, data, bank, key):
        k_idx, k_drop = jax.random.split(key)
        t = data.train
        idx = jax.random.randint(k_idx, (b,), 0, _count(t))
        feats = bank[t["history"][idx]]

        def loss_fn(params):
            wp, tmp = policy_net.apply({"params": params}, feats, t["goal"][idx], train=True, rngs={"dropout": k_drop})
            return downstream_loss(wp, t["waypoints"][idx], tmp, t["temporal"][idx], coef)

        (_, info), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        info["policy/grad_norm"] = optax.tree.norm(grads)
        return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state), info

    def policy_call(state, data, bank):
        loop_key, call_key = jax.random.split(jax.random.wrap_key_data(state.key))
        keys = jax.random.split(call_key, tc.steps_per_call)
        state, info = jax.lax.scan(lambda s, k: policy_step(s, data, bank, k), state, keys)
        return state.replace(key=jax.random.key_data(loop_key)), _mean_info(info)

    def policy_eval(params, data, bank):
        v = data.val
        wp, tmp = policy_net.apply({"params": params}, bank[v["history"]], v["goal"], train=False)
        mask = v.get("valid")
        m = waypoint_metrics(wp, v["waypoints"], mask)
        w = jnp.ones_like(tmp) if mask is None else mask.astype(jnp.float32)
        return {"val/waypoint_mse": m["waypoint_mse"], "val/ade": m["ade"], "val/fde": m["fde"],
                "val/temporal_mse": jnp.sum(w * (tmp - v["temporal"]) ** 2) / jnp.sum(w)}

    return VANPFunctions(pretrain_init=pretrain_init, pretrain_step=pretrain_step, pretrain_call=pretrain_call,
                         pretrain_eval=pretrain_eval, encode_bank=encode_bank, policy_init=policy_init,
                         policy_step=policy_step, policy_call=policy_call, policy_eval=policy_eval,
                         model_config=mc, train_config=tc)


def _host_row(step: int, info: dict) -> dict:
    return {"step": step, **{k: float(np.asarray(v)) for k, v in info.items()}}


def _run_phase(label: str, run, state, call, evaluate, steps: int, tc: VANPTrainConfig, *, step_offset: int,
               progress: bool, on_step, plot, loss_key: str):
    """One phase's host loop on `run` (a RunDir): resume, calls, validation, checkpoints, curves.
    Returns (state, history, step, stopped)."""
    state, history, step = run.resume_state(state)

    def save():
        run.checkpoint_state(step, state, history, plot)  # writes the curves too

    from halo_jax.training.run import progress_bar

    stopped = False
    with progress_bar(label, steps, step, "upd", progress) as update:
        while step < steps and not stopped:
            state, info = call(state)
            step += tc.steps_per_call
            row = _host_row(step, info)
            if evaluate is not None and step % tc.eval_every == 0:
                row.update({k: float(v) for k, v in evaluate(state).items()})
            history.append(row)
            stopped = bool(on_step(step_offset + step)) if on_step is not None else False
            update(step, f"loss {row[loss_key]:.4g}")
            if step % tc.checkpoint_every == 0 or step == steps or stopped:
                save()
    run.finish_state(step, state, history, plot)
    return state, history, step, stopped


def fit_vanp(data, out_dir, model_config: VANPConfig, train_config: VANPTrainConfig, *, progress: bool = True,
             on_step: Callable[[int], bool | None] | None = None, meta: dict | None = None, camera=None) -> dict:
    """Pre-train VANP and train its downstream policy on `data` (`VANPData`) in `out_dir`.

    Args:
      data: the samples (`halo_jax.vanp.data.build_vanp_data`).
      out_dir: the run directory: `pretrain/` and `policy/` phase runs (each resumed from its
        checkpoint when the configuration is the same, refused when not) and `vanp.msgpack`.
      model_config, train_config: the networks and the loops.
      on_step: the interruption hook (`halo_jax.training`): called with the global update count
        (pre-training, then pre-training + downstream) after each call; True checkpoints and stops.
      meta: extra fields recorded in config.json and the bundle's meta.
      camera: the `CameraConfig` of the frames' crop, recorded in the bundle (`export_vanp`).
    Returns:
      {"pretrain": history rows, "policy": history rows, "state": the policy state,
       "bundle": the bundle's path (None when stopped early), "step": updates done in all}.
    """
    from pathlib import Path

    from halo_jax.training.run import RunDir, check_out_dir
    from halo_jax.vanp.bundle import export_vanp
    from halo_jax.vanp.curves import plot_vanp_curves

    out = check_out_dir(out_dir)
    mc, tc = model_config, train_config
    if tuple(data.frames.shape[1:3]) != tuple(mc.image_hw):
        raise InputError(f"data: frames are {tuple(data.frames.shape[1:3])} px, the VANP config's image_hw "
                         f"is {tuple(mc.image_hw)}")
    fns = make_vanp_functions(mc, tc)
    ddata = VANPDeviceData.from_data(data, tc.val_max)
    base = {"model": mc.to_dict(), "train": dataclasses.asdict(tc), "data": data.meta, "meta": meta or {}}
    key = jax.random.key(tc.seed)
    k_pre, k_pol = jax.random.split(key)

    # --- phase 1: pre-training
    pre_run = RunDir(out / "pretrain", {**base, "phase": "pretrain"}, keep=tc.keep_checkpoints)
    pre_call = jax.jit(fns.pretrain_call, donate_argnums=0)
    pre_eval = jax.jit(fns.pretrain_eval)
    state = jax.jit(fns.pretrain_init)(k_pre)
    state, pre_hist, pre_step, stopped = _run_phase(
        "vanp pre-training", pre_run, state, lambda s: pre_call(s, ddata),
        (lambda s: pre_eval(s.params, ddata)) if ddata.val is not None else None, tc.pretrain_steps, tc,
        step_offset=0, progress=progress, on_step=on_step, plot=functools.partial(plot_vanp_curves, phase="pretrain"),
        loss_key="pretext/loss")
    if stopped:
        return {"pretrain": pre_hist, "policy": [], "state": state, "bundle": None, "step": pre_step}

    # --- phase 2: the downstream policy on the frozen encoder
    encoder_params = state.params["frame_encoder"]
    bank = jax.jit(fns.encode_bank)(encoder_params, ddata.frames)
    pol_run = RunDir(out / "policy", {**base, "phase": "policy"}, keep=tc.keep_checkpoints)
    pol_call = jax.jit(fns.policy_call, donate_argnums=0)
    pol_eval = jax.jit(fns.policy_eval)
    pstate = jax.jit(fns.policy_init)(k_pol, encoder_params)
    pstate, pol_hist, pol_step, stopped = _run_phase(
        "vanp policy", pol_run, pstate, lambda s: pol_call(s, ddata, bank),
        (lambda s: pol_eval(s.params, ddata, bank)) if ddata.val is not None else None, tc.policy_steps, tc,
        step_offset=tc.pretrain_steps, progress=progress, on_step=on_step,
        plot=functools.partial(plot_vanp_curves, phase="policy"), loss_key="policy/loss")
    bundle = None
    if not stopped and pol_step >= tc.policy_steps:
        last = [r for r in pol_hist if "val/ade" in r]
        bundle = export_vanp(Path(out) / "vanp.msgpack", pstate.encoder, pstate.params, mc, meta={
            "pretrain_steps": pre_step, "policy_steps": pol_step, "seed": tc.seed, **(meta or {}),
            "val": {k: v for k, v in (last[-1] if last else {}).items() if k.startswith("val/")}}, camera=camera)
    return {"pretrain": pre_hist, "policy": pol_hist, "state": pstate, "bundle": bundle,
            "step": pre_step + pol_step}


def fit_vanp_episodes(episode_dirs, out_dir, model_config: VANPConfig, train_config: VANPTrainConfig, *,
                      tconfig=None, transform=None, progress: bool = True,
                      on_step: Callable[[int], bool | None] | None = None, meta: dict | None = None,
                      camera=None) -> dict:
    """`fit_vanp` on episode directories: reads them (`halo_jax.vanp.data.load_vanp_data` with the
    policies' `TransitionConfig` `tconfig` and the frame `transform`) and trains both phases.
    Returns `fit_vanp`'s dict plus "samples": {"train": N, "val": N}."""
    from halo_jax.vanp.data import load_vanp_data

    data = load_vanp_data(episode_dirs, model_config, tconfig, transform=transform)
    out = fit_vanp(data, out_dir, model_config, train_config, progress=progress, on_step=on_step, meta=meta,
                   camera=camera)
    out["samples"] = {"train": int(len(data.train["history"])), "val": int(len(data.val["history"]))}
    return out
