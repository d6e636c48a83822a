"""Gradient accumulation (halo_jax.training.microbatch): chunk counts, the strided split, and chunked
losses and gradients against the whole batch's (NumPy reference)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.training.microbatch import accumulate, auto_micro_batch, combine_info, merge, num_chunks, split


@pytest.mark.parametrize("batch, micro, n_dev, want", [
    (64, 8, 1, 8), (64, 0, 1, 1), (64, 64, 1, 1), (64, 100, 1, 1), (256, 8, 1, 32),
    (10, 4, 1, 5),  # 3 and 4 do not divide 10; 5 chunks of 2
    (7, 2, 1, 7), (8, 4, 4, 2), (8, 3, 4, 1),  # no split of 8 into chunks of <= 3 that 4 devices share
    (32, 8, 2, 4), (24, 5, 4, 6),  # 24 / 6 = 4 rows, one per device
])
def test_num_chunks(batch, micro, n_dev, want):
    k = num_chunks(batch, micro, n_dev)
    assert k == want
    if k > 1:
        assert batch % k == 0 and (batch // k) <= micro and (batch // k) % n_dev == 0


def test_auto_micro_batch():
    assert auto_micro_batch(0) == 0 and auto_micro_batch(5, 1 << 20) == 5  # explicit settings win
    cpu = jax.default_backend() == "cpu"
    assert auto_micro_batch(None, 16 << 20) == (8 if cpu else 0)  # 128 MiB / 16 MiB per row
    assert auto_micro_batch(None, 100 << 20) == (4 if cpu else 0)  # never below 4 rows
    assert auto_micro_batch(None, None) == 0  # no estimate: the whole batch
    with pytest.raises(ValueError, match="micro_batch"):
        auto_micro_batch(-1)


def test_activation_estimate_tracks_xla_temp_size():
    """train_bytes_per_frame (which sizes the chunks) is within a factor of 2 of XLA's own
    temp-buffer size per frame for a reward-model training step."""
    from halo_jax.nn.reward_model import RewardModelConfig, train_bytes_per_frame
    from halo_jax.reward.dataset import RewardBatch, preference_targets
    from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_functions

    model = RewardModelConfig(d_model=32, num_heads=2, num_layers=1, mlp_dim=64, head_hidden=(16, 16))
    cfg = RewardTrainConfig(model=model, batch_size=8, micro_batch=0)
    rng = np.random.default_rng(0)
    acts, ranks, targets = preference_targets(np.tile([[0.8, 0.1]], (8, 1)), rng.random((8, 5)) < 0.5)
    batch = RewardBatch(features=np.zeros((8, 256, 384), np.float16), actions=acts, rankings=ranks, targets=targets)
    fns = make_functions(cfg, 8, 0)
    state = jax.eval_shape(fns.init, jax.random.key(0), default_reward_hparams(cfg), batch)
    compiled = jax.jit(fns.step).lower(state, batch, fns.step_key(jax.random.key(1), 0)).compile()
    measured = compiled.memory_analysis().temp_size_in_bytes / 8
    estimate = train_bytes_per_frame(model, 25)
    assert 0.5 < estimate / measured < 2.0, (estimate, measured)


def test_split_is_strided_and_merge_inverts_it():
    x = np.arange(24).reshape(12, 2)
    tree = {"a": jnp.asarray(x), "b": jnp.arange(12.0)}
    s = split(tree, 3)
    assert s["a"].shape == (3, 4, 2)
    for j in range(3):
        np.testing.assert_array_equal(np.asarray(s["a"][j]), x[j::3])
        np.testing.assert_array_equal(np.asarray(s["b"][j]), np.arange(12.0)[j::3])
    back = merge(s)
    np.testing.assert_array_equal(np.asarray(back["a"]), x)
    np.testing.assert_array_equal(np.asarray(back["b"]), np.arange(12.0))
    with pytest.raises(ValueError, match="equal chunks"):
        split(jnp.zeros((10, 2)), 3)


def _loss(params, chunk, j, scale):
    pred = chunk["x"] @ params["w"] + params["b"]
    loss = jnp.mean((pred - chunk["y"]) ** 2) * scale
    return loss, {"pred": pred, "j": jnp.broadcast_to(j, pred.shape[:1]), "err_max": jnp.max(jnp.abs(pred - chunk["y"]))}


@pytest.mark.parametrize("k", [1, 2, 4, 8])
def test_accumulate_equals_the_whole_batch_gradient(k):
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(16, 3)), rng.normal(size=16)
    w, b = rng.normal(size=3), 0.3
    params = {"w": jnp.asarray(w, jnp.float32), "b": jnp.float32(b)}
    batch = {"x": jnp.asarray(x, jnp.float32), "y": jnp.asarray(y, jnp.float32)}
    (loss, aux), grads = jax.jit(accumulate(_loss, k))(params, batch, 2.0)
    # NumPy reference: L = 2 mean((x w + b - y)^2), dL/dw = 4 mean(r x), dL/db = 4 mean(r).
    r = x @ w + b - y
    np.testing.assert_allclose(float(loss), 2 * np.mean(r ** 2), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grads["w"]), 4 * (r[:, None] * x).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(grads["b"]), 4 * r.mean(), rtol=1e-5, atol=1e-6)
    assert aux["pred"].shape == (k, 16 // k)
    np.testing.assert_allclose(np.asarray(merge(aux["pred"])), x @ w + b, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(merge(aux["j"])), np.arange(16) % k)  # chunk index of each row
    info = combine_info({"err_max": aux["err_max"]})
    np.testing.assert_allclose(float(info["err_max"]), np.abs(r).max(), rtol=1e-5)


def test_combine_info_by_name():
    info = combine_info({"q_min": jnp.asarray([3.0, -1.0]), "q_max": jnp.asarray([3.0, 5.0]),
                         "loss": jnp.asarray([1.0, 2.0])})
    assert float(info["q_min"]) == -1.0 and float(info["q_max"]) == 5.0 and float(info["loss"]) == 1.5
