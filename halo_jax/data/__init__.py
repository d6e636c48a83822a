"""Episodes, bags, answers and feature stores.

Names are exported lazily so importing `halo_jax.data` stays cheap and each submodule can be
used on its own.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Episode": "halo_jax.data.episode",
    "read_episode": "halo_jax.data.episode",
    "write_episode": "halo_jax.data.episode",
    "write_bag": "halo_jax.data.bagwrite",
    "extract_bag": "halo_jax.data.extract",
    "Answers": "halo_jax.data.answers",
    "read_answers": "halo_jax.data.answers",
    "write_answers": "halo_jax.data.answers",
    "read_features": "halo_jax.data.features",
    "write_features": "halo_jax.data.features",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'halo_jax.data' has no attribute {name!r}")
