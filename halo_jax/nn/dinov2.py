"""DINOv2 ViT/14 in Flax: the model, its inference path and the positional-grid resize.

The frozen encoder of HALO (paper: "DINOv2 ViT-S/14 patch features"). The network is the
register-free DINOv2 ViT: 14 x 14 patch embedding, CLS token, learned positional embedding,
pre-norm blocks `x + ls1(attn(norm1(x)))`, `x + ls2(mlp(norm2(x)))` with LayerScale, exact (erf)
GELU, LayerNorm eps 1e-6, a final LayerNorm. `apply_dinov2` returns the normed patch tokens (the
CLS token is dropped): (B, 256, 384) for ViT-S/14 at 224 x 224. It runs `dinov2_forward`, the
network as pure functions on the Flax module's parameter tree with the XLA:CPU kernels of
`halo_jax.nn.dinov2_kernels`; the Flax modules (`Dinov2`, `apply_dinov2_reference`) define the
tree and are the reference those kernels are tested against.

Reading weight files and converting their layouts into this module's parameter tree is
`halo_jax.nn.dinov2_weights` (`load_encoder`).

The checkpoints carry a 37 x 37 positional grid (518 px pre-training); it is resized ONCE, at
load time, to the 16 x 16 grid of 224 px inputs with the rule of the weights' own code:

- "official" (DINOv2's `vision_transformer.py`, interpolate_offset 0.1):
  `F.interpolate(pos, scale_factor=((16 + 0.1) / 37,) * 2, mode="bicubic")` -- the source
  coordinates use the given scale factor (37 / 16.1), not the output size;
- "transformers" (5.x): `F.interpolate(pos, size=(16, 16), mode="bicubic")` -- scale 37 / 16.

Both are PyTorch's bicubic (Keys A = -0.75, align_corners False, border indices clamped),
re-implemented in NumPy float32 in `torch_bicubic_resize`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.nn.dinov2_kernels import block_forward, layer_norm

# ImageNet statistics, as in DINOv2's eval transform (dinov2/data/transforms.py).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

POS_INTERP_RULES = ("auto", "official", "transformers")
# DINOv2's interpolate_offset = 0.1 (dinov2/models/vision_transformer.py).
OFFICIAL_INTERPOLATE_OFFSET = 0.1


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
    """Shape of a DINOv2 ViT/14 (all fields from DINOv2's published models unless noted)."""

    name: str = "vits14"
    """architecture name used in encoder names (`dinov2_<name>`)."""
    embed_dim: int = 384
    """token width D (ViT-S: 384, ViT-B: 768, ViT-L: 1024)."""
    depth: int = 12
    """number of transformer blocks."""
    num_heads: int = 6
    """attention heads (head width 64 for S/B/L)."""
    mlp_ratio: float = 4.0
    """MLP hidden width / D."""
    patch_size: int = 14
    """pixels per patch side."""
    image_size: int = 224
    """input side in pixels (ours/paper: 224 -> 16 x 16 = 256 patches)."""
    layer_norm_eps: float = 1e-6
    """epsilon of every LayerNorm."""

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    @property
    def mlp_dim(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)


ARCHS: dict[str, Dinov2Config] = {
    "vits14": Dinov2Config("vits14", 384, 12, 6),
    "vitb14": Dinov2Config("vitb14", 768, 12, 12),
    "vitl14": Dinov2Config("vitl14", 1024, 24, 16),
}


def get_config(arch: str | Dinov2Config) -> Dinov2Config:
    if isinstance(arch, Dinov2Config):
        return arch
    if arch not in ARCHS:
        raise InputError(f"arch: unknown DINOv2 architecture {arch!r}; available: {', '.join(ARCHS)}")
    return ARCHS[arch]


# ----------------------------------------------------------------------------------------------
# Flax modules
# ----------------------------------------------------------------------------------------------

class Attention(nn.Module):
    """Multi-head self-attention with one fused qkv projection (official layout)."""

    dim: int
    num_heads: int

    @nn.compact
    def __call__(self, x):  # (B, N, D) -> (B, N, D)
        b, n, d = x.shape
        hd = d // self.num_heads
        qkv = nn.Dense(3 * d, name="qkv")(x).reshape(b, n, 3, self.num_heads, hd)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # (B, N, H, hd)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q * (hd ** -0.5), k)
        weights = jax.nn.softmax(logits, axis=-1)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, n, d)
        return nn.Dense(d, name="proj")(out)


