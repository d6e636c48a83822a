"""The grid demo: what HALO's supervision looks like for one frame, end to end on the pure core.

For a reference action and several answer patterns it builds the 5 x 5 action grid, the
Boltzmann probabilities, the scene scale, the Pref targets and the ranking, computes the
trajectory masks the reward model sees, and draws all of it (arcs on a camera frame coloured
by Pref, heat-maps over the grid, the masks). Nothing is faked: every number comes from
`halo_jax.preferences` / `halo_jax.geometry`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from halo_jax.io import atomic_write_bytes, save_figure
from halo_jax.viz.trajectories import save_png

PATTERNS = {
    "all allowed": ([True, True, True, True], False),
    "no left turn": ([False, True, True, True], False),
    "keep straight, slow down": ([False, False, True, False], False),
    "danger (corrective action)": ([False, True, True, False], True),
}


@dataclasses.dataclass(frozen=True)
class GridDemoConfig:
    """Inputs of the grid demo.

    Attributes:
      reference: recorded (v m/s, omega rad/s) of the frame (ours: a gentle left curve).
      corrective: the corrective reference used for the danger pattern (ours: slow, sharp right).
      camera: camera preset name ('jackal' or 'spot').
    """

    reference: tuple[float, float] = (1.2, 0.2)
    corrective: tuple[float, float] = (0.4, -0.8)
    camera: str = "jackal"


def grid_supervision(reference, answers, danger):
    """Grid, P, lambda, Pref and ranking of one frame (host arrays)."""
    import jax.numpy as jnp

    from halo_jax.preferences import (action_grid, boltzmann_probabilities, preference_ranking,
                                      preference_scores, scene_scale)

    ref = jnp.asarray(reference, jnp.float32)
    ans = jnp.asarray(answers, bool)
    grid = action_grid(ref)
    return {
        "grid": np.asarray(grid),
        "p": np.asarray(boltzmann_probabilities(grid, ref, ans)),
        "lambda": float(scene_scale(ans, danger)),
        "pref": np.asarray(preference_scores(grid, ref, ans, danger)),
        "ranking": np.asarray(preference_ranking(grid, ref, ans, danger)),
    }


def run_grid_demo(out_dir: str | os.PathLike, config: GridDemoConfig = GridDemoConfig()) -> dict:
    """Write the demo's figures and summary into `out_dir`; returns the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from halo_jax.viz.trajectories import draw_trajectories, ground_checkerboard
    from halo_jax.geometry import CameraConfig, trajectory_masks

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    camera = CameraConfig.preset(config.camera)
    view = camera.resized(640, 360)
    frame = ground_checkerboard(view)

    summary = {"reference": list(config.reference), "corrective": list(config.corrective),
               "camera": config.camera, "patterns": {}}
    fig, axes = plt.subplots(len(PATTERNS), 2, figsize=(11, 3.2 * len(PATTERNS)),
                             gridspec_kw={"width_ratios": [1.9, 1]})
    for row, (name, (answers, danger)) in enumerate(PATTERNS.items()):
        ref = config.corrective if danger else config.reference
        sup = grid_supervision(ref, answers, danger)
        position = np.empty(25, int)
        position[sup["ranking"]] = np.arange(25)
        # Colour by rank (green = preferred): Pref itself is negative on danger frames.
        img = draw_trajectories(frame, sup["grid"], view, -position, highlight=12)
        ax = axes[row, 0]
        ax.imshow(img)
        ax.set_title(f"{name}: 3-s arcs coloured by rank, reference white (lambda = {sup['lambda']:.2f}); "
                     "1 m squares", fontsize=8)
        ax.axis("off")
        ax = axes[row, 1]
        p = sup["p"].reshape(5, 5)
        ax.imshow(p, cmap="viridis")
        for k in range(25):
            i, j = divmod(k, 5)
            ax.text(j, i, f"{position[k] + 1}\n{p[i, j]:.3f}", ha="center", va="center", fontsize=6,
                    color="w" if p[i, j] < p.max() / 2 else "k")
        vs, ws = sup["grid"][::5, 0], sup["grid"][:5, 1]
        ax.set_yticks(range(5), [f"{v:.2f}" for v in vs])
        ax.set_xticks(range(5), [f"{w:+.2f}" for w in ws])
        ax.set_ylabel("v (m/s)")
        ax.set_xlabel("omega (rad/s), + = left")
        ax.set_title("P(v, omega | U): rank / probability", fontsize=9)
        g = sup["grid"]
        left_mass = float(sup["p"][g[:, 1] > ref[1]].sum())
        right_mass = float(sup["p"][g[:, 1] < ref[1]].sum())
        slow_mass = float(sup["p"][g[:, 0] < ref[0]].sum())
        fast_mass = float(sup["p"][g[:, 0] > ref[0]].sum())
        summary["patterns"][name] = {
            "answers": dict(zip(["left", "right", "decelerate", "accelerate"], answers)),
            "danger": danger,
            "reference": list(ref),
            "lambda": sup["lambda"],
            "ranking_top5": [[round(float(x), 3) for x in g[k]] for k in sup["ranking"][:5]],
            "mass": {"left": left_mass, "right": right_mass, "slower": slow_mass, "faster": fast_mass},
        }
    fig.tight_layout()
    save_figure(fig, out / "preferences.png", dpi=110, bbox_inches="tight")

    masks = {}
    for label, ref in [("straight", (1.0, 0.0)), ("turning", (1.0, 0.5))]:
        from halo_jax.preferences import action_grid
        import jax.numpy as jnp

        m = np.asarray(trajectory_masks(action_grid(jnp.asarray(ref)), camera))
        masks[label] = m
        tiles = np.pad(m.reshape(5, 5, 32, 32), ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=0.5)
        tiles = tiles.transpose(0, 2, 1, 3).reshape(5 * 34, 5 * 34)
        big = np.kron(tiles, np.ones((3, 3)))
        save_png(out / f"masks_{label}.png", np.repeat((big * 255).astype(np.uint8)[..., None], 3, -1))
        summary[f"mask_cells_{label}"] = [int(x) for x in m.reshape(25, -1).sum(-1)]

    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    return summary
