"""The offline-RL training loop: several seeds in one vmap, K updates per jitted call.

    make_trainer(...) -> Trainer with
      init(keys (S,)) -> agents (S, ...)          jax.vmap(init_iql | init_td3bc)
      update(agents, data, bank, keys (S,))       jax.jit(jax.vmap(update_k)): K updates, lax.scan
      evaluate(agents, val arrays)                validation action error and open-loop Frechet

`fit` drives it: the whole transition table and the feature bank live on the device and batches
are sampled in-graph; metrics (per seed, nan-mean over the K updates of a call) go to
`metrics.jsonl`; `curves.png` draws the paper's IQL / TD3-BC figures (faded raw values, a
rolling mean of 20 logged points, the validation curve); orbax checkpoints hold the agents, the
loop key and the history, so a resumed run continues with exactly the numbers it would have
produced without stopping.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from functools import partial
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_text, save_figure, write_jsonl
from halo_jax.rl.common import Networks
from halo_jax.rl.iql import IQLConfig, init_iql, iql_update_k
from halo_jax.rl.td3bc import TD3BCConfig, init_td3bc, td3bc_update_k

__all__ = ["TrainConfig", "Trainer", "make_trainer", "validation_metrics", "fit", "plot_curves",
           "load_run_checkpoint", "METRICS_FILE", "CURVES_FILE"]

METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"
CHECKPOINT_DIR = "checkpoints"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The run's loop (static).

    Attributes:
      algo: 'iql' or 'td3bc'.
      steps: updates per seed (CORL: 1e6; ours: 100k, the data sets are far smaller than D4RL's).
      batch_size: transitions per update (CORL: 256).
      updates_per_call: K, updates per jitted call (one lax.scan; ours: 100). steps must be a multiple.
      seeds: seeds trained together in one vmap (ours: (0,)).
      eval_every: updates between validations (multiple of K; ours: 1000).
      checkpoint_every: updates between orbax checkpoints (multiple of K; ours: 5000); one is
        always written at the end.
      keep_checkpoints: how many checkpoints orbax keeps (ours: 2).
      val_max: validation transitions evaluated (the first ones; ours: 2048).
      micro_batch: frames per chunk of the critics' gradient, passed to the algorithm's config
        (None: sized from the networks on CPU, the whole batch on a GPU; 0: the whole batch).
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

    def __post_init__(self):
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if self.algo not in ("iql", "td3bc"):
            raise InputError(f"--algo: expected 'iql' or 'td3bc', got {self.algo!r}")
        k = self.updates_per_call
        for name in ("steps", "eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if v <= 0 or v % k:
                raise InputError(f"--{name.replace('_', '-')}: must be a positive multiple of --updates-per-call ({k}), got {v}")
        if not self.seeds:
            raise InputError("--seeds: give at least one seed")
        if self.micro_batch is not None and self.micro_batch < 0:
            raise InputError(f"--micro-batch: must be >= 0 (0 = the whole batch), got {self.micro_batch}")


@dataclasses.dataclass(frozen=True)
class Trainer:
    init: Callable
    update: Callable
    evaluate: Callable
    algo_config: object
    nets: Networks
    config: TrainConfig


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


@functools.lru_cache(maxsize=8)
def make_trainer(config: TrainConfig, nets: Networks, algo_config=None, grid: int = 0, *,
                 horizon_s: float = 3.0, dt: float = 0.1) -> Trainer:
    """Jitted, seed-vmapped init / update / evaluate for `config.algo` (cached: equal arguments
    share the compiled functions, so a resumed run in the same process does not recompile)."""
    if config.algo == "iql":
        ac = algo_config or IQLConfig(max_steps=config.steps, micro_batch=config.micro_batch)
        init_one = partial(init_iql, config=ac, nets=nets, grid=grid)
        upd_one = partial(iql_update_k, k=config.updates_per_call, batch_size=config.batch_size)
    else:
        ac = algo_config or TD3BCConfig(micro_batch=config.micro_batch)
        init_one = partial(init_td3bc, config=ac, nets=nets, grid=grid)
        upd_one = partial(td3bc_update_k, k=config.updates_per_call, batch_size=config.batch_size)
    init = jax.jit(jax.vmap(init_one))
    update = jax.jit(jax.vmap(upd_one, in_axes=(0, None, None, 0)), donate_argnums=0)

    def ev(agents, val, bank, future, has_future):
        return jax.vmap(lambda p: validation_metrics(p, nets, val, bank, future, has_future, horizon_s, dt))(agents.actor)

    return Trainer(init=init, update=update, evaluate=jax.jit(ev), algo_config=ac, nets=nets, config=config)


def _smooth(y, n=20):
    y = np.asarray(y, float)
    out = np.full_like(y, np.nan)
    for i in range(len(y)):
        w = y[max(0, i - n + 1): i + 1]
        w = w[np.isfinite(w)]
        out[i] = w.mean() if w.size else np.nan
    return out


def plot_curves(history: list[dict], path, algo: str) -> None:
    """The paper's figures: training losses (faded raw, rolling mean of 20) and validation curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    train_keys = (["critic/loss", "value/loss", "actor/loss"] if algo == "iql" else ["critic/loss", "actor/loss"])
    val_keys = ["val/action_error", "val/frechet"]
    seeds = sorted({h["seed"] for h in history})
    fig, axes = plt.subplots(2, max(len(train_keys), 2), figsize=(4.3 * max(len(train_keys), 2), 6.5))
    for ax, key in zip(axes[0], train_keys):
        for s in seeds:
            rows = [h for h in history if h["seed"] == s and key in h]
            x = [h["step"] for h in rows]
            y = [h[key] if h[key] is not None else np.nan for h in rows]
            line, = ax.plot(x, y, alpha=0.25)
            ax.plot(x, _smooth(y, 20), color=line.get_color(), label=f"seed {s}")
        ax.set_title(f"{algo.upper()} train {key}")
        ax.set_xlabel("update")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax, key in zip(axes[1], val_keys):
        for s in seeds:
            rows = [h for h in history if h["seed"] == s and key in h]
            x = [h["step"] for h in rows]
            y = [h[key] for h in rows]
            line, = ax.plot(x, y, alpha=0.25)
            ax.plot(x, _smooth(y, 5), color=line.get_color(), label=f"seed {s}")
        ax.set_title(f"{algo.upper()} validation {key}")
        ax.set_xlabel("update")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes[0][len(train_keys):]) + list(axes[1][len(val_keys):]):
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def _rows(step: int, seeds, info: dict) -> list[dict]:
    """Per-seed rows: nan-mean over the K updates of the call (TD3-BC's skipped actor steps are NaN)."""
    host = {k: np.asarray(v) for k, v in info.items()}
    rows = []
    for i, s in enumerate(seeds):
        r = {"step": step, "seed": s}
        for k, v in host.items():
            x = v[i]
            m = float(np.nanmean(x)) if np.isfinite(x).any() else None
            r[k] = m
        rows.append(r)
    return rows


