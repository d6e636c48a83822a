"""Subcommands of `halo-jax`; each module exposes `register(subparsers)`."""
