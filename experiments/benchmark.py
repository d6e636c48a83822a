"""Thin launcher of the benchmark: `python experiments/benchmark.py --preset demo --out results/demo`.

All logic lives in `halo_jax.benchmark` (pipeline, presets, evaluate, report); this parses the
same arguments as `halo-jax benchmark` and calls it.
"""

import sys

from halo_jax.cli import main

if __name__ == "__main__":
    sys.exit(main(["benchmark", *sys.argv[1:]]))
