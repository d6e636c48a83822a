"""DINOv2 weight files -> the parameter tree of `halo_jax.nn.dinov2`, and `load_encoder`.

Weights come from either layout, detected from the file's content:

- official (`dinov2_vits14_pretrain.pth`, a torch zip archive of pickled tensors). Read here
  WITHOUT torch: a restricted unpickler that only rebuilds tensors (nothing else is executed),
  checking every tensor against its storage before viewing it (below).
- Hugging Face (`facebook/dinov2-small` `model.safetensors`, or a directory holding it), read
  with `safetensors.numpy`; q/k/v are merged into one qkv projection, transformers-5 native
  names (`q_proj`/`k_proj`/`v_proj`/`o_proj`) are accepted too.

A `.pth` file is hostile until checked. The unpickler resolves only the globals `torch.save`
writes for a state dict (`torch._utils._rebuild_tensor_v2`, `_rebuild_parameter`,
`collections.OrderedDict`, the `torch.*Storage` types); a tensor's storage offset, sizes and
strides are checked against its storage before NumPy views it (`_Archive.tensor`): integers,
sizes and strides >= 0, at most `MAX_TENSOR_DIMS` dimensions and `MAX_TENSOR_ELEMENTS`
elements, every addressed element inside the storage, no more elements than the storage holds,
and in all no more elements than the file's storages hold. Storages must be stored uncompressed,
as `torch.save` writes them, so that memory is bounded by the file's size. Anything else is an
`InputError` naming the file and the tensor.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import math
import os
import pickle
import re
import struct
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError
from halo_jax.nn.dinov2 import POS_INTERP_RULES, Dinov2Config, Dinov2Encoder, get_config, resize_pos_embed

MAX_TENSOR_ELEMENTS = 1 << 28
"""Largest tensor a `.pth` may hold, in elements (ours: 1 GiB of float32; ViT-L/14's largest
tensor has 4.2 M elements)."""
MAX_TENSOR_DIMS = 8
"""Most dimensions a `.pth` tensor may have (ours; DINOv2's tensors have at most 4)."""

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": "bfloat16", "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}


class _Refuse:
    """Base of the unpickler's own objects: the BUILD opcode (`__setstate__`) may not alter them."""

    __slots__ = ()

    def __setstate__(self, state):
        raise pickle.UnpicklingError(f"unsupported state for {type(self).__name__[1:]}")


@dataclasses.dataclass(frozen=True)
class _StorageType(_Refuse):
    name: str


@dataclasses.dataclass(frozen=True, eq=False)
class _StorageRef(_Refuse):
    """A persistent id `("storage", type, key, location, numel)`, unchecked until a tensor uses it."""

    storage_type: object
    key: object
    numel: object


@dataclasses.dataclass(frozen=True, eq=False)
class _TensorRef(_Refuse):
    """The arguments of one `_rebuild_tensor_v2` call, unchecked; `_Archive.tensor` checks them
    once the state-dict key is known, so that errors can name the tensor."""

    storage: object
    offset: object
    size: object
    stride: object


def _rebuild_tensor_v2(storage, storage_offset, size, stride, *_unused):
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_unused):
    if not isinstance(data, _TensorRef):
        raise pickle.UnpicklingError("a parameter that does not hold a tensor")
    return data


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class _PthUnpickler(pickle.Unpickler):
    """Rebuilds tensor references; refuses every other global (no code runs from the file)."""

    def __init__(self, fileobj):
        super().__init__(fileobj)
        self._refs: dict[str, _StorageRef] = {}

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
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unsupported persistent id {pid!r:.80}")
        ref = _StorageRef(pid[1], pid[2], pid[4])
        if not isinstance(ref.key, str) or not re.fullmatch(r"[0-9A-Za-z_.-]{1,64}", ref.key):
            raise pickle.UnpicklingError(f"unsupported storage key {ref.key!r:.80}")
        # One storage, many tensors: one record, as torch.load keeps it.
        first = self._refs.setdefault(ref.key, ref)
        if (first.storage_type, first.numel) != (ref.storage_type, ref.numel):
            raise pickle.UnpicklingError(f"storage {ref.key} declared with two types or sizes")
        return first


