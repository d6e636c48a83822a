"""Frozen image encoders by name. The name is stored with the features and checked by consumers.

| name            | what                                                           | weights           |
|-----------------|----------------------------------------------------------------|-------------------|
| `dinov2_vits14` | DINOv2 ViT-S/14 (the paper's encoder) -> (256, 384)           | `.pth`/safetensors |
| `dinov2_vitb14` | DINOv2 ViT-B/14 -> (256, 768)                                  | `.pth`/safetensors |
| `dinov2_vitl14` | DINOv2 ViT-L/14 -> (256, 1024)                                 | `.pth`/safetensors |
| `patchproj`     | cheap built-in: fixed random projection of 14x14 RGB patches  | none (seeded)      |
| `patchproj_std` | `patchproj` on each image standardised by its own statistics   | none (seeded)      |
| `patchproj_lcn` | `patchproj` on each patch standardised by its own statistics   | none (seeded)      |
| `patchproj_smooth` | `patchproj_std` with spatially smooth projection filters    | none (seeded)      |
| `patchproj_ground` | `patchproj` on each image standardised by its lower half    | none (seeded)      |
| `geomnet`       | ours: a small CNN trained on the simulator's geometry (`halo_jax.nn.geomnet`) -> (P, 13) | its bundle |

`patchproj` (ours, for demos and tests where no DINOv2 weights exist) has the output shape of
ViT-S/14: each 14 x 14 x 3 patch of the ImageNet-normalised image is projected by a fixed
Gaussian matrix (588 -> 384, seed 0, scaled 1/sqrt(588)), a 2-D sine-cosine position code is
added (the MAE form: half the channels code the row, half the column), and each token is
layer-normalised without affine parameters, like DINOv2's normed tokens. With
`PatchProjConfig.input_norm = 'per_image'` (the encoder named `patchproj_std`) each image is
instead standardised by its own channel means and pixel std before the projection (the same in
feature extraction, the closed loop and the drive node, since all of them build the encoder from
its name); with `'per_patch'` (`patchproj_lcn`, local contrast normalisation) each patch is
standardised by the mean and std of its own pixels and channels, so a change of brightness or
contrast that is uniform over a patch leaves its token alone (what is left of colour is each
channel's difference from the patch's mean). `patchproj_smooth` is `patchproj_std` with smooth
filters (`PatchProjConfig.filter_sigma`, ours): each filter of the projection, a 14 x 14 image
per channel, is blurred by a Gaussian of `filter_sigma` pixels within its patch and rescaled to
its former norm. White random filters weigh every spatial frequency alike, so pixel noise moves
their tokens as much as the scene does; the patch embeddings of encoders trained on natural
images put most of their weight on low frequencies, where the images' energy is.
`patchproj_ground` (`input_norm = 'lower_half'`) standardises each image by the channel means
and pixel std of its lower half, the ground a forward-looking robot camera drives towards, as an
exposure metered on the bottom of the frame: the sky, whatever its brightness, moves no
statistic, and the patches keep their brightness relative to the ground. It sees colour and
texture at patch resolution and nothing semantic. Its "weights hash" is the SHA-256 of the
projection matrix, so a change of the generator is caught like a change of weights.

Every encoder is a callable `encode(images uint8 (B, S, S, 3)) -> (B, N, D) float32` (jitted)
with attributes `name`, `pos_interp`, `weights_file`, `weights_sha256`, `image_size` and
`out_shape` (N, D).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.errors import InputError

DINOV2_ENCODERS = {"dinov2_vits14": "vits14", "dinov2_vitb14": "vitb14", "dinov2_vitl14": "vitl14"}
# The built-in encoders by name -> their `PatchProjConfig` fields (the image size aside).
PATCHPROJ_ENCODERS = {"patchproj": {"input_norm": "imagenet"}, "patchproj_std": {"input_norm": "per_image"},
                      "patchproj_lcn": {"input_norm": "per_patch"},
                      "patchproj_smooth": {"input_norm": "per_image", "filter_sigma": 1.5},
                      "patchproj_ground": {"input_norm": "lower_half"}}
INPUT_NORMS = ("imagenet", "per_image", "per_patch", "lower_half")
ENCODER_NAMES = (*DINOV2_ENCODERS, *PATCHPROJ_ENCODERS)


@dataclasses.dataclass(frozen=True)
class PatchProjConfig:
    """The built-in `patchproj` encoder (all values ours, chosen to match ViT-S/14's output)."""

    patch_size: int = 14
    """pixels per patch side (as DINOv2 /14)."""
    image_size: int = 224
    """input side in pixels -> (224/14)^2 = 256 tokens."""
    dim: int = 384
    """token width (as ViT-S)."""
    seed: int = 0
    """seed of the NumPy PCG64 generator drawing the projection."""
    input_norm: str = "imagenet"
    """'imagenet': ImageNet's fixed channel mean and std (as DINOv2's input); 'per_image': each
    image standardised by its own channel means and its pixels' std, so a global change of
    exposure (a dark frame) does not move the features; 'per_patch': each patch standardised by
    the mean and std of its own pixels and channels (floor 0.01 of the full scale, ours), so
    neither does a change of brightness or contrast uniform over a patch; 'lower_half': each
    image standardised by the channel means and pixel std of its lower half (rows from H / 2 on,
    ours), so neither exposure nor the sky moves the statistics; part of the weights hash."""
    filter_sigma: float = 0.0
    """std (pixels) of the Gaussian that blurs each projection filter within its patch before
    it is rescaled to its former norm (ours; 0: white filters, as drawn). Part of the weights
    hash through the projection."""

    def __post_init__(self):
        if self.input_norm not in INPUT_NORMS:
            raise ValueError(f"PatchProjConfig.input_norm: expected one of {', '.join(map(repr, INPUT_NORMS))}, "
                             f"got {self.input_norm!r}")
        if not self.name:
            raise ValueError(f"PatchProjConfig: no built-in encoder has input_norm {self.input_norm!r} with "
                             f"filter_sigma {self.filter_sigma!r} (PATCHPROJ_ENCODERS lists them)")

    @property
    def name(self) -> str | None:
        """The built-in encoder's name (`PATCHPROJ_ENCODERS`), None if none matches."""
        return next((n for n, kw in PATCHPROJ_ENCODERS.items()
                     if kw["input_norm"] == self.input_norm and kw.get("filter_sigma", 0.0) == self.filter_sigma),
                    None)


def patchproj_config(name: str, image_size: int = 224) -> PatchProjConfig:
    """The configuration of the built-in encoder `name` (a key of `PATCHPROJ_ENCODERS`) for
    `image_size` pixel inputs."""
    return PatchProjConfig(image_size=image_size, **PATCHPROJ_ENCODERS[name])


def sincos_2d(grid: int, dim: int) -> np.ndarray:
    """(grid*grid, dim) float32 2-D sine-cosine position code (rows in the first half of the channels)."""
    assert dim % 4 == 0, dim
    q = dim // 4
    omega = 1.0 / 10000 ** (np.arange(q, dtype=np.float64) / q)
    rows, cols = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64), indexing="ij")

    def code(pos):
        a = pos.reshape(-1)[:, None] * omega[None]
        return np.concatenate([np.sin(a), np.cos(a)], axis=1)

    return np.concatenate([code(rows), code(cols)], axis=1).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _patchproj_arrays(config: PatchProjConfig) -> tuple[np.ndarray, np.ndarray]:
    p = config.patch_size
    rng = np.random.default_rng(config.seed)
    proj = rng.standard_normal((p * p * 3, config.dim)) / np.sqrt(p * p * 3)
    if config.filter_sigma > 0:
        proj = _smooth_filters(proj, p, config.filter_sigma)
    proj = proj.astype(np.float32)
    pos = sincos_2d(config.image_size // p, config.dim)
    return proj, pos


def _smooth_filters(proj: np.ndarray, p: int, sigma: float) -> np.ndarray:
    """Each column of `proj` (P*P*3, D), a (P, P, 3) filter in the patches' row-major layout,
    blurred by a Gaussian of `sigma` pixels along rows and columns (weights renormalised at
    the patch's borders: a blurred constant stays constant), then rescaled to its former norm."""
    i = np.arange(p, dtype=np.float64)
    k = np.exp(-0.5 * ((i[:, None] - i[None]) / sigma) ** 2)
    k /= k.sum(1, keepdims=True)
    f = np.einsum("ai,bj,ijcd->abcd", k, k, proj.reshape(p, p, 3, -1)).reshape(proj.shape)
    return f * (np.linalg.norm(proj, axis=0) / np.linalg.norm(f, axis=0))


@functools.partial(jax.jit, static_argnames=("patch_size", "input_norm"))
def _patchproj_apply(proj, pos, images, *, patch_size: int, input_norm: str = "imagenet"):
    """proj (P*P*3, D), pos (N, D), images uint8 (B, S, S, 3) -> (B, N, D) float32."""
    from halo_jax.nn.dinov2 import IMAGENET_MEAN, IMAGENET_STD

    b, h, w, _ = images.shape
    p = patch_size
    x = images.astype(jnp.float32) * (1.0 / 255.0)
    if input_norm in ("per_image", "lower_half"):  # the floor keeps a uniform (black) frame finite
        ref = x if input_norm == "per_image" else x[:, h // 2:]
        x = (x - ref.mean((1, 2), keepdims=True)) / (ref.std((1, 2, 3), keepdims=True) + 1e-3)
    elif input_norm == "imagenet":
        x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
    x = x.reshape(b, h // p, p, w // p, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, (h // p) * (w // p), p * p * 3)
    if input_norm == "per_patch":  # the floor keeps a uniform patch finite (and its noise small)
        x = (x - x.mean(-1, keepdims=True)) / (x.std(-1, keepdims=True) + 1e-2)
    t = x @ proj + pos
    mu = t.mean(-1, keepdims=True)
    var = ((t - mu) ** 2).mean(-1, keepdims=True)
    return (t - mu) * jax.lax.rsqrt(var + 1e-6)


@dataclasses.dataclass(frozen=True, eq=False)
class PatchProjEncoder:
    """The `patchproj` encoder: uint8 (B, 224, 224, 3) -> (B, 256, 384) float32, jitted."""

    config: PatchProjConfig = PatchProjConfig()

    pos_interp = "none"
    weights_file = None

    @property
    def name(self) -> str:
        """'patchproj' (ImageNet's input normalisation), 'patchproj_std' (per image),
        'patchproj_lcn' (per patch), 'patchproj_smooth' (per image, smooth filters) or
        'patchproj_ground' (by the image's lower half)."""
        return self.config.name

    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def out_shape(self) -> tuple[int, int]:
        return ((self.config.image_size // self.config.patch_size) ** 2, self.config.dim)

    @functools.cached_property
    def weights_sha256(self) -> str:
        h = hashlib.sha256(_patchproj_arrays(self.config)[0].tobytes())
        if self.config.input_norm != "imagenet":  # another input map is another encoder
            h.update(self.config.input_norm.encode())
        return h.hexdigest()

    def __call__(self, images):
        check_images(images, self.config.image_size)
        proj, pos = _patchproj_arrays(self.config)
        return _patchproj_apply(proj, pos, images, patch_size=self.config.patch_size,
                                input_norm=self.config.input_norm)


def check_images(images, size: int, batch: str = "B") -> None:
    """The encoder protocol's input: uint8 (batch, size, size, 3); ValueError naming what came."""
    if images.ndim != 4 or tuple(images.shape[1:]) != (size, size, 3) or images.dtype != np.uint8:
        raise ValueError(f"images: expected uint8 ({batch}, {size}, {size}, 3), got {images.dtype} {tuple(images.shape)}")


def load(name: str, weights: str | None = None, *, pos_interp: str = "auto"):
    """The encoder called `name` (see ENCODER_NAMES, or 'geomnet'); DINOv2 encoders need `weights`,
    a trained GeomNet its bundle as `weights`.

    Raises InputError for an unknown name, missing weights, or weights `load_encoder` rejects.
    """
    if name in DINOV2_ENCODERS:
        if weights is None:
            raise InputError(f"--weights: encoder {name} needs a weights file (.pth or model.safetensors)")
        from halo_jax.nn.dinov2_weights import load_encoder

        return load_encoder(weights, arch=DINOV2_ENCODERS[name], pos_interp=pos_interp)
    if name in PATCHPROJ_ENCODERS:
        if weights is not None:
            raise InputError(f"--weights: encoder {name} has no weights (got {weights})")
        if pos_interp not in ("auto", "none"):
            raise InputError(f"--pos-interp: encoder {name} has no positional grid to resize (got {pos_interp})")
        return PatchProjEncoder(patchproj_config(name))
    if name == "geomnet":  # a trained GeomNet (halo_jax.nn.geomnet): its bundle is the weights
        if weights is None:
            raise InputError("--weights: encoder geomnet needs its bundle (the benchmark's bundles/geomnet.msgpack)")
        if pos_interp not in ("auto", "none"):
            raise InputError(f"--pos-interp: encoder geomnet has no positional grid to resize (got {pos_interp})")
        from halo_jax.export import load_encoder_bundle

        return load_encoder_bundle(weights)
    raise InputError(f"--encoder: unknown encoder {name!r}; available: {', '.join(ENCODER_NAMES)}, geomnet")
