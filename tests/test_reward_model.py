"""RewardModel: shapes, the appendix's mask CNN, the aggregation against a NumPy loop, masks in-graph."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import CameraConfig, trajectory_masks
from halo_jax.nn.reward_model import EncoderLayer, MaskCNN, RewardModel, RewardModelConfig, aggregate, model_camera

TINY = RewardModelConfig(d_model=32, num_heads=2, num_layers=1, mlp_dim=64, head_hidden=(16, 16))
# Eagerly, Flax's init and apply compile op by op: the tests jit them (one program each).


@pytest.fixture(scope="module")
def tiny_params():
    """TINY's parameters (key 0), initialised once: they depend on the shapes of the parameters
    only, not on the batch or the number of actions the init saw."""
    f = jnp.zeros((1, 256, 384))
    return jax.jit(RewardModel(TINY).init)(jax.random.key(0), f, jnp.zeros((1, 1, 2)))


def test_default_config_is_the_papers():
    c = RewardModelConfig()
    assert (c.num_patches, c.feature_dim, c.d_model, c.num_layers, c.num_heads) == (256, 384, 384, 2, 6)
    assert c.head_hidden == (256, 256) and c.head_dropout == 0.1 and c.mask_hw == (32, 32)
    assert c.horizon_s == 3.0 and c.cnn_channels == (4, 8, 4)
    with pytest.raises(ValueError):
        RewardModelConfig(mask_hw=(16, 16))  # pools to 64 weights, not 256
    with pytest.raises(ValueError):
        RewardModelConfig(d_model=32, num_heads=6)


def test_full_model_param_shapes_and_output():
    model = RewardModel()
    f = jnp.zeros((2, 256, 384), jnp.float16)
    a = jnp.tile(jnp.array([0.8, 0.1]), (2, 25, 1))
    shapes = jax.tree.map(lambda x: x.shape, jax.eval_shape(model.init, jax.random.key(0), f, a))["params"]
    # Appendix CNN: Conv(1->4), Conv(4->8), Conv(8->4), Conv(4->1), all 3x3.
    cnn = shapes["mask_cnn"]
    assert cnn["conv1"]["kernel"] == (3, 3, 1, 4) and cnn["conv2"]["kernel"] == (3, 3, 4, 8)
    assert cnn["conv3"]["kernel"] == (3, 3, 8, 4) and cnn["conv4"]["kernel"] == (3, 3, 4, 1)
    # Head 384 -> 256 -> 256 -> 1, two Transformer layers with a fused qkv, no input projection.
    assert shapes["head_0"]["kernel"] == (384, 256) and shapes["head_1"]["kernel"] == (256, 256)
    assert shapes["head_out"]["kernel"] == (256, 1)
    assert shapes["layer_0"]["qkv"]["kernel"] == (384, 1152) and "layer_1" in shapes and "layer_2" not in shapes
    assert "input_proj" not in shapes
    out = jax.eval_shape(lambda p: model.apply(p, f, a), jax.eval_shape(model.init, jax.random.key(0), f, a))
    assert out.shape == (2, 25) and out.dtype == jnp.float32


def _numpy_encoder_layer(p, x, heads):
    """Pre-norm Transformer layer in float64 NumPy, one head and one frame at a time."""
    def ln(z, q):
        m = z.mean(-1, keepdims=True)
        v = ((z - m) ** 2).mean(-1, keepdims=True)
        return (z - m) / np.sqrt(v + 1e-6) * q["scale"] + q["bias"]

    def dense(z, q):
        return z @ q["kernel"] + q["bias"]

    out = np.empty_like(x)
    for b in range(x.shape[0]):
        xb = x[b]
        d = xb.shape[-1]
        hd = d // heads
        qkv = dense(ln(xb, p["norm1"]), p["qkv"])
        att = np.zeros_like(xb)
        for h in range(heads):
            q = qkv[:, h * hd:(h + 1) * hd] / np.sqrt(hd)
            k = qkv[:, d + h * hd:d + (h + 1) * hd]
            v = qkv[:, 2 * d + h * hd:2 * d + (h + 1) * hd]
            s = q @ k.T
            w = np.exp(s - s.max(-1, keepdims=True))
            att[:, h * hd:(h + 1) * hd] = (w / w.sum(-1, keepdims=True)) @ v
        xb = xb + dense(att, p["proj"])
        hid = dense(ln(xb, p["norm2"]), p["fc1"])
        hid = 0.5 * hid * (1 + np.tanh(np.sqrt(2 / np.pi) * (hid + 0.044715 * hid ** 3)))
        out[b] = xb + dense(hid, p["fc2"])
    return out


def test_encoder_layer_matches_numpy_reference():
    layer = EncoderLayer(d_model=12, num_heads=3, mlp_dim=20, dropout=0.1)
    x = jax.random.normal(jax.random.key(2), (2, 7, 12))
    params = jax.jit(layer.init, static_argnames="train")(jax.random.key(3), x, train=False)
    # Non-trivial LayerNorm affine parameters, so a mix-up of scale and bias would show.
    params = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(4), a.shape), params)
    got = jax.jit(layer.apply, static_argnames="train")(params, x, train=False)
    p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    np.testing.assert_allclose(got, _numpy_encoder_layer(p64, np.asarray(x, np.float64), 3), rtol=1e-4, atol=1e-4)


def test_mask_cnn_shapes_and_range():
    cnn = MaskCNN()
    m = (jax.random.uniform(jax.random.key(1), (3, 32, 32)) > 0.5).astype(jnp.float32)
    p = jax.jit(cnn.init)(jax.random.key(0), m)
    w = jax.jit(cnn.apply)(p, m)
    assert w.shape == (3, 16, 16)
    assert bool(jnp.all((w > 0) & (w < 1)))


def _numpy_cnn(params, m):
    """Loop reference of the appendix CNN for one (32, 32) mask (cross-correlation, zero pad 1)."""
    def conv(x, k, b):
        h, w, ci = x.shape
        xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
        out = np.zeros((h, w, k.shape[3]))
        for i in range(h):
            for j in range(w):
                out[i, j] = np.tensordot(xp[i:i + 3, j:j + 3, :], k, axes=([0, 1, 2], [0, 1, 2])) + b
        return out

    p = jax.tree.map(np.asarray, params["params"])
    x = m[..., None].astype(np.float64)
    x = np.maximum(conv(x, p["conv1"]["kernel"], p["conv1"]["bias"]), 0)
    x = x.reshape(16, 2, 16, 2, -1).max(axis=(1, 3))
    x = np.maximum(conv(x, p["conv2"]["kernel"], p["conv2"]["bias"]), 0)
    x = conv(x, p["conv3"]["kernel"], p["conv3"]["bias"])
    x = conv(x, p["conv4"]["kernel"], p["conv4"]["bias"])
    return 1 / (1 + np.exp(-x[..., 0]))


def test_mask_cnn_matches_numpy_loop():
    cnn = MaskCNN()
    masks = jax.jit(trajectory_masks, static_argnums=1)
    m = np.asarray(masks(jnp.array([[0.9, 0.3]]), model_camera(RewardModelConfig())))
    p = jax.jit(cnn.init)(jax.random.key(2), jnp.asarray(m))
    got = np.asarray(jax.jit(cnn.apply)(p, jnp.asarray(m)))[0]
    np.testing.assert_allclose(got, _numpy_cnn(p, m[0]), atol=1e-5)


def test_aggregation_matches_numpy_loop():
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, (2, 3, 5)).astype(np.float32)
    w[1, 2] = 0.0  # an all-zero weight map: eps keeps it finite (f = 0)
    f = rng.normal(size=(2, 5, 4)).astype(np.float32)
    got = np.asarray(aggregate(jnp.asarray(w), jnp.asarray(f), 1e-6))
    ref = np.zeros((2, 3, 4))
    for b in range(2):
        for a in range(3):
            num = np.zeros(4)
            den = 0.0
            for p in range(5):
                num += w[b, a, p] * f[b, p]
                den += w[b, a, p]
            ref[b, a] = num / (den + 1e-6)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)
    # 'modulated_mean': the element-wise modulated patches averaged uniformly over the 5 patches.
    got = np.asarray(aggregate(jnp.asarray(w), jnp.asarray(f), 1e-6, "modulated_mean"))
    np.testing.assert_allclose(got, np.einsum("bap,bpd->bad", w, f) / 5.0, rtol=1e-5, atol=1e-6)
    # Doubling every weight doubles the modulated mean and leaves the weighted mean alone.
    two = np.asarray(aggregate(jnp.asarray(2 * w), jnp.asarray(f), 1e-6, "modulated_mean"))
    np.testing.assert_allclose(two, 2 * got, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(aggregate(jnp.asarray(2 * w[:1]), jnp.asarray(f[:1]), 1e-6)),
                               ref[:1], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="aggregation"):
        aggregate(jnp.asarray(w), jnp.asarray(f), 1e-6, "sum")
    with pytest.raises(ValueError, match="aggregation 'sum' is not one of"):
        RewardModelConfig(aggregation="sum")


def test_transformer_shared_across_actions_and_masks_in_graph(tiny_params):
    """Rewards of one action don't depend on the other actions in the set; they change with the
    action only through its trajectory mask (two actions with the same mask score the same)."""
    model = RewardModel(TINY)
    f = jax.random.normal(jax.random.key(3), (1, 256, 384))
    acts = jnp.array([[[0.8, 0.0], [0.8, 0.5], [1.2, -0.4]]])
    p = tiny_params
    apply = jax.jit(model.apply)
    r_all = apply(p, f, acts)
    r_one = apply(p, f, acts[:, 1:2])
    np.testing.assert_allclose(np.asarray(r_all[:, 1]), np.asarray(r_one[:, 0]), rtol=1e-5, atol=1e-6)
    # v = 0 and a reversed action both leave an empty mask in front of the camera: same reward.
    still = apply(p, f, jnp.array([[[0.0, 0.3], [0.0, -0.7], [0.5, 0.1]]]))
    assert float(still[0, 0]) == pytest.approx(float(still[0, 1]), abs=1e-6)
    assert abs(float(r_all[0, 0] - r_all[0, 1])) > 1e-6


def test_model_camera_is_the_encoders_view():
    cam = model_camera(RewardModelConfig())
    expect = CameraConfig.scand_jackal().center_cropped(224, resize=256)
    assert cam == expect and (cam.width, cam.height) == (224, 224)


def test_dropout_train_vs_eval(tiny_params):
    model = RewardModel(TINY)
    f = jax.random.normal(jax.random.key(3), (2, 256, 384))
    a = jnp.tile(jnp.array([0.8, 0.1]), (2, 4, 1))
    p = tiny_params
    apply = jax.jit(model.apply, static_argnames="train")
    e1 = apply(p, f, a)
    e2 = apply(p, f, a)
    t1 = apply(p, f, a, train=True, rngs={"dropout": jax.random.key(1, impl="rbg")})
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))
    assert not np.allclose(np.asarray(e1), np.asarray(t1))
    g = jax.jit(jax.grad(lambda p: model.apply(p, f, a, train=True, rngs={"dropout": jax.random.key(1)}).sum()))(p)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))


def test_mask_cnn_params_are_nn_conv_params():
    """Same names, shapes and initial values as the nn.Conv version (old checkpoints still load)."""
    import flax.linen as nn

    class ConvCNN(nn.Module):
        @nn.compact
        def __call__(self, masks):
            x = masks[..., None]
            x = nn.relu(nn.Conv(4, (3, 3), padding=1, name="conv1")(x))
            x = nn.max_pool(x, (2, 2), strides=(2, 2))
            x = nn.relu(nn.Conv(8, (3, 3), padding=1, name="conv2")(x))
            x = nn.Conv(4, (3, 3), padding=1, name="conv3")(x)
            return jax.nn.sigmoid(nn.Conv(1, (3, 3), padding=1, name="conv4")(x)[..., 0])

    m = (jax.random.uniform(jax.random.key(1), (5, 32, 32)) > 0.5).astype(jnp.float32)
    p_new = jax.jit(MaskCNN().init)(jax.random.key(0), m)
    p_old = jax.jit(ConvCNN().init)(jax.random.key(0), m)
    jax.tree.map(np.testing.assert_array_equal, p_new, p_old)
    np.testing.assert_allclose(jax.jit(MaskCNN().apply)(p_new, m), jax.jit(ConvCNN().apply)(p_old, m), rtol=1e-5,
                               atol=1e-6)
