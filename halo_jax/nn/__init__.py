"""Flax modules: the DINOv2 encoder, the reward model and its XLA:CPU kernels, policy / Q / V networks.

Names are exported lazily so that importing one module does not build the others.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_EXPORTS = {
    "load_encoder": "halo_jax.nn.dinov2_weights",
    "RewardModel": "halo_jax.nn.reward_model",
    "RewardModelConfig": "halo_jax.nn.reward_model",
    "ActionGridConfig": "halo_jax.nn.reward_model",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
