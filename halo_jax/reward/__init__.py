"""Reward-model training: the preference dataset, the training loop, sweeps.

Names are exported lazily so importing one submodule does not import the others.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_EXPORTS = {
    "DatasetConfig": "halo_jax.reward.dataset",
    "PreferenceDataset": "halo_jax.reward.dataset",
    "load_preference_dataset": "halo_jax.reward.dataset",
    "RewardTrainConfig": "halo_jax.reward.train",
    "make_reward_train": "halo_jax.reward.train",
    "fit_reward": "halo_jax.reward.train",
    "run_sweep": "halo_jax.reward.sweep",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
