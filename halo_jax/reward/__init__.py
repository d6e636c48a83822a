"""Reward-model training: the preference dataset, the training loop, sweeps.

Names are exported lazily so importing one submodule does not import the others.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "DatasetConfig": "halo_jax.reward.dataset",
    "PreferenceDataset": "halo_jax.reward.dataset",
    "load_preference_dataset": "halo_jax.reward.dataset",
    "TrainConfig": "halo_jax.reward.train",
    "make_train": "halo_jax.reward.train",
    "fit": "halo_jax.reward.train",
    "run_sweep": "halo_jax.reward.sweep",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'halo_jax.reward' has no attribute {name!r}")
