"""Evaluation metrics: trajectory metrics of the paper's Table 1 and ranking metrics.

Reference paths: the paper's normalised length and Frechet distance compare a run with a human
teleoperator's path on the real robot; the benchmark compares it with the privileged expert's
path in the same simulated trial (`halo_jax.sim.expert`), the only reference a simulator has.
The Frechet distance of the paper's appendix (metrics table) is the continuous one, an infimum
over continuous non-decreasing time reparameterisations; `continuous_frechet` computes it
exactly for polylines, `discrete_frechet` its vertex coupling (an upper bound, within the
longest segment of it).

Trajectory arrays may be padded to a fixed length by repeating their last point: that changes
neither the discrete Frechet distance nor the path length, so batched trials of different
durations can share one shape. Public functions check ranks and dtypes with chex at trace time
(free under jit): points and rewards float, rankings int, outcomes bool; no other kind is cast.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "discrete_frechet",
    "continuous_frechet",
    "simplify_polyline",
    "continuous_frechet_bounded",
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


def _free_intervals(points, seg_a, seg_b, eps):
    """Free intervals [lo, hi] (segment parameter t in [0, 1]) of each point against each segment:
    the t with |a + t (b - a) - p| <= eps. points (n, 2), segments (m, 2) x 2 -> lo, hi (n, m),
    lo = +inf where empty."""
    d = seg_b - seg_a  # (m, 2)
    rel = seg_a[None, :, :] - points[:, None, :]  # (n, m, 2): a - p
    A = np.sum(d * d, axis=-1)[None, :]
    B = np.sum(rel * d[None], axis=-1)
    C = np.sum(rel * rel, axis=-1) - eps * eps
    disc = B * B - A * C
    deg = A <= 0.0
    safe_a = np.where(deg, 1.0, A)
    root = np.sqrt(np.maximum(disc, 0.0))
    lo = np.where(deg, 0.0, np.maximum((-B - root) / safe_a, 0.0))
    hi = np.where(deg, 1.0, np.minimum((-B + root) / safe_a, 1.0))
    empty = np.where(deg, C > 0.0, (disc < 0.0) | (lo > hi))
    return np.where(empty, np.inf, lo), hi


def _frechet_decide(p, q, eps) -> bool:
    """Alt & Godau's decision: is the continuous Frechet distance of polylines p (n, 2), q (m, 2)
    (n, m >= 2) at most eps? Reachable free space is propagated cell by cell; the cells of one
    anti-diagonal depend only on the previous one, so each anti-diagonal is one vector step."""
    n, m = len(p), len(q)
    d_pq = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
    if d_pq[0, 0] > eps or d_pq[-1, -1] > eps:
        return False
    # L: point p_i on segment q_j q_j+1 (n, m-1); B: point q_j on segment p_i p_i+1 (m, n-1) -> (n-1, m).
    l_lo, l_hi = _free_intervals(p, q[:-1], q[1:], eps)
    b_lo, b_hi = _free_intervals(q, p[:-1], p[1:], eps)
    b_lo, b_hi = b_lo.T, b_hi.T
    # Reachable parts, as their lower ends (their upper ends are the free intervals'); inf = none.
    lr = np.full((n, m - 1), np.inf)
    br = np.full((n - 1, m), np.inf)
    # The diagram's edges: along p_0 (resp. q_0) a path stays reachable while every vertex is free.
    lr[0] = np.where(np.cumprod(d_pq[0, :-1] <= eps).astype(bool), l_lo[0], np.inf)
    br[:, 0] = np.where(np.cumprod(d_pq[:-1, 0] <= eps).astype(bool), b_lo[:, 0], np.inf)
    for k in range(n + m - 3):  # cells (i, j), i + j = k, 0 <= i < n-1, 0 <= j < m-1
        i = np.arange(max(0, k - (m - 2)), min(k, n - 2) + 1)
        j = k - i
        from_left, from_below = np.isfinite(lr[i, j]), np.isfinite(br[i, j])
        # Right edge (p_i+1 x Q_j): entered from below -> all of it; from the left only -> above lr.
        lo = np.where(from_below, l_lo[i + 1, j], np.maximum(l_lo[i + 1, j], lr[i, j]))
        lo = np.where(from_left | from_below, lo, np.inf)
        lr[i + 1, j] = np.where(lo <= l_hi[i + 1, j], lo, np.inf)
        # Top edge (P_i x q_j+1): symmetric.
        lo = np.where(from_left, b_lo[i, j + 1], np.maximum(b_lo[i, j + 1], br[i, j]))
        lo = np.where(from_left | from_below, lo, np.inf)
        br[i, j + 1] = np.where(lo <= b_hi[i, j + 1], lo, np.inf)
        if not (np.isfinite(lr[i + 1, j]).any() or np.isfinite(br[i, j + 1]).any()):
            return False  # a monotone path crosses every anti-diagonal: none gets past this one
    return bool(np.isfinite(lr[-1, -1]) or np.isfinite(br[-1, -1]))


def _point_segment_distance(points, seg_a, seg_b):
    """(n, 2) points, (m, 2) x 2 segments -> (n, m) distances."""
    d = seg_b - seg_a
    rel = points[:, None, :] - seg_a[None, :, :]
    A = np.sum(d * d, axis=-1)[None, :]
    t = np.clip(np.sum(rel * d[None], axis=-1) / np.where(A > 0, A, 1.0), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d[None], axis=-1)


def _bisector_values(p, q, lo, hi, near):
    """Type-(c) critical values of Alt & Godau in [lo, hi]: for two vertices p_k, p_l (k < l) and a
    segment of q, the distance to either vertex from the point of the segment equidistant to both
    (where a horizontal passage through the free space opens). `near` (n, m-1): vertex-to-segment
    distances; a vertex farther than hi from a segment takes part in none of its values."""
    out = []
    for j, (a, b) in enumerate(zip(q[:-1], q[1:])):  # one segment at a time keeps memory at O(n^2)
        idx = np.flatnonzero(near[:, j] <= hi)
        if idx.size < 2:
            continue
        k, l = (idx[x] for x in np.triu_indices(idx.size, 1))
        w = p[l] - p[k]
        s = np.sum(p[l] ** 2, -1) - np.sum(p[k] ** 2, -1)
        d = b - a
        dw = w @ d
        valid = (np.sum(w * w, -1) > 0) & (np.abs(dw) > 1e-15)
        t = (s - 2.0 * (w @ a)) / np.where(valid, 2.0 * dw, 1.0)
        valid &= (t >= 0.0) & (t <= 1.0)
        x = a[None, :] + t[:, None] * d[None, :]
        val = np.linalg.norm(x - p[k], axis=-1)
        out.append(val[valid & (val >= lo) & (val <= hi)])
    return np.concatenate(out) if out else np.zeros((0,))


def _discrete_frechet_np(p, q) -> float:
    """Float64 NumPy twin of `discrete_frechet`, by anti-diagonals (cell i + j = k needs k-1, k-2)."""
    n, m = len(p), len(q)
    d = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
    ca = np.full((n, m), np.inf)
    for k in range(n + m - 1):
        i = np.arange(max(0, k - (m - 1)), min(k, n - 1) + 1)
        j = k - i
        if k == 0:
            ca[0, 0] = d[0, 0]
            continue
        up = np.where(i > 0, ca[np.maximum(i - 1, 0), j], np.inf)
        left = np.where(j > 0, ca[i, np.maximum(j - 1, 0)], np.inf)
        diag = np.where((i > 0) & (j > 0), ca[np.maximum(i - 1, 0), np.maximum(j - 1, 0)], np.inf)
        ca[i, j] = np.maximum(d[i, j], np.minimum(np.minimum(up, left), diag))
    return float(ca[-1, -1])


def continuous_frechet(p, q) -> float:
    """Continuous Frechet distance between two polylines, exact (Alt & Godau 1995).

    inf over continuous non-decreasing reparameterisations alpha, beta of max_t |P(alpha(t)) -
    Q(beta(t))| (the paper's appendix, metrics table). The distance is one of Alt & Godau's
    critical values: the end-point distances, vertex-to-segment distances, and the type-(c) values
    of `_bisector_values`; we binary-search the sorted candidates with the free-space decision.
    Candidates are kept only within [discrete - longest segment, discrete] (Eiter & Mannila:
    continuous <= discrete <= continuous + longest segment; the discrete distance is computed
    here in float64) and not below the end-point distances.

    NumPy, float64, on the host (not jittable: the candidate set's size depends on the data).
    Cost: O(n m) per decision, O(log(n m)) decisions, and up to O(n^2 m + m^2 n) for the
    type-(c) candidates, computed one segment at a time among the vertices within the discrete
    distance of it (few, for paths that do not coil up on themselves). Points repeated in a row
    (the padding of `discrete_frechet`) are zero-length segments: dropped first, they change
    nothing.

    Args:
      p: (n, 2) points; q: (m, 2) points (n, m >= 1, any float or int dtype; NumPy or JAX).
    Returns:
      the distance as a Python float (units of the points).
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    for name, x in (("p", p), ("q", q)):
        if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < 1:
            raise ValueError(f"continuous_frechet: {name} must be (n >= 1, 2), got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"continuous_frechet: {name} has non-finite points")
    # A repeated point is a zero-length segment, which any reparameterisation passes in no time:
    # dropping it (the padding of batched trials, a robot standing still) changes nothing.
    p = p[np.concatenate([[True], np.any(np.diff(p, axis=0) != 0.0, axis=-1)])]
    q = q[np.concatenate([[True], np.any(np.diff(q, axis=0) != 0.0, axis=-1)])]
    if len(p) == 1 or len(q) == 1:
        # One curve is a point: the farthest vertex of the other (a point's distance to a segment
        # is largest at an end).
        return float(np.max(np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)))
    ends = max(float(np.linalg.norm(p[0] - q[0])), float(np.linalg.norm(p[-1] - q[-1])))
    hi = _discrete_frechet_np(p, q)
    longest = max(np.max(np.linalg.norm(np.diff(p, axis=0), axis=-1)),
                  np.max(np.linalg.norm(np.diff(q, axis=0), axis=-1)))
    # Float slack: the end distances here and the DP's may differ in the last bit.
    lo = min(max(ends, hi - float(longest)), hi) * (1.0 - 1e-12) - 1e-12
    p_near = _point_segment_distance(p, q[:-1], q[1:])  # (n, m-1)
    q_near = _point_segment_distance(q, p[:-1], p[1:])  # (m, n-1)
    c = np.unique(np.concatenate([[ends, hi], p_near.ravel(), q_near.ravel(),
                                  _bisector_values(p, q, lo, hi, p_near), _bisector_values(q, p, lo, hi, q_near)]))
    # The answer is a candidate in [lo, hi]; hi (the discrete distance) is always feasible.
    c = np.append(c[(c >= lo) & (c < hi)], hi)
    a, b = 0, len(c) - 1  # smallest feasible candidate; c[b] is feasible
    while a < b:
        mid = (a + b) // 2
        if _frechet_decide(p, q, c[mid] * (1 + 1e-12) + 1e-12):
            b = mid
        else:
            a = mid + 1
    return float(c[b])


def _stretch_bound(v) -> float:
    """An upper bound on the continuous Frechet distance between the polyline `v` (k, 2) and its
    chord [v[0], v[-1]], from two explicit reparameterisations (each a valid coupling, so the
    smaller of their maxima bounds the infimum):

    * projection: when the vertices' projections onto the chord's line are non-decreasing along
      `v`, couple each point with its nearest point of the chord (the clipped projection, which
      then moves monotonically from v[0] to v[-1]); the distance is largest at a vertex (the
      distance to a segment is convex along each edge).
    * three phases: the chord waits at v[0] while the path runs to a vertex v_k, moves to
      v[-1] while the path waits at v_k, and waits there while the path runs on; the maximum
      is max(max_{i<=k} |v_i - v_0|, max_{i>=k} |v_i - v_end|) (again largest at vertices),
      minimised over k.
    """
    a, b = v[0], v[-1]
    da = np.linalg.norm(v - a, axis=-1)
    db = np.linalg.norm(v - b, axis=-1)
    three = float(np.min(np.maximum(np.maximum.accumulate(da), np.maximum.accumulate(db[::-1])[::-1])))
    d = b - a
    dd = float(d @ d)
    if dd > 0.0:
        t = (v - a) @ d / dd
        if np.all(np.diff(t) >= 0.0):
            near = a + np.clip(t, 0.0, 1.0)[:, None] * d
            return min(three, float(np.max(np.linalg.norm(v - near, axis=-1))))
    return three


def simplify_polyline(p, tol: float):
    """A sub-polyline of `p` through some of its vertices (first and last kept) within a proven
    continuous Frechet distance of it.

    Greedy: from each kept vertex the stretch is extended vertex by vertex while
    `_stretch_bound` of the stretch against its chord stays <= `tol`. Matching every stretch of
    `p` with its chord (the stretches share their end vertices) is a reparameterisation of the
    whole path, so the Frechet distance between `p` and the result is at most the largest
    stretch bound, which is returned. Points repeated in a row are dropped first (they change
    no Frechet distance).

    Args:
      p: (n, 2) points (n >= 1); tol: the largest stretch bound allowed (units of the points).
    Returns:
      (q, bound): q (k, 2) float64 vertices of `p`, bound <= tol with d_F(p, q) <= bound.
    """
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"simplify_polyline: p must be (n >= 1, 2), got shape {p.shape}")
    p = p[np.concatenate([[True], np.any(np.diff(p, axis=0) != 0.0, axis=-1)])]
    keep, bound, i, n = [0], 0.0, 0, len(p)
    while i < n - 1:
        j, best = i + 1, 0.0  # one edge is its own chord
        while j + 1 < n:
            b = _stretch_bound(p[i: j + 2])
            if b > tol:
                break
            j, best = j + 1, max(best, b)
        keep.append(j)
        bound = max(bound, best)
        i = j
    return p[keep], bound


def continuous_frechet_bounded(p, q, tol: float = 0.05):
    """The continuous Frechet distance of `p` and `q` to within a proven bound, fast.

    Both paths are simplified (`simplify_polyline`, each within `tol`), and the exact distance
    of the simplified pair is computed (`continuous_frechet`). By the triangle inequality of the
    Frechet distance, |d_F(p, q) - d_F(p', q')| <= d_F(p, p') + d_F(q, q') <= bound_p + bound_q
    (<= 2 tol). A robot's paths are smooth, so a 200-step path keeps a few dozen vertices and
    the exact algorithm's cost (quadratic to cubic in the vertices) drops accordingly.

    Returns:
      (value, error_bound): floats, with |value - continuous_frechet(p, q)| <= error_bound.
    """
    ps, bp = simplify_polyline(p, tol)
    qs, bq = simplify_polyline(q, tol)
    return continuous_frechet(ps, qs), bp + bq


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
