import itertools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from halo_jax.preferences import (
    action_grid,
    boltzmann_probabilities,
    preference_ranking,
    preference_scores,
    reference_index,
    scene_scale,
)

PATTERNS = [np.array(p, bool) for p in itertools.product([False, True], repeat=4)]
boltz = jax.jit(boltzmann_probabilities)
rank = jax.jit(preference_ranking)


def test_action_grid_layout():
    g = np.asarray(action_grid(jnp.array([1.0, 0.1])))
    assert g.shape == (25, 2)
    np.testing.assert_allclose(g[12], [1.0, 0.1])
    # Row-major: v outer, omega inner.
    np.testing.assert_allclose(g[:5, 0], 0.4)
    np.testing.assert_allclose(g[:5, 1], [-0.38, -0.14, 0.1, 0.34, 0.58], atol=1e-6)
    np.testing.assert_allclose(g[::5, 0], [0.4, 0.7, 1.0, 1.3, 1.6], atol=1e-6)


def test_action_grid_clips_to_limits():
    g = np.asarray(action_grid(jnp.array([0.2, 1.4])))
    assert g[:, 0].min() == 0.0 and g[:, 1].max() == 1.5
    np.testing.assert_allclose(g[12], [0.2, 1.4])


def boltzmann_np(actions, ref, answers, v_res=0.3, w_res=0.24, flat=1.0, mass=0.05):
    """Independent reference: per-axis temperatures found by a dense scan over tau."""
    def axis(vals, r, res, allow_below, allow_above):
        d = np.abs(vals - r) / res
        dis = ((vals < r) & (d > 1e-3) & (not allow_below)) | ((vals > r) & (d > 1e-3) & (not allow_above))
        def dis_mass(tau):  # tau: (K,) candidate temperatures -> (K,) disallowed masses
            w_dis = np.where(dis, np.exp(-d[None] / np.asarray(tau)[:, None]), 0.0)
            w_ok = np.where(dis, 0.0, np.exp(-d / flat))
            return w_dis.sum(1) / (w_dis.sum(1) + w_ok.sum())
        tau = flat
        if dis.any() and dis_mass([flat])[0] > mass:
            taus = np.exp(np.linspace(np.log(flat), -12, 20001))
            tau = taus[np.argmax(dis_mass(taus) <= mass)]
        return np.where(dis, np.exp(-d / tau), np.exp(-d / flat))
    left, right, dec, acc = answers
    p = axis(actions[:, 0], ref[0], v_res, dec, acc) * axis(actions[:, 1], ref[1], w_res, right, left)
    return p / p.sum()


@pytest.mark.parametrize("ref", [(1.0, 0.0), (0.2, -1.3), (1.9, 0.5)])
def test_boltzmann_against_numpy(ref):
    g = np.asarray(action_grid(jnp.array(ref)))
    for ans in PATTERNS:
        p = np.asarray(boltz(g, jnp.array(ref), ans))
        np.testing.assert_allclose(p, boltzmann_np(g, np.array(ref, np.float32), ans), atol=2e-4)


def test_boltzmann_hand_values_all_allowed():
    # Everything allowed: flat temperature 1 step on both axes, exp(-|k|) per axis.
    g = action_grid(jnp.array([1.0, 0.0]))
    p = np.asarray(boltz(g, jnp.array([1.0, 0.0]), np.ones(4, bool))).reshape(5, 5)
    marg = np.exp(-np.abs(np.arange(-2, 3)))
    marg /= marg.sum()
    np.testing.assert_allclose(p, np.outer(marg, marg), rtol=1e-5)


@given(v=st.floats(0.0, 2.0), w=st.floats(-1.5, 1.5), bits=st.integers(0, 15))
def test_boltzmann_properties(v, w, bits):
    ans = np.array([(bits >> i) & 1 for i in range(4)], bool)
    ref = jnp.array([v, w], jnp.float32)
    g = np.asarray(action_grid(ref))
    p = np.asarray(boltz(g, ref, ans))
    assert np.all(p >= 0)
    assert p.sum() == pytest.approx(1.0, abs=1e-5)
    # The 95% rule on every axis: disallowed sides hold at most 5% of the marginal mass.
    r = np.asarray(ref)
    left, right, dec, acc = ans
    # Grid values within 1e-3 steps of the reference count as the reference (clipping artefacts).
    dv, dw = (g[:, 0] - r[0]) / 0.3, (g[:, 1] - r[1]) / 0.24
    dis_v = ((dv < -1e-3) & (not dec)) | ((dv > 1e-3) & (not acc))
    dis_w = ((dw > 1e-3) & (not left)) | ((dw < -1e-3) & (not right))
    assert p[dis_v].sum() <= 0.05 + 1e-5
    assert p[dis_w].sum() <= 0.05 + 1e-5
    # Allowed sides keep the flat temperature: the allowed neighbour one step away has
    # exp(-1) of the reference's weight on that axis.
    if left and g[13, 1] > r[1] + 1e-6:
        assert p[13] / p[12] == pytest.approx(math.exp(-(g[13, 1] - r[1]) / 0.24), rel=1e-3)


def test_clipping_residue_counts_as_reference():
    # v* = 2e-17 clips the two slower grid values to 0: a rounding error below v*, not a
    # disallowed "slower" action, so the 95% rule does not apply to them.
    ref = jnp.array([1.9172312e-17, 0.0], jnp.float32)
    g = np.asarray(action_grid(ref))
    p = np.asarray(boltz(g, ref, np.zeros(4, bool))).reshape(5, 5)
    np.testing.assert_allclose(p[0], p[2], rtol=1e-6)
    assert p[3:].sum() <= 0.05 + 1e-6


