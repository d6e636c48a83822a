"""Our DINOv2 against an independent implementation: a random `transformers` Dinov2Model (PyTorch, CPU).

The same random weights are written as Hugging Face safetensors (`save_pretrained`) and as the
official `.pth` layout (`torch.save` of the state dict renamed to the official key names), loaded
by `load_encoder`, and the normed patch tokens compared: max |diff| <= 1e-4 in float32 at the
highest matmul precision. The "official" reference is the transformers model with its positional
interpolation swapped for the official code's (`scale_factor=(16.1/37,)*2`), computed by torch.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from halo_jax.nn import dinov2, dinov2_weights
from halo_jax.nn.dinov2 import Dinov2Config, torch_bicubic_resize
from halo_jax.nn.dinov2_reference import random_transformers_dinov2
from halo_jax.nn.dinov2_weights import load_encoder

torch.manual_seed(0)
VITS = Dinov2Config()  # ViT-S/14: the shape that matters


def _hf_model(config: Dinov2Config):
    return random_transformers_dinov2(config, seed=1)


def _official_pos(pos_embed: torch.Tensor, grid: int) -> torch.Tensor:
    """dinov2/models/vision_transformer.py interpolate_pos_encoding (interpolate_offset 0.1)."""
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    s = float(grid + 0.1) / m
    patch = F.interpolate(pos_embed[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2),
                          scale_factor=(s, s), mode="bicubic", antialias=False)
    assert patch.shape[-2:] == (grid, grid)
    return torch.cat([pos_embed[:, :1], patch.permute(0, 2, 3, 1).reshape(1, grid * grid, -1)], dim=1)


def _torch_tokens(model, images: np.ndarray, official: bool) -> np.ndarray:
    x = images.astype(np.float32) / 255.0
    x = (x - np.array(dinov2.IMAGENET_MEAN, np.float32)) / np.array(dinov2.IMAGENET_STD, np.float32)
    pixel = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()
    emb = model.embeddings
    original = emb.interpolate_pos_encoding
    if official:
        emb.interpolate_pos_encoding = lambda e, h, w: _official_pos(emb.position_embeddings, h // 14)
    try:
        with torch.no_grad():
            out = model(pixel_values=pixel).last_hidden_state
    finally:
        emb.interpolate_pos_encoding = original
    return out[:, 1:].numpy()


def _official_state_dict(model) -> dict[str, torch.Tensor]:
    """transformers' state dict renamed to the official names (q, k, v merged into qkv)."""
    arrays = {k: v.numpy() for k, v in model.state_dict().items()}
    merged = {}
    rename = {v: k for k, v in {
        "cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token",
        "pos_embed": "embeddings.position_embeddings",
        "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
        "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}.items()}
    for k, v in arrays.items():
        if k in rename:
            merged[rename[k]] = torch.from_numpy(v.copy())
            continue
        parts = k.split(".")
        i = parts[2] if k.startswith("encoder.layer.") else None
        if i is None:
            raise AssertionError(k)
        rest = ".".join(parts[3:])
        b = f"blocks.{i}."
        for ours, theirs in (("norm1", "norm1"), ("norm2", "norm2"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")):
            if rest.startswith(ours + "."):
                merged[b + theirs + rest[len(ours):]] = torch.from_numpy(v.copy())
        if rest.startswith("layer_scale"):
            merged[b + f"ls{rest[len('layer_scale')]}.gamma"] = torch.from_numpy(v.copy())
        if rest.startswith("attention.o_proj.") or rest.startswith("attention.output.dense."):
            merged[b + "attn.proj." + parts[-1]] = torch.from_numpy(v.copy())
    layers = {k.split(".")[2] for k in arrays if k.startswith("encoder.layer.")}
    for i in layers:
        for leaf in ("weight", "bias"):
            qkv = []
            for a, b_ in (("q_proj", "query"), ("k_proj", "key"), ("v_proj", "value")):
                key = next(k for k in (f"encoder.layer.{i}.attention.{a}.{leaf}",
                                       f"encoder.layer.{i}.attention.attention.{b_}.{leaf}") if k in arrays)
                qkv.append(arrays[key])
            merged[f"blocks.{i}.attn.qkv.{leaf}"] = torch.from_numpy(np.concatenate(qkv, 0))
    return merged


@pytest.fixture(scope="module")
def model_and_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("parity")
    model = _hf_model(VITS)
    model.save_pretrained(root / "hf")
    torch.save(_official_state_dict(model), root / "dinov2_vits14_pretrain.pth")
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 224, 224, 3), dtype=np.uint8)
    return model, root, images


def test_bicubic_matches_torch():
    rng = np.random.default_rng(0)
    cases = [((37, 37), dict(scale_factor=(16.1 / 37, 16.1 / 37))), ((37, 37), dict(size=(16, 16))),
             ((5, 7), dict(size=(9, 4))), ((6, 6), dict(scale_factor=(2.5, 1.7))), ((3, 3), dict(size=(1, 8)))]
    for (h, w), kw in cases:
        x = rng.standard_normal((h, w, 4)).astype(np.float32)
        ref = F.interpolate(torch.from_numpy(x).permute(2, 0, 1)[None], mode="bicubic",
                            align_corners=False, **kw)[0].permute(1, 2, 0).numpy()
        ours = torch_bicubic_resize(x, **kw)
        assert ours.shape == ref.shape
        # Same taps and weights; the last float32 bits differ (torch's compiled arithmetic).
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("source", ["safetensors", "pth"])
def test_dinov2_parity(model_and_files, source):
    model, root, images = model_and_files
    path = root / "hf" / "model.safetensors" if source == "safetensors" else root / "dinov2_vits14_pretrain.pth"
    with jax.default_matmul_precision("highest"):
        encode = load_encoder(path, arch="vits14")
        ours = np.asarray(encode(images))
    assert encode.pos_interp == ("transformers" if source == "safetensors" else "official")
    theirs = _torch_tokens(model, images, official=(source == "pth"))
    assert ours.shape == theirs.shape == (2, 256, 384)
    diff = np.abs(ours - theirs).max()
    print(f"{source}: max |ours - transformers| = {diff:.2e}")
    assert diff <= 1e-4
    # The two interpolation rules really differ: the other rule's reference is further away.
    other = _torch_tokens(model, images, official=(source != "pth"))
    assert np.abs(ours - other).max() > 1e-3


def test_pth_read_without_torch_matches_torch_load(model_and_files):
    _, root, _ = model_and_files
    path = root / "dinov2_vits14_pretrain.pth"
    ours = dinov2_weights.read_pth(str(path))
    theirs = torch.load(path, map_location="cpu", weights_only=True)
    assert set(ours) == set(theirs)
    for k, v in theirs.items():
        np.testing.assert_array_equal(ours[k], v.numpy())


def test_pth_reader_accepts_what_torch_save_writes(tmp_path):
    """The storage checks must pass real `torch.save` output: views sharing one storage, a
    transposed view, half and bfloat16, 0-d and empty tensors, a Parameter, a tied entry."""
    w = torch.randn(12, 5)
    q, k, v = w.split(4)
    sd = {"q": q, "k": k, "v": v, "t": torch.randn(3, 7).t(), "h": torch.randn(6).half(),
          "bf": torch.randn(4).bfloat16(), "s": torch.tensor(3.5), "e": torch.zeros(0, 3),
          "p": torch.nn.Parameter(torch.randn(2, 2))}
    sd["tied"] = sd["q"]
    torch.save(sd, tmp_path / "views.pth")
    ours = dinov2_weights.read_pth(str(tmp_path / "views.pth"))
    assert set(ours) == set(sd)
    for key, t in sd.items():
        ref = t.detach().float() if t.dtype == torch.bfloat16 else t.detach()
        assert ours[key].shape == tuple(t.shape), key
        np.testing.assert_array_equal(ours[key], ref.numpy())
