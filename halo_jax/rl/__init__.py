"""Offline RL on the learned reward: transitions and relabelling, IQL, TD3-BC, the training loop.

Names are exported lazily so importing `halo_jax.rl` stays cheap.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_EXPORTS = {
    "TransitionConfig": "halo_jax.rl.transitions",
    "RewardConfig": "halo_jax.rl.rewards",
    "Transitions": "halo_jax.rl.transitions",
    "OfflineData": "halo_jax.rl.transitions",
    "build_offline_data": "halo_jax.rl.transitions",
    "load_offline_data": "halo_jax.rl.transitions",
    "IQLConfig": "halo_jax.rl.iql",
    "IQLAgent": "halo_jax.rl.iql",
    "init_iql": "halo_jax.rl.iql",
    "iql_update": "halo_jax.rl.iql",
    "TD3BCConfig": "halo_jax.rl.td3bc",
    "TD3BCAgent": "halo_jax.rl.td3bc",
    "init_td3bc": "halo_jax.rl.td3bc",
    "td3bc_update": "halo_jax.rl.td3bc",
    "Networks": "halo_jax.rl.common",
    "PolicyTrainConfig": "halo_jax.rl.train",
    "make_policy_train": "halo_jax.rl.train",
    "fit_policy": "halo_jax.rl.train",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
