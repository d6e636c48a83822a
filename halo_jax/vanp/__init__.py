"""VANP (self-supervised vision-action pre-training for navigation) in JAX / Flax.

* `model`: the frame encoder, the history / action Transformers, the projector, the policy head.
* `losses`: VICReg and the pre-training and downstream objectives.
* `data`: episodes -> image histories, future waypoints, goal frames and goals.
* `train`: the pure steps of both phases and `fit_vanp`, their run on the shared harness.
* `bundle`: the VANP bundle, its loader and the closed-loop policy.
* `curves`: the training curves.
* `presets`: the sizes per benchmark preset.

Names are exported lazily so importing `halo_jax.vanp` stays cheap.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_EXPORTS = {
    "VANPConfig": "halo_jax.vanp.model",
    "VICRegCoefficients": "halo_jax.vanp.losses",
    "vicreg_loss": "halo_jax.vanp.losses",
    "vicreg_terms": "halo_jax.vanp.losses",
    "VANPData": "halo_jax.vanp.data",
    "build_vanp_data": "halo_jax.vanp.data",
    "load_vanp_data": "halo_jax.vanp.data",
    "VANPTrainConfig": "halo_jax.vanp.train",
    "make_vanp_functions": "halo_jax.vanp.train",
    "fit_vanp": "halo_jax.vanp.train",
    "fit_vanp_episodes": "halo_jax.vanp.train",
    "vanp_preset": "halo_jax.vanp.presets",
    "export_vanp": "halo_jax.vanp.bundle",
    "load_vanp": "halo_jax.vanp.bundle",
    "read_vanp_bundle": "halo_jax.vanp.bundle",
    "make_vanp_policy": "halo_jax.vanp.bundle",
    "vanp_initial_carry": "halo_jax.vanp.bundle",
    "vanp_policy_factory": "halo_jax.vanp.bundle",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
