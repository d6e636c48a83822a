"""The `halo-jax` command.

Each subcommand lives in its own module under `halo_jax.commands` and exposes
`register(subparsers)`; registration is cheap (no JAX import) so `--help` is fast. Bad input
raises `halo_jax.errors.InputError`, printed here as one line with exit code 2; so is a usage
error (`halo_jax.errors.OneLineParser`: no usage block, a pointer to `--help`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from halo_jax.errors import InputError, OneLineParser

# One line per subcommand module; the order is the order in `--help`.
COMMAND_MODULES = [
    "halo_jax.commands.preferences",
    "halo_jax.commands.bench",
    "halo_jax.commands.extract",
    "halo_jax.commands.annotate",
    "halo_jax.commands.train_policy",
    "halo_jax.commands.features",
    "halo_jax.commands.train_reward",
    "halo_jax.commands.export_reward",
    "halo_jax.commands.show_reward",
    "halo_jax.commands.show_actions",
    "halo_jax.commands.benchmark",
    "halo_jax.commands.presets",
    "halo_jax.commands.drive",
    "halo_jax.commands.sim_ros",
]


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="halo-jax",
        description="HALO in JAX: learn a navigation reward from yes/no answers, then use it.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except InputError as err:
        print(f"halo-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"halo-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
