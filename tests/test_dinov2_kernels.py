"""The encoder's XLA:CPU kernels equal the plain expressions: erf against float64 `math.erf`,
GELU against jax's erfc form, the split CLS attention against a NumPy softmax, a block and the
whole forward against the Flax modules on the same parameters."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.nn import dinov2
from halo_jax.nn.dinov2_kernels import block_forward, erf_f32, gelu_erf, layer_norm, token_attention


def test_erf_f32_against_float64_erf():
    x = np.concatenate([np.linspace(-6, 6, 20001), [-4.0, 4.0, 0.0, 1e-30, -1e-30, 40.0, -40.0]]).astype(np.float32)
    want = np.array([math.erf(float(v)) for v in x])
    got = np.asarray(erf_f32(jnp.asarray(x)), np.float64)
    assert np.abs(got - want).max() < 5e-7
    assert got[-2] == 1.0 and got[-1] == -1.0  # saturates, no NaN from the clamp
    np.testing.assert_array_equal(np.sign(got[x != 0]), np.sign(x[x != 0]))  # odd, sign-exact


def test_gelu_erf_equals_exact_gelu():
    x = jnp.asarray(np.random.default_rng(0).standard_normal(50000).astype(np.float32) * 4)
    want = np.asarray(x, np.float64)
    want = 0.5 * want * (1 + np.array([math.erf(v / math.sqrt(2)) for v in want]))
    got = np.asarray(gelu_erf(x), np.float64)
    assert np.abs(got - want).max() < 2e-6
    # Against jax's own exact GELU (erfc form): same function to float32 rounding.
    np.testing.assert_allclose(got, np.asarray(jax.nn.gelu(x, approximate=False)), rtol=0, atol=2e-6)
    # Far from the origin: x for large x, 0 for very negative x (PyTorch's form rounds there too).
    big = np.asarray(gelu_erf(jnp.asarray([8.0, 30.0, -8.0, -30.0], jnp.float32)))
    np.testing.assert_allclose(big, [8.0, 30.0, 0.0, 0.0], atol=1e-5)


def test_token_attention_equals_softmax_over_all_tokens():
    r = np.random.default_rng(1)
    q, k, v = (r.standard_normal((2, 3, 1 + 9, 4)).astype(np.float32) for _ in range(3))
    s = np.einsum("bhqc,bhkc->bhqk", q.astype(np.float64), k.astype(np.float64))
    w = np.exp(s - s.max(-1, keepdims=True))
    want = (w / w.sum(-1, keepdims=True)) @ v.astype(np.float64)
    got = np.asarray(token_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # The CLS row sees every key, and every patch row sees the CLS key: moving the CLS key changes both.
    k2 = k.copy()
    k2[:, :, 0] += 3.0
    got2 = np.asarray(token_attention(jnp.asarray(q), jnp.asarray(k2), jnp.asarray(v)))
    assert np.abs(got2 - got)[:, :, 0].min() > 0 and np.abs(got2 - got)[:, :, 1:].min() > 0


def test_layer_norm_equals_flax():
    x = jnp.asarray(np.random.default_rng(2).standard_normal((4, 6, 16)).astype(np.float32) * 3 + 5)
    scale, bias = jnp.linspace(0.5, 1.5, 16), jnp.linspace(-1, 1, 16)
    ln = dinov2.nn.LayerNorm(epsilon=1e-6, use_fast_variance=False)
    want = ln.apply({"params": {"scale": scale, "bias": bias}}, x)
    np.testing.assert_allclose(layer_norm(x, scale, bias, 1e-6), want, rtol=1e-5, atol=1e-5)


TINY = dinov2.Dinov2Config("tiny", embed_dim=32, depth=2, num_heads=4, image_size=56)


def _random_params(config, seed=0):
    """init_params with every leaf non-trivial (LayerScale 1e-5 would hide a wrong branch)."""
    params = dinov2.init_params(config, seed=seed)
    rng = np.random.default_rng(seed + 1)
    return jax.tree.map(lambda a: jnp.asarray(np.asarray(a) + 0.3 * rng.standard_normal(a.shape).astype(np.float32)),
                        params)


def test_block_forward_equals_flax_block():
    params = _random_params(TINY)
    blk = params["blocks_0"]
    x = jnp.asarray(np.random.default_rng(3).standard_normal((2, 1 + TINY.num_patches, 32)).astype(np.float32))
    want = dinov2.Block(TINY).apply({"params": blk}, x)
    got = block_forward(blk, x, num_heads=TINY.num_heads, eps=TINY.layer_norm_eps)
    assert float(jnp.abs(want - x).max()) > 0.1  # the block does something
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_default_forward_equals_flax_module():
    params = _random_params(TINY, seed=4)
    images = np.random.default_rng(5).integers(0, 256, (3, 56, 56, 3), dtype=np.uint8)
    want = np.asarray(dinov2.apply_dinov2_reference(params, images, config=TINY))
    got = np.asarray(dinov2.apply_dinov2(params, images, config=TINY))
    assert got.shape == (3, TINY.num_patches, 32)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # The CLS token is dropped after the final norm, not before: changing it changes the patches.
    shift = np.random.default_rng(6).standard_normal(params["cls_token"].shape).astype(np.float32)
    other = dict(params, cls_token=params["cls_token"] + shift)  # random: a constant would be normed away
    assert np.abs(np.asarray(dinov2.apply_dinov2(other, images, config=TINY)) - got).max() > 1e-3
