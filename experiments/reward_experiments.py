"""Reward-model experiments on a finished benchmark run: one variable at a time, over seeds.

    .venv/bin/python experiments/reward_experiments.py ceilings --run RUN_DIR [--preset demo] [--privileged]
    .venv/bin/python experiments/reward_experiments.py train --run RUN_DIR [--preset demo] \
        --name lr3e-3 --set '{"learning_rate": 3e-3}' [--seeds 0,1] [--out results.jsonl] [--privileged]

`ceilings` prints what the data allow (`halo_jax.reward.diagnostics.ceilings`: the oracle's
targets as scores, the mask ceiling, the image-blind prior, a kNN probe of the features).
`train` trains the preset's reward model with the overrides of `--set` (fields of
`RewardTrainConfig`; "model" and "loss" take dicts of their own fields) for every seed at once
(`jax.jit(jax.vmap(make_reward_train(...)))`), and appends one JSON line per call: per seed the
train and validation top-1 and Kendall tau at the epoch of the best validation loss, that epoch,
the best validation top-1 of any epoch, and the CPU and wall seconds of the whole call.
`--privileged` reads the run's privileged features (a run with the `privileged_iql` rung) with the
preset's reward model on them, as that rung's stage does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from halo_jax.errors import OneLineParser


def _dataset(run: Path, preset: str, overrides: dict, privileged: bool = False):
    from halo_jax.benchmark.pipeline import LEARNED_SOURCE, PRIVILEGED_SOURCE
    from halo_jax.benchmark.presets import PRESETS
    from halo_jax.errors import InputError
    from halo_jax.reward.dataset import load_preference_dataset

    if preset not in PRESETS:
        raise InputError(f"--preset: {preset!r} is not one of {sorted(PRESETS)}")
    source = PRIVILEGED_SOURCE if privileged else LEARNED_SOURCE
    cfg = source.view(PRESETS[preset]()).reward
    overrides = dict(overrides)
    model = overrides.pop("model", {})
    loss = overrides.pop("loss", {})
    try:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **model),
                                  loss=dataclasses.replace(cfg.loss, **loss), **overrides)
    except (TypeError, ValueError) as err:
        raise InputError(f"--set: {err}") from None
    episodes = run / "episodes"
    if not episodes.is_dir():
        raise InputError(f"--run: {episodes} is not a directory (a finished benchmark run's episodes)")
    dirs = sorted(p for p in episodes.iterdir() if p.is_dir() and not p.name.startswith("."))  # .halo-extract: the extractor's state
    return cfg, load_preference_dataset(dirs, cfg.model, cfg.data, features=source.features)


def ceilings_cmd(args) -> dict:
    from halo_jax.reward.diagnostics import ceilings

    cfg, ds = _dataset(Path(args.run), args.preset, {}, args.privileged)
    return {"run": args.run, "preset": args.preset, **ceilings(ds, cfg, k=args.k)}


def train_cmd(args) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from halo_jax.errors import InputError
    from halo_jax.reward.train import default_reward_hparams, make_reward_train

    try:
        overrides = json.loads(args.set)
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError as err:
        raise InputError(f"--set / --seeds: {err}") from None
    if not isinstance(overrides, dict) or not seeds:
        raise InputError("--set: expected a JSON object; --seeds: at least one seed")
    cfg, ds = _dataset(Path(args.run), args.preset, overrides, args.privileged)
    train = make_reward_train(cfg, ds)
    hp = default_reward_hparams(cfg)
    keys = jnp.stack([jax.random.fold_in(jax.random.key(cfg.data.seed), s) for s in seeds])
    hps = jax.tree.map(lambda x: jnp.stack([x] * len(seeds)), hp)
    t0, c0 = time.time(), time.process_time()
    state, hist = jax.jit(jax.vmap(train))(keys, hps)
    jax.block_until_ready(state)
    wall, cpu = time.time() - t0, time.process_time() - c0
    hist = jax.tree.map(np.asarray, hist)
    per = []
    for i, seed in enumerate(seeds):
        best = int(np.argmin(hist["val/loss/total"][i]))
        row = {"seed": seed, "best_epoch": best, "max_val_top1": round(float(hist["val/rank/top1"][i].max()), 3)}
        for name, key in (("train_top1", "train/rank/top1"), ("train_tau", "train/rank/kendall_tau"),
                          ("val_top1", "val/rank/top1"), ("val_tau", "val/rank/kendall_tau")):
            row[name] = round(float(hist[key][i][best]), 3)
        per.append(row)
    mean = {k: round(float(np.mean([r[k] for r in per])), 3) for k in per[0] if k != "seed"}
    return {"name": args.name, "preset": args.preset, "privileged": args.privileged, "set": overrides, "seeds": seeds,
            "cpu_s": round(cpu, 1), "wall_s": round(wall, 1), "mean": mean, "per_seed": per}


def main(argv=None) -> int:
    from halo_jax.errors import InputError

    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("ceilings", "train"):
        s = sub.add_parser(name)
        s.add_argument("--run", required=True, help="a finished benchmark run directory (with episodes/)")
        s.add_argument("--preset", default="demo", help="preset whose reward config is the starting point")
        s.add_argument("--out", default=None, help="JSONL file to append the result to (default: stdout only)")
        s.add_argument("--privileged", action="store_true",
                       help="read the run's privileged features (the privileged rung's), not the encoder's")
        if name == "ceilings":
            s.add_argument("--k", type=int, default=20, help="neighbours of the kNN probe (ours: 20)")
        else:
            s.add_argument("--name", required=True, help="label of this experiment")
            s.add_argument("--set", default="{}", help="JSON overrides of the preset's RewardTrainConfig")
            s.add_argument("--seeds", default="0,1", help="comma-separated seeds, trained at once (vmapped)")
    args = p.parse_args(argv)
    try:
        result = ceilings_cmd(args) if args.cmd == "ceilings" else train_cmd(args)
    except InputError as err:
        print(f"reward_experiments: error: {err}", file=sys.stderr)
        return 2
    line = json.dumps(result)
    print(line)
    if args.out:
        with open(args.out, "a") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
