"""The benchmark's report in `results/RUN/`: the table, plots, heat-maps, curves and a summary.

This module picks what to show and reads the run's files; the figures are drawn by
`halo_jax.viz.report`.

    table.md, table.csv        ours beside the paper's Table 1 (`halo_jax.benchmark.table`)
    plots/trajectories_<scenario>.png   every method's path over the map in the scenario's first
                               trial, the expert's dashed (`halo_jax.viz.report`)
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

from halo_jax.io import atomic_write_bytes

__all__ = ["write_report", "load_table", "summary_text"]

_LABELS = {"dwa": "DWA (LiDAR)", "her_td3bc": "HER + TD3-BC", "her_iql": "HER + IQL", "halo_td3bc": "HALO + TD3-BC",
           "halo_iql": "HALO + IQL", "halo_dwa": "HALO + DWA"}


def load_table(run_dir) -> dict:
    """{table scenario key: {method: MethodResult}} from `eval/results.json`."""
    from halo_jax.benchmark.table import MethodResult

    res = json.loads((Path(run_dir) / "eval" / "results.json").read_text())
    return {s: {m: MethodResult(**c) for m, c in cells.items()} for s, cells in res["table"].items()}


def _trajectory_plots(run: Path, out: Path, scenarios, trials: int, methods, robot_width_m: float) -> list[str]:
    from halo_jax.sim.world import load_world
    from halo_jax.viz.report import save_trajectory_plots

    worlds = load_world(run / "eval" / "worlds.npz")
    with np.load(run / "eval" / "trials.npz") as z:
        arr = {k: z[k] for k in z.files}
    paths = save_trajectory_plots(out, worlds, arr, scenarios, trials, methods, robot_width_m, labels=_LABELS)
    return [str(p.relative_to(run)) for p in paths]


def _heatmaps(run: Path, out: Path, preset, n_frames: int) -> list[str]:
    """The HALO reward of the 5 x 5 grid around the recorded action, drawn on training frames."""
    import jax.numpy as jnp

    from halo_jax.data.answers import read_answers
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, eval_transform, read_features
    from halo_jax.export import load_reward
    from halo_jax.viz.report import save_reward_heatmap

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
        names = ("left", "right", "dec", "acc", "danger")
        yes = ", ".join(n for n, a in zip(names, ans.answers[t]) if a) or "none"
        path = out / f"frame_{k}_{d.name}_{t}.png"
        save_reward_heatmap(path, eval_transform(ep.image(t), transform), actions, scorer.camera, r,
                            (scorer.grid.n_v, scorer.grid.n_w),
                            title=f"{d.name} frame {t} ({kind}); oracle yes: {yes}")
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
