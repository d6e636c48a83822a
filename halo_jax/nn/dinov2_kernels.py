"""The DINOv2 encoder's inference kernels, laid out for XLA:CPU; each equals the plain expression.

    erf_f32 / gelu_erf   exact (erf) GELU through one rational erf, without erfc's branches
    token_attention      softmax(q kᵀ) v with the CLS query apart from the 256 patch queries
    block_forward        one pre-norm ViT block on our parameter tree (inference, no autodiff)

Their equality to the plain expressions (and to the Flax modules of `halo_jax.nn.dinov2`) is
tested in tests/test_dinov2_kernels.py; what each saves was measured by
experiments/encoder_ab.py (docs/encoder.md, Benchmark).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.nn.cpu_kernels import attention

__all__ = ["erf_f32", "gelu_erf", "token_attention", "layer_norm", "block_forward"]

# Rational approximation of erf on [-4, 4] (numerator odd, degree 13; denominator even, degree 8):
# the coefficients of Eigen's float erf. Outside [-4, 4], 1 - |erf(x)| < 2e-8, below float32's
# resolution at 1, so clamping the argument costs nothing.
_ERF_NUM = (-2.72614225801306e-10, 2.77068142495902e-08, -2.10102402082508e-06, -5.69250639462346e-05,
            -7.34990630326855e-04, -2.95459980854025e-03, -1.60960333262415e-02)
_ERF_DEN = (-1.45660718464996e-05, -2.13374055278905e-04, -1.68282697438203e-03, -7.37332916720468e-03,
            -1.42647390514189e-02)


def erf_f32(x):
    """erf(x) in float32 as one rational function of x (its error bound: tests/test_dinov2_kernels.py).

    `jax.nn.gelu(approximate=False)` computes 0.5 x erfc(-x/√2), whose branches (an exp and two
    polynomials, selected per element) XLA:CPU evaluates on every element; this single polynomial
    quotient is much cheaper on the encoder's (B·N, 1536) activations (docs/encoder.md, Benchmark).
    """
    x = jnp.clip(x, -4.0, 4.0)
    x2 = x * x
    p = jnp.full_like(x, _ERF_NUM[0])
    for c in _ERF_NUM[1:]:
        p = p * x2 + c
    q = jnp.full_like(x, _ERF_DEN[0])
    for c in _ERF_DEN[1:]:
        q = q * x2 + c
    return x * p / q


def gelu_erf(x):
    """Exact GELU 0.5 x (1 + erf(x / √2)) as PyTorch's `nn.GELU()` writes it (same cancellation
    for large negative x), with `erf_f32`."""
    return 0.5 * x * (1.0 + erf_f32(x * np.float32(1.0 / math.sqrt(2.0))))


def token_attention(q, k, v):
    """softmax(q kᵀ) v for (B, H, 1 + P, c) operands whose first token is CLS (q already scaled).

    The CLS query and the P patch queries are two calls of `cpu_kernels.attention` over all keys:
    XLA:CPU ran 256 + 1 queries in one call far more slowly than 256 (docs/encoder.md, Benchmark),
    and the one CLS query on its own is a small matrix-vector product. Same values as one call,
    to float rounding.
    """
    cls = attention(q[:, :, :1], k, v)
    patches = attention(q[:, :, 1:], k, v)
    return jnp.concatenate([cls, patches], axis=2)


def layer_norm(x, scale, bias, eps: float):
    """LayerNorm over the last axis with the two-pass variance (flax `use_fast_variance=False`)."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    xc = x - mean
    var = jnp.mean(xc * xc, axis=-1, keepdims=True)
    return xc * jax.lax.rsqrt(var + eps) * scale + bias


def block_forward(p: dict, x, *, num_heads: int, eps: float):
    """One DINOv2 block on its parameter subtree `p` (the Flax `Block`'s names): (B, N, D) -> (B, N, D).

    The dense products run on (B·N, D) rows; q, k, v are laid out heads-leading once, straight
    from the fused qkv product, for `token_attention`.
    """
    b, n, d = x.shape
    hd = d // num_heads
    rows = x.reshape(b * n, d)
    h = layer_norm(rows, p["norm1"]["scale"], p["norm1"]["bias"], eps)
    qkv = jnp.dot(h, p["attn"]["qkv"]["kernel"]) + p["attn"]["qkv"]["bias"]
    qkv = qkv.reshape(b, n, 3, num_heads, hd).transpose(2, 0, 3, 1, 4)  # (3, B, H, N, hd)
    out = token_attention(qkv[0] * (hd ** -0.5), qkv[1], qkv[2])
    out = out.transpose(0, 2, 1, 3).reshape(b * n, d)
    out = jnp.dot(out, p["attn"]["proj"]["kernel"]) + p["attn"]["proj"]["bias"]
    rows = rows + out * p["ls1"]["gamma"]
    h = layer_norm(rows, p["norm2"]["scale"], p["norm2"]["bias"], eps)
    h = gelu_erf(jnp.dot(h, p["fc1"]["kernel"]) + p["fc1"]["bias"])
    h = jnp.dot(h, p["fc2"]["kernel"]) + p["fc2"]["bias"]
    rows = rows + h * p["ls2"]["gamma"]
    return rows.reshape(b, n, d)
