"""DINOv2 test support (imported by tests only): a torch-free writer of the torch zip format,
random official-layout weights, a float64 NumPy forward of the official model, and the
inverse layout converters (our tree -> official names -> Hugging Face names)."""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import zipfile

import numpy as np

from halo_jax.nn import dinov2
from halo_jax.nn.dinov2 import Dinov2Config, resize_pos_embed

TINY = Dinov2Config("tiny", embed_dim=32, depth=2, num_heads=2)  # 224 px -> 16 x 16 patches


@dataclasses.dataclass(frozen=True)
class RawTensor:
    """One `_rebuild_tensor_v2(storage, offset, size, stride, ...)` record, exactly as written
    (hostile files set any field). `numel` is the storage's declared element count (default: its
    true length); `storage_type` the pickled `torch.<name>` global."""

    storage: str
    offset: object
    size: tuple
    stride: tuple
    storage_type: str = "FloatStorage"
    numel: int | None = None


def _pickle_ops():
    def uni(s: str) -> bytes:
        b = s.encode()
        return b"X" + struct.pack("<I", len(b)) + b

    def glob(mod: str, name: str) -> bytes:
        return b"c" + mod.encode() + b"\n" + name.encode() + b"\n"

    def tup(items) -> bytes:
        return b"(" + b"".join(items) + b"t"

    def num(i) -> bytes:
        if isinstance(i, bool):
            return b"\x88" if i else b"\x89"
        if -2 ** 31 <= i < 2 ** 31:
            return b"J" + struct.pack("<i", int(i))
        raw = int(i).to_bytes((int(i).bit_length() + 8) // 8, "little", signed=True)
        return b"\x8a" + bytes([len(raw)]) + raw  # LONG1

    return uni, glob, tup, num


def state_dict_pickle(tensors: dict[str, RawTensor], storages: dict[str, bytes]) -> bytes:
    """The protocol-2 pickle `torch.save(state_dict)` writes, for the given tensor records."""
    uni, glob, tup, num = _pickle_ops()
    pkl = bytearray(b"\x80\x02" + glob("collections", "OrderedDict") + b")R(")
    for k, t in tensors.items():
        itemsize = 2 if t.storage_type in ("HalfStorage", "BFloat16Storage") else 4
        numel = t.numel if t.numel is not None else len(storages.get(t.storage, b"")) // itemsize
        pid = tup([uni("storage"), glob("torch", t.storage_type), uni(t.storage), uni("cpu"), num(numel)]) + b"Q"
        pkl += uni(k) + glob("torch._utils", "_rebuild_tensor_v2") + b"(" + pid + num(t.offset)
        pkl += tup([num(s) for s in t.size]) + tup([num(s) for s in t.stride])
        pkl += b"\x89" + glob("collections", "OrderedDict") + b")R" + b"tR"
    pkl += b"u."
    return bytes(pkl)


def write_pth_archive(path, pkl: bytes, storages: dict[str, bytes], prefix: str = "archive",
                      compression=zipfile.ZIP_STORED) -> None:
    """A torch zip archive: `<prefix>/data.pkl`, `byteorder`, `data/<key>` records, `version`."""
    with zipfile.ZipFile(path, "w", compression) as z:
        z.writestr(f"{prefix}/data.pkl", pkl)
        z.writestr(f"{prefix}/byteorder", "little")
        for key, raw in storages.items():
            z.writestr(f"{prefix}/data/{key}", raw)
        z.writestr(f"{prefix}/version", "3\n")


def write_pth(path, sd: dict[str, np.ndarray], prefix: str = "archive") -> None:
    """What `torch.save(state_dict)` writes: a zip of a protocol-2 pickle and raw float32 storages."""
    tensors, storages = {}, {}
    for n, (k, v) in enumerate(sd.items()):
        v = np.ascontiguousarray(v, np.float32)
        storages[str(n)] = v.tobytes()
        tensors[k] = RawTensor(str(n), 0, tuple(v.shape), tuple(s // 4 for s in v.strides))
    write_pth_archive(path, state_dict_pickle(tensors, storages), storages, prefix)


def write_tiny_files(root) -> tuple:
    """`root/tiny.pth` and `root/model.safetensors` of the same random TINY weights, and 2 images:
    (root, official state dict, uint8 (2, 224, 224, 3))."""
    from safetensors.numpy import save_file

    sd = random_official(TINY)
    write_pth(root / "tiny.pth", sd)
    save_file(official_to_transformers(sd), str(root / "model.safetensors"))
    images = np.random.default_rng(1).integers(0, 256, (2, 224, 224, 3), dtype=np.uint8)
    return root, sd, images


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