def test_disallowed_side_is_sharp():
    ref = jnp.array([1.0, 0.0])
    g = action_grid(ref)
    no_left = np.array([False, True, True, True])
    p = np.asarray(boltz(g, ref, no_left)).reshape(5, 5)
    assert p[:, 3:].sum() == pytest.approx(0.05, abs=1e-4)  # exactly at the bound: the flattest allowed
    assert p[:, 3].sum() > p[:, 4].sum()


def test_scene_scale_equation():
    for ans in PATTERNS:
        n = ans.sum()
        assert float(scene_scale(ans, False)) == pytest.approx(1 + n)
        assert float(scene_scale(ans, True)) == pytest.approx(-1 / (1 + n))


def test_preference_scores_are_lambda_times_p():
    ref = jnp.array([0.8, 0.2])
    g = action_grid(ref)
    ans = np.array([True, False, True, False])
    p = boltz(g, ref, ans)
    np.testing.assert_allclose(preference_scores(g, ref, ans, False), 3 * p, rtol=1e-6)
    np.testing.assert_allclose(preference_scores(g, ref, ans, True), -p / 3, rtol=1e-6)


def test_ranking_hand_case():
    ref = jnp.array([1.0, 0.0])
    g = action_grid(ref)
    # Only turning left allowed among the omega moves; only slowing among the v moves.
    ans = np.array([True, False, True, False])
    sigma = np.asarray(rank(g, ref, ans))
    assert sigma[0] == 12
    # Next: one step left (13) and one step slower (7) tie at exp(-1): index order.
    assert list(sigma[1:3]) == [7, 13]
    assert np.asarray(preference_ranking(g, ref, ans, True))[0] == 12  # danger does not reorder


@given(v=st.floats(0.0, 2.0), w=st.floats(-1.5, 1.5), bits=st.integers(0, 15))
def test_ranking_properties(v, w, bits):
    ans = np.array([(bits >> i) & 1 for i in range(4)], bool)
    ref = jnp.array([v, w], jnp.float32)
    g = action_grid(ref)
    sigma = np.asarray(rank(g, ref, ans))
    assert sorted(sigma.tolist()) == list(range(25))
    assert sigma[0] == 12
    p = np.asarray(boltz(g, ref, ans))
    rest = p[sigma[1:]]
    # Non-increasing up to the documented 1e-4-step rounding of the energies.
    assert np.all(rest[1:] <= rest[:-1] * (1 + 2e-4) + 1e-12)
    # Ties broken by index (underflowed probabilities are still ordered by their energies).
    for a, b in zip(sigma[1:-1], sigma[2:]):
        if p[a] == p[b] and p[a] > 1e-30:
            assert a < b


def test_reference_index_prefers_centre_on_duplicates():
    ref = jnp.array([0.0, 0.0])
    g = action_grid(ref)  # v clipped at 0: rows 0-2 coincide
    assert int(reference_index(g, ref)) == 12
    assert int(reference_index(g[:7], jnp.array([0.0, 0.24]))) == 3


def test_vmap_matches_loop():
    rng = np.random.default_rng(0)
    refs = np.stack([rng.uniform(0, 2, 6), rng.uniform(-1.5, 1.5, 6)], 1).astype(np.float32)
    answers = rng.integers(0, 2, (6, 4)).astype(bool)
    grids = jax.vmap(action_grid)(refs)
    pb = jax.vmap(boltzmann_probabilities)(grids, refs, answers)
    sb = jax.vmap(preference_ranking)(grids, refs, answers)
    for i in range(6):
        np.testing.assert_allclose(pb[i], boltz(grids[i], refs[i], answers[i]), rtol=1e-6)
        np.testing.assert_array_equal(sb[i], rank(grids[i], refs[i], answers[i]))


def test_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(ref, ans, danger):
        g = action_grid(ref)
        return preference_ranking(g, ref, ans), preference_scores(g, ref, ans, danger)

    for i in range(3):
        f(jnp.array([1.0, 0.1 * i]), jnp.array([i % 2, 1, 0, 1], bool), jnp.array(i == 1))


_REF = jnp.array([1.0, 0.0])
_GRID = action_grid(_REF)
_ANS = jnp.ones(4, bool)


@pytest.mark.parametrize("call,match", [
    (lambda: action_grid(jnp.array([1, 0])), "float"),                       # an int reference
    (lambda: action_grid(jnp.array([1.0, 0.0, 0.0])), "shape"),              # wrong length
    (lambda: boltzmann_probabilities(_GRID[None], _REF, _ANS), "shape"),     # a batch axis too many
    (lambda: boltzmann_probabilities(_GRID, _REF, jnp.ones(4, jnp.int32)), "bool"),  # int answers
    (lambda: boltzmann_probabilities(_GRID, _REF, jnp.ones(3, bool)), "4 entries"),
    (lambda: scene_scale(_ANS, jnp.array([True])), "rank"),                  # danger not a scalar
    (lambda: scene_scale(_ANS, 1), "bool"),                                  # danger as an int
    (lambda: preference_ranking(_GRID.astype(jnp.int32), _REF, _ANS), "float"),
    (lambda: reference_index(_GRID, jnp.array([1.0])), "shape"),
])
def test_wrong_rank_or_dtype_is_refused(call, match):
    with pytest.raises(AssertionError, match=match):
        call()


def test_checks_are_free_under_jit():
    # The checks run at trace time only: the jitted program is the same with or without them.
    f = jax.jit(lambda r, a: preference_ranking(action_grid(r), r, a))
    np.testing.assert_array_equal(np.asarray(f(_REF, _ANS)), np.asarray(preference_ranking(_GRID, _REF, _ANS)))
    text = jax.make_jaxpr(lambda r, a: preference_ranking(action_grid(r), r, a))(_REF, _ANS).pretty_print()
    assert "assert" not in text and "callback" not in text
