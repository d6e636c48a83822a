"""GeomNet (halo_jax.nn.geomnet): its forward pass by hand, that it learns the geometry from the
pixels, its bundle and the hostile bundles it refuses."""

import dataclasses

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.export import export_encoder, load_encoder_bundle, read_encoder_bundle
from halo_jax.nn.geomnet import GeomNet, GeomNetConfig, GeomNetEncoder, features_of, fit_geomnet, geomnet_metrics

# 28 px images of 2 x 2 patches; a context layer whose 3 x 3 window covers the whole grid.
SMALL = GeomNetConfig(image_size=28, width=6, context_layers=1, steps=240, batch_size=32, lr=3e-3, chunk=60)


def _numpy_forward(p, images, c: GeomNetConfig):
    x = images.astype(np.float64) / 255.0
    x = (x - x.mean((1, 2, 3), keepdims=True)) / (x.std((1, 2, 3), keepdims=True) + 1e-3)
    b, g, k = len(x), c.grid, c.patch_px
    patches = np.zeros((b, g, g, k * k * 3))
    for r in range(g):
        for q in range(g):
            patches[:, r, q] = x[:, r * k:(r + 1) * k, q * k:(q + 1) * k].reshape(b, -1)
    h = np.maximum(patches @ p["embed"]["kernel"] + p["embed"]["bias"], 0)
    lin = np.linspace(-1, 1, g)
    pos = np.stack(np.meshgrid(lin, lin, indexing="ij"), -1)
    h = np.concatenate([h, np.broadcast_to(pos, (b, g, g, 2))], -1)
    for i in range(c.context_layers):
        w, bias = p[f"context_{i}"]["kernel"], p[f"context_{i}"]["bias"]  # (3, 3, in, out)
        pad = np.pad(h, ((0, 0), (1, 1), (1, 1), (0, 0)))
        out = np.zeros(h.shape[:3] + (w.shape[-1],))
        for r in range(g):
            for q in range(g):
                out[:, r, q] = np.einsum("bijc,ijco->bo", pad[:, r:r + 3, q:q + 3], w) + bias
        h = np.maximum(out, 0)
    raw = (h @ p["head"]["kernel"] + p["head"]["bias"]).reshape(b, g * g, 13)
    depth = 1 / (1 + np.exp(-raw[..., :4]))
    e = np.exp(raw[..., 4:] - raw[..., 4:].max(-1, keepdims=True))
    return np.concatenate([depth, e / e.sum(-1, keepdims=True)], -1)


def _scenes(n, seed):
    """Frames of 2 x 2 patches: blue-green patches are glass (class 6), grey ones floor (class 4),
    each at its own brightness; the top h of a patch's 14 rows are black, and its depth
    statistics are h / 14 (what the per-image standardisation leaves alone: where an edge is)."""
    rng = np.random.default_rng(seed)
    glass = rng.random((n, 2, 2)) < 0.5
    bright = rng.uniform(0.5, 1.0, (n, 2, 2))
    rows = rng.integers(0, 14, (n, 2, 2))
    rgb = np.where(glass[..., None], np.array([0.3, 0.6, 0.7]), np.array([0.5, 0.5, 0.5])) * bright[..., None]
    img = np.repeat(np.repeat(rgb, 14, 1), 14, 2)
    dark = np.repeat(np.repeat(rows, 14, 1), 14, 2) > (np.arange(28) % 14)[None, :, None]
    img[dark] = 0.02
    targets = np.zeros((n, 4, 13), np.float32)
    targets[..., :4] = (rows / 14.0).reshape(n, 4, 1)
    targets[..., 4 + 6] = glass.reshape(n, 4)
    targets[..., 4 + 4] = ~glass.reshape(n, 4)
    return (img * 255).astype(np.uint8), targets


@pytest.fixture(scope="module")
def trained():
    images, targets = _scenes(256, 0)
    params, hist = fit_geomnet(images, targets, SMALL, key=jax.random.key(1))
    return params, hist


def test_forward_by_hand():
    c = dataclasses.replace(SMALL, context_layers=2)
    images = np.random.default_rng(3).integers(0, 256, (3, 28, 28, 3), dtype=np.uint8)
    params = GeomNet(c).init(jax.random.key(0), jnp.asarray(images))["params"]
    got = np.asarray(features_of(GeomNet(c).apply({"params": params}, jnp.asarray(images))))
    want = _numpy_forward(jax.tree.map(lambda a: np.asarray(a, np.float64), params), images, c)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)
    assert got.shape == (3, *c.out_shape) == (3, 4, 13)
    np.testing.assert_allclose(got[..., 4:].sum(-1), 1.0, rtol=1e-5)


