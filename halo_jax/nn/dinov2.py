"""DINOv2 ViT/14 in Flax, with weights from the official `.pth` and the Hugging Face layouts.

The frozen encoder of HALO (paper: "DINOv2 ViT-S/14 patch features"). The network is the
register-free DINOv2 ViT: 14 x 14 patch embedding, CLS token, learned positional embedding,
pre-norm blocks `x + ls1(attn(norm1(x)))`, `x + ls2(mlp(norm2(x)))` with LayerScale, exact (erf)
GELU, LayerNorm eps 1e-6, a final LayerNorm. `encode` returns the normed patch tokens (the CLS
token is dropped): (B, 256, 384) for ViT-S/14 at 224 x 224.

Weights (`load_encoder`) come from either layout, detected from the file's content:

- official (`dinov2_vits14_pretrain.pth`, a torch zip archive of pickled tensors). Read here
  WITHOUT torch: a restricted unpickler that only rebuilds tensors (nothing else is executed).
- Hugging Face (`facebook/dinov2-small` `model.safetensors`, or a directory holding it), read
  with `safetensors.numpy`; q/k/v are merged into one qkv projection, transformers-5 native
  names (`q_proj`/`k_proj`/`v_proj`/`o_proj`) are accepted too.

The checkpoints carry a 37 x 37 positional grid (518 px pre-training); it is resized ONCE, at
load time, to the 16 x 16 grid of 224 px inputs with the rule of the weights' own code:

- "official": `F.interpolate(pos, scale_factor=((16 + 0.1) / 37,) * 2, mode="bicubic")` --
  the source coordinates use the given scale factor (37 / 16.1), not the output size;
- "transformers" (5.x): `F.interpolate(pos, size=(16, 16), mode="bicubic")` -- scale 37 / 16.

Both are PyTorch's bicubic (Keys A = -0.75, align_corners False, border indices clamped),
re-implemented in NumPy float32 in `torch_bicubic_resize`. `pos_interp="auto"` picks "official"
for `.pth` files and "transformers" for safetensors; the rule used is recorded with features.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import math
import os
import pickle
import re
import struct
import zipfile
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError

# ImageNet statistics, as in DINOv2's eval transform (as DINOv2's `dinov2/data/transforms.py` defines them).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

POS_INTERP_RULES = ("auto", "official", "transformers")
# Official code: interpolate_offset = 0.1 (dinov2/models/vision_transformer.py).
OFFICIAL_INTERPOLATE_OFFSET = 0.1


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
    """Shape of a DINOv2 ViT/14 (all fields follow DINOv2's published ViT/14 models unless noted)."""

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
        b, h, w, _ = images.shape
        p, g = c.patch_size, c.grid
        x = images.astype(jnp.float32) * (1.0 / 255.0)
        x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
        # The 14x14 stride-14 convolution as one matmul over flattened (row, col, channel) patches.
        x = x.reshape(b, g, p, g, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, g * g, p * p * 3)
        x = nn.Dense(c.embed_dim, name="patch_embed")(x)
        cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, c.embed_dim))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (1, 1 + g * g, c.embed_dim))
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, c.embed_dim)), x], axis=1) + pos
        for i in range(c.depth):
            x = Block(c, name=f"blocks_{i}")(x)
        x = nn.LayerNorm(epsilon=c.layer_norm_eps, use_fast_variance=False, name="norm")(x)
        return x[:, 1:]


@functools.partial(jax.jit, static_argnames=("config",))
def apply_dinov2(params, images, *, config: Dinov2Config):
    """Jitted forward: params (our tree), images uint8 (B, S, S, 3) -> (B, N, D) float32."""
    return Dinov2(config).apply({"params": params}, images)