class LayerScale(nn.Module):
    dim: int

    @nn.compact
    def __call__(self, x):
        return x * self.param("gamma", nn.initializers.constant(1e-5), (self.dim,))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (no drop-path: inference only)."""

    config: Dinov2Config

    @nn.compact
    def __call__(self, x):
        c = self.config
        ln = functools.partial(nn.LayerNorm, epsilon=c.layer_norm_eps, use_fast_variance=False)
        x = x + LayerScale(c.embed_dim, name="ls1")(Attention(c.embed_dim, c.num_heads, name="attn")(ln(name="norm1")(x)))
        h = ln(name="norm2")(x)
        h = nn.Dense(c.mlp_dim, name="fc1")(h)
        h = jax.nn.gelu(h, approximate=False)  # exact erf GELU, as torch.nn.GELU()
        h = nn.Dense(c.embed_dim, name="fc2")(h)
        return x + LayerScale(c.embed_dim, name="ls2")(h)


class Dinov2(nn.Module):
    """uint8 RGB (B, S, S, 3) -> normed patch tokens (B, (S/14)^2, D) float32, S = config.image_size."""

    config: Dinov2Config

    @nn.compact
    def __call__(self, images):
        c = self.config
        b, g = images.shape[0], c.grid
        # The 14x14 stride-14 convolution as one matmul over flattened (row, col, channel) patches.
        x = nn.Dense(c.embed_dim, name="patch_embed")(_patch_rows(images, c))
        cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, c.embed_dim))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, 1 + g * g, c.embed_dim))
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, c.embed_dim)), x], axis=1) + pos
        for i in range(c.depth):
            x = Block(c, name=f"blocks_{i}")(x)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, use_fast_variance=False, name="norm")(x)
        return x[:, 1:]


def _patch_rows(images, config: Dinov2Config):
    """uint8 (B, S, S, 3) -> ImageNet-normalised patches (B, grid², 14·14·3) in (row, col, channel) order."""
    b = images.shape[0]
    p, g = config.patch_size, config.grid
    x = images.astype(jnp.float32) * (1.0 / 255.0)
    x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
    return x.reshape(b, g, p, g, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, g * g, p * p * 3)


def dinov2_forward(params, images, config: Dinov2Config):
    """The inference forward on our parameter tree (unjitted): the `Dinov2` module's function,
    written with the XLA:CPU kernels of `halo_jax.nn.dinov2_kernels` (equal to float rounding)."""
    b, d = images.shape[0], config.embed_dim
    pe = params["patch_embed"]
    x = jnp.dot(_patch_rows(images, config), pe["kernel"]) + pe["bias"]
    cls = jnp.broadcast_to(params["cls_token"], (b, 1, d))
    x = jnp.concatenate([cls, x], axis=1) + params["pos_embed"]
    for i in range(config.depth):
        x = block_forward(params[f"blocks_{i}"], x, num_heads=config.num_heads, eps=config.layer_norm_eps)
    return layer_norm(x[:, 1:], params["norm"]["scale"], params["norm"]["bias"], config.layer_norm_eps)


@functools.partial(jax.jit, static_argnames=("config",))
def apply_dinov2(params, images, *, config: Dinov2Config):
    """Jitted forward: params (our tree), images uint8 (B, S, S, 3) -> (B, N, D) float32."""
    return dinov2_forward(params, images, config)


@functools.partial(jax.jit, static_argnames=("config",))
def apply_dinov2_reference(params, images, *, config: Dinov2Config):
    """The same forward through the plain Flax `Dinov2` module (the reference the kernels are
    tested against, and the "before" of the encoder's A/B timings)."""
    return Dinov2(config).apply({"params": params}, images)


def init_params(config: Dinov2Config, seed: int = 0) -> dict:
    """Random parameters in our tree layout (benchmarks and tests; not a trained model).

    DINOv2's initialisation, leaf by leaf, drawn on the host with NumPy (tracing Flax's
    `init`, or eager `jax.random`, is far slower on a CPU): weights N(0, 0.02) clipped at
    2 sigma, biases 0, LayerNorm scale 1, LayerScale 1e-5, CLS N(0, 1e-6), positional N(0, 0.02).
    """
    dummy = jax.ShapeDtypeStruct((1, config.image_size, config.image_size, 3), jnp.uint8)
    shapes = jax.eval_shape(Dinov2(config).init, jax.random.key(0), dummy)["params"]
    rng = np.random.default_rng(seed)

    def leaf(path, shape):
        name = str(getattr(path[-1], "key", path[-1]))
        if name in ("kernel", "pos_embed"):
            return 0.02 * np.clip(rng.standard_normal(shape.shape, np.float32), -2.0, 2.0)
        if name == "bias":
            return np.zeros(shape.shape, np.float32)
        if name == "scale":
            return np.ones(shape.shape, np.float32)
        if name == "gamma":
            return np.full(shape.shape, 1e-5, np.float32)
        if name == "cls_token":
            return 1e-6 * rng.standard_normal(shape.shape, np.float32)
        raise AssertionError(name)  # every leaf of Dinov2 is named above

    return jax.tree.map(jnp.asarray, jax.tree_util.tree_map_with_path(leaf, shapes))


# ----------------------------------------------------------------------------------------------
# PyTorch-exact bicubic resize (NumPy, float32)
# ----------------------------------------------------------------------------------------------

def _cubic_coefficients(t: np.ndarray) -> np.ndarray:
    """Keys cubic weights (A = -0.75) of the 4 taps at offsets -1, 0, 1, 2; t (n,) -> (n, 4) float32."""
    a = np.float32(-0.75)
    one = np.float32(1.0)
    t = t.astype(np.float32)

    def conv1(x):  # |x| <= 1
        return ((a + np.float32(2)) * x - (a + np.float32(3))) * x * x + one

    def conv2(x):  # 1 < |x| < 2
        return ((a * x - np.float32(5) * a) * x + np.float32(8) * a) * x - np.float32(4) * a

    x2 = one - t
    return np.stack([conv2(t + one), conv1(t), conv1(x2), conv2(x2 + one)], axis=-1).astype(np.float32)


def _axis_taps(in_size: int, out_size: int, scale_factor: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Source indices (out, 4) and weights (out, 4) of one axis, as aten's upsample_bicubic2d."""
    if scale_factor is not None and scale_factor > 0:
        scale = np.float32(1.0 / scale_factor)  # computed in double, then cast (compute_scales_value)
    else:
        scale = np.float32(in_size) / np.float32(out_size)
    dst = np.arange(out_size).astype(np.float32)
    real = scale * (dst + np.float32(0.5)) - np.float32(0.5)  # cubic: no clamping to 0
    index = np.minimum(np.floor(real).astype(np.int64), in_size - 1)  # guard_index_and_lambda
    lam = np.clip(real - index.astype(np.float32), np.float32(0), np.float32(1)).astype(np.float32)
    taps = np.clip(index[:, None] + np.arange(-1, 3)[None, :], 0, in_size - 1)  # border clamping
    return taps, _cubic_coefficients(lam)


def torch_bicubic_resize(x: np.ndarray, *, size: tuple[int, int] | None = None,
                         scale_factor: tuple[float, float] | None = None) -> np.ndarray:
    """PyTorch `F.interpolate(mode="bicubic", align_corners=False)` of a (H, W, C) array, float32.

    Give `size` (sampling scale in/out) or `scale_factor` (output size floor(in * s), sampling
    scale 1/s, as torch does when `recompute_scale_factor` is unset). Height is interpolated
    outermost, width innermost, each accumulated tap by tap in float32, like aten's CPU kernel.
    """
    x = np.asarray(x, np.float32)
    h, w = x.shape[:2]
    if (size is None) == (scale_factor is None):
        raise ValueError("give exactly one of size and scale_factor")
    if size is not None:
        oh, ow = size
        sh = sw = None
    else:
        sh, sw = (float(s) for s in scale_factor)
        oh, ow = math.floor(h * sh), math.floor(w * sw)
    ty, wy = _axis_taps(h, oh, sh)
    tx, wx = _axis_taps(w, ow, sw)
    out = None
    for j in range(4):
        rows = x[ty[:, j]]  # (oh, W, C)
        inner = None
        for i in range(4):
            term = rows[:, tx[:, i]] * wx[None, :, i, None]
            inner = term if inner is None else (inner + term).astype(np.float32)
        term = inner * wy[:, j, None, None]
        out = term if out is None else (out + term).astype(np.float32)
    return out.astype(np.float32)


def resize_pos_embed(pos_embed: np.ndarray, grid: int, rule: str) -> np.ndarray:
    """(1, 1 + M*M, D) -> (1, 1 + grid*grid, D) with the "official" or "transformers" rule.

    Both codes return the embedding untouched when the grids already agree.
    """
    n = pos_embed.shape[1] - 1
    m = int(round(math.sqrt(n)))
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[0, 1:].reshape(m, m, -1)
    if m == grid:
        return np.asarray(pos_embed, np.float32)
    if rule == "official":
        s = (grid + OFFICIAL_INTERPOLATE_OFFSET) / m
        resized = torch_bicubic_resize(patch_pos, scale_factor=(s, s))
    elif rule == "transformers":
        resized = torch_bicubic_resize(patch_pos, size=(grid, grid))
    else:
        raise InputError(f"pos_interp: unknown rule {rule!r}; use one of {', '.join(POS_INTERP_RULES)}")
    assert resized.shape[:2] == (grid, grid), resized.shape
    return np.concatenate([cls_pos.astype(np.float32), resized.reshape(1, grid * grid, -1)], axis=1)


# ----------------------------------------------------------------------------------------------
# The encoder object
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class Dinov2Encoder:
    """`encode(images uint8 (B, S, S, 3)) -> (B, (S/14)^2, D) float32` (jitted), and its provenance."""

    config: Dinov2Config
    params: Any
    pos_interp: str
    """rule the positional grid was resized with ("official" | "transformers")."""
    weights_file: str
    weights_format: str
    """"pth" | "safetensors"."""
    weights_layout: str
    """"official" | "transformers"."""
    weights_sha256: str

    @property
    def name(self) -> str:
        return f"dinov2_{self.config.name}"

    @property
    def out_shape(self) -> tuple[int, int]:
        return (self.config.num_patches, self.config.embed_dim)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def __call__(self, images):
        from halo_jax.nn.encoders import check_images

        check_images(images, self.config.image_size)
        return apply_dinov2(self.params, images, config=self.config)
