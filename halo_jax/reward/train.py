"""Reward-model training: one jitted step, two data paths, early stopping, exact resume.

Pieces (all pure functions of arrays and a frozen `RewardTrainConfig`):

* `make_functions(config, n_train, n_val)` -> `TrainFunctions`: `init(key, hparams, sample)`,
  `step(state, batch, key) -> (state, metrics)`, `eval_sums(params, hparams, batch, valid)`,
  `end_epoch(state, train_sums, n_steps, last_lr, val_sums) -> (state, row)` (the epoch's means,
  validation and early stopping), `permutation(key, epoch)`, `step_key(key, step)`.
* `make_reward_train(config, data) -> train(key, hparams)`: the in-graph path. The dataset lives
  on the device, epochs and steps are nested `lax.scan`s over `step`, then `eval_sums` and
  `end_epoch` (after `patience` epochs without improvement the updates are masked off), so the
  whole run is one pure function: `jax.jit(jax.vmap(train))` trains K configurations at once
  (`sweep.py`).
* `fit_reward(config, dataset, out_dir, ...)`: the host-driven run the CLI uses, calling the same
  `step`, `eval_sums` and `end_epoch`, jitted. Batches come from the device copy (in-graph data)
  or are gathered from the memory-mapped features by a background prefetch thread (streamed
  data). It shards every batch over all local devices (data parallel, `jax.sharding`) and keeps
  its run directory with `halo_jax.training.run.RunDir` (config.json, metrics.jsonl, curves.png,
  orbax checkpoints every `checkpoint_every` steps and at the end, the resume rule). A resumed run
  ends with the same parameters as one that never stopped: every random choice is a function of
  the run key and the global step or epoch, and the checkpoint holds the whole loop state.

Hyperparameters that sweeps vary (learning rate, weight decay, lambda_1..3) are a dict of float32
arrays `hparams` carried in the state; everything shaped is static in the config.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from halo_jax.errors import InputError
from halo_jax.losses import LossWeights, halo_loss
from halo_jax.metrics import kendall_tau, top1_accuracy
from halo_jax.nn.reward_model import RewardModel, RewardModelConfig, train_bytes_per_frame
from halo_jax.reward.dataset import DatasetConfig, PreferenceDataset, RewardBatch
from halo_jax.training.microbatch import accumulate, auto_micro_batch, combine_info, merge, num_chunks
from halo_jax.training.prefetch import prefetched
from halo_jax.training.run import RunDir, load_checkpoint, progress_bar

__all__ = [
    "RewardTrainConfig", "TrainState", "TrainFunctions", "default_reward_hparams", "make_functions",
    "make_reward_train", "lr_schedule", "fit_reward", "load_checkpoint", "batch_size_for", "loss_weights",
    "HPARAM_NAMES", "load_init_params", "restart_config", "fit_reward_two_stage", "stage_history",
]

HPARAM_NAMES = ("learning_rate", "weight_decay", "diversity_weight", "l2_weight", "focal_weight")


@dataclasses.dataclass(frozen=True)
class RewardTrainConfig:
    """Everything static about a reward-model training run.

    Attributes:
      model: the model's shapes (`RewardModelConfig`).
      data: how episodes become the dataset (`DatasetConfig`, incl. the 20% by-episode split).
      loss: default loss weights and constants (`LossWeights`: lambda_1 2.0, lambda_2 0.01,
        lambda_3 0.05 from the paper); the weights are also hparams (traced, sweepable).
      learning_rate: AdamW peak learning rate (paper: 2e-4); default of hparams['learning_rate'].
      weight_decay: AdamW decoupled weight decay (paper: 1e-3).
      batch_size: frames per step, each with its 25 actions (paper: 256). Smaller datasets use
        all their training frames, rounded down to a multiple of the device count.
      epochs: training epochs (paper: 200).
      warmup_epochs: linear warm-up from warmup_start x lr to lr (paper: 3 epochs).
      warmup_start: learning-rate fraction the warm-up starts from (ours: 0.01).
      t0_epochs: first cosine cycle of the warm restarts (paper: T_0 = 25 epochs).
      t_mult: cycle growth factor (paper: T_mult = 2).
      lr_min_fraction: floor of each cosine cycle as a fraction of lr (ours: 0, PyTorch's eta_min).
      patience_epochs: early stopping: stop after this many epochs without a new best validation
        loss (paper: early stopping, patience unstated; ours: 25, one first cycle).
      min_delta: improvement below this does not count (ours: 0).
      eval_batch_size: frames per validation chunk (ours: 256).
      checkpoint_every: steps between orbax checkpoints (ours: 500); one is always written at the end.
      keep_checkpoints: checkpoints kept (ours: 3).
      dropout_rng: PRNG implementation of the per-step dropout key (ours: 'rbg'; 'threefry2x32'
        uses the run key as is). Each dropout layer draws 64 bits from it and hashes them with
        the element index (`halo_jax.nn.cpu_kernels.hash_dropout`), so the choice costs nothing
        per element either way.
      micro_batch: frames per gradient chunk (ours: None = on CPU as many frames as fit 128 MiB
        of activations, 4 for the paper's model; the whole batch on a GPU; 0 = the whole batch).
        The step takes the batch's mean gradient over chunks of this many frames in a
        `lax.scan` (`halo_jax.training.microbatch`): the same gradient up to float rounding, with one
        chunk's activations in memory instead of the batch's, which on CPU avoids re-faulting a
        1.8 GB buffer per step (~20% faster at B = 64). Each chunk draws its own dropout masks.
      prefetch: batches the streamed path's host thread keeps ready (ours: 2).
      plot_every: epochs between redraws of curves.png (ours: 10; at the end too, unless the last epoch redrew it).
      init_from: run directory of a finished reward run whose best validation parameters this
        run starts from, with a fresh optimiser and schedule (the appendix's two-stage training:
        a warm-up phase, then a restart at a lower learning rate; ours: None = fresh parameters).
        `load_init_params` checks the run; `restart_config` derives a stage-2 config.
    """

    model: RewardModelConfig = RewardModelConfig()
    data: DatasetConfig = DatasetConfig()
    loss: LossWeights = LossWeights()
    learning_rate: float = 2e-4
    weight_decay: float = 1e-3
    batch_size: int = 256
    epochs: int = 200
    warmup_epochs: int = 3
    warmup_start: float = 0.01
    t0_epochs: int = 25
    t_mult: int = 2
    lr_min_fraction: float = 0.0
    patience_epochs: int = 25
    min_delta: float = 0.0
    eval_batch_size: int = 256
    checkpoint_every: int = 500
    keep_checkpoints: int = 3
    dropout_rng: str = "rbg"
    micro_batch: int | None = None
    prefetch: int = 2
    plot_every: int = 10
    init_from: str | None = None

    def __post_init__(self):
        if self.micro_batch is not None and self.micro_batch < 0:
            raise InputError(f"--micro-batch: must be >= 0 (0 = the whole batch), got {self.micro_batch}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["data"] = self.data.to_dict()  # its options of ours only where set
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RewardTrainConfig":
        from halo_jax.nn.reward_model import ActionGridConfig

        d = dict(d)
        model = RewardModelConfig.from_dict(d.pop("model", {}))
        data = dict(d.pop("data", {}))
        grid = ActionGridConfig.from_dict(data.pop("grid", {}))
        data = DatasetConfig(grid=grid, **data)
        loss = LossWeights(**d.pop("loss", {}))
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(model=model, data=data, loss=loss, **{k: v for k, v in d.items() if k in names})


def default_reward_hparams(config: RewardTrainConfig) -> dict[str, jnp.ndarray]:
    """The traced hyperparameters at the config's (paper) values: a dict of float32 scalars."""
    return {
        "learning_rate": jnp.float32(config.learning_rate),
        "weight_decay": jnp.float32(config.weight_decay),
        "diversity_weight": jnp.float32(config.loss.diversity),
        "l2_weight": jnp.float32(config.loss.l2),
        "focal_weight": jnp.float32(config.loss.focal),
    }


class TrainState(flax.struct.PyTreeNode):
    """Whole training state (a pytree; checkpointed as is).

    step/epoch: int32 counters (optimiser steps taken, epochs finished); params / opt_state;
    hparams: the traced hyperparameters; best_params / best_val / best_epoch: early stopping's
    best validation loss so far and its parameters; bad_epochs: epochs since it improved;
    stopped: bool, True once patience ran out (further updates are no-ops).
    """

    step: jnp.ndarray
    epoch: jnp.ndarray
    params: Any
    opt_state: Any
    hparams: dict
    best_params: Any
    best_val: jnp.ndarray
    best_epoch: jnp.ndarray
    bad_epochs: jnp.ndarray
    stopped: jnp.ndarray


def lr_schedule(config: RewardTrainConfig, steps_per_epoch: int) -> Callable:
    """Unit learning-rate multiplier per step: linear warm-up, then SGDR (cosine warm restarts).

    Built from optax schedules: `join_schedules([linear warm-up, sgdr_schedule(cycles)])`, cycles
    of T_0, T_0 T_mult, T_0 T_mult^2 ... epochs until the run's end. Multiply by hparams lr.
    """
    spe = int(steps_per_epoch)
    warm = max(0, config.warmup_epochs * spe)
    total = config.epochs * spe
    cycles, length, covered = [], config.t0_epochs * spe, warm
    while covered < total or not cycles:
        cycles.append(dict(init_value=1.0, peak_value=1.0, warmup_steps=0, decay_steps=max(1, length),
                           end_value=config.lr_min_fraction))
        covered += max(1, length)
        length *= config.t_mult
    restarts = optax.sgdr_schedule(cycles)
    if warm == 0:
        return restarts
    warmup = optax.linear_schedule(config.warmup_start, 1.0, warm)
    return optax.join_schedules([warmup, restarts], [warm])


def batch_size_for(config: RewardTrainConfig, n_train: int, n_devices: int = 1) -> int:
    """Frames per step: config.batch_size, capped at the training set, a multiple of n_devices."""
    b = min(config.batch_size, n_train)
    b -= b % n_devices
    if b <= 0:
        raise InputError(f"batch_size: {min(config.batch_size, n_train)} frames per step (of {n_train} training "
                         f"frames) cannot be split over {n_devices} devices")
    return b


class TrainFunctions(NamedTuple):
    """The pure pieces of training for one (config, dataset size); see the module docstring."""

    model: RewardModel
    batch_size: int
    steps_per_epoch: int
    eval_batch_size: int
    n_eval_chunks: int
    schedule: Callable
    init: Callable
    micro_batch: int
    step: Callable
    eval_sums: Callable
    finish_epoch: Callable
    end_epoch: Callable
    permutation: Callable
    step_key: Callable


def loss_weights(base: LossWeights, hp: dict) -> LossWeights:
    """The loss weights with the (traced) lambdas of `hparams`."""
    return base.replace(diversity=hp["diversity_weight"], l2=hp["l2_weight"], focal=hp["focal_weight"])


def _frame_metrics(rewards, batch, hp, weights: LossWeights):
    """Per-frame loss terms and ranking metrics: dict of (B,) arrays."""
    def one(r, a, rk, t):
        _, info = halo_loss(r[None], a[None], rk[None], t[None], loss_weights(weights, hp))
        info = dict(info)
        info["rank/top1"] = top1_accuracy(r[None], rk[None])
        info["rank/kendall_tau"] = kendall_tau(r, rk)
        return info

    return jax.vmap(one)(rewards, batch.actions, batch.rankings, batch.targets)


def make_functions(config: RewardTrainConfig, n_train: int, n_val: int, n_devices: int = 1) -> TrainFunctions:
    """Build the step, evaluation and early-stopping functions for a dataset of this size.

    Cached: equal arguments give the same functions, so the runs of one configuration in a
    process (a resume, a restart, a second stage) trace and compile them once. `init_from` is no
    part of them (it only says where `fit_reward` takes its starting parameters from)."""
    return _make_functions(dataclasses.replace(config, init_from=None), n_train, n_val, n_devices)


@functools.lru_cache(maxsize=16)
def _make_functions(config: RewardTrainConfig, n_train: int, n_val: int, n_devices: int) -> TrainFunctions:
    model = RewardModel(config.model)
    bsz = batch_size_for(config, n_train, n_devices)
    spe = max(1, n_train // bsz)
    ebs = max(1, min(config.eval_batch_size, max(n_val, 1)))
    n_chunks = 0 if n_val == 0 else math.ceil(n_val / ebs)
    schedule = lr_schedule(config, spe)
    tx = optax.inject_hyperparams(optax.adamw)(learning_rate=config.learning_rate, weight_decay=config.weight_decay)
    weights = config.loss

    def init(key, hparams, sample, params=None, best_val=None):
        """TrainState at step 0; `sample` is a batch (only its shapes matter).

        params: None draws fresh parameters from `key`; given (another run's best, say), the run
        starts from them with a fresh optimiser state and schedule, and they are the best so far
        with validation loss `best_val` (None: +inf), so a restart that never improves on its
        starting point keeps it (`best_epoch` stays -1)."""
        hparams = {k: jnp.asarray(hparams[k], jnp.float32) for k in HPARAM_NAMES}
        if params is None:
            params = model.init(key, sample.features[:1], sample.actions[:1])["params"]
        else:
            params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
        best_val = jnp.float32(jnp.inf) if best_val is None else jnp.asarray(best_val, jnp.float32)
        return TrainState(step=jnp.int32(0), epoch=jnp.int32(0), params=params, opt_state=tx.init(params),
                          hparams=hparams, best_params=params, best_val=best_val,
                          best_epoch=jnp.int32(-1), bad_epochs=jnp.int32(0), stopped=jnp.bool_(False))

    def loss_fn(params, batch, key, hp):
        rewards = model.apply({"params": params}, batch.features, batch.actions, train=True,
                              rngs={"dropout": key})
        loss, info = halo_loss(rewards, batch.actions, batch.rankings, batch.targets,
                               loss_weights(weights, hp))
        return loss, (info, rewards)

    micro = auto_micro_batch(config.micro_batch, train_bytes_per_frame(config.model, config.data.grid.size))

    def step(state: TrainState, batch, key):
        """One AdamW step on a batch: (state, batch, key) -> (state, metrics). No-op once stopped.

        The gradient is the batch mean, accumulated over `config.micro_batch`-frame chunks."""
        hp = state.hparams
        k = num_chunks(batch.actions.shape[0], micro, n_devices)

        def chunk_loss(params, chunk, j, key, hp):
            return loss_fn(params, chunk, key if k == 1 else jax.random.fold_in(key, j), hp)

        (_, (info, rewards)), grads = accumulate(chunk_loss, k)(state.params, batch, key, hp)
        info, rewards = combine_info(info), merge(rewards)
        lr = hp["learning_rate"] * schedule(state.step)
        opt_state = state.opt_state._replace(hyperparams={
            **state.opt_state.hyperparams, "learning_rate": lr, "weight_decay": hp["weight_decay"]})
        updates, opt_state = tx.update(grads, opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
        new = jax.tree.map(lambda n, o: jnp.where(state.stopped, o, n), new, state)
        metrics = dict(info)
        metrics["rank/top1"] = top1_accuracy(rewards, batch.rankings)
        metrics["rank/kendall_tau"] = jnp.mean(kendall_tau(rewards, batch.rankings))
        metrics["optim/grad_norm"] = optax.tree.norm(grads)
        metrics["optim/lr"] = lr
        return new, metrics

    def eval_sums(params, hparams, batch, valid):
        """Sums over the valid frames of a validation chunk: dict of scalars, plus 'count'."""
        rewards = model.apply({"params": params}, batch.features, batch.actions, train=False)
        per = _frame_metrics(rewards, batch, hparams, weights)
        valid = valid.astype(jnp.float32)
        out = {k: jnp.sum(v * valid) for k, v in per.items()}
        out["count"] = jnp.sum(valid)
        return out

    def finish_epoch(state: TrainState, val_loss):
        """Early stopping bookkeeping after an epoch with validation loss `val_loss`."""
        active = ~state.stopped
        improved = active & (val_loss < state.best_val - config.min_delta)
        best_params = jax.tree.map(lambda n, o: jnp.where(improved, n, o), state.params, state.best_params)
        bad = jnp.where(improved, 0, state.bad_epochs + active.astype(jnp.int32))
        return state.replace(
            epoch=state.epoch + active.astype(jnp.int32), best_params=best_params,
            best_val=jnp.where(improved, val_loss, state.best_val),
            best_epoch=jnp.where(improved, state.epoch, state.best_epoch), bad_epochs=bad,
            stopped=state.stopped | (bad >= config.patience_epochs))

    def end_epoch(state: TrainState, train_sums: dict, n_steps, last_lr, val_sums: dict | None):
        """The end of an epoch: its logged row (train means over its `n_steps` steps, validation
        from `eval_sums` summed over the chunks, or None without a validation split) and the
        early-stopping update, which monitors the validation loss (the training loss without
        validation). -> (state, row of scalars)."""
        row = {f"train/{k}": v / n_steps for k, v in train_sums.items() if k != "optim/lr"}
        row["optim/lr"] = last_lr
        if val_sums is not None:
            row.update(_summarise(val_sums))
            monitor = row["val/loss/total"]
        else:
            monitor = row["train/loss/total"]
        row["stopped"] = state.stopped
        state = finish_epoch(state, monitor)
        row["best_val"] = state.best_val
        return state, row

    def permutation(key, epoch):
        return jax.random.permutation(jax.random.fold_in(key, epoch), n_train)

    def step_key(key, step_i):
        k = jax.random.fold_in(key, step_i)
        if config.dropout_rng in ("threefry", "threefry2x32"):
            return k
        # A per-step key of the cheaper implementation, derived from the threefry run key.
        return jax.random.wrap_key_data(jax.random.bits(k, (4,), jnp.uint32), impl=config.dropout_rng)

    return TrainFunctions(model, bsz, spe, ebs, n_chunks, schedule, init, micro, step, eval_sums, finish_epoch,
                          end_epoch, permutation, step_key)


def run_keys(key):
    """(init, permutation, dropout) keys of a run from its key."""
    k_init, k_perm, k_drop = jax.random.split(key, 3)
    return k_init, k_perm, k_drop


def _as_split_arrays(data) -> tuple[RewardBatch, RewardBatch]:
    if isinstance(data, PreferenceDataset):
        return data.split_arrays("train"), data.split_arrays("val")
    return tuple(d if isinstance(d, RewardBatch) else RewardBatch(**d) for d in (data["train"], data["val"]))


def _summarise(sums):
    count = jnp.maximum(sums["count"], 1.0)
    return {f"val/{k}": v / count for k, v in sums.items() if k != "count"}


def make_reward_train(config: RewardTrainConfig, data) -> Callable:
    """The in-graph path: `train(key, hparams) -> (state, history)`, pure and vmappable.

    Args:
      config: the static config.
      data: a `PreferenceDataset` or {"train": RewardBatch, "val": RewardBatch} (or the same
        fields as dicts); copied to the device once.
    Returns:
      train(key, hparams): key a typed PRNG key, hparams the dict of `default_reward_hparams` (arrays).
      It returns the final `TrainState` (use `best_params`) and a history dict of (epochs,) arrays
      per metric (train means over the epoch's steps, validation, 'optim/lr', 'stopped').
      train(key, hparams, init_params) starts from `init_params` (a parameter tree, e.g. stage
      1's `best_params`; batched along with key and hparams under vmap) with a fresh optimiser
      and schedule: the restart of two-stage training.
    """
    train_np, val_np = _as_split_arrays(data)
    train_d = jax.tree.map(jnp.asarray, train_np)
    val_d = jax.tree.map(jnp.asarray, val_np)
    n_train = int(train_np.actions.shape[0])
    n_val = int(val_np.actions.shape[0])
    fns = make_functions(config, n_train, n_val)
    bsz, spe = fns.batch_size, fns.steps_per_epoch
    ebs, n_chunks = fns.eval_batch_size, fns.n_eval_chunks

    def val_sums(params, hparams):
        if n_chunks == 0:
            return None

        def chunk(carry, c):
            rows = c * ebs + jnp.arange(ebs)
            valid = rows < n_val
            batch = jax.tree.map(lambda x: x[jnp.minimum(rows, n_val - 1)], val_d)
            s = fns.eval_sums(params, hparams, batch, valid)
            return jax.tree.map(jnp.add, carry, s), None

        zero = jax.tree.map(jnp.zeros_like, jax.eval_shape(
            lambda: fns.eval_sums(params, hparams, jax.tree.map(lambda x: x[:ebs], val_d), jnp.ones(ebs, bool))))
        sums, _ = jax.lax.scan(chunk, zero, jnp.arange(n_chunks))
        return sums

    def monitor(params, hparams):
        """The early-stopping monitor of `params`: validation loss (training loss without a split)."""
        sums = val_sums(params, hparams)
        if sums is None:
            sums = fns.eval_sums(params, hparams, train_d, jnp.ones(n_train, bool))
        return sums["loss/total"] / jnp.maximum(sums["count"], 1.0)

    def train(key, hparams, init_params=None):
        k_init, k_perm, k_drop = run_keys(key)
        sample = jax.tree.map(lambda x: x[:1], train_d)
        if init_params is None:
            state = fns.init(k_init, hparams, sample)
        else:
            state = fns.init(k_init, hparams, sample, init_params, monitor(init_params, hparams))

        def epoch_body(state, e):
            perm = fns.permutation(k_perm, e)

            def step_body(state, i):
                rows = jax.lax.dynamic_slice_in_dim(perm, i * bsz, bsz)
                batch = jax.tree.map(lambda x: x[rows], train_d)
                return fns.step(state, batch, fns.step_key(k_drop, state.step))

            state, ms = jax.lax.scan(step_body, state, jnp.arange(spe))
            sums = jax.tree.map(lambda v: jnp.sum(v, axis=0), ms)
            return fns.end_epoch(state, sums, spe, ms["optim/lr"][-1], val_sums(state.params, state.hparams))

        return jax.lax.scan(epoch_body, state, jnp.arange(config.epochs))

    train.functions = fns
    return train


# ----------------------------------------------------------------------------------------------
# Host-driven run: checkpoints, streamed data, sharding, logging
# ----------------------------------------------------------------------------------------------

def _history_row(epoch, step, out) -> dict:
    row = {"epoch": int(epoch), "step": int(step)}
    for k, v in out.items():
        v = np.asarray(v)
        row[k] = bool(v) if v.dtype == bool else float(v)
    return row


def _data_path(dataset: PreferenceDataset, data_path: str, limit_bytes: int) -> str:
    if data_path == "auto":
        nbytes = len(dataset) * int(np.prod(dataset.features[0].shape[1:])) * dataset.features[0].dtype.itemsize
        data_path = "in_graph" if nbytes <= limit_bytes else "streamed"
    if data_path not in ("in_graph", "streamed"):
        raise InputError(f"data_path: {data_path!r} is not 'auto', 'in_graph' or 'streamed'")
    return data_path


def _batch_sources(dataset: PreferenceDataset, data_path: str, repl, shard, prefetch: int):
    """(train_batches(index lists), val_batches(index lists)): generators of device batches, the
    indices counting rows of the train / validation split."""
    train_rows, val_rows = dataset.train_indices, dataset.val_indices
    if data_path == "in_graph":
        dev = {part: jax.device_put(dataset.split_arrays(part), repl) for part, n in
               (("train", len(train_rows)), ("val", len(val_rows))) if n}
        take = {s: jax.jit(lambda arrs, idx: jax.tree.map(lambda x: x[idx], arrs), out_shardings=s)
                for s in (shard, repl)}
        return (lambda idx_lists: (take[shard](dev["train"], jnp.asarray(i)) for i in idx_lists),
                lambda idx_lists: (take[repl](dev["val"], jnp.asarray(i)) for i in idx_lists))
    return (lambda idx_lists: prefetched(lambda i: jax.device_put(dataset.batch(train_rows[i]), shard), idx_lists,
                                         prefetch),
            lambda idx_lists: prefetched(lambda i: jax.device_put(dataset.batch(val_rows[i]), repl), idx_lists,
                                         prefetch))


def _params_digest(params) -> str:
    """sha256 of a parameter tree's paths, dtypes, shapes and bytes (what a restart started from)."""
    import hashlib

    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def load_init_params(run_dir, config: RewardTrainConfig, dataset: PreferenceDataset | None = None):
    """The best validation parameters of a finished reward run, checked against this run.

    Args:
      run_dir: a `fit_reward` / `train-reward` run directory (stage 1 of two-stage training).
      config: this run's config: the source run's model must be the same (field for field).
      dataset: when given, the source run must have held out the same validation episodes, so
        that stage 2's validation (and early stopping) sees no frame stage 1 trained on.
    Returns:
      the `best_params` tree as float32 jnp arrays, and its sha256 (`_params_digest`).
    Raises:
      InputError (one line naming the run's file or field): a missing directory, one without a
      finished checkpoint, an unreadable (damaged) checkpoint or config.json, a run of another
      kind (a policy run) or of another model, another validation split, parameters whose names,
      shapes or dtypes do not match the model, or non-finite values.
    """
    import json
    from pathlib import Path

    from halo_jax.training.run import CONFIG_FILE, first_difference

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"--init-from: {run_dir} is not a directory (a finished train-reward run)")
    state, meta = load_checkpoint(run_dir)
    cfg_path = run_dir / CONFIG_FILE
    try:
        saved = json.loads(cfg_path.read_text())
        saved_cfg = saved["config"]
        source = RewardTrainConfig.from_dict(saved_cfg)
        best = state["best_params"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{cfg_path}: not the configuration of a train-reward run "
                         f"({type(err).__name__}: {str(err)[:80]})") from None
    if "model" not in saved_cfg or not isinstance(best, dict):
        raise InputError(f"{cfg_path}: not a train-reward run (no reward-model config or best parameters)")
    diff = first_difference(json.loads(json.dumps(source.model.to_dict())),
                            json.loads(json.dumps(config.model.to_dict())), "config.model.")
    if diff is not None:
        raise InputError(f"{cfg_path}: {diff} differs from this run's; --init-from needs a run of the same model")
    if dataset is not None:
        theirs = (saved.get("dataset") or {}).get("val_episodes")
        ours = dataset.summary().get("val_episodes")
        if theirs is not None and sorted(map(str, theirs)) != sorted(map(str, ours)):
            raise InputError(f"{cfg_path}: dataset.val_episodes differ from this run's; the restart must validate "
                             f"on the episodes the first stage held out")
    model = RewardModel(config.model)
    n = config.model.num_patches
    want = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, n, config.model.feature_dim)),
                                             jnp.zeros((1, 1, 2)))["params"])
    want_paths = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(want)}
    got_paths = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_leaves_with_path(best)}
    where = f"{run_dir / 'checkpoints'}: best_params"
    for name in sorted(set(want_paths) | set(got_paths)):
        if name not in got_paths or name not in want_paths:
            raise InputError(f"{where}{name}: {'missing' if name not in got_paths else 'not in the model'}")
        g, w = np.asarray(got_paths[name]), want_paths[name]
        if g.shape != w.shape or not np.issubdtype(g.dtype, np.floating):
            raise InputError(f"{where}{name}: {g.dtype}{list(g.shape)}, expected float{list(w.shape)}")
        if not np.all(np.isfinite(g)):
            raise InputError(f"{where}{name}: holds NaN or inf")
    params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(want),
                                          [jnp.asarray(got_paths[name], jnp.float32) for name in want_paths])
    return params, _params_digest(params)


