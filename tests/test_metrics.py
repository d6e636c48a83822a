import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from halo_jax.metrics import (
    discrete_frechet,
    kendall_tau,
    normalized_trajectory_length,
    path_length,
    success_rate,
    top1_accuracy,
)

frechet = jax.jit(discrete_frechet)


def frechet_np(p, q):
    """Eiter & Mannila's dynamic programme, a plain Python double loop."""
    n, m = len(p), len(q)
    ca = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            d = np.linalg.norm(p[i] - q[j])
            if i == 0 and j == 0:
                ca[i, j] = d
            elif i == 0:
                ca[i, j] = max(ca[i, j - 1], d)
            elif j == 0:
                ca[i, j] = max(ca[i - 1, j], d)
            else:
                ca[i, j] = max(min(ca[i - 1, j], ca[i - 1, j - 1], ca[i, j - 1]), d)
    return ca[-1, -1]


curves = st.integers(1, 9).flatmap(lambda n: arrays(np.float32, (n, 2), elements=st.floats(-10, 10, width=32)))


def pad_to(x, n=9):
    """Repeat the last point up to n points: one compiled shape for every drawn curve."""
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), 0)])


@given(curves, curves)
def test_frechet_properties(p, q):
    d_pq = float(frechet(pad_to(p), pad_to(q)))
    assert d_pq == pytest.approx(frechet_np(p, q), rel=1e-5, abs=1e-4)
    assert d_pq == pytest.approx(float(frechet(pad_to(q), pad_to(p))), rel=1e-5, abs=1e-5)
    assert float(frechet(pad_to(p), pad_to(p))) == pytest.approx(0.0, abs=1e-6)
    endpoints = max(np.linalg.norm(p[0] - q[0]), np.linalg.norm(p[-1] - q[-1]))
    assert d_pq >= endpoints - 1e-4


def test_frechet_hand_cases():
    p = np.array([[0, 0], [1, 0], [2, 0]], np.float32)
    q = np.array([[0, 1], [1, 1], [2, 1]], np.float32)
    assert float(frechet(p, q)) == pytest.approx(1.0)
    # Classic case where the Hausdorff distance is small but the order matters.
    a = np.array([[0, 0], [1, 0], [2, 0], [3, 0]], np.float32)
    b = np.array([[3, 0], [2, 0], [1, 0], [0, 0]], np.float32)
    assert float(discrete_frechet(a, b)) == pytest.approx(3.0)
    rng = np.random.default_rng(3)
    long_p, long_q = rng.normal(size=(60, 2)).astype(np.float32), rng.normal(size=(45, 2)).astype(np.float32)
    assert float(discrete_frechet(long_p, long_q)) == pytest.approx(frechet_np(long_p, long_q), rel=1e-5)


def test_padding_by_repeating_last_point_changes_nothing():
    rng = np.random.default_rng(4)
    p = np.cumsum(rng.normal(size=(12, 2)), 0).astype(np.float32)
    q = np.cumsum(rng.normal(size=(9, 2)), 0).astype(np.float32)
    pad = np.concatenate([p, np.repeat(p[-1:], 8, 0)])
    assert float(discrete_frechet(pad, q)) == pytest.approx(float(discrete_frechet(p, q)), rel=1e-6)
    assert float(path_length(pad)) == pytest.approx(float(path_length(p)), rel=1e-6)


def test_frechet_vmapped_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(ps, qs):
        return jax.vmap(discrete_frechet)(ps, qs)

    rng = np.random.default_rng(5)
    for _ in range(2):
        ps = rng.normal(size=(4, 10, 2)).astype(np.float32)
        qs = rng.normal(size=(4, 7, 2)).astype(np.float32)
        out = np.asarray(batched(ps, qs))
        np.testing.assert_allclose(out, [frechet_np(a, b) for a, b in zip(ps, qs)], rtol=1e-5)


def test_lengths_and_success():
    expert = np.array([[0, 0], [3, 0], [3, 4]], np.float32)  # length 7
    actual = np.array([[0, 0], [0, 4], [3, 4], [3, 4]], np.float32)  # length 7
    assert float(path_length(expert)) == pytest.approx(7.0)
    assert float(normalized_trajectory_length(actual, expert)) == pytest.approx(1.0)
    assert float(normalized_trajectory_length(expert[:2], expert)) == pytest.approx(3 / 7)
    reached = np.array([1, 1, 0, 1], bool)
    collided = np.array([0, 1, 0, 0], bool)
    assert float(success_rate(reached, collided)) == pytest.approx(0.5)
    assert float(success_rate(reached)) == pytest.approx(0.75)


def test_ranking_metrics():
    ranking = np.array([[2, 0, 1, 3], [0, 1, 2, 3]])
    rewards = np.array([[1.0, 0.5, 2.0, -1.0], [0.0, 1.0, 2.0, 3.0]], np.float32)
    assert float(top1_accuracy(rewards, ranking)) == pytest.approx(0.5)
    tau = np.asarray(kendall_tau(rewards, ranking))
    assert tau[0] == pytest.approx(1.0)  # rewards order 2 > 0 > 1 > 3 = the ranking
    assert tau[1] == pytest.approx(-1.0)  # exactly reversed
    # One adjacent swap out of 6 pairs: (5 - 1) / 6.
    assert float(kendall_tau(np.array([3.0, 1.0, 2.0, 0.0]), np.array([0, 1, 2, 3]))) == pytest.approx(4 / 6)



_P = jnp.array([[0.0, 0.0], [1.0, 0.0]])


@pytest.mark.parametrize("call,match", [
    (lambda: discrete_frechet(_P.astype(jnp.int32), _P), "float"),
    (lambda: discrete_frechet(_P[None], _P), "rank"),
    (lambda: discrete_frechet(_P, jnp.zeros((2, 3))), "2"),
    (lambda: path_length(jnp.array([[0, 0], [3, 4]])), "float"),              # int points
    (lambda: path_length(jnp.zeros(4)), "rank"),
    (lambda: success_rate(jnp.array([1, 0])), "bool"),                         # int outcomes
    (lambda: success_rate(jnp.array([True, False]), jnp.array([True])), "shape"),
    (lambda: top1_accuracy(jnp.array([[1.0, 2.0]]), jnp.array([[0.0, 1.0]])), "int"),  # float ranking
    (lambda: kendall_tau(jnp.array([1.0, 2.0, 3.0]), jnp.array([0, 1])), "shape"),
    (lambda: kendall_tau(jnp.array([1, 2]), jnp.array([0, 1])), "float"),     # int rewards
])
def test_wrong_rank_or_dtype_is_refused(call, match):
    with pytest.raises(AssertionError, match=match):
        call()
