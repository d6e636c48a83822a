"""Grid augmentation on vs off for HALO + IQL, on a finished benchmark run's data.

    python experiments/grid_augmentation.py [--run results/demo] [--preset demo] [--out results/grid_aug]

Reads the run's episodes, features and reward bundle, relabels the transitions twice (recorded
action only; recorded action + the 24 other grid actions with their HALO rewards), trains IQL on
each with the preset's networks, schedule and seeds, then drives both policies in the same
randomised closed-loop trials as the benchmark's evaluation. Writes `grid_augmentation.json` and
`grid_augmentation.md` (wall time per update, validation action error and Frechet, closed-loop
success, normalised length and Frechet per scenario) and prints the table.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from halo_jax.errors import OneLineParser


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="results/demo", help="finished `halo-jax benchmark` run directory")
    ap.add_argument("--preset", default="demo", help="the preset that run used")
    ap.add_argument("--out", default="results/grid_aug")
    ap.add_argument("--steps", type=int, default=None, help="IQL updates (default: the preset's)")
    args = ap.parse_args(argv)
    from halo_jax.errors import InputError

    try:
        return _augment(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _augment(args) -> int:
    from halo_jax.benchmark import evaluate as E
    from halo_jax.benchmark.pipeline import BenchmarkContext, _episode_dirs, evaluation_key, make_encoder
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.benchmark.table import SCENARIOS
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features
    from halo_jax.errors import InputError
    from halo_jax.export import load_policy, load_reward
    from halo_jax.io import atomic_write_text
    from halo_jax.rl.common import Networks
    from halo_jax.rl.train import fit_policy
    from halo_jax.rl.rewards import RewardConfig
    from halo_jax.rl.transitions import build_offline_data
    from halo_jax.sim.expert import run_expert

    p = get_preset(args.preset)
    run = Path(args.run)
    bundle = run / "bundles" / "reward.msgpack"
    if not bundle.exists():
        raise InputError(f"{bundle}: no reward bundle; run `halo-jax benchmark --preset {args.preset} --out {run}` first")
    dirs = _episode_dirs(BenchmarkContext(out=run, preset=p, progress=False))
    episodes = [read_episode(d) for d in dirs]
    feats = [read_features(d)[0] for d in dirs]
    score = load_reward(bundle).score
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = p.iql if args.steps is None else dataclasses.replace(p.iql, steps=args.steps)
    nets = Networks(p.networks, camera=p.encoder_camera)

    rows = {}
    for grid in (False, True):
        name = "grid_on" if grid else "grid_off"
        data = build_offline_data(episodes, feats, dataclasses.replace(p.transitions, grid_augmentation=grid),
                                  RewardConfig(kind="halo"), score=score)
        if (out / name).exists():
            shutil.rmtree(out / name)  # train from scratch, so the wall time is the training's
        t0 = time.perf_counter()
        res = fit_policy(data, out / name, cfg, nets, transition_meta={"reward": "halo", "grid": grid}, progress=True)
        wall = time.perf_counter() - t0
        last = res["history"][-1]
        rows[name] = {"train_s": wall, "s_per_update": wall / max(int(res["step"]), 1), "steps": int(res["step"]),
                      "val_action_error": last.get("val/action_error"), "val_frechet": last.get("val/frechet"),
                      "bundle": str(res["bundles"][0])}

    ev, robot = p.eval, p.robot_config
    worlds = E.evaluation_worlds(ev, robot)
    n = int(worlds.start.shape[0])
    key = evaluation_key(ev)
    expert = E.trial_record(*run_expert(worlds, key, robot, E.sim_config(ev, robot, None)), E.sim_config(ev, robot, None))
    encoder = make_encoder(p)
    for name, row in rows.items():
        policy, camera = E.make_policy("halo_iql", robot=robot, dwa_config=p.dwa, dt=ev.dt, encoder=encoder,
                                       act=load_policy(row["bundle"]).act)
        rec = E.run_method(policy, worlds, np.zeros((n,), np.float32), key, E.sim_config(ev, robot, p.encoder_camera))
        m = E.trial_metrics(rec, expert)
        table = E.summarise({"halo_iql": m}, tuple(ev.scenarios), ev.trials, SCENARIOS)
        row["closed_loop"] = {s: dataclasses.asdict(c["halo_iql"]) for s, c in table.items()}
        row["success_pct_all"] = float(100 * np.mean(m["success"]))

    md = _markdown(rows, args)
    atomic_write_text(out / "grid_augmentation.json", json.dumps(rows, indent=2, default=float) + "\n")
    atomic_write_text(out / "grid_augmentation.md", md)
    print(md)
    return 0


def _fmt(x, spec=".3f"):
    return "—" if x is None else format(float(x), spec)


def _markdown(rows: dict, args) -> str:
    lines = [f"# Grid augmentation, HALO + IQL ({args.preset} preset data from {args.run})", "",
             "| | s / update | val action error | val Frechet (m) | closed-loop success (all trials) |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name.replace('_', ' ')} | {_fmt(r['s_per_update'], '.4f')} | {_fmt(r['val_action_error'])} | "
                     f"{_fmt(r['val_frechet'])} | {r['success_pct_all']:.0f} % |")
    lines += ["", "Per scenario (success %, normalised length, Frechet m):", ""]
    for name, r in rows.items():
        cells = "; ".join(f"{s}: {c['success']:.0f} %, {c['norm_length']:.2f}, {c['frechet']:.2f}"
                          for s, c in r["closed_loop"].items())
        lines.append(f"- {name.replace('_', ' ')}: {cells}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
