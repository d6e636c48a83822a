"""DINOv2 in Flax: PyTorch-semantics bicubic resize (hand values), weight layouts, a NumPy forward
reference, the real ViT-S/14 shape, and bad weight files. (Torch parity: tests/parity.)"""

from __future__ import annotations

import math
import struct
import zipfile

import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.nn import dinov2
from halo_jax.nn.dinov2 import (ARCHS, Dinov2Config, apply_dinov2, init_params, load_encoder,
                                official_to_transformers, params_to_official, resize_pos_embed,
                                torch_bicubic_resize)

TINY = Dinov2Config("tiny", embed_dim=32, depth=2, num_heads=2)  # 224 px -> 16 x 16 patches


# ----------------------------------------------------------------------------------------------
# helpers: a torch-free writer of the torch zip checkpoint format, a random official state dict,
# and a plain NumPy forward pass of the official model
# ----------------------------------------------------------------------------------------------

def write_pth(path, sd: dict[str, np.ndarray], prefix: str = "archive") -> None:
    """What `torch.save(state_dict)` writes: a zip of a protocol-2 pickle and raw storages."""

    def uni(s: str) -> bytes:
        b = s.encode()
        return b"X" + struct.pack("<I", len(b)) + b

    def glob(mod: str, name: str) -> bytes:
        return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"

    def tup(items) -> bytes:
        return b"(" + b"".join(items) + b"t"

    def i32(i: int) -> bytes:
        return b"J" + struct.pack("<i", int(i))

    pkl = bytearray(b"\x80\x02" + glob("collections", "OrderedDict") + b")R(")
    storages = {}
    for n, (k, v) in enumerate(sd.items()):
        v = np.ascontiguousarray(v, np.float32)
        storages[str(n)] = v.tobytes()
        pid = tup([uni("storage"), glob("torch", "FloatStorage"), uni(str(n)), uni("cpu"), i32(v.size)]) + b"Q"
        pkl += uni(k) + glob("torch._utils", "_rebuild_tensor_v2") + b"(" + pid + i32(0)
        pkl += tup([i32(s) for s in v.shape]) + tup([i32(s // 4) for s in v.strides])
        pkl += b"\x89" + glob("collections", "OrderedDict") + b")R" + b"tR"
    pkl += b"u."
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{prefix}/data.pkl", bytes(pkl))
        z.writestr(f"{prefix}/byteorder", "little")
        for key, raw in storages.items():
            z.writestr(f"{prefix}/data/{key}", raw)
        z.writestr(f"{prefix}/version", "3\n")


def random_official(config: Dinov2Config, grid: int = 5, seed: int = 0) -> dict[str, np.ndarray]:
    """Random official-named weights with a (grid x grid) pre-training positional grid."""
    rng = np.random.default_rng(seed)
    d, m, p = config.embed_dim, config.mlp_dim, config.patch_size

    def r(*shape, s=0.1):
        return (s * rng.standard_normal(shape)).astype(np.float32)

    sd = {"cls_token": r(1, 1, d, s=0.5), "mask_token": r(1, d), "pos_embed": r(1, 1 + grid * grid, d, s=0.5),
          "patch_embed.proj.weight": r(d, 3, p, p, s=0.05), "patch_embed.proj.bias": r(d),
          "norm.weight": 1 + r(d), "norm.bias": r(d)}
    for i in range(config.depth):
        b = f"blocks.{i}."
        sd |= {b + "norm1.weight": 1 + r(d), b + "norm1.bias": r(d),
               b + "attn.qkv.weight": r(3 * d, d, s=0.2), b + "attn.qkv.bias": r(3 * d),
               b + "attn.proj.weight": r(d, d, s=0.2), b + "attn.proj.bias": r(d),
               b + "ls1.gamma": 0.5 + r(d), b + "norm2.weight": 1 + r(d), b + "norm2.bias": r(d),
               b + "mlp.fc1.weight": r(m, d, s=0.2), b + "mlp.fc1.bias": r(m),
               b + "mlp.fc2.weight": r(d, m, s=0.1), b + "mlp.fc2.bias": r(d), b + "ls2.gamma": 0.5 + r(d)}
    return sd


def numpy_forward(sd, images, config: Dinov2Config, rule: str) -> np.ndarray:
    """Official DINOv2 forward in float64 NumPy (conv as an explicit sum, erf GELU via math.erf)."""
    f = {k: np.asarray(v, np.float64) for k, v in sd.items()}
    d, p, g, nh = config.embed_dim, config.patch_size, config.grid, config.num_heads
    x = images.astype(np.float64) / 255.0
    x = (x - np.array(dinov2.IMAGENET_MEAN)) / np.array(dinov2.IMAGENET_STD)
    b = x.shape[0]
    patches = x.reshape(b, g, p, g, p, 3)
    tok = np.einsum("bgihjc,dcij->bghd", patches, f["patch_embed.proj.weight"]).reshape(b, g * g, d)
    tok = tok + f["patch_embed.proj.bias"]
    pos = resize_pos_embed(sd["pos_embed"], g, rule).astype(np.float64)
    x = np.concatenate([np.broadcast_to(f["cls_token"], (b, 1, d)), tok], axis=1) + pos

    def ln(x, w, bb):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-6) * w + bb

    erf = np.vectorize(math.erf)
    for i in range(config.depth):
        k = f"blocks.{i}."
        h = ln(x, f[k + "norm1.weight"], f[k + "norm1.bias"])
        qkv = (h @ f[k + "attn.qkv.weight"].T + f[k + "attn.qkv.bias"]).reshape(b, -1, 3, nh, d // nh)
        q, kk, v = (qkv[:, :, j].transpose(0, 2, 1, 3) for j in range(3))
        a = q @ kk.transpose(0, 1, 3, 2) / math.sqrt(d // nh)
        a = np.exp(a - a.max(-1, keepdims=True))
        a /= a.sum(-1, keepdims=True)
        o = (a @ v).transpose(0, 2, 1, 3).reshape(b, -1, d)
        x = x + f[k + "ls1.gamma"] * (o @ f[k + "attn.proj.weight"].T + f[k + "attn.proj.bias"])
        h = ln(x, f[k + "norm2.weight"], f[k + "norm2.bias"])
        h = h @ f[k + "mlp.fc1.weight"].T + f[k + "mlp.fc1.bias"]
        h = 0.5 * h * (1 + erf(h / math.sqrt(2)))
        x = x + f[k + "ls2.gamma"] * (h @ f[k + "mlp.fc2.weight"].T + f[k + "mlp.fc2.bias"])
    return ln(x, f["norm.weight"], f["norm.bias"])[:, 1:]


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory):
    from safetensors.numpy import save_file

    root = tmp_path_factory.mktemp("dinov2")
    sd = random_official(TINY)
    write_pth(root / "tiny.pth", sd)
    save_file(official_to_transformers(sd), str(root / "model.safetensors"))
    images = np.random.default_rng(1).integers(0, 256, (2, 224, 224, 3), dtype=np.uint8)
    return root, sd, images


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


def test_layouts_agree_and_the_switch_overrides(tiny_files, tmp_path):
    from safetensors.numpy import save_file

    root, sd, images = tiny_files
    a = np.asarray(load_encoder(root / "tiny.pth", arch=TINY, pos_interp="transformers")(images))
    b = np.asarray(load_encoder(root / "model.safetensors", arch=TINY)(images))
    np.testing.assert_allclose(a, b, atol=1e-5)
    c = np.asarray(load_encoder(root / "tiny.pth", arch=TINY)(images))  # auto -> official
    assert np.abs(a - c).max() > 1e-3
    # transformers-5 native names (q_proj/k_proj/v_proj/o_proj) and a model-with-head prefix.
    native = {}
    for k, v in official_to_transformers(sd).items():
        k = (k.replace("attention.attention.query", "attention.q_proj")
              .replace("attention.attention.key", "attention.k_proj")
              .replace("attention.attention.value", "attention.v_proj")
              .replace("attention.output.dense", "attention.o_proj"))
        native["dinov2." + k] = v
    native["classifier.weight"] = np.zeros((3, 64), np.float32)
    save_file(native, str(tmp_path / "model.safetensors"))
    d = np.asarray(load_encoder(tmp_path, arch=TINY)(images))  # a directory holding model.safetensors
    np.testing.assert_allclose(d, b, atol=1e-6)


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


# ----------------------------------------------------------------------------------------------
# bad weight files
# ----------------------------------------------------------------------------------------------

def test_missing_empty_and_foreign_files(tmp_path):
    with pytest.raises(InputError, match="no such weights file"):
        load_encoder(tmp_path / "nope.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(InputError, match="empty.pth: empty weights file"):
        load_encoder(tmp_path / "empty.pth")
    (tmp_path / "notes.txt").write_text("hello, I am not a checkpoint\n")
    with pytest.raises(InputError, match="notes.txt: neither"):
        load_encoder(tmp_path / "notes.txt")
    with pytest.raises(InputError, match="without model.safetensors"):
        load_encoder(tmp_path)
    with pytest.raises(InputError, match="pos_interp"):
        load_encoder(tmp_path / "nope.pth", pos_interp="bilinear")
    with pytest.raises(InputError, match="arch"):
        load_encoder(tmp_path / "nope.pth", arch="vitg14")


def test_truncated_and_malicious_pth(tiny_files, tmp_path):
    root, _, _ = tiny_files
    raw = (root / "tiny.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="cut.pth: cannot read torch checkpoint"):
        load_encoder(tmp_path / "cut.pth", arch=TINY)
    # A pickle that calls os.system must be refused, not run.
    evil = b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00true\x85R."
    with zipfile.ZipFile(tmp_path / "evil.pth", "w") as z:
        z.writestr("archive/data.pkl", evil)
    with pytest.raises(InputError, match="evil.pth: .*unsupported object os.system"):
        load_encoder(tmp_path / "evil.pth", arch=TINY)


def test_wrong_shapes_name_the_file_and_key(tiny_files, tmp_path):
    root, sd, _ = tiny_files
    with pytest.raises(InputError, match=r"tiny.pth: pos_embed has shape \(1, 26, 32\), "
                                         r"expected \(1, 1 \+ M\*M, 384\) for vits14"):
        load_encoder(root / "tiny.pth")  # tiny weights, ViT-S architecture
    bad = dict(sd)
    bad["blocks.1.mlp.fc1.weight"] = bad["blocks.1.mlp.fc1.weight"][:100]
    write_pth(tmp_path / "bad.pth", bad)
    with pytest.raises(InputError, match=r"bad.pth: blocks.1.mlp.fc1.weight has shape \(100, 32\)"):
        load_encoder(tmp_path / "bad.pth", arch=TINY)
    missing = {k: v for k, v in sd.items() if k != "blocks.0.ls1.gamma"}
    write_pth(tmp_path / "missing.pth", missing)
    with pytest.raises(InputError, match="missing.pth: missing blocks.0.ls1.gamma"):
        load_encoder(tmp_path / "missing.pth", arch=TINY)
    deeper = random_official(Dinov2Config("d3", 32, 3, 2))
    write_pth(tmp_path / "deeper.pth", deeper)
    with pytest.raises(InputError, match="deeper.pth: 3 blocks, expected 2"):
        load_encoder(tmp_path / "deeper.pth", arch=TINY)
    write_pth(tmp_path / "other.pth", {"fc.weight": np.zeros((2, 2), np.float32)})
    with pytest.raises(InputError, match="other.pth: not a DINOv2 state dict"):
        load_encoder(tmp_path / "other.pth", arch=TINY)
