"""Train a goal-conditioned offline policy: `python experiments/train_policy.py --algo iql --reward halo
--reward-bundle reward.msgpack --out runs/iql_halo EPISODE...` (the same flags as `halo-jax train-policy`)."""

import sys

from halo_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["train-policy", *sys.argv[1:]]))
