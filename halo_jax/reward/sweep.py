"""Hyperparameter sweeps: K configurations (learning rate x lambda_1 x seed) in ONE program.

`jax.jit(jax.vmap(train))` over stacked keys and hparams, where `train = make_reward_train(config, data)`
is the in-graph training run: the dataset is shared (not copied per configuration) and every
configuration runs the same compiled step. Results: `sweep.csv`, `sweep.md` (final validation
metrics per configuration, at each run's best epoch) and `sweep_curves.png`.
"""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_text, save_figure
from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_reward_train

__all__ = ["sweep_grid", "run_sweep", "write_sweep_report", "load_grid_file"]


def sweep_grid(config: RewardTrainConfig, learning_rates, diversity_weights, seeds) -> list[dict]:
    """The K = |lr| x |lambda_1| x |seeds| configurations as dicts {learning_rate, diversity_weight, seed}."""
    lrs, divs, seeds = list(learning_rates), list(diversity_weights), list(seeds)
    if not (lrs and divs and seeds):
        raise InputError("sweep: every axis (learning rates, lambda_1 values, seeds) needs at least one value")
    return [{"learning_rate": float(lr), "diversity_weight": float(d), "seed": int(s)}
            for lr, d, s in itertools.product(lrs, divs, seeds)]


def load_grid_file(path) -> dict:
    """A small grid file (YAML or JSON): {learning_rate: [...], diversity_weight: [...], seed: [...]}."""
    import yaml

    path = Path(path)
    try:
        grid = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise InputError(f"{path}: unreadable grid file ({err})") from None
    if not isinstance(grid, dict):
        raise InputError(f"{path}: expected a mapping of axis -> list of values")
    unknown = set(grid) - {"learning_rate", "diversity_weight", "seed"}
    if unknown:
        raise InputError(f"{path}: unknown axes {sorted(unknown)} (learning_rate, diversity_weight, seed)")
    return {k: list(v) if isinstance(v, (list, tuple)) else [v] for k, v in grid.items()}


def stack_runs(config: RewardTrainConfig, runs: list[dict]):
    """(keys (K,), hparams dict of (K,) arrays) for the runs."""
    base = default_reward_hparams(config)
    hp = {k: jnp.full((len(runs),), v, jnp.float32) for k, v in base.items()}
    hp["learning_rate"] = jnp.asarray([r["learning_rate"] for r in runs], jnp.float32)
    hp["diversity_weight"] = jnp.asarray([r["diversity_weight"] for r in runs], jnp.float32)
    keys = jax.vmap(jax.random.key)(jnp.asarray([r["seed"] for r in runs], jnp.uint32))
    return keys, hp


def run_sweep(config: RewardTrainConfig, data, runs: list[dict], out_dir=None):
    """Train all runs in one `jax.jit(jax.vmap(train))`; returns (rows, history, states).

    rows: per run, its hyperparameters and validation metrics at its best epoch.
    history: dict metric -> (K, epochs) NumPy array. Writes the report when `out_dir` is given.
    """
    train = make_reward_train(config, data)
    keys, hp = stack_runs(config, runs)
    states, history = jax.jit(jax.vmap(train))(keys, hp)
    history = {k: np.asarray(v) for k, v in history.items()}
    best = np.asarray(states.best_epoch)
    rows = []
    for i, run in enumerate(runs):
        e = int(best[i]) if best[i] >= 0 else config.epochs - 1
        row = dict(run)
        row["best_epoch"] = e
        row["stopped_early"] = bool(np.asarray(states.stopped)[i])
        for k in ("val/loss/total", "val/loss/pl", "val/rank/top1", "val/rank/kendall_tau", "train/loss/total"):
            if k in history:
                row[k] = float(history[k][i, e])
        rows.append(row)
    if out_dir is not None:
        write_sweep_report(rows, history, out_dir)
    return rows, history, states


def write_sweep_report(rows: list[dict], history: dict, out_dir) -> None:
    """sweep.csv, sweep.md and sweep_curves.png in out_dir."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0].keys())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "sweep.csv", buf.getvalue())
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    atomic_write_text(out / "sweep.md", "\n".join(lines) + "\n")
    atomic_write_text(out / "sweep.json", json.dumps(rows, indent=2) + "\n")

    keys = [k for k in ("val/loss/pl", "val/rank/top1", "train/loss/total") if k in history]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 4), squeeze=False)
    for ax, k in zip(axes[0], keys):
        for i, r in enumerate(rows):
            ax.plot(history[k][i], label=f"lr={r['learning_rate']:.0e} l1={r['diversity_weight']:g} s={r['seed']}")
        ax.set_title(k)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, out / "sweep_curves.png", dpi=90)
