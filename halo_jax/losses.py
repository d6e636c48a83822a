"""Reward-model losses: Plackett-Luce (Eq. 6) and the appendix's three regularisers.

Every loss takes the action axis last and maps over any leading batch axes. `halo_loss`
combines them and returns `(loss, info)` with scalar, namespaced info. Each loss checks ranks
and dtypes with chex at trace time (free under jit): rewards, actions and targets float (any
width, computed in float32), rankings int; no other kind is cast.
"""

from __future__ import annotations

import chex
import flax.struct
import jax
import jax.numpy as jnp

__all__ = [
    "LossWeights",
    "plackett_luce_loss",
    "tie_group_starts",
    "diversity_loss",
    "focal_loss",
    "l2_loss",
    "halo_loss",
]


@flax.struct.dataclass
class LossWeights:
    """Weights and constants of the total reward loss (appendix, "Reward Model Training").

    A pytree: the three weights are leaves (floats, or traced arrays when a sweep varies them),
    the two shape constants are static.

    Attributes:
      diversity: lambda_1 (paper: 2.0).
      l2: lambda_2 (paper: 0.01).
      focal: lambda_3 (paper: 0.05).
      diversity_c: c, the reward/action-distance proportionality of the diversity hinge
        (paper: unspecified; ours: 0.5, which admits |dr| in [0.5, 2] x ||da||).
      focal_gamma: gamma of the focal term (paper: unspecified; ours: 2.0 as in focal losses).
      pl_ties: treat actions of equal preference (equal targets) as tied in the Plackett-Luce
        term (Breslow's rule, `tie_group_starts`) instead of in the ranking's index order (paper:
        unspecified; ours: True. False fits the ranking as given, which orders every tie by grid
        index, so the slower of two equally preferred speeds is asked to score higher).
    """

    diversity: float = 2.0
    l2: float = 0.01
    focal: float = 0.05
    diversity_c: float = flax.struct.field(pytree_node=False, default=0.5)
    focal_gamma: float = flax.struct.field(pytree_node=False, default=2.0)
    pl_ties: bool = flax.struct.field(pytree_node=False, default=True)


def tie_group_starts(targets, ranking, tol: float = 1e-4) -> jnp.ndarray:
    """For each ranked position, the first position of its group of equally preferred actions.

    Two neighbours in the ranking tie when their targets agree to `tol` in log |target| (the
    targets are lambda * P with P ~ exp(-E), so this is a tie of the energies E to `tol`, the
    same rounding the ranking's own tie rule uses). Actions whose P underflows to 0 tie too.

    Args:
      targets: (..., n) float lambda * P per action; ranking: (..., n) int permutation.
    Returns:
      (..., n) int32, non-decreasing along the ranking, start[k] <= k (start[k] = k: no tie).
    """
    targets, ranking = jnp.asarray(targets), jnp.asarray(ranking)
    chex.assert_equal_shape([targets, ranking])
    chex.assert_type([targets, ranking], [float, int])
    ranked = jnp.take_along_axis(jnp.abs(targets.astype(jnp.float32)), ranking.astype(jnp.int32), axis=-1)
    key = jnp.log(jnp.maximum(ranked, jnp.finfo(jnp.float32).tiny))
    tie = jnp.abs(key[..., 1:] - key[..., :-1]) < tol
    n = ranked.shape[-1]
    new = jnp.concatenate([jnp.ones(tie.shape[:-1] + (1,), bool), ~tie], axis=-1)
    pos = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), new.shape)
    return jax.lax.cummax(jnp.where(new, pos, 0), axis=new.ndim - 1)


def plackett_luce_loss(rewards, ranking, group_start=None) -> jnp.ndarray:
    """Negative log-likelihood of a ranking under the Plackett-Luce model (paper Eq. 6).

    L = -sum_{i<n} theta_sigma(i) + sum_{i<n} log sum_{j>=i} exp(theta_sigma(j)); the i = n term
    is identically 0 so summing over all n is the same. The suffix log-sum-exps are one masked
    (n, n) logsumexp rather than a reverse cumulative scan: exact, stable for |reward| up to 1e4
    and beyond, and for n = 25 far cheaper to compile than `lax.cumlogsumexp`.

    With `group_start` (from `tie_group_starts`) a group of tied actions is unordered (Breslow's
    rule for ties, as in Cox's partial likelihood): every member's denominator sums over its
    whole group and everything ranked below it, so the loss does not ask for an order within it.

    Args:
      rewards: (..., n) float predicted rewards theta.
      ranking: (..., n) int permutation sigma (best first).
      group_start: None, or (..., n) int: position k's group starts at group_start[k] <= k.
    Returns:
      (...) float32 losses.
    """
    rewards, ranking = jnp.asarray(rewards), jnp.asarray(ranking)
    chex.assert_rank(rewards, {1, 2, 3})
    chex.assert_equal_shape([rewards, ranking])
    chex.assert_type([rewards, ranking], [float, int])
    ranked = jnp.take_along_axis(rewards.astype(jnp.float32), ranking.astype(jnp.int32), axis=-1)
    n = ranked.shape[-1]
    if group_start is None:
        suffix_mask = jnp.arange(n)[None, :] >= jnp.arange(n)[:, None]  # (i, j): j >= i
    else:
        chex.assert_equal_shape([rewards, group_start])
        suffix_mask = jnp.arange(n) >= jnp.asarray(group_start)[..., :, None]  # (..., i, j): j >= start(i)
    suffix = jax.nn.logsumexp(ranked[..., None, :], axis=-1, where=suffix_mask)
    return jnp.sum(suffix - ranked, axis=-1)


