"""The continuous Frechet distance to within a proven bound: path simplification and its bound
against the exact `continuous_frechet` on hand-built and random paths."""

import numpy as np
import pytest

from halo_jax.metrics import continuous_frechet, continuous_frechet_bounded, simplify_polyline


def _walk(n, seed, step=0.3):
    r = np.random.default_rng(seed)
    th = np.cumsum(np.clip(np.cumsum(r.normal(0, 0.3, n)), -1, 1) * 0.2)
    return np.concatenate([[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(th), np.sin(th)], -1), 0)])


def test_straight_path_collapses_to_its_ends_with_zero_bound():
    p = np.stack([np.linspace(0, 10, 51), np.zeros(51)], -1)
    q, b = simplify_polyline(np.concatenate([p, p[-1:].repeat(4, 0)]), 0.05)  # padding dropped too
    np.testing.assert_array_equal(q, [[0.0, 0.0], [10.0, 0.0]])
    assert b == pytest.approx(0.0, abs=1e-12)


def test_hand_built_stretch_bounds():
    # A right angle (0,0) -> (1,0) -> (1,1): chord (0,0)-(1,1). The corner's projection onto the
    # chord is monotone, so the bound is the corner's distance to the chord, sqrt(2) / 2.
    corner = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    q, b = simplify_polyline(corner, 0.8)
    assert len(q) == 2 and b == pytest.approx(np.sqrt(0.5))
    assert continuous_frechet(corner, q) <= b + 1e-12
    q, b = simplify_polyline(corner, 0.5)  # too far: the corner is kept, nothing is lost
    np.testing.assert_array_equal(q, corner)
    assert b == 0.0
    # Out and back to the start: the chord is one point, the three-phase coupling gives the
    # farthest vertex, 2 m, which is the exact distance.
    back = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    q, b = simplify_polyline(back, 2.0)
    np.testing.assert_array_equal(q, [[0.0, 0.0], [0.0, 0.0]])
    assert b == pytest.approx(2.0) and continuous_frechet(back, q) == pytest.approx(2.0)


@pytest.mark.parametrize("seed", range(4))
def test_bounded_value_within_its_bound_of_the_exact_one(seed):
    p, q = _walk(60, seed), 0.9 * _walk(60, seed + 10) + [0.5, 0.0]
    for tol in (0.02, 0.1):
        ps, bp = simplify_polyline(p, tol)
        assert bp <= tol and len(ps) < len(p)
        # The simplification's own bound holds against the exact distance ...
        assert continuous_frechet(p, ps) <= bp + 1e-9
        # ... and the pair's value is within the summed bound of the exact one.
        v, err = continuous_frechet_bounded(p, q, tol)
        assert err <= 2 * tol and abs(v - continuous_frechet(p, q)) <= err + 1e-9


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="simplify_polyline"):
        simplify_polyline(np.zeros((3, 3)), 0.1)
