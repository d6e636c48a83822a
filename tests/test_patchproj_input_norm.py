"""patchproj's per-image and per-patch input standardisation and its smooth filters: NumPy
references, invariance to exposure (per image) and to a patch's own brightness and contrast (per
patch), robustness to pixel noise (smooth filters), their names and hashes."""

import numpy as np
import pytest

from halo_jax.nn.encoders import PatchProjConfig, PatchProjEncoder, _patchproj_arrays, load, patchproj_config


def _reference(images, cfg):
    proj, pos = _patchproj_arrays(cfg)
    x = images.astype(np.float64) / 255.0
    if cfg.input_norm == "per_image":
        x = (x - x.mean((1, 2), keepdims=True)) / (x.std((1, 2, 3), keepdims=True) + 1e-3)
    if cfg.input_norm == "lower_half":
        low = x[:, x.shape[1] // 2:]
        x = (x - low.mean((1, 2), keepdims=True)) / (low.std((1, 2, 3), keepdims=True) + 1e-3)
    b, s, p = x.shape[0], cfg.image_size, cfg.patch_size
    x = x.reshape(b, s // p, p, s // p, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, -1, p * p * 3)
    if cfg.input_norm == "per_patch":
        x = (x - x.mean(-1, keepdims=True)) / (x.std(-1, keepdims=True) + 1e-2)
    t = x @ proj + pos
    t = t - t.mean(-1, keepdims=True)
    return t / np.sqrt((t ** 2).mean(-1, keepdims=True) + 1e-6)


def test_per_image_matches_numpy_and_ignores_exposure():
    cfg = PatchProjConfig(image_size=28, input_norm="per_image")
    enc = PatchProjEncoder(cfg)
    rng = np.random.default_rng(0)
    img = rng.integers(60, 250, size=(2, 28, 28, 3)).astype(np.uint8)
    np.testing.assert_allclose(enc(img), _reference(img, cfg), atol=2e-4)
    # A frame at 30 % exposure: per-image features barely move, ImageNet-normalised ones do.
    dark = np.round(img.astype(np.float64) * 0.3).astype(np.uint8)
    base = PatchProjEncoder(PatchProjConfig(image_size=28))
    d_per = np.abs(np.asarray(enc(dark)) - np.asarray(enc(img))).mean()
    d_base = np.abs(np.asarray(base(dark)) - np.asarray(base(img))).mean()
    assert d_per < 0.05 < d_base
    # A uniform frame stays finite.
    assert np.all(np.isfinite(np.asarray(enc(np.zeros((1, 28, 28, 3), np.uint8)))))


def test_per_patch_matches_numpy_and_ignores_each_patchs_brightness_and_contrast():
    cfg = PatchProjConfig(image_size=28, input_norm="per_patch")
    enc = PatchProjEncoder(cfg)
    assert enc.name == "patchproj_lcn"
    rng = np.random.default_rng(1)
    img = rng.integers(20, 120, size=(2, 28, 28, 3)).astype(np.uint8)
    np.testing.assert_allclose(enc(img), _reference(img, cfg), atol=2e-4)
    # Each of the four 14 x 14 patches on its own affine map (gain 2 or 0.5, offsets): exact in
    # uint8 for these values; tokens move only by the std floor's share.
    out = img.astype(np.int64).copy()
    for (i, j), (g, o) in zip(((0, 0), (0, 14), (14, 0), (14, 14)), ((2, 10), (1, 100), (2, 0), (1, -20))):
        out[:, i:i + 14, j:j + 14] = g * out[:, i:i + 14, j:j + 14] + o
    moved = out.astype(np.uint8)
    assert np.array_equal(moved.astype(np.int64), out)
    d_lcn = np.abs(np.asarray(enc(moved)) - np.asarray(enc(img))).max()
    per_image = PatchProjEncoder(PatchProjConfig(image_size=28, input_norm="per_image"))
    d_img = np.abs(np.asarray(per_image(moved)) - np.asarray(per_image(img))).max()
    assert d_lcn < 0.05 < d_img
    # A uniform patch (and frame) stays finite.
    assert np.all(np.isfinite(np.asarray(enc(np.full((1, 28, 28, 3), 7, np.uint8)))))


def test_input_norm_is_part_of_the_identity():
    a = PatchProjEncoder(PatchProjConfig(image_size=28))
    b = PatchProjEncoder(PatchProjConfig(image_size=28, input_norm="per_image"))
    c = PatchProjEncoder(PatchProjConfig(image_size=28, input_norm="per_patch"))
    assert len({a.weights_sha256, b.weights_sha256, c.weights_sha256}) == 3
    # the default keeps the old hash: the SHA-256 of the projection alone
    import hashlib

    assert a.weights_sha256 == hashlib.sha256(_patchproj_arrays(a.config)[0].tobytes()).hexdigest()
    with pytest.raises(ValueError, match="input_norm"):
        PatchProjConfig(input_norm="gamma")


def _smooth_reference(cfg):
    """The smooth projection by explicit sums: filter d of channel c at pixel (a, b) is
    sum_ij w(a, i) w(b, j) f[i, j], w(a, i) proportional to exp(-(a - i)^2 / 2 sigma^2) and summing
    to 1 over i, then every filter rescaled to the white filter's norm."""
    p, s = cfg.patch_size, cfg.filter_sigma
    rng = np.random.default_rng(cfg.seed)
    white = rng.standard_normal((p * p * 3, cfg.dim)) / np.sqrt(p * p * 3)
    f = white.reshape(p, p, 3, cfg.dim)
    w = np.array([[np.exp(-(a - i) ** 2 / (2 * s * s)) for i in range(p)] for a in range(p)])
    w = w / w.sum(1, keepdims=True)
    g = np.zeros_like(f)
    for a in range(p):
        for b in range(p):
            for i in range(p):
                g[a, b] += w[a, i] * np.tensordot(w[b], f[i], axes=(0, 0))
    g = g.reshape(white.shape)
    return g * np.linalg.norm(white, axis=0) / np.linalg.norm(g, axis=0)


def test_smooth_filters_match_explicit_sums_and_resist_pixel_noise():
    cfg = patchproj_config("patchproj_smooth", 28)
    assert cfg.input_norm == "per_image" and cfg.filter_sigma == 1.5
    enc = PatchProjEncoder(cfg)
    assert enc.name == "patchproj_smooth" and load("patchproj_smooth").name == "patchproj_smooth"
    proj, _ = _patchproj_arrays(cfg)
    np.testing.assert_allclose(proj, _smooth_reference(cfg), rtol=1e-5, atol=1e-7)
    rng = np.random.default_rng(2)
    # A smooth scene (ramps and two blocks), and the same scene darker and with sensor noise.
    yy, xx = np.mgrid[0:28, 0:28] / 27.0
    scene = np.stack([60 + 120 * yy, 80 + 100 * xx, 100 + 50 * yy * xx], -1)
    scene[4:12, 6:20] = (200, 40, 40)
    scene[16:26, 2:9] = (30, 160, 60)
    img = np.clip(np.round(scene), 0, 255).astype(np.uint8)[None]
    noisy = np.clip(np.round(0.3 * scene + rng.normal(0, 12.75, scene.shape)), 0, 255).astype(np.uint8)[None]
    np.testing.assert_allclose(enc(img), _reference(img, cfg), atol=2e-4)  # the same encoder, smooth filters
    white = PatchProjEncoder(patchproj_config("patchproj_std", 28))

    def cos(e):
        a, b = np.asarray(e(img))[0], np.asarray(e(noisy))[0]
        return float(np.mean((a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)))

    assert cos(white) < 0.9 < cos(enc)


def test_lower_half_matches_numpy_and_ignores_exposure_and_the_sky():
    cfg = patchproj_config("patchproj_ground", 28)
    enc = PatchProjEncoder(cfg)
    assert enc.name == "patchproj_ground"
    rng = np.random.default_rng(3)
    img = rng.integers(60, 250, size=(2, 28, 28, 3)).astype(np.uint8)
    np.testing.assert_allclose(enc(img), _reference(img, cfg), atol=2e-4)
    # Another sky (the upper half): the lower patches' tokens do not move; per image they do.
    night = img.copy()
    night[:, :14] = rng.integers(0, 30, size=(2, 14, 28, 3))
    lower = slice(2, 4)  # the 2 x 2 patch grid, row-major: patches 2 and 3 are the lower row
    per_image = PatchProjEncoder(patchproj_config("patchproj_std", 28))
    assert np.abs(np.asarray(enc(night))[:, lower] - np.asarray(enc(img))[:, lower]).max() < 1e-5
    assert np.abs(np.asarray(per_image(night))[:, lower] - np.asarray(per_image(img))[:, lower]).max() > 0.05
    # A frame at 30 % exposure barely moves any token.
    dark = np.round(img.astype(np.float64) * 0.3).astype(np.uint8)
    assert np.abs(np.asarray(enc(dark)) - np.asarray(enc(img))).mean() < 0.05
    assert np.all(np.isfinite(np.asarray(enc(np.zeros((1, 28, 28, 3), np.uint8)))))


def test_every_built_in_name_builds_its_own_encoder():
    from halo_jax.nn.encoders import PATCHPROJ_ENCODERS

    encs = {n: PatchProjEncoder(patchproj_config(n, 28)) for n in PATCHPROJ_ENCODERS}
    assert {n: e.name for n, e in encs.items()} == {n: n for n in PATCHPROJ_ENCODERS}
    assert len({e.weights_sha256 for e in encs.values()}) == len(encs)
    with pytest.raises(ValueError, match="no built-in encoder"):
        PatchProjConfig(input_norm="per_patch", filter_sigma=1.5)
