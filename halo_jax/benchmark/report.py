"""The benchmark's report in `results/RUN/`: the table, plots, heat-maps, curves and a summary.

    table.md, table.csv        ours beside the paper's Table 1 (`halo_jax.benchmark.table`)
    plots/trajectories_<scenario>.png   every method's path over the map in the scenario's first
                               trial, the expert's dashed (`halo_jax.sim.viz.draw_map`)
    plots/trials_<scenario>.png         all trials of the scenario, one small map each
    heatmaps/frame_*.png       the HALO reward of a candidate grid drawn on training frames
    curves/*.png               the reward model's and the four policies' training curves
    bundles/                   reward.msgpack and the four policy bundles (exported by the stages)
    manifest.json              configs, seeds, versions, wall time per stage (the pipeline)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from halo_jax.io import atomic_write_bytes, save_figure

__all__ = ["write_report", "load_table", "summary_text"]

_LABELS = {"dwa": "DWA (LiDAR)", "her_td3bc": "HER + TD3-BC", "her_iql": "HER + IQL", "halo_td3bc": "HALO + TD3-BC",
           "halo_iql": "HALO + IQL", "halo_dwa": "HALO + DWA"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_fig(fig, path: Path, dpi: int = 110) -> None:
    save_figure(fig, path, dpi=dpi, bbox_inches="tight")


def load_table(run_dir) -> dict:
    """{table scenario key: {method: MethodResult}} from `eval/results.json`."""
    from halo_jax.benchmark.table import MethodResult

    res = json.loads((Path(run_dir) / "eval" / "results.json").read_text())
    return {s: {m: MethodResult(**c) for m, c in cells.items()} for s, cells in res["table"].items()}


def _trajectory_plots(run: Path, out: Path, scenarios, trials: int, methods, robot_width_m: float) -> list[str]:
    from halo_jax.sim.viz import _TRAJ_COLOURS, draw_map
    from halo_jax.sim.world import load_world, unstack_world

    plt = _plt()
    worlds = load_world(run / "eval" / "worlds.npz")
    with np.load(run / "eval" / "trials.npz") as z:
        arr = {k: z[k] for k in z.files}
    written = []
    for s, scen in enumerate(scenarios):
        # The scenario's first trial, every method over the map; the expert dashed.
        i = s * trials
        world = unstack_world(worlds, i)
        fig, ax = plt.subplots(figsize=(6.4, 6.4))
        paths = {}
        for m in methods:
            ok = bool(arr[f"{m}/metric/success"][i])
            paths[f"{_LABELS.get(m, m)} ({'success' if ok else 'fail'})"] = arr[f"{m}/path"][i]
        draw_map(ax, world, trajectories=paths, robot_width_m=robot_width_m)
        e = arr["expert/path"][i]
        ax.plot(e[:, 0], e[:, 1], "--", color="k", lw=2.0, label="expert")
        ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
        ax.set_title(f"{scen}: trial 1 of {trials}")
        path = out / f"trajectories_{scen}.png"
        _save_fig(fig, path)
        written.append(str(path.relative_to(run)))
        # All trials, one small panel each.
        cols = min(5, trials)
        rows = int(np.ceil(trials / cols))
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
        for t in range(rows * cols):
            ax = axes[t // cols][t % cols]
            if t >= trials:
                ax.set_axis_off()
                continue
            j = s * trials + t
            draw_map(ax, unstack_world(worlds, j))
            for k, m in enumerate(methods):
                p = arr[f"{m}/path"][j]
                ax.plot(p[:, 0], p[:, 1], "-", color=_TRAJ_COLOURS[k % len(_TRAJ_COLOURS)], lw=1.2,
                        label=_LABELS.get(m, m) if t == 0 else None)
            e = arr["expert/path"][j]
            ax.plot(e[:, 0], e[:, 1], "--", color="k", lw=1.2, label="expert" if t == 0 else None)
            ax.set_title(f"trial {t + 1}", fontsize=8)
            ax.set_xlabel("")
            ax.set_ylabel("")
            ax.tick_params(labelsize=6)
        # One legend from the first panel (every panel draws its own start and goal markers).
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 5), fontsize=7)
        fig.suptitle(scen)
        path = out / f"trials_{scen}.png"
        _save_fig(fig, path, dpi=80)
        written.append(str(path.relative_to(run)))
    return written


def _heatmaps(run: Path, out: Path, preset, n_frames: int) -> list[str]:
    """The HALO reward of the 5 x 5 grid around the recorded action, drawn on training frames."""
    import jax.numpy as jnp

    from halo_jax.data.answers import read_answers
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, eval_transform, read_features
    from halo_jax.draw import draw_trajectories
    from halo_jax.export import load_reward

    scorer = load_reward(run / "bundles" / "reward.msgpack")
    info = json.loads((run / "episodes" / "index.json").read_text())["episodes"]
    # Frames from expert and danger drives alike, spread over the episodes.
    picks = []
    for e in info[:: max(1, len(info) // max(n_frames, 1))][:n_frames]:
        d = run / "episodes" / e["episode"]
        ep = read_episode(d)
        ans = read_answers(d, num_frames=len(ep))
        danger = np.flatnonzero(ans.answers[:, 4])
        picks.append((d, ep, ans, int(danger[0]) if len(danger) else len(ep) // 2, e["kind"]))
    transform = EvalTransform(resize_short=preset.resize_px, crop=preset.image_px)
    written = []
    for k, (d, ep, ans, t, kind) in enumerate(picks):
        feats, _ = read_features(d)
        ref = np.array([ep.v[t], ep.omega[t]], np.float32)
        if ans.answers[t, 4] and np.all(np.isfinite(ans.corrective[t])):
            ref = ans.corrective[t]
        actions = np.asarray(scorer.grid.actions(jnp.asarray(ref)))
        r = np.asarray(scorer(jnp.asarray(feats[t], jnp.float32), jnp.asarray(actions)))
        img = eval_transform(ep.image(t), transform)
        scale = 3 if img.shape[0] < 200 else 2
        big = np.repeat(np.repeat(img, scale, 0), scale, 1)
        cam = scorer.camera.resized(scorer.camera.width * scale, scorer.camera.height * scale)
        drawn = draw_trajectories(big, actions, cam, r, highlight=int(np.argmax(r)))
        plt = _plt()
        fig, (a0, a1) = plt.subplots(1, 2, figsize=(9.0, 4.2), gridspec_kw={"width_ratios": [1.3, 1.0]})
        a0.imshow(drawn)
        a0.set_axis_off()
        names = ("left", "right", "dec", "acc", "danger")
        yes = ", ".join(n for n, a in zip(names, ans.answers[t]) if a) or "none"
        a0.set_title(f"{d.name} frame {t} ({kind}); oracle yes: {yes}", fontsize=8)
        grid = r.reshape(scorer.grid.n_v, scorer.grid.n_w)
        im = a1.imshow(grid, cmap="RdYlGn", origin="lower")
        a1.set_xticks(range(scorer.grid.n_w), [f"{w:+.2f}" for w in actions[: scorer.grid.n_w, 1]], fontsize=7)
        a1.set_yticks(range(scorer.grid.n_v), [f"{v:.2f}" for v in actions[:: scorer.grid.n_w, 0]], fontsize=7)
        a1.set_xlabel("omega (rad/s)")
        a1.set_ylabel("v (m/s)")
        a1.set_title("HALO reward of the 5x5 grid (centre = reference)", fontsize=8)
        fig.colorbar(im, ax=a1, fraction=0.046)
        path = out / f"frame_{k}_{d.name}_{t}.png"
        _save_fig(fig, path)
        written.append(str(path.relative_to(run)))
    return written


def _curves(run: Path, out: Path) -> list[str]:
    written = []
    sources = [("reward", run / "reward" / "curves.png")]
    for name in ("halo_iql", "halo_td3bc", "her_iql", "her_td3bc"):
        sources.append((name, run / "policies" / name / "curves.png"))
    for name, src in sources:
        if src.exists():
            dst = out / f"{name}.png"
            shutil.copyfile(src, dst)
            written.append(str(dst.relative_to(run)))
    return written


def summary_text(run: Path, table: dict, manifest: dict | None) -> str:
    """The lines printed at the end of a benchmark run."""
    from halo_jax.benchmark.table import METHOD_TITLES, SCENARIO_TITLES

    lines = [f"halo-jax benchmark: results in {run}/"]
    for scen, cells in table.items():
        lines.append(f"  {SCENARIO_TITLES.get(scen, scen)}")
        for m, c in cells.items():
            lines.append(f"    {METHOD_TITLES.get(m, m):<18} success {c.success:5.1f}%  norm. length {c.norm_length:6.3f}"
                         f"  Frechet {c.frechet:6.3f} m")
    if manifest:
        total = sum(s.get("wall_s", 0.0) for s in manifest.get("stages", {}).values())
        lines.append("  stage wall times (s): " + ", ".join(f"{k} {v.get('wall_s', 0):.0f}"
                                                           for k, v in manifest.get("stages", {}).items())
                     + f"; total {total:.0f} s")
    lines += [f"  table:        {run}/table.md (and table.csv), ours beside the paper's Table 1",
              f"  trajectories: {run}/plots/trajectories_*.png (first trial), trials_*.png (all trials)",
              f"  reward:       {run}/heatmaps/*.png (HALO reward on frames), curves in {run}/curves/",
              f"  bundles:      {run}/bundles/ (reward.msgpack, four policy bundles)",
              f"  provenance:   {run}/manifest.json (configs, seeds, versions, wall time per stage)"]
    return "\n".join(lines)


def write_report(ctx) -> dict:
    """Write the report of a finished evaluation into the run directory; returns what it wrote."""
    from halo_jax.benchmark.table import to_csv, to_markdown

    run = Path(ctx.out)
    preset = ctx.preset
    res = json.loads((run / "eval" / "results.json").read_text())
    table = load_table(run)
    atomic_write_bytes(run / "table.md", to_markdown(table).encode())
    atomic_write_bytes(run / "table.csv", to_csv(table).encode())
    out = {"table": ["table.md", "table.csv"]}
    for sub in ("plots", "heatmaps", "curves"):
        (run / sub).mkdir(exist_ok=True)
    methods = [m for m in res["methods"] if m != "expert"]
    out["plots"] = _trajectory_plots(run, run / "plots", res["scenarios"], res["trials"], methods,
                                     preset.robot_config.width_m)
    out["heatmaps"] = _heatmaps(run, run / "heatmaps", preset, preset.heatmap_frames)
    out["curves"] = _curves(run, run / "curves")
    out["bundles"] = sorted(str(p.relative_to(run)) for p in (run / "bundles").glob("*.msgpack"))
    manifest = None
    if (run / "manifest.json").exists():
        manifest = json.loads((run / "manifest.json").read_text())
    text = summary_text(run, table, manifest)
    atomic_write_bytes(run / "summary.txt", (text + "\n").encode())
    ctx.log(text)
    return out
