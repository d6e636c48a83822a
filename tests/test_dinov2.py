"""DINOv2 in Flax: PyTorch-semantics bicubic resize (hand values), weight layouts, a NumPy forward
reference, the real ViT-S/14 shape. (Weight files: test_dinov2_weights.py; torch parity: tests/parity.)"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dinov2_support import TINY, numpy_forward, params_to_official, write_pth, write_tiny_files
from halo_jax.nn import dinov2
from halo_jax.nn.dinov2 import ARCHS, apply_dinov2, init_params, resize_pos_embed, torch_bicubic_resize
from halo_jax.nn.dinov2_weights import load_encoder


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory):
    return write_tiny_files(tmp_path_factory.mktemp("dinov2"))


# ----------------------------------------------------------------------------------------------
# bicubic resize: hand values
# ----------------------------------------------------------------------------------------------

def test_cubic_coefficients_hand_values():
    c = dinov2._cubic_coefficients(np.array([0.0, 0.5, 0.25], np.float32))
    np.testing.assert_allclose(c[0], [0, 1, 0, 0], atol=1e-7)
    # Keys A = -0.75 at t = 1/2: w(1.5) = -0.09375, w(0.5) = 0.59375.
    np.testing.assert_allclose(c[1], [-0.09375, 0.59375, 0.59375, -0.09375], atol=1e-7)
    # t = 1/4, with w(x) = (1.25x - 2.25)x^2 + 1 (|x| <= 1), ((-0.75x + 3.75)x - 6)x + 3 (1 < |x| < 2):
    # w(1.25) = -0.10546875, w(0.25) = 0.87890625, w(0.75) = 0.26171875, w(1.75) = -0.03515625.
    np.testing.assert_allclose(c[2], [-0.10546875, 0.87890625, 0.26171875, -0.03515625], atol=1e-7)
    t = np.random.default_rng(0).uniform(0, 1, 50).astype(np.float32)
    np.testing.assert_allclose(dinov2._cubic_coefficients(t).sum(-1), 1.0, atol=1e-6)


def _ramp(n=37):
    y = np.arange(n, dtype=np.float32)
    return np.broadcast_to(y[:, None, None], (n, n, 1)).copy()


def test_official_rule_samples_with_the_scale_factor_not_the_output_size():
    ramp = _ramp()
    s = 16.1 / 37
    off = torch_bicubic_resize(ramp, scale_factor=(s, s))[:, 0, 0]
    hf = torch_bicubic_resize(ramp, size=(16, 16))[:, 0, 0]
    assert off.shape == hf.shape == (16,)  # floor(37 * 16.1 / 37) = 16
    # Plain-Python reference: the symmetric Keys kernel W(x) summed over the 4 taps around the
    # source coordinate src = (i + 0.5) * scale - 0.5, tap indices clamped into [0, 36].
    def keys(x, a=-0.75):
        x = abs(x)
        return ((a + 2) * x - (a + 3)) * x * x + 1 if x <= 1 else ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    def expected(scale):
        out = []
        for i in range(16):
            src = (i + 0.5) * scale - 0.5
            k = math.floor(src)
            out.append(sum(keys(src - n) * min(max(n, 0), 36) for n in range(k - 1, k + 3)))
        return np.array(out)

    np.testing.assert_allclose(off, expected(37 / 16.1), rtol=2e-6, atol=1e-5)  # official: 1 / scale_factor
    np.testing.assert_allclose(hf, expected(37 / 16), rtol=2e-6, atol=1e-5)  # transformers: in / out
    assert abs(off[8] - hf[8]) > 0.05  # the two rules sample different places
    # Border, by hand: dst 0 samples at 0.5 * 37/16.1 - 0.5; taps -1, 0, 1, 2 clamp to 0, 0, 1, 2.
    t = 0.5 * 37 / 16.1 - 0.5
    a = -0.75
    w2 = ((a + 2) * (1 - t) - (a + 3)) * (1 - t) ** 2 + 1
    w3 = ((a * (2 - t) - 5 * a) * (2 - t) + 8 * a) * (2 - t) - 4 * a
    assert off[0] == pytest.approx(w2 * 1 + w3 * 2, abs=1e-5)
    # Last output, index clamping at the far side: taps clamp to 36.
    t_last = 15.5 * 37 / 16.1 - 0.5  # 35.12...: taps 34, 35, 36, 37 -> 36
    lam = t_last - 35
    c = dinov2._cubic_coefficients(np.array([lam], np.float32))[0].astype(np.float64)
    assert off[-1] == pytest.approx(c @ np.array([34, 35, 36, 36.0]), abs=1e-4)


def test_bicubic_constant_and_transpose():
    x = np.full((7, 5, 2), 3.25, np.float32)
    np.testing.assert_allclose(torch_bicubic_resize(x, size=(4, 11)), 3.25, rtol=1e-6)  # float32 weights
    z = np.random.default_rng(0).standard_normal((6, 9, 3)).astype(np.float32)
    a = torch_bicubic_resize(z, size=(4, 5))
    b = torch_bicubic_resize(z.transpose(1, 0, 2), size=(5, 4)).transpose(1, 0, 2)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_resize_pos_embed_keeps_cls_and_skips_equal_grids():
    pos = np.random.default_rng(0).standard_normal((1, 1 + 37 * 37, 4)).astype(np.float32)
    for rule in ("official", "transformers"):
        out = resize_pos_embed(pos, 16, rule)
        assert out.shape == (1, 257, 4)
        np.testing.assert_array_equal(out[:, 0], pos[:, 0])
    assert np.abs(resize_pos_embed(pos, 16, "official") - resize_pos_embed(pos, 16, "transformers")).max() > 1e-2
    same = np.random.default_rng(1).standard_normal((1, 257, 4)).astype(np.float32)
    np.testing.assert_array_equal(resize_pos_embed(same, 16, "official"), same)


# ----------------------------------------------------------------------------------------------
# layouts and the forward pass
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("source", ["pth", "safetensors"])
def test_forward_matches_numpy_reference(tiny_files, source):
    root, sd, images = tiny_files
    path = root / ("tiny.pth" if source == "pth" else "model.safetensors")
    encode = load_encoder(path, arch=TINY)
    rule = "official" if source == "pth" else "transformers"
    assert (encode.pos_interp, encode.weights_format) == (rule, source)
    assert encode.weights_layout == ("official" if source == "pth" else "transformers")
    out = encode(images)
    assert out.dtype == np.float32 and out.shape == (2, 256, 32)
    ref = numpy_forward(sd, images, TINY, rule)
    np.testing.assert_allclose(np.asarray(out), ref, atol=2e-4)


def test_vits14_real_shape_round_trip(tmp_path):
    """The real ViT-S/14: our random params -> official .pth -> loader -> same tokens (B, 256, 384)."""
    import jax

    config = ARCHS["vits14"]
    params = init_params(config, seed=0)
    # LayerScale 1 (not the 1e-5 init) so that every block changes the tokens.
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: np.ones_like(x) if str(getattr(path[-1], "key", "")) == "gamma" else x, params)
    sd = params_to_official(params, config)
    assert sd["pos_embed"].shape == (1, 257, 384) and sd["blocks.11.attn.qkv.weight"].shape == (1152, 384)
    write_pth(tmp_path / "dinov2_vits14_pretrain.pth", sd)
    encode = load_encoder(tmp_path / "dinov2_vits14_pretrain.pth")  # arch="vits14"
    images = np.random.default_rng(0).integers(0, 256, (1, 224, 224, 3), dtype=np.uint8)
    out = np.asarray(encode(images))
    assert out.shape == (1, 256, 384) and out.dtype == np.float32 and encode.name == "dinov2_vits14"
    np.testing.assert_allclose(out, np.asarray(apply_dinov2(params, images, config=config)), atol=1e-5)
    # Normed tokens: per-token mean 0 / std 1 before the affine (init: scale 1, bias 0).
    np.testing.assert_allclose(out.mean(-1), 0, atol=1e-4)
    with pytest.raises(ValueError, match="uint8"):
        encode(images.astype(np.float32))
