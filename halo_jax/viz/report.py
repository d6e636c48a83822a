"""The benchmark report's figures: every method's path over the map, and the HALO reward of a
candidate grid drawn on a camera frame (matplotlib, Agg backend; writes through `halo_jax.io`).

`halo_jax.benchmark.report` reads the run's files and decides what to show; this module only draws.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from halo_jax.io import save_figure

__all__ = ["save_trajectory_plots", "save_reward_heatmap", "save_outcome_bars", "OUTCOME_COLOURS"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_fig(fig, path: Path, dpi: int = 110) -> None:
    save_figure(fig, path, dpi=dpi, bbox_inches="tight")


def _bounds(point_sets, margin_m: float = 2.5, min_span_m: float = 8.0):
    """(centre, half-size) (m, x and y) of the finite points of `point_sets` ((K, >=2) arrays)
    with `margin_m` around them and at least `min_span_m` across; None without a finite point."""
    pts = np.concatenate([np.asarray(p, np.float64)[:, :2].reshape(-1, 2) for p in point_sets], 0)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return None
    lo, hi = pts.min(0) - margin_m, pts.max(0) + margin_m
    return (lo + hi) / 2, np.maximum((hi - lo) / 2, min_span_m / 2)


def _crop_to(ax, point_sets) -> None:
    """Zoom `ax` onto the points of `point_sets` (`_bounds`; the map's aspect kept), so the
    paths fill the panel instead of a corner of the whole world."""
    b = _bounds(point_sets)
    if b is None:
        return
    centre, half = b
    ax.set_xlim(centre[0] - half[0], centre[0] + half[0])
    ax.set_ylim(centre[1] - half[1], centre[1] + half[1])


def save_trajectory_plots(out: Path, worlds, arr: dict, scenarios, trials: int, methods, robot_width_m: float,
                          *, labels: dict | None = None) -> list[Path]:
    """Per scenario, `trajectories_<scenario>.png` (its first trial, every method over the map, the
    expert dashed) and `trials_<scenario>.png` (all trials, one small map each) in `out`.

    Args:
      worlds: the stacked evaluation worlds, trials of scenario s at s * trials + t.
      arr: {"<method>/path": (N, T, >=2), "<method>/metric/success": (N,), "expert/path": ...}.
      labels: legend label per method (default the method's key).
    Returns: the paths written.
    """
    from halo_jax.sim.world import unstack_world
    from halo_jax.viz.sim import TRAJECTORY_COLOURS, draw_map

    labels = labels or {}
    plt = _plt()
    out = Path(out)
    written = []
    for s, scen in enumerate(scenarios):
        # The scenario's first trial, every method over the map; the expert dashed.
        i = s * trials
        world = unstack_world(worlds, i)
        fig, ax = plt.subplots(figsize=(6.4, 6.4))
        paths = {}
        for m in methods:
            ok = bool(arr[f"{m}/metric/success"][i])
            paths[f"{labels.get(m, m)} ({'success' if ok else 'fail'})"] = arr[f"{m}/path"][i]
        draw_map(ax, world, trajectories=paths, robot_width_m=robot_width_m)
        e = arr["expert/path"][i]
        ax.plot(e[:, 0], e[:, 1], "--", color="k", lw=2.0, label="expert")
        _crop_to(ax, [*paths.values(), e, np.asarray(world.start)[None], np.asarray(world.goal)[None]])
        # Below the map, never over it: a long, cropped map leaves no free corner for a dozen rows.
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7, frameon=False)
        ax.set_title(f"{scen}: trial 1 of {trials}")
        path = out / f"trajectories_{scen}.png"
        _save_fig(fig, path)
        written.append(path)
        # All trials, one small panel each, shaped like the paths' extent (a long hallway stacks
        # its panels in one column rather than leaving most of each square panel empty).
        crops = []
        for t in range(trials):
            j = s * trials + t
            wj = unstack_world(worlds, j)
            crops.append([*(arr[f"{m}/path"][j] for m in methods), arr["expert/path"][j],
                          np.asarray(wj.start)[None], np.asarray(wj.goal)[None]])
        spans = [np.array([8.0, 8.0]) if b is None else 2 * b[1] for b in map(_bounds, crops)]  # the crops' sizes
        aspect = float(np.median([w / h for w, h in spans]))
        cols = 1 if aspect > 2.5 else min(5, trials)
        rows = int(np.ceil(trials / cols))
        pw = 10.0 if cols == 1 else 3.2
        ph = float(np.clip(pw / aspect, 1.6, 4.0))
        fig, axes = plt.subplots(rows, cols, figsize=(pw * cols, ph * rows + 0.6), squeeze=False)
        for t in range(rows * cols):
            ax = axes[t // cols][t % cols]
            if t >= trials:
                ax.set_axis_off()
                continue
            j = s * trials + t
            draw_map(ax, unstack_world(worlds, j))
            for k, m in enumerate(methods):
                p = arr[f"{m}/path"][j]
                ax.plot(p[:, 0], p[:, 1], "-", color=TRAJECTORY_COLOURS[k % len(TRAJECTORY_COLOURS)], lw=1.2,
                        label=labels.get(m, m) if t == 0 else None)
            e = arr["expert/path"][j]
            ax.plot(e[:, 0], e[:, 1], "--", color="k", lw=1.2, label="expert" if t == 0 else None)
            _crop_to(ax, crops[t])
            ax.set_title(f"trial {t + 1}", fontsize=8)
            ax.set_xlabel("")
            ax.set_ylabel("")
            ax.tick_params(labelsize=6)
        # One legend from the first panel (every panel draws its own start and goal markers).
        handles, legend = axes[0][0].get_legend_handles_labels()
        # Below the panels, never over them (bbox_inches="tight" keeps it in the PNG).
        fig.legend(handles, legend, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(len(legend), 6),
                   fontsize=8, frameon=False)
        fig.suptitle(scen)
        fig.tight_layout()
        path = out / f"trials_{scen}.png"
        _save_fig(fig, path, dpi=100)
        written.append(path)
    return written


def save_reward_heatmap(path: Path, image, actions, camera, rewards, grid_shape: tuple[int, int], *,
                        title: str = "") -> None:
    """One frame's figure: the candidate arcs on the image coloured by reward (best white), beside
    the rewards as an (n_v, n_w) heat-map over the grid.

    Args:
      image: (H, W, 3) uint8 RGB, the encoder's view that `camera` describes.
      actions: (n_v * n_w, 2) the candidate grid, row-major in (v, omega).
      rewards: (n_v * n_w,) the predicted rewards.
    """
    from halo_jax.viz.trajectories import draw_trajectories

    img = np.asarray(image)
    r = np.asarray(rewards)
    actions = np.asarray(actions)
    n_v, n_w = grid_shape
    # Small frames are upscaled so that the arcs stay legible.
    scale = 3 if img.shape[0] < 200 else 2
    big = np.repeat(np.repeat(img, scale, 0), scale, 1)
    cam = camera.resized(camera.width * scale, camera.height * scale)
    drawn = draw_trajectories(big, actions, cam, r, highlight=int(np.argmax(r)))
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9.0, 4.2), gridspec_kw={"width_ratios": [1.3, 1.0]})
    a0.imshow(drawn)
    a0.set_axis_off()
    a0.set_title(title, fontsize=8)
    grid = r.reshape(n_v, n_w)
    im = a1.imshow(grid, cmap="RdYlGn", origin="lower")
    a1.set_xticks(range(n_w), [f"{w:+.2f}" for w in actions[:n_w, 1]], fontsize=7)
    a1.set_yticks(range(n_v), [f"{v:.2f}" for v in actions[::n_w, 0]], fontsize=7)
    a1.set_xlabel("omega (rad/s)")
    a1.set_ylabel("v (m/s)")
    a1.set_title("HALO reward of the 5x5 grid (centre = reference)", fontsize=8)
    fig.colorbar(im, ax=a1, fraction=0.046)
    _save_fig(fig, path)


#: Colours of the outcomes (`halo_jax.benchmark.evaluate.OUTCOMES`), in that order.
OUTCOME_COLOURS = {"reached": "#2a9d4b", "obstacle": "#6c6c6c", "glass": "#5fb3d9", "pedestrian": "#e07b28",
                   "time_limit": "#9b6fc4"}


def save_outcome_bars(path: Path, shares: dict, scenarios, methods, *, labels: dict | None = None,
                      titles: dict | None = None, suptitle: str = "") -> Path:
    """One panel per scenario: a bar per method split by how its trials end.

    Args:
      shares: {method: {scenario: {outcome: % of trials}}} (`evaluate.outcome_shares` per method).
      scenarios, methods: the panels' and the bars' order (top to bottom).
      labels, titles: display names of the methods and the scenarios.
    """
    plt = _plt()
    labels, titles = labels or {}, titles or {}
    methods = [m for m in methods if m in shares]
    fig, axes = plt.subplots(1, len(scenarios), figsize=(3.6 * len(scenarios) + 1.6, 0.34 * len(methods) + 1.3),
                             sharey=True, squeeze=False)
    ys = np.arange(len(methods))[::-1]
    for ax, scen in zip(axes[0], scenarios):
        left = np.zeros(len(methods))
        for outcome, colour in OUTCOME_COLOURS.items():
            width = np.array([shares[m][scen].get(outcome, 0.0) for m in methods])
            ax.barh(ys, width, left=left, color=colour, height=0.75, label=outcome.replace("_", " "))
            left += width
        ax.set_xlim(0, 100)
        ax.set_xticks([0, 25, 50, 75, 100])
        ax.set_xlabel("% of trials")
        ax.set_title(titles.get(scen, scen), fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(ys)
    axes[0][0].set_yticklabels([labels.get(m, m) for m in methods], fontsize=8)
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=len(OUTCOME_COLOURS), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _save_fig(fig, path)
    plt.close(fig)
    return path
