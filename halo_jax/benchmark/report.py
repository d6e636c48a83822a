"""The benchmark's report in `results/RUN/`: the table, plots, heat-maps, curves and a summary.

This module picks what to show and reads the run's files; the figures are drawn by
`halo_jax.viz.report`.

    table.md, table.csv        ours beside the paper's Table 1 (`halo_jax.benchmark.table`), one
                               table per evaluation robot: the Husky (headline), then the Jackal
    plots/trajectories_<scenario>.png   every method's path over the map in the scenario's first
                               trial, the expert's dashed (`halo_jax.viz.report`)
    plots/trials_<scenario>.png         all trials of the scenario, one small map each
    heatmaps/frame_*.png       the HALO reward of a candidate grid drawn on training frames
    curves/*.png               every reward model's and every policy's training curves (VANP's:
                               vanp_pretrain_seed<s>.png and vanp_policy_seed<s>.png per seed; the
                               privileged features' reward models: reward_privileged_seed<s>.png)
    ladder.md                  the diagnostic ladder: what each row reads, its reward model's train /
                               validation top-1 and Kendall tau (the learned features' and the
                               privileged features'), its curves; how every row's trials end
    plots/outcomes_<robot>.png how each method's trials end per scenario (goal, what it hit, time limit)
    bundles/                   reward_seed<s>.msgpack and <method>_seed<s>.msgpack per seed
                               (reward.msgpack, <method>.msgpack: the first seed's)
    manifest.json              configs, seeds, versions, wall time per stage (the pipeline)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from halo_jax.io import atomic_write_bytes

__all__ = ["write_report", "load_table", "load_tables", "summary_text", "read_finished_run"]

_LABELS = {"dwa": "DWA (LiDAR)", "vanp": "VANP", "her_td3bc": "HER + TD3-BC", "her_iql": "HER + IQL",
           "halo_td3bc": "HALO + TD3-BC", "halo_iql": "HALO + IQL", "halo_dwa": "HALO + DWA", "bc": "BC (diag.)",
           "oracle_iql": "Oracle + IQL (diag.)",
           "oracle_td3bc": "Oracle + TD3-BC (diag.)", "oracle_dwa": "Oracle + DWA (diag., privileged)",
           "privileged_iql": "Privileged feat. + IQL (diag.)"}
POLICY_DIRS = ("halo_iql", "halo_td3bc", "her_iql", "her_td3bc", "bc", "oracle_iql", "oracle_td3bc", "privileged_iql")
# The reward models' directories: the learned one's (`reward/`) and the privileged features' rung's.
REWARD_DIRS = ("reward", "reward_privileged")


def read_finished_run(run) -> tuple[dict, dict]:
    """(manifest.json, eval/results.json) of a finished benchmark run directory, for the scripts
    that drive its bundles again; InputError names the file that is missing, unreadable or lacks
    the fields they read (the preset and its configuration; the scenarios, trials, robots and
    each robot's seeds)."""
    from halo_jax.errors import InputError

    run = Path(run)
    manifest_path, results_path = run / "manifest.json", run / "eval" / "results.json"
    for path in (manifest_path, results_path, run / "eval" / "worlds.npz"):
        if not path.is_file():
            raise InputError(f"{path}: missing (give a finished benchmark run directory with --run)")
    try:
        manifest, results = json.loads(manifest_path.read_text()), json.loads(results_path.read_text())
        fields = (manifest["preset"], manifest["config"]["eval"], results["scenarios"], int(results["trials"]),
                  results["robots"], results["robot_seeds"])
        if not all(isinstance(x, t) for x, t in zip(fields, (str, dict, list, int, list, dict))):
            raise TypeError("a field of the wrong type")
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{manifest_path}: not a benchmark run's manifest and results ({err})") from None
    return manifest, results


def _cells(table: dict) -> dict:
    from halo_jax.benchmark.table import MethodResult

    return {s: {m: MethodResult(**c) for m, c in cells.items()} for s, cells in table.items()}


def load_table(run_dir) -> dict:
    """{table scenario key: {method: MethodResult}} of the headline robot from `eval/results.json`."""
    res = json.loads((Path(run_dir) / "eval" / "results.json").read_text())
    return _cells(res["table"])


def load_tables(run_dir) -> dict:
    """{robot: {table scenario key: {method: MethodResult}}}, headline robot first (a run without
    per-robot tables: its one table under the training robot's name)."""
    res = json.loads((Path(run_dir) / "eval" / "results.json").read_text())
    tables = res.get("tables") or {res.get("train_robot", "jackal"): res["table"]}
    return {r: _cells(t) for r, t in tables.items()}


def _trajectory_plots(run: Path, out: Path, scenarios, trials: int, methods, robot_width_m: float) -> list[str]:
    from halo_jax.sim.world import load_world
    from halo_jax.viz.report import save_trajectory_plots

    worlds = load_world(run / "eval" / "worlds.npz")
    with np.load(run / "eval" / "trials.npz") as z:
        # Arrays are (seeds, trials, ...); the plots show the first seed's trials.
        arr = {k: z[k][0] for k in z.files}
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
    written, sources = [], []
    for stem in REWARD_DIRS:
        seeds = sorted((run / stem).glob("seed*/curves.png"))
        sources += [(stem, seeds[0])] if seeds else []
        sources += [(f"{stem}_{p.parent.name}", p) for p in seeds]
    for name in POLICY_DIRS:
        sources.append((name, run / "policies" / name / "curves.png"))
    sources.append(("geomnet", run / "encoder" / "curves.png"))  # with the geomnet encoder only
    for name, src in sources:
        if src.exists():
            dst = out / f"{name}.png"
            shutil.copyfile(src, dst)
            written.append(str(dst.relative_to(run)))
    from halo_jax.benchmark.vanp_stage import vanp_curves

    return written + vanp_curves(run, out)


def _reward_rows(run: Path, stem: str = "reward") -> list[dict]:
    rows = []
    for p in sorted((run / stem).glob("seed*/summary.json")):
        rows.append(json.loads(p.read_text()))
    return rows


def _fmt(x) -> str:
    return "–" if x is None else f"{x:.3f}"


def ladder_text(run: Path, res: dict) -> str:
    """ladder.md: per row of the run (learned path and diagnostics), what it reads, its reward
    model's train / validation top-1 and Kendall tau (mean over seeds, each seed's in brackets)
    and its curves."""
    from halo_jax.benchmark.table import ALL_TITLES, LADDER_READS

    rews = {stem: _reward_rows(run, stem) for stem in REWARD_DIRS}
    keys = ("train_top1", "train_kendall_tau", "val_top1", "val_kendall_tau")

    def learned_cell(k, stem="reward"):
        xs = [r.get(k) for r in rews[stem]]
        vals = [x for x in xs if x is not None]
        if not vals:
            return "–"
        return f"{np.mean(vals):.3f} ({', '.join(_fmt(x) for x in xs)})"

    reads = {"dwa": "LiDAR + goal", "her_td3bc": "camera + goal; trained on the hand-engineered reward (LiDAR)",
             "her_iql": "camera + goal; trained on the hand-engineered reward (LiDAR)",
             "vanp": "camera history + goal; its own encoder, pre-trained from scratch on the same episodes",
             "halo_td3bc": "camera + goal; trained on the learned reward", "halo_iql":
             "camera + goal; trained on the learned reward", "halo_dwa": "camera + goal (learned reward live)",
             **LADDER_READS}
    learned_reward = ("halo_td3bc", "halo_iql", "halo_dwa")
    oracle = ("oracle_iql", "oracle_td3bc", "oracle_dwa")
    lines = ["# Learned path and diagnostic ladder", "",
             f"Seeds: {', '.join(str(s) for s in res.get('seeds', []))}. Reward-model metrics of the best "
             "(lowest validation loss) epoch, mean over seeds (each seed's in brackets). The oracle rows use "
             "the reward model's targets themselves (top-1 and tau 1 by construction). The privileged "
             "features' row: the same reward model, split, answers and epochs on what a perfect encoder "
             "could give (the renderer's per-patch depth and surface class), the encoder's ceiling.", "",
             "| Row | Reads at test time | Reward | Train top-1 | Train tau | Val top-1 | Val tau | Curves |",
             "|" + "---|" * 8]
    for m in res["methods"]:
        if m == "expert":
            continue
        if m in learned_reward:
            reward, cells = "learned (one model per seed)", [learned_cell(k) for k in keys]
        elif m in oracle:
            reward, cells = "oracle's targets", ["1 (exact)"] * 4
        elif m == "privileged_iql":
            reward = "learned on the privileged features (one model per seed)"
            cells = [learned_cell(k, "reward_privileged") for k in keys]
        elif m == "bc":
            reward, cells = "none", ["–"] * 4
        elif m == "vanp":
            reward, cells = "none (VICReg pre-training, then the recorded waypoints)", ["–"] * 4
        elif m.startswith("her"):
            reward, cells = "hand-engineered", ["–"] * 4
        else:
            reward, cells = "none (DWA costs)", ["–"] * 4
        curve = f"curves/{m}.png" if (run / "curves" / f"{m}.png").exists() else (
            "curves/reward_seed*.png" if m == "halo_dwa" else "–")
        if m == "privileged_iql" and rews["reward_privileged"]:
            curve += ", curves/reward_privileged_seed*.png"
        lines.append(f"| {ALL_TITLES.get(m, m)} | {reads.get(m, '–')} | {reward} | " + " | ".join(cells)
                     + f" | {curve} |")
    return "\n".join(lines) + "\n"


def _scenario_titles(res: dict) -> dict:
    from halo_jax.benchmark.table import SCENARIO_TITLES, SCENARIOS

    return {name: SCENARIO_TITLES[key] for name, key in zip(res["scenarios"], SCENARIOS)}


def outcomes_text(res: dict) -> str:
    """Markdown: per evaluation robot and scenario, how each row's trials end (% of its trials,
    every seed pooled); '' for a run whose results predate the outcomes."""
    from halo_jax.benchmark.evaluate import OUTCOMES
    from halo_jax.benchmark.table import ALL_TITLES

    outcomes = res.get("outcomes")
    if not outcomes:
        return ""
    titles = _scenario_titles(res)
    lines = ["## How the trials end", "",
             "% of each row's trials (every seed pooled): the goal reached without a collision, a "
             "collision with an opaque obstacle (boxes, walls, cylinders), a glass pane or a "
             "pedestrian, or the time limit. Figures: plots/outcomes_<robot>.png.", ""]
    for robot, per_method in outcomes.items():
        lines += [f"### Driven by the {robot.capitalize()}", "",
                  "| Scenario | Row | " + " | ".join(o.replace("_", " ") for o in OUTCOMES) + " |",
                  "|" + "---|" * (len(OUTCOMES) + 2)]
        for scen in res["scenarios"]:
            first = True
            for m in res["methods"]:
                if m not in per_method:
                    continue
                cells = " | ".join(f"{per_method[m][scen][o]:.0f}" for o in OUTCOMES)
                name = "Expert (privileged, the reference)" if m == "expert" else ALL_TITLES.get(m, m)
                lines.append(f"| {titles[scen] if first else ''} | {name} | {cells} |")
                first = False
        lines.append("")
    return "\n".join(lines)


def _outcome_plots(run: Path, res: dict) -> list[str]:
    from halo_jax.viz.report import save_outcome_bars

    written = []
    for robot, per_method in (res.get("outcomes") or {}).items():
        path = save_outcome_bars(run / "plots" / f"outcomes_{robot}.png", per_method, res["scenarios"],
                                 res["methods"], labels={**_LABELS, "expert": "Expert (privileged)"},
                                 titles=_scenario_titles(res),
                                 suptitle=f"How the trials end, driven by the {robot.capitalize()}")
        written.append(str(path.relative_to(run)))
    return written


def summary_text(run: Path, table: dict, manifest: dict | None, *, train_robot: str = "jackal") -> str:
    """The lines printed at the end of a benchmark run. `table`: one robot's table, or
    {robot: table} for every evaluation robot (headline first)."""
    from halo_jax.benchmark.table import ALL_TITLES, SCENARIO_TITLES

    lines = [f"halo-jax benchmark: results in {run}/"]
    tables = table if table and all(k not in SCENARIO_TITLES for k in table) else {None: table}
    for robot, tab in tables.items():
        if robot is not None:
            how = "the training robot" if robot == train_robot else f"trained on {train_robot} drives"
            lines.append(f" driven by the {robot} ({how})")
        for scen, cells in tab.items():
            lines.append(f"  {SCENARIO_TITLES.get(scen, scen)}")
            for m, c in cells.items():
                cont = "" if np.isnan(c.frechet_cont) else f" (continuous {c.frechet_cont:6.3f} m)"
                lines.append(f"    {ALL_TITLES.get(m, m):<18} success {c.success:5.1f}%  norm. length "
                             f"{c.norm_length:6.3f}  Frechet {c.frechet:6.3f} m{cont}")
    if manifest:
        total = sum(s.get("wall_s", 0.0) for s in manifest.get("stages", {}).values())
        lines.append("  stage wall times (s): " + ", ".join(f"{k} {v.get('wall_s', 0):.0f}"
                                                           for k, v in manifest.get("stages", {}).items())
                     + f"; total {total:.0f} s")
    lines += [f"  table:        {run}/table.md (and table.csv), ours beside the paper's Table 1, per robot",
              f"  trajectories: {run}/plots/trajectories_*.png (first trial), trials_*.png (all trials)",
              f"  actions:      {run}/plots/actions.png (the four policies' actions on five training frames)",
              f"  reward:       {run}/heatmaps/*.png (HALO reward on frames), curves in {run}/curves/",
              f"  diagnostics:  {run}/ladder.md (what each row reads, reward-model metrics, curves, "
              "how the trials end)",
              f"  outcomes:     {run}/plots/outcomes_*.png (goal, what each method hit, or the time limit)",
              f"  bundles:      {run}/bundles/ (reward and policy bundles, one per seed)",
              f"  provenance:   {run}/manifest.json (configs, seeds, versions, wall time per stage)"]
    return "\n".join(lines)


def _actions_figure(run: Path) -> str | None:
    """The paper appendix's qualitative figure (five frames, the four policies' actions against
    the recorded one) on the run's first long-enough episode; None if a bundle is missing."""
    from halo_jax.viz.actions import BENCHMARK_BUNDLES, show_benchmark_actions

    if not all((run / "bundles" / f"{stem}.msgpack").exists() for stem in BENCHMARK_BUNDLES.values()):
        return None
    return str(show_benchmark_actions(run, run / "plots" / "actions.png", frames=5).relative_to(run))


def write_report(ctx) -> dict:
    """Write the report of a finished evaluation into the run directory; returns what it wrote."""
    from halo_jax.benchmark.table import tables_csv, tables_markdown
    from halo_jax.robots import RobotConfig

    run = Path(ctx.out)
    preset = ctx.preset
    res = json.loads((run / "eval" / "results.json").read_text())
    tables = load_tables(run)
    err = res.get("frechet_tol_m")
    atomic_write_bytes(run / "table.md", tables_markdown(tables, train_robot=preset.robot,
                                                         frechet_err_m=None if err is None else 2 * err).encode())
    atomic_write_bytes(run / "table.csv", tables_csv(tables).encode())
    out = {"table": ["table.md", "table.csv"]}
    for sub in ("plots", "heatmaps", "curves"):
        (run / sub).mkdir(exist_ok=True)
    methods = [m for m in res["methods"] if m != "expert"]
    # The plots show the headline robot's trials (eval/trials.npz), drawn with its width.
    head = RobotConfig.preset(next(iter(tables)))
    out["plots"] = _trajectory_plots(run, run / "plots", res["scenarios"], res["trials"], methods, head.width_m)
    out["heatmaps"] = _heatmaps(run, run / "heatmaps", preset, preset.heatmap_frames)
    out["curves"] = _curves(run, run / "curves")
    out["actions"] = _actions_figure(run)
    out["plots"] += _outcome_plots(run, res)
    ladder = ladder_text(run, res)
    outcomes = outcomes_text(res)
    atomic_write_bytes(run / "ladder.md", (ladder + ("\n" + outcomes if outcomes else "")).encode())
    out["ladder"] = "ladder.md"
    out["bundles"] = sorted(str(p.relative_to(run)) for p in (run / "bundles").glob("*.msgpack"))
    manifest = None
    if (run / "manifest.json").exists():
        manifest = json.loads((run / "manifest.json").read_text())
    text = summary_text(run, tables, manifest, train_robot=preset.robot)
    atomic_write_bytes(run / "summary.txt", (text + "\n").encode())
    ctx.log(text)
    return out
