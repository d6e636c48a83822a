"""The validation split by episode, one rule for the reward model and the policies.

Both hold out the same episodes for the same (number of episodes, fraction, seed): the policies
are validated on episodes the reward model never trained on.
"""

from __future__ import annotations

import numpy as np

from halo_jax.errors import InputError

__all__ = ["split_episodes", "validation_mask"]


def split_episodes(n: int, fraction: float, seed: int) -> tuple[int, ...]:
    """Sorted indices of the validation episodes among `n`.

    round(fraction x n) episodes, at least 1 and at most n - 1 (so both sides are non-empty),
    the first of a NumPy `default_rng(seed)` permutation of range(n). Fraction 0, or fewer
    than 2 episodes, hold none out (callers that need a validation split refuse that).

    Raises:
      InputError: fraction outside [0, 1).
    """
    if not 0.0 <= fraction < 1.0:
        raise InputError(f"val_fraction: {fraction} is not in [0, 1)")
    if fraction == 0.0 or n < 2:
        return ()
    k = min(n - 1, max(1, int(round(fraction * n))))
    perm = np.random.default_rng(seed).permutation(n)
    return tuple(sorted(int(i) for i in perm[:k]))


def validation_mask(n: int, fraction: float, seed: int) -> np.ndarray:
    """(n,) bool, True for the episodes `split_episodes` holds out."""
    mask = np.zeros((n,), bool)
    mask[list(split_episodes(n, fraction, seed))] = True
    return mask
