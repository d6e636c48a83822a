"""Gradient accumulation: a batch's mean loss and gradient computed in k equal chunks.

Why (measured on the 2-core CPU, see docs/reward.md): XLA:CPU allocates one temporary buffer
per call, sized for every activation of the step, and the kernel page-faults it in again on
every call. For the reward model's B = 64 step that is 1.8 GB, ~480,000 minor faults and 0.7 s
of system time in a 2.7 s step. Taking the gradient of 4-frame chunks inside a `lax.scan`
reuses one chunk's buffers for all of them: 30,000 faults, and the step is ~20% faster. On a
GPU the whole batch in one pass is faster, so callers default to one chunk there.

When the loss is a mean over the batch's rows, the mean of the chunks' losses and gradients is
the whole batch's (up to float rounding); losses coupled across rows (a batch statistic) are
not, so chunk only per-row means. Chunks are strided (chunk j holds rows j, j + k, j + 2k ...),
so a batch sharded over devices in contiguous blocks stays spread over every device.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["num_chunks", "split", "merge", "accumulate", "combine_info", "auto_micro_batch"]

CPU_CHUNK_BYTES = 128 << 20  # activation memory per chunk on CPU (measured optimum, docs/reward.md)
MIN_CHUNK_ROWS = 4  # smaller chunks cost more in per-op overhead than they save


def auto_micro_batch(micro_batch: int | None, bytes_per_row: int | None = None) -> int:
    """Rows per chunk: `micro_batch` if given (0 = the whole batch); else, on CPU, as many rows
    as fit `CPU_CHUNK_BYTES` of activations at `bytes_per_row` (at least `MIN_CHUNK_ROWS`),
    and the whole batch on an accelerator or without an estimate."""
    if micro_batch is not None:
        if micro_batch < 0:
            raise ValueError(f"micro_batch: must be >= 0 (0 = the whole batch), got {micro_batch}")
        return int(micro_batch)
    if jax.default_backend() != "cpu" or not bytes_per_row:
        return 0
    return max(MIN_CHUNK_ROWS, CPU_CHUNK_BYTES // int(bytes_per_row))


def num_chunks(batch_size: int, micro_batch: int, n_devices: int = 1) -> int:
    """The fewest equal chunks of at most `micro_batch` rows (0: one chunk), each divisible by
    `n_devices`; 1 when no such split exists."""
    if micro_batch <= 0 or batch_size <= micro_batch:
        return 1
    for k in range(-(-batch_size // micro_batch), batch_size + 1):
        if batch_size % k == 0 and (batch_size // k) % n_devices == 0:
            return k
    return 1


def split(tree, k: int):
    """Leaves (B, ...) -> (k, B // k, ...), chunk j = rows j, j + k, j + 2k, ..."""
    def one(x):
        if x.shape[0] % k:
            raise ValueError(f"split: {x.shape[0]} rows do not split into {k} equal chunks")
        return jnp.swapaxes(x.reshape(x.shape[0] // k, k, *x.shape[1:]), 0, 1)
    return jax.tree.map(one, tree)


def merge(tree):
    """Inverse of `split`: leaves (k, m, ...) -> (k * m, ...) in the original row order."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1).reshape(x.shape[0] * x.shape[1], *x.shape[2:]), tree)


def accumulate(fn: Callable, k: int) -> Callable:
    """Chunked `jax.value_and_grad(fn, has_aux=True)`.

    Args:
      fn: `fn(params, chunk, j, *args) -> (loss, aux)`; `chunk` is the batch's pytree with
        B // k rows, `j` the chunk's index (an int32 scalar; derive per-chunk random keys from
        it), `loss` a mean over the chunk's rows.
      k: chunks (1: one call on the whole batch, j = 0).
    Returns:
      `g(params, batch, *args) -> ((loss, aux), grads)`: loss and grads averaged over the
      chunks; aux's leaves stacked on a leading (k,) axis (`merge` turns per-row ones back into
      the batch's rows; `combine_info` reduces scalar metrics).
    """
    vg = jax.value_and_grad(fn, has_aux=True)

    def g(params, batch, *args):
        if k == 1:
            (loss, aux), grads = vg(params, batch, jnp.int32(0), *args)
            return (loss, jax.tree.map(lambda x: x[None], aux)), grads

        chunks = split(batch, k)

        def body(acc, xs):
            j, chunk = xs
            (loss, aux), grads = vg(params, chunk, j, *args)
            return jax.tree.map(jnp.add, acc, (loss, grads)), aux

        first = jax.tree.map(lambda x: x[0], chunks)
        shapes = jax.eval_shape(lambda: vg(params, first, jnp.int32(0), *args))
        zero = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), (shapes[0][0], shapes[1]))
        (loss, grads), aux = jax.lax.scan(body, zero, (jnp.arange(k, dtype=jnp.int32), chunks))
        return (loss / k, aux), jax.tree.map(lambda x: x / k, grads)

    return g


def combine_info(info: dict) -> dict:
    """Per-chunk scalar metrics (k,) -> batch metrics: names ending in `_min` take the minimum,
    `_max` the maximum, everything else (means over equal chunks) the mean."""
    out = {}
    for name, v in info.items():
        if name.endswith("_min"):
            out[name] = jnp.min(v, axis=0)
        elif name.endswith("_max"):
            out[name] = jnp.max(v, axis=0)
        else:
            out[name] = jnp.mean(v, axis=0)
    return out
