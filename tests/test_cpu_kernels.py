"""The XLA:CPU kernels: each equals the plain JAX expression (or flax layer) it replaces, in value
and gradient, including under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.nn.cpu_kernels import attention, conv3x3, dense_apply, hash_dropout, max_pool_2x2, mix32


def test_attention_equals_softmax_reference():
    k1, k2, k3 = jax.random.split(jax.random.key(4), 3)
    q, k, v = (jax.random.normal(kk, (2, 3, 7, 4)) for kk in (k1, k2, k3))
    s = np.einsum("bhqc,bhkc->bhqk", np.asarray(q, np.float64), np.asarray(k, np.float64))
    w = np.exp(s - s.max(-1, keepdims=True))
    want = (w / w.sum(-1, keepdims=True)) @ np.asarray(v, np.float64)
    np.testing.assert_allclose(attention(q, k, v), want, rtol=1e-5, atol=1e-5)
    # Gradients equal those of the textbook form.
    plain = lambda q, k, v: jax.nn.softmax(jnp.einsum("bhqc,bhkc->bhqk", q, k), -1) @ v  # noqa: E731
    for g, r in zip(jax.grad(lambda *a: attention(*a).sum(), (0, 1, 2))(q, k, v),
                    jax.grad(lambda *a: plain(*a).sum(), (0, 1, 2))(q, k, v)):
        np.testing.assert_allclose(g, r, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("d_in,d_out", [(8, 24), (24, 8)])
def test_dense_apply_value_and_gradients_are_the_plain_expressions(d_in, d_out):
    """The custom backward (wider operand on the left) gives autodiff's gradients of x @ k + b."""
    k1, k2, k3, k4 = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(k1, (3, 5, d_in))
    kern = jax.random.normal(k2, (d_in, d_out))
    bias = jax.random.normal(k3, (d_out,))
    dy = jax.random.normal(k4, (3, 5, d_out))

    def plain(x, kern, bias):
        return x @ kern + bias

    np.testing.assert_allclose(dense_apply(x, kern, bias), plain(x, kern, bias), rtol=1e-6, atol=1e-6)
    got = jax.vjp(dense_apply, x, kern, bias)[1](dy)
    want = jax.vjp(plain, x, kern, bias)[1](dy)
    for g, w in zip(got, want):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)
    # And against NumPy: dk = xᵀ dy over all rows, db = Σ dy.
    np.testing.assert_allclose(got[1], np.einsum("bnd,bnf->df", np.asarray(x), np.asarray(dy)), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[2], np.asarray(dy).sum((0, 1)), rtol=1e-5, atol=1e-5)


def test_hash_dropout_mask_statistics_and_determinism():
    rate = 0.1
    x = jnp.ones((64, 128, 96))
    drop = jax.jit(hash_dropout, static_argnums=2)
    y = np.asarray(drop(x, jax.random.key(7), rate))
    kept = y != 0
    n = kept.size
    # Kept values are scaled by 1/(1-rate): the expectation is unchanged.
    np.testing.assert_allclose(y[kept], 1 / (1 - rate), rtol=1e-6)
    # Keep fraction within 5 standard errors of 1 - rate.
    assert abs(kept.mean() - (1 - rate)) < 5 * np.sqrt(rate * (1 - rate) / n)
    # Neighbours along every axis and across keys are independent: P(both dropped) ~ rate².
    d = ~kept
    for both in (d[:, :, 1:] & d[:, :, :-1], d[:, 1:] & d[:, :-1], d[1:] & d[:-1]):
        assert abs(both.mean() - rate ** 2) < 5 * np.sqrt(rate ** 2 / both.size)
    d2 = np.asarray(drop(x, jax.random.key(8), rate)) == 0
    assert abs((d & d2).mean() - rate ** 2) < 5 * np.sqrt(rate ** 2 / n)
    # The same key gives the same mask; rate 0 and 1 are identity and zero.
    np.testing.assert_array_equal(np.asarray(drop(x, jax.random.key(7), rate)), y)
    np.testing.assert_array_equal(np.asarray(hash_dropout(x, jax.random.key(7), 0.0)), np.asarray(x))
    assert not np.asarray(hash_dropout(x, jax.random.key(7), 1.0)).any()
    # Per-bit balance of the hash over the elements (a stuck or biased bit would show).
    h = np.asarray(mix32(mix32(jax.lax.iota(jnp.uint32, 1 << 16) ^ jnp.uint32(12345)) + jnp.uint32(678)))
    bits = (h[:, None] >> np.arange(32, dtype=np.uint32)) & 1
    assert np.all(np.abs(bits.mean(0) - 0.5) < 5 * 0.5 / np.sqrt(h.size))


@pytest.mark.parametrize("ci,co,hw", [(1, 4, 32), (4, 8, 16), (8, 4, 16), (4, 1, 16), (3, 2, 5)])
def test_conv3x3_equals_lax_conv_and_its_gradients(ci, co, hw):
    k1, k2, k3, k4 = jax.random.split(jax.random.key(ci * 10 + co), 4)
    x = jax.random.normal(k1, (3, hw, hw, ci))
    kern = jax.random.normal(k2, (3, 3, ci, co))
    bias = jax.random.normal(k3, (co,))

    def ref(x, kern, bias):
        return jax.lax.conv_general_dilated(x, kern, (1, 1), ((1, 1), (1, 1)),
                                            dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias

    np.testing.assert_allclose(conv3x3(x, kern, bias), ref(x, kern, bias), rtol=1e-5, atol=1e-5)
    dy = jax.random.normal(k4, (3, hw, hw, co))
    for g, w in zip(jax.vjp(conv3x3, x, kern, bias)[1](dy), jax.vjp(ref, x, kern, bias)[1](dy)):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4)


def test_max_pool_2x2_value_and_gradient_equal_reduce_window():
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(9), (3, 8, 8, 2))
    x = jnp.maximum(x, 0.0)  # ReLU zeros: windows with tied maxima
    x = x.at[0, 0, 0, 0].set(1.0).at[0, 1, 1, 0].set(1.0)  # a tie between two non-zero maxima
    g = jax.random.normal(jax.random.key(10), (3, 4, 4, 2))

    def ref(x):
        return nn.max_pool(x, (2, 2), strides=(2, 2))

    np.testing.assert_array_equal(max_pool_2x2(x), ref(x))
    np.testing.assert_array_equal(jax.vjp(max_pool_2x2, x)[1](g)[0], jax.vjp(ref, x)[1](g)[0])
    # And under vmap, as the sweeps run it.
    xs = jnp.stack([x, 2 * x])
    np.testing.assert_array_equal(jax.vmap(max_pool_2x2)(xs), jax.vmap(ref)(xs))
