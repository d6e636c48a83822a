"""Kernels laid out for XLA:CPU, each equal in value and gradient to the plain JAX expression.

The reward model and the policies' critics spend their CPU time in a few operations that XLA:CPU
lowers poorly as written the obvious way; each function here computes the same thing in a form
it runs faster, and each module wraps one with the parameter names, shapes and initialisers of
the flax layer it replaces (so checkpoints are interchangeable):

    dense_apply / Dense      x @ kernel + bias, with the weight gradient's wider operand on the left
    attention                softmax(q kᵀ) v with heads leading, normalised after the product
    hash_dropout / Dropout   inverted dropout with a counter-based hash mask (64 PRNG bits a call)
    conv3x3 / Conv3x3        3x3 convolution as one block-Toeplitz matmul
    max_pool_2x2             2x2 max-pool as a one-hot select (batches under vmap)

Their equality to the plain expressions is tested in tests/test_cpu_kernels.py; what each saves
was measured with `halo-jax bench` (docs/reward.md, Bench).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["dense_apply", "Dense", "attention", "mix32", "hash_dropout", "Dropout", "conv3x3", "Conv3x3",
           "max_pool_2x2"]


@jax.custom_vjp
def dense_apply(x, kernel, bias):
    """x (..., d_in) @ kernel (d_in, d_out) + bias: `nn.Dense` with a backward pass laid out for XLA:CPU.

    The value and the gradients are those of the plain expression; only the order of the
    weight-gradient dot differs. XLA:CPU makes the right operand of a dot that contracts the row
    axis of both operands contiguous with a transposed copy. Autodiff puts the output gradient on
    the right, so for qkv and fc1 it copied the (B·N, 3d) or (B·N, 4d) gradient instead of the
    (B·N, d) input. Here the wider operand goes on the left (the saving: docs/reward.md, Bench).
    """
    return jnp.dot(x, kernel) + bias


def _dense_fwd(x, kernel, bias):
    return dense_apply(x, kernel, bias), (x, kernel)


def _dense_bwd(res, dy):
    x, kernel = res
    x2 = x.reshape(-1, x.shape[-1])
    dy2 = dy.reshape(-1, dy.shape[-1])
    if dy2.shape[1] > x2.shape[1]:
        d_kernel = jnp.einsum("nf,nd->fd", dy2, x2).T
    else:
        d_kernel = jnp.einsum("nd,nf->df", x2, dy2)
    return jnp.dot(dy, kernel.T).astype(x.dtype), d_kernel.astype(kernel.dtype), dy2.sum(0).astype(kernel.dtype)


dense_apply.defvjp(_dense_fwd, _dense_bwd)


class Dense(nn.Module):
    """`nn.Dense` (same 'kernel'/'bias' names, shapes and initialisers) computed by `dense_apply`."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return dense_apply(x, kernel, bias)


def attention(q, k, v):
    """softmax(q kᵀ) v per head: q, k, v (B, H, N, c) -> (B, H, N, c) (q already scaled).

    Heads lead so each (N, N) product is a contiguous batched matmul (with (B, N, H, c) operands
    XLA:CPU ran the two products markedly slower). The softmax normaliser divides the (N, c)
    output instead of the (N, N) weights: one pass fewer over the largest tensor.
    """
    logits = jnp.einsum("bhqc,bhkc->bhqk", q, k)
    e = jnp.exp(logits - jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True)))
    return jnp.einsum("bhqk,bhkc->bhqc", e, v) / jnp.sum(e, axis=-1)[..., None]


def mix32(h):
    """lowbias32 (C. Wellons' integer hash): a bijection of uint32 whose output bits each flip
    with probability ~1/2 when any input bit flips."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x7FEB352D)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x846CA68B)
    return h ^ (h >> 16)


def hash_dropout(x, key, rate: float):
    """Inverted dropout whose keep mask is a counter-based hash of (element index, key).

    Each element keeps with probability 1 - rate (to 2^-32) independently of the others; the mask
    is a pure function of the key, so runs, resumes and sharded steps see the same one. The PRNG
    draws only 64 bits per call: the per-element bits are integer arithmetic XLA fuses into the
    multiply, where `jax.random.bernoulli` had RngBitGenerator write one uint32 per element (its
    measured cost: docs/reward.md, Bench).
    """
    if rate <= 0.0:
        return x
    if rate >= 1.0:
        return jnp.zeros_like(x)
    seed = jax.random.bits(key, (2,), jnp.uint32)
    idx = jax.lax.iota(jnp.uint32, x.size).reshape(x.shape)
    h = mix32(mix32(idx ^ seed[0]) + seed[1])
    keep = h >= jnp.uint32(min(round(rate * 2.0 ** 32), 2 ** 32 - 1))
    return jnp.where(keep, x / jnp.asarray(1.0 - rate, x.dtype), jnp.zeros((), x.dtype))


class Dropout(nn.Module):
    """`nn.Dropout` with the mask from `hash_dropout` (same 'dropout' RNG stream)."""

    rate: float
    deterministic: bool

    @nn.compact
    def __call__(self, x):
        if self.deterministic or self.rate <= 0.0:
            return x
        return hash_dropout(x, self.make_rng("dropout"), self.rate)


def conv3x3(x, kernel, bias):
    """3x3 cross-correlation, zero padding 1, stride 1, as one matmul: `lax.conv` to float rounding.

    x (M, H, W, C_in), kernel (3, 3, C_in, C_out), bias (C_out,) -> (M, H, W, C_out).
    Each output row is (3 padded input rows, flattened) @ a block-Toeplitz (3 (W+2) C_in, W C_out)
    matrix built from the kernel. XLA:CPU runs convolutions with the mask CNN's 1-8 channels
    slowly; as matmuls with K = 102-432 they run far faster even counting the Toeplitz zeros.
    """
    m, h, w, ci = x.shape
    co = kernel.shape[-1]
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    rows = jnp.stack([xp[:, di:di + h] for di in range(3)], axis=2).reshape(m * h, 3 * (w + 2) * ci)
    sel = np.zeros((3, w + 2, w), np.float32)  # sel[dj, j + dj, j] = 1
    for dj in range(3):
        sel[dj, np.arange(w) + dj, np.arange(w)] = 1.0
    toeplitz = jnp.einsum("dJj,edio->eJijo", sel, kernel).reshape(3 * (w + 2) * ci, w * co)
    return (rows @ toeplitz).reshape(m, h, w, co) + bias


def max_pool_2x2(x):
    """2x2 max-pool, stride 2: (M, H, W, C) -> (M, H/2, W/2, C), equal to `nn.max_pool` in value
    and gradient (all of a window's gradient goes to its first maximum in row-major order, as
    reduce_window's select-and-scatter does, also on ties such as ReLU zeros).

    Written as a one-hot select so that it batches: under `jax.vmap` (the sweeps) reduce_window's
    gradient became an indexed scatter, a large share of the vmapped sweep (docs/reward.md, Bench).
    """
    m, h, w, c = x.shape
    win = x.reshape(m, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(m, h // 2, w // 2, 4, c)
    first = jax.lax.stop_gradient(jnp.argmax(win, axis=3))
    onehot = (first[:, :, :, None, :] == jnp.arange(4)[:, None]).astype(x.dtype)
    return jnp.sum(win * onehot, axis=3)


class Conv3x3(nn.Module):
    """`nn.Conv(features, (3, 3), padding=1)` (same 'kernel'/'bias' names, shapes, initialisers)
    computed by `conv3x3`."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return conv3x3(x, kernel, bias)
