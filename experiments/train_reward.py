"""Train the HALO reward model (the paper's recipe by default): a thin wrapper over
`halo_jax.reward.train.fit_reward`, with the same flags as `halo-jax train-reward`.

    .venv/bin/python experiments/train_reward.py EPISODE_DIR... --out runs/reward [--epochs 200]

Rerun it with the same --out and flags to resume a stopped run.
"""

import argparse
import sys

from halo_jax.commands.train_reward import add_init_argument, add_train_arguments, run
from halo_jax.errors import InputError, OneLineParser


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    add_init_argument(p)
    p.add_argument("--resume", action="store_true",
                   help="accepted and ignored (kept for old scripts): a run directory with checkpoints of the same "
                        "configuration always resumes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        return run(args)
    except InputError as err:
        print(f"train_reward: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
