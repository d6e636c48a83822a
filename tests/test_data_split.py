"""The shared validation split by episode (halo_jax.data.split)."""

import numpy as np
import pytest

from halo_jax.data.split import split_episodes, validation_mask
from halo_jax.errors import InputError


@pytest.mark.parametrize("n, fraction, k", [(5, 0.2, 1), (10, 0.2, 2), (10, 0.25, 2), (2, 0.2, 1), (3, 0.9, 2),
                                            (4, 0.5, 2), (1, 0.2, 0), (0, 0.2, 0), (6, 0.0, 0)])
def test_count_is_rounded_and_leaves_both_sides_non_empty(n, fraction, k):
    val = split_episodes(n, fraction, seed=0)
    assert len(val) == k and list(val) == sorted(val) and len(set(val)) == k
    assert all(0 <= i < n for i in val)
    if k:
        assert k < n  # a training episode always remains


def test_episodes_are_the_head_of_a_seeded_permutation_and_the_mask_agrees():
    for seed in range(4):
        perm = np.random.default_rng(seed).permutation(10)
        assert split_episodes(10, 0.2, seed) == tuple(sorted(perm[:2].tolist()))
        mask = validation_mask(10, 0.2, seed)
        assert mask.dtype == bool and np.flatnonzero(mask).tolist() == list(split_episodes(10, 0.2, seed))
    assert len({split_episodes(10, 0.2, s) for s in range(8)}) > 1


@pytest.mark.parametrize("fraction", [1.0, -0.1, 1.5])
def test_fraction_outside_0_1_is_refused(fraction):
    with pytest.raises(InputError, match="val_fraction"):
        split_episodes(5, fraction, 0)