def _read_history(run_dir) -> list[dict]:
    """The rows of a run's metrics.jsonl ([] when it has none or it cannot be read: it is only drawn)."""
    import json
    from pathlib import Path

    from halo_jax.training.run import METRICS_FILE

    try:
        return [json.loads(line) for line in (Path(run_dir) / METRICS_FILE).read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        return []


def stage_history(stages: list[list[dict]]) -> list[dict]:
    """One history from consecutive stages' histories: every row gains 'stage' (1, 2, ...) and
    'epoch' counts on across the stages (its own stage's epoch stays in 'stage_epoch')."""
    rows, offset = [], 0
    for i, hist in enumerate(stages, start=1):
        for h in hist:
            rows.append({**h, "stage": i, "stage_epoch": h["epoch"], "epoch": offset + h["epoch"]})
        offset += len(hist)
    return rows


def _plot_stages(before: list[dict], history: list[dict], path) -> None:
    from halo_jax.viz.curves import plot_reward_curves

    if before:
        plot_reward_curves(stage_history([before, history]), path, stage_starts=(len(before),))
    else:
        plot_reward_curves(history, path)


def restart_config(config: RewardTrainConfig, init_from, *, lr_scale: float = 0.1, epochs: int | None = None,
                   warmup_epochs: int = 0, patience_epochs: int | None = None) -> RewardTrainConfig:
    """The second stage of two-stage training: `config` restarted from `init_from`'s best
    parameters at `lr_scale` x its learning rate (ours: 0.1; the paper says only "a lower
    learning rate"), with no warm-up (ours: the parameters are trained already) and a fresh
    schedule of `epochs` (default: the same) under early stopping (`patience_epochs`, default
    the same) -- the appendix's "terminated early once signs of overfitting appeared"."""
    if not lr_scale > 0:
        raise InputError(f"lr_scale: must be > 0, got {lr_scale}")
    return dataclasses.replace(
        config, learning_rate=config.learning_rate * lr_scale, warmup_epochs=warmup_epochs,
        epochs=config.epochs if epochs is None else epochs, init_from=str(init_from),
        patience_epochs=config.patience_epochs if patience_epochs is None else patience_epochs)


def fit_reward_two_stage(stage1: RewardTrainConfig, stage2: RewardTrainConfig, dataset: PreferenceDataset, out_dir,
                         *, key=None, data_path: str = "auto", progress: bool = True) -> dict:
    """Two-stage training (appendix): `stage1` into OUT/stage1, then `stage2` from stage 1's best
    parameters (fresh optimiser and schedule) into OUT/stage2; OUT/curves.png draws both.

    `stage2.init_from` is set to OUT/stage1 (whatever it held), so each stage is an ordinary run
    directory under the resume rule: rerunning resumes whichever stage was stopped. Both stages
    use `key` (default `jax.random.key(stage1.data.seed)`) and validate on the same split.
    Returns {"stage1", "stage2"} (`fit_reward`'s results), "state" (stage 2's: its `best_params`
    are the result; stage 1's best when the restart never improved, `best_epoch` -1), and
    "history" (`stage_history` of both).
    """
    from pathlib import Path

    from halo_jax.training.run import CURVES_FILE
    from halo_jax.viz.curves import plot_reward_curves

    out_dir = Path(out_dir)
    key = jax.random.key(stage1.data.seed) if key is None else key
    first = fit_reward(stage1, dataset, out_dir / "stage1", key=key, data_path=data_path, progress=progress)
    stage2 = dataclasses.replace(stage2, init_from=str(out_dir / "stage1"))
    second = fit_reward(stage2, dataset, out_dir / "stage2", key=key, data_path=data_path, progress=progress)
    history = stage_history([first["history"], second["history"]])
    plot_reward_curves(history, out_dir / CURVES_FILE, stage_starts=(len(first["history"]),))
    return {"stage1": first, "stage2": second, "state": second["state"], "history": history}


def fit_reward(config: RewardTrainConfig, dataset: PreferenceDataset, out_dir, *, key=None, hparams=None,
               data_path: str = "auto", progress: bool = True, on_step: Callable[[int], bool | None] | None = None,
               in_graph_limit_bytes: int = 2 << 30, init_params=None) -> dict:
    """Train with checkpoints, metrics and plots in `out_dir`; returns {"state", "history", "data_path",
    "functions", "stopped_by_hook"}.

    Args:
      config: the static config; dataset: from `load_preference_dataset`.
      out_dir: run directory (`halo_jax.training.run`): a directory holding a checkpoint of the
        same configuration is resumed from it; of another configuration, refused (InputError).
      key: run key (default `jax.random.key(config.data.seed)`); hparams: default_reward_hparams(config).
      data_path: 'in_graph' (features copied to the device once), 'streamed' (gathered from the
        memory maps by a prefetch thread) or 'auto' (in-graph below `in_graph_limit_bytes`).
      on_step: the interruption hook (`halo_jax.training`): called with the global step after
        each step; returning True checkpoints and stops.
      init_params: start from these parameters (fresh optimiser and schedule); None: from
        `config.init_from`'s best parameters when it is set (`load_init_params`), else fresh.
        Their sha256 is part of config.json, so a resume must start from the same parameters.
    """
    key = jax.random.key(config.data.seed) if key is None else key
    hparams = default_reward_hparams(config) if hparams is None else hparams
    n_dev = jax.device_count()
    mesh = Mesh(np.asarray(jax.devices()), ("data",))
    repl, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    n_train, n_val = len(dataset.train_indices), len(dataset.val_indices)
    fns = make_functions(config, n_train, n_val, n_dev)
    bsz, spe, ebs = fns.batch_size, fns.steps_per_epoch, fns.eval_batch_size
    total_steps = config.epochs * spe
    data_path = _data_path(dataset, data_path, in_graph_limit_bytes)
    before = []  # the source run's history, drawn before this run's in curves.png
    if init_params is None and config.init_from is not None:
        init_params, digest = load_init_params(config.init_from, config, dataset)
        before = _read_history(config.init_from)
    elif init_params is not None:
        digest = _params_digest(init_params)
    run_config = {"config": config.to_dict(), "hparams": {k: float(v) for k, v in hparams.items()},
                  "dataset": dataset.summary(), "batch_size": bsz, "steps_per_epoch": spe}
    if init_params is not None:
        run_config["init_params_sha256"] = digest
    run = RunDir(out_dir, run_config, keep=config.keep_checkpoints)

    k_init, k_perm, k_drop = run_keys(key)
    sample = jax.tree.map(jnp.asarray, dataset.batch(dataset.train_indices[:1]))
    eval_fn = jax.jit(fns.eval_sums, out_shardings=repl)
    train_batches, val_batches = _batch_sources(dataset, data_path, repl, shard, config.prefetch)
    # Validation chunks: fixed, padded with the last row, padding masked by `valid`.
    val_chunks = [(np.minimum(c * ebs + np.arange(ebs), n_val - 1), c * ebs + np.arange(ebs) < n_val)
                  for c in range(fns.n_eval_chunks)]

    def val_sums(params, hp):
        sums = None
        for (_, valid), vb in zip(val_chunks, val_batches([c[0] for c in val_chunks])):
            s = eval_fn(params, hp, vb, jnp.asarray(valid))
            sums = s if sums is None else jax.tree.map(jnp.add, sums, s)
        return sums

    if init_params is None:
        state = jax.jit(fns.init)(k_init, hparams, sample)
    elif run.resuming:  # the checkpoint holds the state; only its structure is needed here
        state = jax.jit(fns.init)(k_init, hparams, sample, init_params)
    else:
        hp = jax.tree.map(jnp.asarray, hparams)
        if n_val:
            s = val_sums(init_params, hp)
            start_val = s["loss/total"] / jnp.maximum(s["count"], 1.0)
        else:
            s = eval_fn(init_params, hp, jax.tree.map(jnp.asarray, dataset.batch(dataset.train_indices)),
                        jnp.ones(n_train, bool))
            start_val = s["loss/total"] / jnp.maximum(s["count"], 1.0)
        state = jax.jit(fns.init)(k_init, hparams, sample, init_params, start_val)
    step_fn = jax.jit(fns.step, donate_argnums=0, out_shardings=(repl, repl))
    end_fn = jax.jit(fns.end_epoch, static_argnums=2)
    perm_fn = jax.jit(fns.permutation)
    key_fn = jax.jit(fns.step_key)

    # The epoch's running sums of the step metrics are loop state too: checkpointed with it.
    zero_acc = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                            jax.eval_shape(fns.step, state, sample, fns.step_key(k_drop, 0))[1])
    acc, acc_steps, history = zero_acc, 0, []
    restored = run.restore({"state": state, "acc": zero_acc})
    if restored is not None:
        items, meta = restored
        state, acc = items["state"], items["acc"]
        history, acc_steps = list(meta["history"]), int(meta["acc_steps"])
    state = jax.device_put(state, repl)
    run.start()
    run.write_metrics(history)

    def save(step_i: int):
        run.save(step_i, {"state": state, "acc": acc}, {"history": history, "acc_steps": acc_steps, "step": step_i,
                                                        "config": config.to_dict()})

    start, t_start, hooked = int(state.step), time.perf_counter(), False
    stopped = bool(state.stopped)
    plotted = None  # len(history) when curves.png was last drawn by this call
    with progress_bar("train-reward", total_steps, start, "steps", progress) as update:
        epoch = start // spe
        while epoch < config.epochs and not (stopped or hooked):
            perm = np.asarray(perm_fn(k_perm, epoch))
            offset = int(state.step) - epoch * spe
            for batch in train_batches([perm[i * bsz:(i + 1) * bsz] for i in range(offset, spe)]):
                step_i = int(state.step)
                state, m = step_fn(state, batch, key_fn(k_drop, step_i))
                acc = jax.tree.map(jnp.add, acc, m)
                acc_steps += 1
                done = step_i + 1
                hooked = bool(on_step(done)) if on_step is not None else False
                update(done)
                if done % spe == 0:
                    sums = val_sums(state.params, state.hparams)
                    state, out = end_fn(state, acc, acc_steps, m["optim/lr"], sums)
                    out = dict(out, time_s=time.perf_counter() - t_start)
                    history.append(_history_row(epoch, done, out))
                    run.write_metrics(history)
                    if (epoch + 1) % config.plot_every == 0:
                        _plot_stages(before, history, run.curves_path)
                        plotted = len(history)
                    acc, acc_steps = zero_acc, 0
                    stopped = bool(state.stopped)
                    update(done, f"epoch {epoch + 1} val {float(out['val/loss/total' if n_val else 'train/loss/total']):.4f}")
                if done % config.checkpoint_every == 0 or done == total_steps or stopped or hooked:
                    save(done)
                if stopped or hooked:
                    break
            epoch += 1
    if run.latest_step() != int(state.step):
        save(int(state.step))
    if plotted != len(history):  # not drawn already with the whole history
        _plot_stages(before, history, run.curves_path)
    run.close()
    return {"state": state, "history": history, "data_path": data_path, "functions": fns, "stopped_by_hook": hooked}
