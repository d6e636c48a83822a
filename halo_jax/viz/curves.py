"""Training-curve figures: the reward model's and the offline policies' (the paper's figures),
and the GeomNet encoder's."""

from __future__ import annotations

import numpy as np

from halo_jax.io import save_figure

__all__ = ["plot_reward_curves", "plot_policy_curves", "plot_geomnet_curves", "rolling_mean"]

REWARD_PANELS = (
    ("Plackett-Luce NLL", ("train/loss/pl", "val/loss/pl")),
    ("total loss", ("train/loss/total", "val/loss/total")),
    ("auxiliary losses", ("train/loss/div", "train/loss/l2", "train/loss/focal", "val/loss/div", "val/loss/l2",
                          "val/loss/focal")),
    ("ranking", ("train/rank/top1", "val/rank/top1", "train/rank/kendall_tau", "val/rank/kendall_tau")),
    ("learning rate", ("optim/lr",)),
    ("grad norm", ("train/optim/grad_norm",)),
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def rolling_mean(y, n: int = 20) -> np.ndarray:
    """Mean of the last `n` finite values at every point (NaN where there is none)."""
    y = np.asarray(y, float)
    out = np.full_like(y, np.nan)
    for i in range(len(y)):
        w = y[max(0, i - n + 1): i + 1]
        w = w[np.isfinite(w)]
        out[i] = w.mean() if w.size else np.nan
    return out


def plot_reward_curves(history: list[dict], path, stage_starts=()) -> None:
    """PNG of the reward model's training curves per epoch: losses, ranking metrics, lr, grad norm.

    stage_starts: epochs where a training stage begins (two-stage training), drawn as lines."""
    if not history:
        return
    plt = _pyplot()
    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (title, keys) in zip(axes.ravel(), REWARD_PANELS):
        for k in keys:
            ys = [h.get(k) for h in history]
            if any(y is not None for y in ys):
                ax.plot(ep, [np.nan if y is None else y for y in ys], label=k, ls="--" if k.startswith("val") else "-")
        for i, e in enumerate(stage_starts):
            ax.axvline(e - 0.5, color="k", lw=0.8, ls=":", label="restart" if i == 0 else None)
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


POLICY_TRAIN_KEYS = ("critic/loss", "value/loss", "actor/loss")
POLICY_VAL_KEYS = ("val/action_error", "val/frechet")


def plot_policy_curves(history: list[dict], path, algo: str) -> list[str]:
    """The paper's IQL / TD3-BC figures: training losses (faded raw values, a rolling mean of up to
    20 logged points) and validation curves (up to 5), one line per seed; the window is at most a
    tenth of a seed's points, so a short run's line follows its values. A panel is drawn
    only for a quantity the history logs (behaviour cloning has no critic and no value network;
    TD3-BC no value network). Returns the panels' titles, training row first."""
    if not history:
        return []
    plt = _pyplot()
    logged = {k for h in history for k in h}
    train_keys = [k for k in POLICY_TRAIN_KEYS if k in logged]
    val_keys = [k for k in POLICY_VAL_KEYS if k in logged]
    seeds = sorted({h["seed"] for h in history})
    cols = max(len(train_keys), len(val_keys), 2)
    fig, axes = plt.subplots(2, cols, figsize=(4.3 * cols, 6.5))
    titles = []
    for row, keys, kind, window in ((0, train_keys, "train", 20), (1, val_keys, "validation", 5)):
        for ax, key in zip(axes[row], keys):
            for s in seeds:
                rows = [h for h in history if h["seed"] == s and key in h]
                x = [h["step"] for h in rows]
                y = [np.nan if h[key] is None else h[key] for h in rows]
                line, = ax.plot(x, y, alpha=0.25)
                ax.plot(x, rolling_mean(y, max(1, min(window, len(y) // 10))), color=line.get_color(),
                        label=f"seed {s}")
            titles.append(f"{algo.upper()} {kind} {key}")
            ax.set_title(titles[-1])
            ax.set_xlabel("update")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        for ax in axes[row][len(keys):]:
            ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return titles


GEOMNET_PANELS = (("loss", "training: total loss"), ("depth_mse", "training: depth statistics' squared error"),
                  ("class_xent", "training: surface classes' cross-entropy"))


def plot_geomnet_curves(history: list[dict], path, validation: dict | None = None) -> list[str]:
    """PNG of GeomNet's training (`halo_jax.nn.geomnet.fit_geomnet`'s history): one panel per
    loss term against the update, each chunk's mean; the held-out metrics (`geomnet_metrics`)
    in the title. Returns the panels' titles."""
    if not history:
        return []
    plt = _pyplot()
    x = [h["updates"] for h in history]
    fig, axes = plt.subplots(1, len(GEOMNET_PANELS), figsize=(12, 3.6))
    for ax, (key, title) in zip(axes, GEOMNET_PANELS):
        ax.plot(x, [h[key] for h in history])
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("update")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    if validation:
        v = validation
        parts = [f"depth error {v['depth_mae_m']:.2f} m", f"class accuracy {v['class_accuracy']:.3f}"]
        if v.get("glass_recall") is not None and v.get("glass_precision") is not None:
            parts.append(f"glass recall {v['glass_recall']:.2f}, precision {v['glass_precision']:.2f}")
        fig.suptitle("GeomNet on held-out episodes: " + "; ".join(parts), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    return [t for _, t in GEOMNET_PANELS]