def test_it_learns_the_geometry_from_the_pixels(trained):
    params, hist = trained
    assert [h["updates"] for h in hist] == [60, 120, 180, 240]
    assert hist[-1]["loss"] < 0.3 * hist[0]["loss"]
    images, targets = _scenes(64, 1)  # frames it never saw
    pred = np.asarray(GeomNetEncoder(params, SMALL)(images))
    m = geomnet_metrics(pred, targets, max_depth_m=30.0)
    assert m["class_accuracy"] > 0.95 and m["glass_recall"] > 0.95 and m["glass_precision"] > 0.95
    assert m["glass_patches"] == int(targets[..., 10].sum())
    guess = np.abs(targets[..., 0] - targets[..., 0].mean()).mean() * 30  # the mean depth for every patch
    assert m["depth_mae_m"] < 0.3 * guess


def test_metrics_by_hand():
    t = np.zeros((1, 3, 13), np.float32)
    t[0, :, 4 + 6] = [1, 1, 0]
    t[0, 2, 4 + 4] = 1
    t[0, :, 0] = [0.1, 0.2, 0.3]
    p = t.copy()
    p[0, 1, 4 + 6], p[0, 1, 4 + 8] = 0.2, 0.8  # one glass patch read as sky
    p[0, :, 0] = [0.2, 0.2, 0.3]
    m = geomnet_metrics(p, t, max_depth_m=30.0)
    assert m["glass_patches"] == 2 and m["glass_recall"] == 0.5 and m["glass_precision"] == 1.0
    assert m["class_accuracy"] == pytest.approx(2 / 3)
    assert m["depth_mae_m"] == pytest.approx(0.1 / 3 * 30, rel=1e-5)


def test_bundle_round_trip_and_the_encoder_by_name(trained, tmp_path):
    from halo_jax.nn.encoders import load

    params, _ = trained
    path = export_encoder(tmp_path / "g.msgpack", params, SMALL, meta={"note": "test"})
    enc = load_encoder_bundle(path)
    images, _ = _scenes(5, 2)
    want = np.asarray(GeomNetEncoder(params, SMALL)(images))
    np.testing.assert_array_equal(np.asarray(enc(images)), want)
    assert enc.config == SMALL and enc.out_shape == (4, 13) and enc.image_size == 28
    assert read_encoder_bundle(path)["meta"] == {"note": "test"}
    by_name = load("geomnet", str(path))
    np.testing.assert_array_equal(np.asarray(by_name(images)), want)
    assert by_name.weights_sha256 == enc.weights_sha256 != GeomNetEncoder(
        jax.tree.map(lambda a: a * 0.5, params), SMALL).weights_sha256
    # Inside a jitted closed loop, as the benchmark's policies call it.
    np.testing.assert_allclose(jax.jit(lambda x: enc(x))(images), want, rtol=1e-6)
    with pytest.raises(InputError, match="needs its bundle"):
        load("geomnet")
    with pytest.raises(ValueError, match="uint8"):
        enc(images.astype(np.float32))


def _damaged(raw, tmp_path, name, edit):
    d = msgpack.unpackb(raw, raw=False)
    edit(d)
    p = tmp_path / name
    p.write_bytes(msgpack.packb(d, use_bin_type=True))
    return p


def test_hostile_bundles_are_one_line(trained, tmp_path):
    params, _ = trained
    good = export_encoder(tmp_path / "g.msgpack", params, SMALL).read_bytes()

    def nan(d):
        k = d["params"]["embed"]["kernel"]
        k["data"] = np.full(k["shape"], np.nan, np.float32).tobytes()

    cases = {
        "truncated": (None, r"not a msgpack encoder bundle"),
        "format": (lambda d: d.update(format="halo-jax/policy-bundle"), r"not a halo-jax/encoder-bundle"),
        "encoder": (lambda d: d.update(encoder="dinov2"), r"encoder: expected 'geomnet'"),
        "width": (lambda d: d["config"].update(width=7), r"params/\w+/\w+: shape .* the config implies"),
        "chunk": (lambda d: d["config"].update(chunk=7), r"config: GeomNetConfig.steps"),
        "missing": (lambda d: d["params"].pop("head"), r"params/head: missing"),
        "nan": (nan, r"embed/kernel: .*non-finite"),
        "shape": (lambda d: d["params"]["embed"]["kernel"].update(shape=[1]), r"embed/kernel: data"),
    }
    for name, (edit, pattern) in cases.items():
        p = tmp_path / f"{name}.msgpack"
        if edit is None:
            p.write_bytes(good[: len(good) // 2])
        else:
            p = _damaged(good, tmp_path, f"{name}.msgpack", edit)
        before = p.read_bytes()
        with pytest.raises(InputError, match=pattern) as err:
            load_encoder_bundle(p)
        assert str(p) in str(err.value) and "\n" not in str(err.value), name
        assert p.read_bytes() == before


def test_config_checks():
    for bad, field in ((dict(steps=250, chunk=60), "steps"), (dict(image_size=30), "image_size"),
                       (dict(width=0), "width"), (dict(lr=0.0), "lr"), (dict(context_layers=-1), "context_layers")):
        with pytest.raises(ValueError, match=f"GeomNetConfig.{field}"):
            dataclasses.replace(SMALL, **bad)
    with pytest.raises(ValueError, match="targets"):
        fit_geomnet(*(_scenes(4, 0)[0], np.zeros((4, 5, 13))), SMALL)
