"""Evaluation metrics: trajectory metrics of the paper's Table 1 and ranking metrics.

Trajectory arrays may be padded to a fixed length by repeating their last point: that changes
neither the discrete Frechet distance nor the path length, so batched trials of different
durations can share one shape. Public functions check ranks and dtypes with chex at trace time
(free under jit): points and rewards float, rankings int, outcomes bool; no other kind is cast.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

__all__ = [
    "discrete_frechet",
    "path_length",
    "normalized_trajectory_length",
    "success_rate",
    "top1_accuracy",
    "kendall_tau",
]


def _scores_and_ranking(rewards, ranking):
    """(..., n) float rewards and (..., n) int ranking, checked; as float32 and int32."""
    rewards, ranking = jnp.asarray(rewards), jnp.asarray(ranking)
    chex.assert_rank(rewards, {1, 2, 3})
    chex.assert_equal_shape([rewards, ranking])
    chex.assert_type([rewards, ranking], [float, int])
    return rewards.astype(jnp.float32), ranking.astype(jnp.int32)


def _compose_clips(f, g):
    """Composition of clip maps x -> clip(x, lo, hi): g after f (associative_scan order)."""
    lo_f, hi_f = f
    lo_g, hi_g = g
    return jnp.clip(lo_f, lo_g, hi_g), jnp.clip(hi_f, lo_g, hi_g)


def discrete_frechet(p, q) -> jnp.ndarray:
    """Discrete Frechet distance between two polylines (Eiter & Mannila's coupling DP).

    ca[i, j] = max(d(p_i, q_j), min(ca[i-1, j], ca[i-1, j-1], ca[i, j-1])). Rows are a
    `lax.scan`; within a row the recurrence x -> max(d_j, min(a_j, x)) is a clip map, and clip
    maps compose associatively, so each row is one `associative_scan` instead of a loop over j.

    Args:
      p: (n, 2) float points; q: (m, 2) float points (n != m allowed).
    Returns:
      scalar float32 distance (same units as the points).
    """
    p, q = jnp.asarray(p), jnp.asarray(q)
    chex.assert_rank([p, q], 2)
    chex.assert_axis_dimension(p, 1, 2)
    chex.assert_axis_dimension(q, 1, 2)
    chex.assert_type([p, q], float)
    p, q = p.astype(jnp.float32), q.astype(jnp.float32)
    d = jnp.sqrt(jnp.sum((p[:, None, :] - q[None, :, :]) ** 2, axis=-1))  # (n, m)
    first = jax.lax.cummax(d[0])

    def row(prev, d_i):
        a = jnp.minimum(prev, jnp.concatenate([jnp.full((1,), jnp.inf, prev.dtype), prev[:-1]]))
        lo = d_i
        hi = jnp.maximum(a, d_i)
        lo_c, hi_c = jax.lax.associative_scan(_compose_clips, (lo, hi))
        # Start value x = +inf (no left neighbour): clip(inf, lo, hi) = hi.
        cur = jnp.clip(jnp.inf, lo_c, hi_c)
        return cur, None

    last, _ = jax.lax.scan(row, first, d[1:])
    return last[-1]


def path_length(traj) -> jnp.ndarray:
    """Length of a float polyline (..., T, 2) -> (...) (up to two leading axes)."""
    traj = jnp.asarray(traj)
    chex.assert_rank(traj, {2, 3, 4})
    chex.assert_axis_dimension(traj, -1, 2)
    chex.assert_type(traj, float)
    traj = traj.astype(jnp.float32)
    return jnp.sum(jnp.linalg.norm(jnp.diff(traj, axis=-2), axis=-1), axis=-1)


def normalized_trajectory_length(actual, expert) -> jnp.ndarray:
    """L_actual / L_expert (appendix; lower is better): (..., T, 2), (..., T', 2) -> (...)."""
    return path_length(actual) / jnp.maximum(path_length(expert), 1e-9)


def success_rate(reached, collided=None) -> jnp.ndarray:
    """Fraction of trials that reached the goal without a collision: (N,) bools -> scalar."""
    ok = jnp.asarray(reached)
    chex.assert_rank(ok, 1)
    chex.assert_type(ok, bool)
    if collided is not None:
        collided = jnp.asarray(collided)
        chex.assert_equal_shape([ok, collided])
        chex.assert_type(collided, bool)
        ok = ok & ~collided
    return jnp.mean(ok.astype(jnp.float32))


def top1_accuracy(rewards, ranking) -> jnp.ndarray:
    """Mean of [argmax reward == ranking[..., 0]] over the batch: (..., n) float, (..., n) int -> scalar."""
    rewards, ranking = _scores_and_ranking(rewards, ranking)
    hit = jnp.argmax(rewards, axis=-1) == ranking[..., 0]
    return jnp.mean(hit.astype(jnp.float32))


def kendall_tau(rewards, ranking) -> jnp.ndarray:
    """Kendall's tau-a between the predicted order (by reward) and the target ranking.

    tau = sum_{i<j} sign(r_i - r_j) sign(t_i - t_j) / (n (n-1) / 2), t_i = -(position of i in the
    ranking). Ties in the prediction count 0.

    Args:
      rewards: (..., n) float; ranking: (..., n) int permutation.
    Returns:
      (...) float32 in [-1, 1].
    """
    rewards, ranking = _scores_and_ranking(rewards, ranking)
    n = rewards.shape[-1]
    positions = jnp.argsort(ranking, axis=-1)  # position of item i in the ranking
    target = -positions.astype(jnp.float32)
    sr = jnp.sign(rewards[..., :, None] - rewards[..., None, :])
    st = jnp.sign(target[..., :, None] - target[..., None, :])
    upper = jnp.triu(jnp.ones((n, n), bool), k=1)
    return jnp.sum(jnp.where(upper, sr * st, 0.0), axis=(-2, -1)) / (n * (n - 1) / 2)
