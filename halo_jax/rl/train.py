"""Offline-RL training: one pure `train(key, hparams)`, and the host run that drives its pieces.

    make_policy_functions(config, nets, algo_config, grid) -> PolicyTrainFunctions with
      init(key, hparams) -> PolicyRunState         one seed's agent and loop key
      call(run_state, data) -> (run_state, info)   K updates (one lax.scan), info the nan-mean
                                                   over them per metric (TD3-BC's skipped actor
                                                   steps are NaN)
      evaluate(agent, data) -> val metrics         validation action error and open-loop Frechet
    make_policy_train(config, nets, data) -> train(key, hparams) -> (agent, metrics)
      the whole run as nested lax.scans (evaluation periods of `eval_every` updates, calls of K
      updates, updates); pure, so `jax.jit(jax.vmap(train))` trains several seeds or
      hyperparameter settings at once (purejaxrl's make_train).

`fit_policy` drives the same `call` and `evaluate` from the host, one call at a time, for the
progress bar, metrics.jsonl, curves.png and orbax checkpoints (`halo_jax.training.run.RunDir`: the
same resume rule as the reward model's). Every call's key is split from the run state's loop key,
so a resumed run continues with exactly the numbers it would have produced without stopping.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.rl.bc import BCConfig, bc_update_k, init_bc
from halo_jax.rl.common import Networks, network_bank
from halo_jax.rl.iql import ACTOR_SCHEDULES, IQLConfig, init_iql, iql_update_k
from halo_jax.rl.td3bc import TD3BCConfig, init_td3bc, td3bc_update_k
from halo_jax.training.run import RunDir, load_checkpoint, progress_bar

__all__ = ["PolicyTrainConfig", "PolicyData", "PolicyRunState", "PolicyTrainFunctions", "make_policy_functions",
           "make_policy_train", "default_policy_hparams", "validation_metrics", "fit_policy", "per_seed_data",
           "load_checkpoint", "ALGOS"]


ALGOS = ("iql", "td3bc", "bc")


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig:
    """The run's loop (static).

    Attributes:
      algo: 'iql', 'td3bc' or 'bc' (behaviour cloning, `halo_jax.rl.bc`: a diagnostic).
      steps: updates per seed (CORL: 1e6; ours: 100k, the data sets are far smaller than D4RL's).
      batch_size: transitions per update (CORL: 256).
      updates_per_call: K, updates per jitted call (one lax.scan; ours: 100). steps must be a multiple.
      seeds: seeds trained together in one vmap (ours: (0,)); `fit_policy` may give each seed
        its own rewards (the benchmark: HALO seed s on reward model s's relabelling).
      eval_every: updates between validations (multiple of K; ours: 1000).
      checkpoint_every: updates between orbax checkpoints (multiple of K; ours: 5000); one is
        always written at the end.
      keep_checkpoints: how many checkpoints orbax keeps (ours: 2).
      val_max: validation transitions evaluated (the first ones; ours: 2048).
      micro_batch: frames per chunk of the critics' gradient, passed to the algorithm's config
        (None: sized from the networks on CPU, the whole batch on a GPU; 0: the whole batch).
      actor_schedule: the IQL actor's learning-rate schedule, passed to `IQLConfig.schedule`:
        'cosine' (CORL), 'warm_restarts' (the paper appendix's CosineAnnealingWarmRestarts) or
        'constant'. TD3-BC keeps its constant rate, BC its cosine decay.
      alpha: TD3-BC's weight of the Q term, lambda = alpha / mean|Q|, passed to
        `TD3BCConfig.alpha` (CORL: 2.5, the default and the paper preset's; the demo and
        standard presets: 0.1, ours; IQL and BC do not read it). On our small returns 2.5 lets
        the actor leave the recorded actions (docs/benchmark.md, "Why TD3-BC did not drive").
      beta: IQL's inverse temperature of the advantage weights exp(beta A), passed to
        `IQLConfig.beta` (CORL and the IQL paper's locomotion value: 3; TD3-BC and BC do not
        read it).
      grid_actor: IQL's actor regresses on every grid candidate, each weighted by its own
        advantage (`IQLConfig.grid_actor`, ours; off: CORL's IQL). Needs transitions with grid
        actions (`TransitionConfig.grid_augmentation`); TD3-BC and BC do not read it.
    """

    algo: str = "iql"
    steps: int = 100_000
    batch_size: int = 256
    updates_per_call: int = 100
    seeds: tuple[int, ...] = (0,)
    eval_every: int = 1000
    checkpoint_every: int = 5000
    keep_checkpoints: int = 2
    val_max: int = 2048
    micro_batch: int | None = None
    actor_schedule: str = "cosine"
    alpha: float = TD3BCConfig.alpha
    beta: float = IQLConfig.beta
    grid_actor: bool = False

    def __post_init__(self):
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if self.algo not in ALGOS:
            raise InputError(f"--algo: expected one of {', '.join(ALGOS)}, got {self.algo!r}")
        k = self.updates_per_call
        if k < 1:
            raise InputError(f"--updates-per-call: must be >= 1, got {k}")
        if self.batch_size < 1:
            raise InputError(f"--batch-size: must be >= 1, got {self.batch_size}")
        for name in ("steps", "eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if v <= 0 or v % k:
                raise InputError(f"--{name.replace('_', '-')}: must be a positive multiple of --updates-per-call ({k}), got {v}")
        if not self.seeds:
            raise InputError("--seeds: give at least one seed")
        if self.micro_batch is not None and self.micro_batch < 0:
            raise InputError(f"--micro-batch: must be >= 0 (0 = the whole batch), got {self.micro_batch}")
        if not (math.isfinite(self.alpha) and self.alpha > 0):
            raise InputError(f"--alpha: must be a positive number, got {self.alpha}")
        if not (math.isfinite(self.beta) and self.beta > 0):
            raise InputError(f"--beta: must be a positive number, got {self.beta}")
        if self.actor_schedule not in ACTOR_SCHEDULES:
            raise InputError(f"--actor-schedule: expected one of {', '.join(ACTOR_SCHEDULES)}, "
                             f"got {self.actor_schedule!r}")


class PolicyData(struct.PyTreeNode):
    """The device arrays a run reads (a pytree, passed to the jitted functions as an argument).

    train / val: `OfflineData.device_arrays` of the training and (the first `val_max`) validation
    transitions (val None without a validation split); bank: (F, P, d_e) features; future:
    (N, S+1, 2) recorded paths of the validation transitions; has_future: (N,) bool.
    """

    train: dict
    bank: jnp.ndarray
    val: dict | None = None
    future: jnp.ndarray | None = None
    has_future: jnp.ndarray | None = None

    @classmethod
    def from_offline(cls, data, val_max: int, network_config=None) -> "PolicyData":
        """From an `OfflineData` (InputError without training transitions). With the networks'
        config the bank is what they read (`halo_jax.rl.common.network_bank`: pooled once for
        pooled critics)."""
        if len(data.train) == 0:
            raise InputError("episodes: no training transitions (every episode went to validation?)")
        bank = jnp.asarray(data.bank) if network_config is None else jnp.asarray(network_bank(data.bank, network_config))
        n_val = min(len(data.val), val_max)
        if not n_val:
            return cls(train=data.device_arrays("train"), bank=bank)
        return cls(train=data.device_arrays("train"), bank=bank,
                   val={k: v[:n_val] for k, v in data.device_arrays("val").items()},
                   future=jnp.asarray(data.val.future[:n_val]), has_future=jnp.asarray(data.val.has_future[:n_val]))


class PolicyRunState(struct.PyTreeNode):
    """One seed's loop state: the agent and the raw key data the next call's key is split from."""

    agent: Any
    key: jnp.ndarray


class PolicyTrainFunctions(NamedTuple):
    """The pure pieces of a policy run (see the module docstring); one seed each, vmap them."""

    init: Callable
    call: Callable
    evaluate: Callable
    algo_config: Any
    nets: Networks
    config: PolicyTrainConfig


def validation_metrics(actor_params, nets: Networks, val: dict, bank, future, has_future, horizon_s: float,
                       dt: float):
    """Mean-action errors vs the recorded action and open-loop Frechet of the 3-s paths.

    val: device arrays of the validation transitions; future: (N, S+1, 2) recorded paths in the
    frame of t; has_future: (N,) bool. Returns a dict of scalars: `val/action_error` (mean L2 in
    normalised units), `val/v_mae` (m/s), `val/w_mae` (rad/s), `val/frechet` (m).
    """
    from halo_jax.geometry import rollout_unicycle
    from halo_jax.metrics import discrete_frechet

    feats = bank[val["frame"]]
    mean, _ = nets.policy.apply(actor_params, feats, val["goal"])
    scale = nets.config.action_scale
    err = jnp.sqrt(jnp.sum((mean - val["action"]) ** 2, axis=-1))
    phys_pred, phys_rec = scale.denormalize(mean), scale.denormalize(val["action"])
    paths = jax.vmap(lambda a: rollout_unicycle(a, horizon_s, dt)[:, :2])(phys_pred)
    fr = jax.vmap(discrete_frechet)(paths, future)
    w = has_future.astype(jnp.float32)
    return {"val/action_error": jnp.mean(err), "val/v_mae": jnp.mean(jnp.abs(phys_pred[:, 0] - phys_rec[:, 0])),
            "val/w_mae": jnp.mean(jnp.abs(phys_pred[:, 1] - phys_rec[:, 1])),
            "val/frechet": jnp.sum(fr * w) / jnp.maximum(jnp.sum(w), 1.0)}


def _algo_config(config: PolicyTrainConfig, algo_config):
    if algo_config is not None:
        return algo_config
    if config.algo == "iql":
        return IQLConfig(max_steps=config.steps, micro_batch=config.micro_batch, schedule=config.actor_schedule,
                         beta=config.beta, grid_actor=config.grid_actor)
    if config.algo == "bc":
        return BCConfig(max_steps=config.steps)
    return TD3BCConfig(micro_batch=config.micro_batch, alpha=config.alpha)


def default_policy_hparams(config: PolicyTrainConfig, algo_config=None) -> dict:
    """The traced hyperparameters at the algorithm config's values (dict of float32 scalars)."""
    return _algo_config(config, algo_config).hparams()


@functools.lru_cache(maxsize=8)
def make_policy_functions(config: PolicyTrainConfig, nets: Networks, algo_config=None, grid: int = 0, *,
                          horizon_s: float = 3.0, dt: float = 0.1) -> PolicyTrainFunctions:
    """init / call / evaluate for `config.algo`, one seed each (cached: equal arguments give the
    same functions, so their jitted versions compile once per process)."""
    ac = _algo_config(config, algo_config)
    if getattr(ac, "grid_actor", False) and not grid:
        raise InputError("grid_actor: IQL's actor over the grid's candidates needs transitions with grid "
                         "actions (TransitionConfig.grid_augmentation)")
    init_agent = {"iql": init_iql, "td3bc": init_td3bc, "bc": init_bc}[config.algo]
    update_k = {"iql": iql_update_k, "td3bc": td3bc_update_k, "bc": bc_update_k}[config.algo]

    def init(key, hparams):
        k_agent, k_loop = jax.random.split(key)
        agent = init_agent(k_agent, ac, nets, grid, hparams)
        return PolicyRunState(agent=agent, key=jax.random.key_data(k_loop))

    def call(state: PolicyRunState, data: PolicyData):
        loop_key, call_key = jax.random.split(jax.random.wrap_key_data(state.key))
        agent, info = update_k(state.agent, data.train, data.bank, call_key, k=config.updates_per_call,
                               batch_size=config.batch_size)
        info = {k: jnp.nanmean(v, axis=0) for k, v in info.items()}
        return PolicyRunState(agent=agent, key=jax.random.key_data(loop_key)), info

    def evaluate(agent, data: PolicyData):
        return validation_metrics(agent.actor, nets, data.val, data.bank, data.future, data.has_future, horizon_s, dt)

    return PolicyTrainFunctions(init=init, call=call, evaluate=evaluate, algo_config=ac, nets=nets, config=config)


def _grid(data) -> int:
    return 0 if data.train.grid_actions is None else int(data.train.grid_actions.shape[1])


def make_policy_train(config: PolicyTrainConfig, networks: Networks, data, algo_config=None) -> Callable:
    """The whole run in-graph: `train(key, hparams) -> (agent, metrics)`, pure, jittable, vmappable.

    Args:
      config: the loop (steps, K, eval_every; `seeds` is the host run's business, not used here).
      networks: the networks; data: an `OfflineData` (copied to the device once).
      algo_config: IQLConfig / TD3BCConfig (default: the paper's, as `fit_policy`).
    Returns:
      train(key, hparams): key a typed PRNG key (one seed), hparams `default_policy_hparams`'s
      dict (traced: vmap over it to sweep). It returns the final agent and
      {"train": {metric: (steps // K,) nan-means per call}, "val": {metric: (steps // eval_every,)}}
      ("val" empty without validation transitions).
    """
    fns = make_policy_functions(config, networks, algo_config, _grid(data))
    pdata = PolicyData.from_offline(data, config.val_max, networks.config)
    k = config.updates_per_call
    per_eval, n_evals = config.eval_every // k, config.steps // config.eval_every
    rest = (config.steps - n_evals * config.eval_every) // k

    def calls(state, n):
        return jax.lax.scan(lambda s, _: fns.call(s, pdata), state, None, length=n)

    def period(state, _):
        state, info = calls(state, per_eval)
        val = fns.evaluate(state.agent, pdata) if pdata.val is not None else {}
        return state, (info, val)

    def train(key, hparams):
        state = fns.init(key, hparams)
        state, (info, val) = jax.lax.scan(period, state, None, length=n_evals)
        info = jax.tree.map(lambda x: x.reshape(n_evals * per_eval, *x.shape[2:]), info)
        if rest:
            state, tail = calls(state, rest)
            info = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), info, tail)
        return state.agent, {"train": info, "val": val}

    train.functions = fns
    return train


def _rows(step: int, seeds, info: dict) -> list[dict]:
    """Per-seed history rows of a call's (S,) metrics (NaN -> None: TD3-BC's skipped actor steps)."""
    host = {k: np.asarray(v) for k, v in info.items()}
    return [{"step": step, "seed": s, **{k: (float(v[i]) if np.isfinite(v[i]) else None) for k, v in host.items()}}
            for i, s in enumerate(seeds)]


def per_seed_data(pdata: PolicyData, rewards, grid_rewards=None):
    """`pdata` with per-seed training rewards, and the `in_axes` that vmap it over seeds.

    rewards: (S, N) training rewards, row s for seed s (the transitions are shared; only the
    relabelling differs); grid_rewards: (S, N, G) with grid augmentation, else None. Only these
    leaves carry the seed axis: the feature bank and every other array are shared by the seeds.
    """
    train = dict(pdata.train)
    axes = {k: None for k in train}
    train["reward"], axes["reward"] = jnp.asarray(rewards, jnp.float32), 0
    if "grid_rewards" in train:
        if grid_rewards is None:
            raise InputError("rewards: the transitions have grid actions; give per-seed grid rewards too")
        train["grid_rewards"], axes["grid_rewards"] = jnp.asarray(grid_rewards, jnp.float32), 0
    return pdata.replace(train=train), PolicyData(train=axes, bank=None, val=None, future=None, has_future=None)


@functools.lru_cache(maxsize=16)
def _jitted(fns: PolicyTrainFunctions, per_seed_keys: tuple | None):
    """The seed-vmapped, jitted init / call / evaluate, one set per (functions, data layout): every
    run of the same algorithm and shapes in a process reuses one compilation (the benchmark's
    HALO, HER and oracle runs), with or without the persistent compilation cache."""
    axes = None
    if per_seed_keys is not None:
        mapped = ("reward", "grid_rewards")
        axes = PolicyData(train={k: (0 if k in mapped else None) for k in per_seed_keys}, bank=None, val=None,
                          future=None, has_future=None)
    return (jax.jit(jax.vmap(fns.init, in_axes=(0, None))),
            jax.jit(jax.vmap(fns.call, in_axes=(0, axes)), donate_argnums=0),
            jax.jit(jax.vmap(fns.evaluate, in_axes=(0, None))))


def fit_policy(data, out_dir, config: PolicyTrainConfig, nets: Networks, algo_config=None, *,
               transition_meta: dict | None = None, progress: bool = True,
               on_step: Callable[[int], bool | None] | None = None, rewards=None, grid_rewards=None) -> dict:
    """Train `len(config.seeds)` agents on `data` (`OfflineData`) in the run directory `out_dir`.

    Args:
      data: relabelled `halo_jax.rl.transitions.OfflineData`.
      out_dir: run directory (`halo_jax.training.run`): a directory holding a checkpoint of the
        same configuration is resumed from it; of another configuration, refused (InputError).
      config, nets, algo_config: the loop, the networks and the algorithm's hyperparameters.
      transition_meta: recorded in config.json (how the data were made).
      on_step: the interruption hook (`halo_jax.training`): called with the global update count
        after each call of K updates; returning True checkpoints and stops.
      rewards: None (every seed trains on `data`'s rewards) or (len(seeds), N_train) per-seed
        training rewards for the same transitions (grid_rewards: (S, N_train, G) with grid
        augmentation); the seeds still train in one vmap (`per_seed_data`).
    Returns:
      {"agents": the seed-stacked agent pytree, "history": rows, "functions", "step", "bundles"}.
    """
    from halo_jax.viz.curves import plot_policy_curves

    pdata = PolicyData.from_offline(data, config.val_max, nets.config)
    grid = _grid(data)
    # The seeds are no part of the per-seed functions (they only pick the init keys): runs that
    # differ only in their seeds share one set of functions, so one trace and one compilation.
    fns = make_policy_functions(dataclasses.replace(config, seeds=(0,)), nets, algo_config, grid)
    seeds = config.seeds
    data_axes = None
    if rewards is not None:
        rewards = np.asarray(rewards, np.float32)
        if rewards.shape != (len(seeds), len(data.train)):
            raise InputError(f"rewards: expected ({len(seeds)}, {len(data.train)}) per-seed training rewards, "
                             f"got {rewards.shape}")
        if not np.isfinite(rewards).all():
            raise InputError("rewards: non-finite per-seed rewards")
        pdata, data_axes = per_seed_data(pdata, rewards, grid_rewards)
    hparams = fns.algo_config.hparams()
    run = RunDir(out_dir, {"train": dataclasses.asdict(config), "algo": dataclasses.asdict(fns.algo_config),
                           "networks": nets.config.to_dict(), "data": data.meta, "transitions": transition_meta or {},
                           "grid": grid, "per_seed_rewards": rewards is not None}, keep=config.keep_checkpoints)
    init, call, evaluate = _jitted(fns, tuple(pdata.train) if data_axes is not None else None)
    state = init(jax.vmap(jax.random.key)(jnp.asarray(seeds)), hparams)
    state, history, step = run.resume_state(state)

    def plot(h, path):
        plot_policy_curves(h, path, config.algo)

    def save():
        run.checkpoint_state(step, state, history, plot)

    hooked = False
    with progress_bar(f"train-policy {config.algo}", config.steps, step, "upd", progress) as update:
        while step < config.steps and not hooked:
            state, info = call(state, pdata)
            step += config.updates_per_call
            rows = _rows(step, seeds, info)
            if pdata.val is not None and step % config.eval_every == 0:
                for i, r in enumerate(rows):
                    r.update({m: float(v[i]) for m, v in evaluate(state.agent, pdata).items()})
            history.extend(rows)
            hooked = bool(on_step(step)) if on_step is not None else False
            update(step, f"critic {rows[0].get('critic/loss') or float('nan'):.4g}")
            if step % config.checkpoint_every == 0 or step == config.steps or hooked:
                save()
    run.finish_state(step, state, history, plot)
    bundles = []
    agents = state.agent
    if step >= config.steps:
        from halo_jax.export import export_policy

        for i, s in enumerate(seeds):
            actor = jax.tree.map(lambda x: np.asarray(x[i]), agents.actor)
            last = [h for h in history if h["seed"] == s and "val/action_error" in h]
            bundles.append(export_policy(run.path / f"policy_seed{s}.msgpack", actor, nets.config, meta={
                "algo": config.algo, "seed": s, "step": step, "reward": data.meta.get("reward"),
                "val": {k: v for k, v in (last[-1] if last else {}).items() if k.startswith("val/")}}))
    return {"agents": agents, "history": history, "functions": fns._replace(config=config), "step": step,
            "bundles": bundles}