def init_params(config: Dinov2Config, seed: int = 0) -> dict:
    """Random parameters in our tree layout (benchmarks and tests; not a trained model).

    DINOv2's initialisation scheme, leaf by leaf, drawn on the host with NumPy (tracing Flax's
    `init`, or eager `jax.random`, is far slower; docs/encoder.md gives the times): weights
    N(0, 0.02) clipped at 2 sigma, biases 0, LayerNorm scale 1, LayerScale 1e-5, CLS
    N(0, 1e-6), positional N(0, 0.02).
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
# Reading weight files
# ----------------------------------------------------------------------------------------------

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": "bfloat16", "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


@dataclasses.dataclass(frozen=True)
class _StorageType:
    name: str


def _rebuild_tensor_v2(storage, storage_offset, size, stride, *_unused):
    if len(size) == 0:
        return np.array(storage[storage_offset])
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(storage[storage_offset:], shape=tuple(size),
                                           strides=tuple(s * item for s in stride))
    return np.array(view)


def _rebuild_parameter(data, *_unused):
    return data


class _PthUnpickler(pickle.Unpickler):
    """Rebuilds tensors as NumPy arrays; refuses every other global (no code runs from the file)."""

    def __init__(self, fileobj, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        super().__init__(fileobj)
        self._archive, self._prefix, self._byteorder = archive, prefix, byteorder

    def find_class(self, module, name):
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_v2
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"unsupported object {module}.{name}")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) >= 3 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r}")
        storage_type, key = pid[1], pid[2]
        if not isinstance(storage_type, _StorageType):
            raise pickle.UnpicklingError(f"unsupported storage {storage_type!r}")
        raw = self._archive.read(f"{self._prefix}data/{key}")
        dtype = _STORAGE_DTYPES[storage_type.name]
        end = "<" if self._byteorder == "little" else ">"
        if dtype == "bfloat16":
            bits = np.frombuffer(raw, dtype=end + "u2").astype(np.uint32) << 16
            return bits.view(np.float32)
        return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(end))


def read_pth(path: str) -> dict[str, np.ndarray]:
    """State dict of a torch zip checkpoint (`torch.save`, PyTorch >= 1.6) as NumPy arrays, without torch."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            pkl = [n for n in names if n.endswith("data.pkl")]
            if not pkl:
                raise InputError(f"{path}: zip file without data.pkl (not a torch checkpoint)")
            prefix = pkl[0][: -len("data.pkl")]
            byteorder = "little"
            if f"{prefix}byteorder" in names:
                byteorder = archive.read(f"{prefix}byteorder").decode().strip()
            with archive.open(pkl[0]) as f:
                obj = _PthUnpickler(f, archive, prefix, byteorder).load()
    except InputError:
        raise
    except (zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError, ValueError, TypeError,
            AttributeError, struct.error) as err:
        raise InputError(f"{path}: cannot read torch checkpoint ({type(err).__name__}: {err})") from None
    if isinstance(obj, dict):
        for wrapper in ("model", "state_dict", "teacher"):  # common checkpoint wrappers
            if wrapper in obj and isinstance(obj[wrapper], dict) and not isinstance(obj.get("cls_token"), np.ndarray):
                obj = obj[wrapper]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
        raise InputError(f"{path}: checkpoint is not a plain state dict of tensors")
    return dict(obj)


def read_safetensors(path: str) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    try:
        return dict(load_file(path))
    except Exception as err:  # safetensors raises its own SafetensorError / OSError / TypeError (bf16)
        raise InputError(f"{path}: cannot read safetensors ({type(err).__name__}: {err})") from None


def read_weights(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], str, str]:
    """(state dict, file format "pth" | "safetensors", resolved path); format from the content."""
    path = os.fspath(path)
    if os.path.isdir(path):
        candidate = os.path.join(path, "model.safetensors")
        if not os.path.isfile(candidate):
            raise InputError(f"{path}: directory without model.safetensors")
        path = candidate
    if not os.path.exists(path):
        raise InputError(f"{path}: no such weights file")
    size = os.path.getsize(path)
    if size == 0:
        raise InputError(f"{path}: empty weights file")
    with open(path, "rb") as f:
        head = f.read(16)
    if head[:4] == b"PK\x03\x04":
        return read_pth(path), "pth", path
    if len(head) >= 9 and head[8:9] == b"{":
        header_len = struct.unpack("<Q", head[:8])[0]
        if 8 + header_len <= size:
            return read_safetensors(path), "safetensors", path
    raise InputError(f"{path}: neither a torch .pth (zip) checkpoint nor a .safetensors file")


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# Layouts -> our parameter tree
# ----------------------------------------------------------------------------------------------