def _pairwise(x):
    """(..., n, d) -> (..., n, n) Euclidean distances, with a safe gradient at 0."""
    diff = x[..., :, None, :] - x[..., None, :, :]
    sq = jnp.sum(diff**2, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def diversity_loss(rewards, actions, c: float = 0.5) -> jnp.ndarray:
    """Symmetric hinge that ties reward gaps to action distances (appendix).

    mean over pairs i < j of max(0, ||a_i - a_j|| - |r_i - r_j| / c) + max(0, c |r_i - r_j| - ||a_i - a_j||).

    Args:
      rewards: (..., n) float; actions: (..., n, 2) float; c: proportionality constant.
    Returns:
      (...) float32.
    """
    rewards, actions = jnp.asarray(rewards), jnp.asarray(actions)
    chex.assert_rank(rewards, {1, 2, 3})
    chex.assert_shape(actions, (*rewards.shape, 2))
    chex.assert_type([rewards, actions], float)
    rewards = rewards.astype(jnp.float32)
    n = rewards.shape[-1]
    da = _pairwise(actions.astype(jnp.float32))
    dr = jnp.abs(rewards[..., :, None] - rewards[..., None, :])
    hinge = jax.nn.relu(da - dr / c) + jax.nn.relu(c * dr - da)
    upper = jnp.triu(jnp.ones((n, n), bool), k=1)
    return jnp.sum(jnp.where(upper, hinge, 0.0), axis=(-2, -1)) / (n * (n - 1) / 2)


def focal_loss(rewards, targets, gamma: float = 2.0) -> jnp.ndarray:
    """Focal regression: mean over actions of (r_hat - r)^2 |r_hat - r|^gamma: (..., n) float
    rewards and targets -> (...)."""
    rewards, targets = jnp.asarray(rewards), jnp.asarray(targets)
    chex.assert_rank(rewards, {1, 2, 3})
    chex.assert_equal_shape([rewards, targets])
    chex.assert_type([rewards, targets], float)
    err = rewards.astype(jnp.float32) - targets.astype(jnp.float32)
    abs_err = jnp.abs(err)
    # |e|^gamma with a safe gradient at e = 0 for any gamma >= 0.
    powered = jnp.where(abs_err > 0, jnp.power(jnp.where(abs_err > 0, abs_err, 1.0), gamma), 0.0)
    return jnp.mean(err**2 * powered, axis=-1)


def l2_loss(rewards) -> jnp.ndarray:
    """||r_hat||_2^2 over the action axis (appendix): (..., n) float -> (...); the batch mean is
    taken by `halo_loss`."""
    rewards = jnp.asarray(rewards)
    chex.assert_rank(rewards, {1, 2, 3})
    chex.assert_type(rewards, float)
    return jnp.sum(rewards.astype(jnp.float32) ** 2, axis=-1)


def halo_loss(rewards, actions, ranking, targets, weights: LossWeights = LossWeights()):
    """L_total = L_PL + l1 L_div + l2 L_L2 + l3 L_focal, averaged over the batch.

    `weights` is a pytree: its lambdas may be traced arrays (a vmapped sweep over lambda_1, say).

    Args:
      rewards: (B, n) predicted; actions: (B, n, 2); ranking: (B, n) int; targets: (B, n) Pref.
    Returns:
      (loss scalar, info dict of scalars: loss/total, loss/pl, loss/div, loss/l2, loss/focal).
    """
    l1, l2w, l3 = weights.diversity, weights.l2, weights.focal
    starts = tie_group_starts(targets, ranking) if weights.pl_ties else None
    pl = jnp.mean(plackett_luce_loss(rewards, ranking, starts))
    div = jnp.mean(diversity_loss(rewards, actions, weights.diversity_c))
    l2 = jnp.mean(l2_loss(rewards))
    focal = jnp.mean(focal_loss(rewards, targets, weights.focal_gamma))
    total = pl + l1 * div + l2w * l2 + l3 * focal
    info = {"loss/total": total, "loss/pl": pl, "loss/div": div, "loss/l2": l2, "loss/focal": focal}
    return total, info
