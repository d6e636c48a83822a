"""Episodes, bags, answers and feature stores.

Names are exported lazily so importing `halo_jax.data` stays cheap and each submodule can be
used on its own.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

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

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