_PREFIXES = ("module.", "dinov2.", "backbone.")


def _strip_prefixes(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    for prefix in _PREFIXES:
        if sd and all(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items()}
    # A model with a head (e.g. Dinov2ForImageClassification) keeps the backbone under "dinov2.".
    if any(k.startswith("dinov2.") for k in sd):
        sd = {k[len("dinov2."):]: v for k, v in sd.items() if k.startswith("dinov2.")}
    return sd


def detect_layout(sd: dict[str, np.ndarray]) -> str:
    """ "official" (blocks.N.attn.qkv) or "transformers" (encoder.layer.N...)."""
    if "blocks.0.attn.qkv.weight" in sd or any(re.match(r"blocks\.\d+\.\d+\.attn\.qkv\.weight$", k) for k in sd):
        return "official"
    if any(k.startswith("encoder.layer.0.") for k in sd):
        return "transformers"
    return "unknown"


def _official_names(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten chunked block names `blocks.C.N.` (block_chunks > 0) to `blocks.N.`."""
    out = {}
    for k, v in sd.items():
        m = re.match(r"blocks\.\d+\.(\d+)\.(.*)$", k)
        out[f"blocks.{m.group(1)}.{m.group(2)}" if m else k] = v
    return out


def _transformers_to_official(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rename the Hugging Face layout to the official names, merging q, k, v into qkv."""
    out: dict[str, np.ndarray] = {}
    simple = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    block = {
        "norm1": "norm1", "norm2": "norm2", "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
        "attention.output.dense": "attn.proj", "attention.o_proj": "attn.proj",
    }
    qkv: dict[tuple[int, str], dict[str, np.ndarray]] = collections.defaultdict(dict)
    for k, v in sd.items():
        if k in simple:
            out[simple[k]] = v
            continue
        m = re.match(r"encoder\.layer\.(\d+)\.(.+)\.(weight|bias|lambda1)$", k)
        if not m:
            out[k] = v  # unknown keys are reported by the converter
            continue
        i, mod, leaf = int(m.group(1)), m.group(2), m.group(3)
        if mod in ("layer_scale1", "layer_scale2") and leaf == "lambda1":
            out[f"blocks.{i}.ls{mod[-1]}.gamma"] = v
        elif mod in block:
            out[f"blocks.{i}.{block[mod]}.{leaf}"] = v
        else:
            qm = re.match(r"attention\.(?:attention\.(query|key|value)|(q|k|v)_proj)$", mod)
            if qm is None:
                out[k] = v
                continue
            which = (qm.group(1) or qm.group(2))[0]  # q / k / v
            qkv[(i, leaf)][which] = v
    for (i, leaf), parts in qkv.items():
        if set(parts) != {"q", "k", "v"}:
            missing = sorted({"q", "k", "v"} - set(parts))
            raise InputError(f"encoder.layer.{i}.attention: missing {', '.join(missing)} {leaf}")
        out[f"blocks.{i}.attn.qkv.{leaf}"] = np.concatenate([parts["q"], parts["k"], parts["v"]], axis=0)
    return out


def official_to_params(sd: dict[str, np.ndarray], config: Dinov2Config, *, pos_interp: str,
                       where: str = "weights") -> dict:
    """Official-named state dict -> our Flax parameter tree, checking every shape against `config`."""
    d, mlp, p = config.embed_dim, config.mlp_dim, config.patch_size
    used: set[str] = set()

    def get(key: str, shape: tuple[int, ...]) -> np.ndarray:
        if key not in sd:
            raise InputError(f"{where}: missing {key} (expected shape {shape} for {config.name})")
        arr = np.asarray(sd[key])
        if tuple(arr.shape) != tuple(shape):
            raise InputError(f"{where}: {key} has shape {tuple(arr.shape)}, expected {tuple(shape)} for {config.name}")
        if not np.issubdtype(arr.dtype, np.floating):
            raise InputError(f"{where}: {key} has dtype {arr.dtype}, expected floating point")
        used.add(key)
        return arr.astype(np.float32)

    def dense(prefix: str, din: int, dout: int) -> dict:
        return {"kernel": get(f"{prefix}.weight", (dout, din)).T.copy(), "bias": get(f"{prefix}.bias", (dout,))}

    def norm(prefix: str) -> dict:
        return {"scale": get(f"{prefix}.weight", (d,)), "bias": get(f"{prefix}.bias", (d,))}

    if "register_tokens" in sd:
        raise InputError(f"{where}: register_tokens present: DINOv2-with-registers checkpoints are not supported")
    if "pos_embed" not in sd:
        raise InputError(f"{where}: missing pos_embed")
    n_pos = int(np.asarray(sd["pos_embed"]).shape[1]) - 1 if np.ndim(sd["pos_embed"]) == 3 else -1
    m = int(round(math.sqrt(max(n_pos, 0))))
    if n_pos <= 0 or m * m != n_pos or np.shape(sd["pos_embed"])[2] != d:
        raise InputError(f"{where}: pos_embed has shape {tuple(np.shape(sd['pos_embed']))}, "
                         f"expected (1, 1 + M*M, {d}) for {config.name}")
    conv = get("patch_embed.proj.weight", (d, 3, p, p))
    params = {
        "patch_embed": {"kernel": conv.transpose(2, 3, 1, 0).reshape(p * p * 3, d).copy(),
                        "bias": get("patch_embed.proj.bias", (d,))},
        "cls_token": get("cls_token", (1, 1, d)),
        "pos_embed": resize_pos_embed(get("pos_embed", (1, 1 + m * m, d)), config.grid, pos_interp),
        "norm": norm("norm"),
    }
    for i in range(config.depth):
        b = f"blocks.{i}"
        params[f"blocks_{i}"] = {
            "norm1": norm(f"{b}.norm1"),
            "attn": {"qkv": dense(f"{b}.attn.qkv", d, 3 * d), "proj": dense(f"{b}.attn.proj", d, d)},
            "ls1": {"gamma": get(f"{b}.ls1.gamma", (d,))},
            "norm2": norm(f"{b}.norm2"),
            "fc1": dense(f"{b}.mlp.fc1", d, mlp),
            "fc2": dense(f"{b}.mlp.fc2", mlp, d),
            "ls2": {"gamma": get(f"{b}.ls2.gamma", (d,))},
        }
    extra_blocks = sorted({int(k.split(".")[1]) for k in sd if re.match(r"blocks\.\d+\.", k)} - set(range(config.depth)))
    if extra_blocks:
        raise InputError(f"{where}: {extra_blocks[-1] + 1} blocks, expected {config.depth} for {config.name}")
    # mask_token is a pre-training parameter; it takes no part in inference.
    leftover = sorted(set(sd) - used - {"mask_token"})
    if leftover:
        raise InputError(f"{where}: unexpected parameter {leftover[0]} ({len(leftover)} unused) for {config.name}")
    return params


# ----------------------------------------------------------------------------------------------
# Public API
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
        s = self.config.image_size
        if images.ndim != 4 or tuple(images.shape[1:]) != (s, s, 3) or images.dtype != np.uint8:
            raise ValueError(f"images: expected uint8 (B, {s}, {s}, 3), got {images.dtype} {tuple(images.shape)}")
        return apply_dinov2(self.params, images, config=self.config)


def load_encoder(weights_path: str | os.PathLike, *, arch: str | Dinov2Config = "vits14",
                 pos_interp: str = "auto") -> Dinov2Encoder:
    """Load DINOv2 weights (official `.pth` or Hugging Face safetensors) into a jitted encoder.

    `pos_interp`: "auto" (official rule for `.pth`, transformers' rule for safetensors),
    "official" or "transformers". Raises InputError naming the file for a missing, unreadable
    or mis-shaped weights file.
    """
    if pos_interp not in POS_INTERP_RULES:
        raise InputError(f"pos_interp: unknown rule {pos_interp!r}; use one of {', '.join(POS_INTERP_RULES)}")
    config = get_config(arch)
    sd, fmt, path = read_weights(weights_path)
    sd = _strip_prefixes(sd)
    layout = detect_layout(sd)
    if layout == "unknown":
        sample = ", ".join(sorted(sd)[:3]) or "no tensors"
        raise InputError(f"{path}: not a DINOv2 state dict (keys: {sample} ...)")
    sd = _official_names(sd) if layout == "official" else _transformers_to_official(sd)
    rule = pos_interp if pos_interp != "auto" else ("official" if fmt == "pth" else "transformers")
    params = official_to_params(sd, config, pos_interp=rule, where=path)
    params = jax.tree.map(jnp.asarray, params)
    return Dinov2Encoder(config=config, params=params, pos_interp=rule, weights_file=path,
                         weights_format=fmt, weights_layout=layout, weights_sha256=file_sha256(path))


def params_to_official(params: dict, config: Dinov2Config) -> dict[str, np.ndarray]:
    """Our tree -> official-named state dict (pos_embed as stored in `params`); the inverse map, for tests and export."""
    d, p = config.embed_dim, config.patch_size
    sd = {
        "cls_token": np.asarray(params["cls_token"]),
        "pos_embed": np.asarray(params["pos_embed"]),
        "patch_embed.proj.weight": np.asarray(params["patch_embed"]["kernel"]).reshape(p, p, 3, d).transpose(3, 2, 0, 1).copy(),
        "patch_embed.proj.bias": np.asarray(params["patch_embed"]["bias"]),
        "norm.weight": np.asarray(params["norm"]["scale"]),
        "norm.bias": np.asarray(params["norm"]["bias"]),
    }
    for i in range(config.depth):
        blk, b = params[f"blocks_{i}"], f"blocks.{i}"
        for ours, theirs in (("norm1", "norm1"), ("norm2", "norm2")):
            sd[f"{b}.{theirs}.weight"] = np.asarray(blk[ours]["scale"])
            sd[f"{b}.{theirs}.bias"] = np.asarray(blk[ours]["bias"])
        for ours, theirs in ((blk["attn"]["qkv"], "attn.qkv"), (blk["attn"]["proj"], "attn.proj"),
                             (blk["fc1"], "mlp.fc1"), (blk["fc2"], "mlp.fc2")):
            sd[f"{b}.{theirs}.weight"] = np.asarray(ours["kernel"]).T.copy()
            sd[f"{b}.{theirs}.bias"] = np.asarray(ours["bias"])
        sd[f"{b}.ls1.gamma"] = np.asarray(blk["ls1"]["gamma"])
        sd[f"{b}.ls2.gamma"] = np.asarray(blk["ls2"]["gamma"])
    return {k: np.ascontiguousarray(v, np.float32) for k, v in sd.items()}


def official_to_transformers(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Official names -> the Hugging Face `facebook/dinov2-*` safetensors names (qkv split)."""
    out = {}
    rename = {
        "cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token",
        "pos_embed": "embeddings.position_embeddings",
        "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
        "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias",
    }
    for k, v in sd.items():
        if k in rename:
            out[rename[k]] = v
            continue
        m = re.match(r"blocks\.(\d+)\.(.+)$", k)
        i, rest = m.group(1), m.group(2)
        pre = f"encoder.layer.{i}."
        if rest.startswith("attn.qkv."):
            leaf = rest.split(".")[-1]
            q, kk, vv = np.split(v, 3, axis=0)
            out[pre + f"attention.attention.query.{leaf}"] = q.copy()
            out[pre + f"attention.attention.key.{leaf}"] = kk.copy()
            out[pre + f"attention.attention.value.{leaf}"] = vv.copy()
        elif rest.startswith("attn.proj."):
            out[pre + "attention.output.dense." + rest.split(".")[-1]] = v
        elif rest in ("ls1.gamma", "ls2.gamma"):
            out[pre + f"layer_scale{rest[2]}.lambda1"] = v
        else:
            out[pre + rest] = v
    return out