class _Archive:
    """Reads the storages of an open torch zip archive and checks tensors against them."""

    def __init__(self, archive: zipfile.ZipFile, prefix: str, byteorder: str):
        self._archive, self._prefix, self._end = archive, prefix, "<" if byteorder == "little" else ">"
        self._arrays: dict[str, np.ndarray] = {}
        self.storage_elements = 0  # of every storage read so far

    def storage(self, ref) -> np.ndarray:
        """The flat array of one storage record (bfloat16 widened to float32); ValueError if odd."""
        if not isinstance(ref, _StorageRef):
            raise ValueError("its storage is not a storage record")
        if ref.key in self._arrays:
            return self._arrays[ref.key]
        if not isinstance(ref.storage_type, _StorageType):
            raise ValueError(f"storage {ref.key}: unknown storage type {ref.storage_type!r:.80}")
        member = f"{self._prefix}data/{ref.key}"
        try:
            info = self._archive.getinfo(member)
        except KeyError:
            raise ValueError(f"storage {ref.key}: no record {member} in the archive") from None
        if info.compress_type != zipfile.ZIP_STORED:
            raise ValueError(f"storage {ref.key}: compressed record (torch.save stores storages uncompressed)")
        dtype = _STORAGE_DTYPES[ref.storage_type.name]
        itemsize = 2 if dtype == "bfloat16" else np.dtype(dtype).itemsize
        if not _is_int(ref.numel) or ref.numel < 0 or info.file_size != ref.numel * itemsize:
            raise ValueError(f"storage {ref.key}: {info.file_size} bytes, but {ref.numel!r:.40} elements "
                             f"of {itemsize} bytes declared")
        raw = self._archive.read(member)
        if dtype == "bfloat16":
            array = (np.frombuffer(raw, dtype=self._end + "u2").astype(np.uint32) << 16).view(np.float32)
        else:
            array = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder(self._end))
        self._arrays[ref.key] = array
        self.storage_elements += array.size
        return array

    def tensor(self, ref: _TensorRef) -> np.ndarray:
        """The tensor `ref` as an owned NumPy array, after checking it against its storage.

        Raises ValueError for anything `torch.save` does not write for a state dict.
        """
        flat = self.storage(ref.storage)
        offset, size, stride = ref.offset, ref.size, ref.stride
        if not _is_int(offset) or offset < 0:
            raise ValueError(f"storage offset {offset!r:.40} is not an integer >= 0")
        for what, seq in (("sizes", size), ("strides", stride)):
            if not isinstance(seq, tuple) or not all(_is_int(n) and n >= 0 for n in seq):
                raise ValueError(f"{what} {seq!r:.80} are not a tuple of integers >= 0")
        if len(size) != len(stride):
            raise ValueError(f"{len(size)} sizes but {len(stride)} strides")
        if len(size) > MAX_TENSOR_DIMS:
            raise ValueError(f"{len(size)} dimensions (at most {MAX_TENSOR_DIMS})")
        numel = math.prod(size)  # Python integers: no overflow
        if numel > MAX_TENSOR_ELEMENTS:
            raise ValueError(f"{numel} elements (at most {MAX_TENSOR_ELEMENTS})")
        if numel == 0:
            return np.zeros(size, flat.dtype.newbyteorder("="))
        last = offset + sum((n - 1) * st for n, st in zip(size, stride))
        if last >= flat.size:
            raise ValueError(f"offset {offset}, sizes {size} and strides {stride} reach element {last} "
                             f"of a storage of {flat.size}")
        if numel > flat.size:
            raise ValueError(f"{numel} elements from a storage of {flat.size} (an overlapping view)")
        view = np.lib.stride_tricks.as_strided(flat[offset:], shape=size, writeable=False,
                                               strides=tuple(st * flat.itemsize for st in stride))
        return np.array(view, dtype=flat.dtype.newbyteorder("="))


def read_pth(path: str) -> dict[str, np.ndarray]:
    """State dict of a torch zip checkpoint (`torch.save`, PyTorch >= 1.6) as NumPy arrays, without torch.

    Raises InputError naming the file (and the tensor, where one is at fault) for anything that
    is not a plain state dict of well-formed tensors (see the module docstring).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            pkl = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
            if len(pkl) != 1:
                raise InputError(f"{path}: zip file with {len(pkl)} data.pkl records (not a torch checkpoint)")
            prefix = pkl[0][: -len("data.pkl")]
            if archive.getinfo(pkl[0]).compress_type != zipfile.ZIP_STORED:
                raise InputError(f"{path}: compressed data.pkl (torch.save stores it uncompressed)")
            byteorder = "little"
            if f"{prefix}byteorder" in names:
                byteorder = archive.read(f"{prefix}byteorder")[:16].decode("ascii", "replace").strip()
                if byteorder not in ("little", "big"):
                    raise InputError(f"{path}: unknown byteorder {byteorder!r}")
            with archive.open(pkl[0]) as f:
                obj = _PthUnpickler(f).load()
            if isinstance(obj, dict):
                for wrapper in ("model", "state_dict", "teacher"):  # common checkpoint wrappers
                    if (wrapper in obj and isinstance(obj[wrapper], dict)
                            and not isinstance(obj.get("cls_token"), _TensorRef)):
                        obj = obj[wrapper]
                        break
            if not isinstance(obj, dict) or not all(isinstance(k, str) and isinstance(v, _TensorRef)
                                                    for k, v in obj.items()):
                raise InputError(f"{path}: checkpoint is not a plain state dict of tensors")
            reader = _Archive(archive, prefix, byteorder)
            built: dict[int, np.ndarray] = {}  # a tensor under two keys (the pickle memo) is built once
            used = 0
            out: dict[str, np.ndarray] = {}
            for key, ref in obj.items():
                if id(ref) not in built:
                    try:
                        built[id(ref)] = reader.tensor(ref)
                    except ValueError as err:
                        raise InputError(f"{path}: tensor {key}: {err}") from None
                    used += built[id(ref)].size
                    if used > reader.storage_elements:
                        raise InputError(f"{path}: tensor {key}: the tensors hold more elements than "
                                         f"the file's storages ({reader.storage_elements})")
                out[key] = built[id(ref)]
    except InputError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, pickle.UnpicklingError, EOFError, KeyError, ValueError,
            TypeError, AttributeError, IndexError, struct.error, RecursionError, MemoryError, OverflowError,
            UnicodeDecodeError, NotImplementedError, OSError) as err:
        raise InputError(f"{path}: cannot read torch checkpoint ({type(err).__name__}: {str(err)[:200]})") from None
    return out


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
