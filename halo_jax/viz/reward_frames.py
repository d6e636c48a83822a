"""The qualitative reward figure of `halo-jax show-reward`: per frame, the candidate 3-s arcs on
the encoder's view coloured by predicted reward, beside the same arcs coloured by the target
ranking from the frame's answers (matplotlib; the caller saves the figure)."""

from __future__ import annotations

import numpy as np

from halo_jax.viz.trajectories import pixel_paths

__all__ = ["reward_frames_figure"]


def reward_frames_figure(images, actions, rewards, rankings, camera, *, horizon_s: float, frames, answered):
    """A (len(frames), 2) grid of panels.

    Args:
      images: per frame, the (H, W, 3) uint8 image that `camera` describes.
      actions: (F, A, 2) candidates per frame, the reference at the grid's centre (index A // 2).
      rewards: (F, A) predicted rewards; rankings: (F, A) candidate indices, best first.
      horizon_s: how long each candidate is held (s).
      frames, answered: frame indices and whether each was answered (for the titles).
    Returns: the matplotlib figure.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rewards, rankings = np.asarray(rewards), np.asarray(rankings)
    fig, axes = plt.subplots(len(frames), 2, figsize=(9, 4.4 * len(frames)), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for row, f in enumerate(frames):
        uv, valid = pixel_paths(np.asarray(actions[row]), camera, horizon_s=horizon_s)
        ref = uv.shape[0] // 2
        r = rewards[row]
        rn = (r - r.min()) / max(float(r.max() - r.min()), 1e-9)
        pos = np.empty(len(r))
        pos[rankings[row]] = np.arange(len(r))
        tn = 1.0 - pos / max(len(r) - 1, 1)
        best = int(np.argmax(r))
        for col, (values, title) in enumerate([
                (rn, f"frame {f}: predicted reward (best #{best})"),
                (tn, f"frame {f}: target ranking" + ("" if answered[row] else " (not answered)"))]):
            ax = axes[row, col]
            ax.imshow(images[row])
            order = np.argsort(values)  # best drawn last, on top
            for k in order:
                line = uv[k][valid[k]]
                if len(line) > 1:
                    ax.plot(line[:, 0], line[:, 1], color=cmap(values[k]), lw=2.5 if k == ref else 1.5,
                            ls="--" if k == ref else "-")
            ax.set_xlim(0, camera.width)
            ax.set_ylim(camera.height, 0)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    sm = plt.cm.ScalarMappable(cmap=cmap)
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.6, label="normalised reward / rank (1 = best); dashed = reference")
    return fig
