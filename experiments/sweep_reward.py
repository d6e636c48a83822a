"""Sweep the reward model: learning rate x lambda_1 x seeds, all K runs in one
`jax.jit(jax.vmap(train))` (halo_jax.reward.sweep). Writes OUT/sweep.csv, sweep.md, sweep_curves.png.

    .venv/bin/python experiments/sweep_reward.py EPISODE_DIR... --out runs/sweep \
        --lrs 1e-4,2e-4,4e-4 --lambda1s 1,2 --seeds 0,1  [--grid grid.yaml] [--epochs 200]
"""

import argparse
import sys

from halo_jax.commands.train_reward import add_train_arguments, train_config_from_args
from halo_jax.errors import InputError, OneLineParser


def _floats(text):
    return [float(x) for x in text.split(",") if x.strip()]


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    p.add_argument("--lrs", default="2e-4", help="comma-separated learning rates")
    p.add_argument("--lambda1s", default="2.0", help="comma-separated lambda_1 (diversity) weights")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (initialisation and batches)")
    p.add_argument("--grid", default=None, help="YAML/JSON grid file {learning_rate: [...], diversity_weight: [...], seed: [...]}")
    args = p.parse_args(argv)
    try:
        from halo_jax.reward.dataset import load_preference_dataset
        from halo_jax.reward.sweep import load_grid_file, run_sweep, sweep_grid

        config = train_config_from_args(args)
        axes = {"learning_rate": _floats(args.lrs), "diversity_weight": _floats(args.lambda1s),
                "seed": [int(s) for s in _floats(args.seeds)]}
        if args.grid:
            axes.update(load_grid_file(args.grid))
        runs = sweep_grid(config, axes["learning_rate"], axes["diversity_weight"], axes["seed"])
        dataset = load_preference_dataset(args.episodes, config.model, config.data)
        rows, _, _ = run_sweep(config, dataset, runs, args.out)
        print((__import__("pathlib").Path(args.out) / "sweep.md").read_text())
        return 0
    except (InputError, ValueError) as err:
        print(f"sweep_reward: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