def _manager(out_dir: Path, keep: int):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager((out_dir / CHECKPOINT_DIR).absolute(), options=ocp.CheckpointManagerOptions(
        max_to_keep=keep, enable_async_checkpointing=False, create=True))


def load_run_checkpoint(run_dir, step: int | None = None):
    """(state as nested dicts of NumPy arrays, meta dict) of a run directory's checkpoint."""
    import orbax.checkpoint as ocp

    root = Path(run_dir) / CHECKPOINT_DIR
    if not root.is_dir():
        raise InputError(f"{run_dir}: not a train-policy run directory (no {CHECKPOINT_DIR}/)")
    mgr = ocp.CheckpointManager(root.absolute(), options=ocp.CheckpointManagerOptions(create=False))
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise InputError(f"{root}: holds no finished checkpoint")
    out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
    return out["state"], out["meta"]


def fit(data, out_dir, config: TrainConfig, nets: Networks, algo_config=None, *, transition_meta: dict | None = None,
        progress: bool = True, stop_after: int | None = None) -> dict:
    """Train `len(config.seeds)` agents on `data` (`OfflineData`), resuming from out_dir's checkpoint.

    Args:
      data: relabelled `halo_jax.rl.transitions.OfflineData`.
      out_dir: run directory (metrics.jsonl, curves.png, config.json, checkpoints/).
      config, nets, algo_config: the loop, the networks and the algorithm's hyperparameters.
      transition_meta: recorded in config.json (how the data were made).
      stop_after: stop (with a checkpoint) after this many updates: simulates an interruption.
    Returns:
      {"agents": the seed-stacked agent pytree, "history": rows, "trainer": Trainer}.
    """
    import orbax.checkpoint as ocp
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if len(data.train) == 0:
        raise InputError("episodes: no training transitions (every episode went to validation?)")
    grid = 0 if data.train.grid_actions is None else int(data.train.grid_actions.shape[1])
    trainer = make_trainer(config, nets, algo_config, grid)
    seeds = config.seeds
    bank = jnp.asarray(data.bank)
    train_arrays = data.device_arrays("train")
    n_val = min(len(data.val), config.val_max)
    val = None
    if n_val:
        val = {k: v[:n_val] for k, v in data.device_arrays("val").items()}
        future = jnp.asarray(data.val.future[:n_val])
        has_future = jnp.asarray(data.val.has_future[:n_val])

    run_meta = {"train": dataclasses.asdict(config), "algo": dataclasses.asdict(trainer.algo_config),
                "networks": nets.config.to_dict(), "data": data.meta, "transitions": transition_meta or {},
                "grid": grid}
    run_meta = json.loads(json.dumps(run_meta, default=str))
    keys = jax.vmap(lambda s: jax.random.split(jax.random.key(s)))(jnp.asarray(seeds))  # (S, 2)
    agents = trainer.init(keys[:, 0])
    loop_key = jax.random.key_data(keys[:, 1])
    history: list[dict] = []
    step = 0
    mgr = _manager(out_dir, config.keep_checkpoints)
    if mgr.latest_step() is not None:
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, {"agents": agents, "loop_key": loop_key})
        restored = mgr.restore(mgr.latest_step(), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()))
        meta = restored["meta"]
        if meta["run"] != run_meta:
            raise InputError(f"{out_dir}: holds a run with a different configuration; use a new --out")
        agents, loop_key = restored["state"]["agents"], restored["state"]["loop_key"]
        history, step = list(meta["history"]), int(meta["step"])
    atomic_write_text(out_dir / "config.json", json.dumps(run_meta, indent=2) + "\n")

    def save():
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave({"agents": agents, "loop_key": loop_key}),
                                               meta=ocp.args.JsonSave({"run": run_meta, "history": history,
                                                                       "step": step})), force=True)
        mgr.wait_until_finished()

    k = config.updates_per_call
    split = jax.jit(jax.vmap(lambda kd: tuple(jax.random.key_data(x) for x in jax.random.split(jax.random.wrap_key_data(kd)))))
    columns = [TextColumn(f"[bold]train-policy {config.algo}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
               TimeRemainingColumn()]
    t0, done_here = time.perf_counter(), 0
    with Progress(*columns, disable=not progress) as bar:
        task = bar.add_task("train", total=config.steps, completed=step, rate="", info="")
        while step < config.steps:
            loop_key, call_key = split(loop_key)
            agents, info = trainer.update(agents, train_arrays, bank, jax.random.wrap_key_data(call_key))
            step += k
            done_here += k
            rows = _rows(step, seeds, info)
            if val is not None and step % config.eval_every == 0:
                ev = trainer.evaluate(agents, val, bank, future, has_future)
                for i, r in enumerate(rows):
                    r.update({m: float(v[i]) for m, v in ev.items()})
            history.extend(rows)
            rate = done_here / max(time.perf_counter() - t0, 1e-9)
            lead = rows[0]
            bar.update(task, completed=step, rate=f"{rate:.1f} upd/s",
                       info=f"critic {lead.get('critic/loss') or float('nan'):.4g}")
            if step % config.checkpoint_every == 0 or step == config.steps or (stop_after and step >= stop_after):
                write_jsonl(out_dir / METRICS_FILE, history)
                plot_curves(history, out_dir / CURVES_FILE, config.algo)
                save()
            if stop_after is not None and step >= stop_after:
                break
    write_jsonl(out_dir / METRICS_FILE, history)
    plot_curves(history, out_dir / CURVES_FILE, config.algo)
    mgr.close()
    bundles = []
    if step >= config.steps:
        from halo_jax.export import export_policy

        for i, s in enumerate(seeds):
            actor = jax.tree.map(lambda x: np.asarray(x[i]), agents.actor)
            last = [h for h in history if h["seed"] == s and "val/action_error" in h]
            bundles.append(export_policy(out_dir / f"policy_seed{s}.msgpack", actor, nets.config, meta={
                "algo": config.algo, "seed": s, "step": step, "reward": data.meta.get("reward"),
                "val": {k: v for k, v in (last[-1] if last else {}).items() if k.startswith("val/")}}))
    return {"agents": agents, "history": history, "trainer": trainer, "step": step, "bundles": bundles}
