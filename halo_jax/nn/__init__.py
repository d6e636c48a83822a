"""Flax modules: the DINOv2 encoder, the reward model, policy / Q / V networks.

Names are exported lazily so that importing one module does not build the others.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "load_encoder": "halo_jax.nn.dinov2",
    "RewardModel": "halo_jax.nn.reward_model",
    "RewardModelConfig": "halo_jax.nn.reward_model",
    "ActionGridConfig": "halo_jax.nn.reward_model",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'halo_jax.nn' has no attribute {name!r}")
