"""GeomNet (ours): a small camera encoder trained on the simulator's geometry.

The paper's encoder is DINOv2, whose patch tokens carry depth and semantics learnt from a
large image corpus. No weights can be downloaded here, and the built-in `patchproj` encoders
are fixed random projections of the pixels: they see colour and texture, not what a surface is
or how far away it is. GeomNet stands in for a pretrained encoder: it is trained, in the
benchmark's `encoder` stage, on the training drives' frames to predict each patch's privileged
features (`halo_jax.sim.privileged`: four depth statistics and the nine-class surface
histogram) from the pixels alone. Its output has that format, (P, FEATURE_DIM) per image, so
the reward model and the networks read estimates of the features the privileged rung reads
exactly. At test time it reads the camera image only. Its training reads the renderer's
geometry of the training drives (never of the evaluation scenarios), as a pretrained encoder's
training read data from elsewhere; a table built on it says so.

    image uint8 (B, S, S, 3) ──standardised by its own mean and std──▶ 14 x 14 patches
        (B, g, g, 588) ──Dense width, ReLU──▶ ++ patch (row, col) in [-1, 1]
        ──context_layers x (3 x 3 conv over the patch grid, ReLU)──▶ ──Dense 13──▶
        sigmoid(4 depth statistics) ++ softmax(9 class shares)        (B, g g, 13)

The loss is `depth_weight` x the squared error of the depth statistics plus the cross-entropy
of the class shares (soft targets: the patch's class histogram).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import time
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.nn.encoders import check_images

__all__ = ["GEOMNET_ENCODER", "GeomNetConfig", "GeomNet", "GeomNetEncoder", "fit_geomnet", "geomnet_metrics"]

GEOMNET_ENCODER = "geomnet"
N_DEPTH = 4  # = halo_jax.sim.privileged.N_DEPTH_STATS
N_CLASSES = 9  # = halo_jax.sim.privileged.N_CLASSES
GLASS = 6  # = halo_jax.sim.render.GLASS


@dataclasses.dataclass(frozen=True)
class GeomNetConfig:
    """GeomNet's shape and training (all values ours).

    Attributes:
      image_size: side of the (square) input crop (px; the preset's `image_px`).
      patch_px: pixels per patch side (14: DINOv2's /14 patches, as `patchproj` and the
        privileged features).
      width: channels of the patch embedding and the context convolutions (64).
      context_layers: 3 x 3 convolutions over the patch grid (3: each patch sees the patches
        up to 3 away, which a wall or a pane spans).
      steps: Adam updates (3,000 of 64 frames: ~23 epochs of the standard preset's ~8,300
        training frames; measured on those drives, the held-out loss had levelled by then).
      batch_size: frames per update (64).
      lr: Adam's learning rate (1e-3).
      depth_weight: weight of the depth statistics' squared error against the class
        cross-entropy (10: the two are then of one size at the start).
      chunk: updates per logged row (100; progress is reported after each); `steps` is a
        multiple of it.
    """

    image_size: int = 112
    patch_px: int = 14
    width: int = 64
    context_layers: int = 3
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    depth_weight: float = 10.0
    chunk: int = 100

    def __post_init__(self):
        for name in ("image_size", "patch_px", "width", "steps", "batch_size", "chunk"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"GeomNetConfig.{name}: expected an integer >= 1, got {v!r}")
        if not (isinstance(self.context_layers, int) and self.context_layers >= 0):
            raise ValueError(f"GeomNetConfig.context_layers: expected an integer >= 0, got {self.context_layers!r}")
        if self.steps % self.chunk:
            raise ValueError(f"GeomNetConfig.steps: {self.steps} is not a multiple of chunk {self.chunk}")
        if self.image_size % self.patch_px:
            raise ValueError(f"GeomNetConfig.image_size: {self.image_size} is not a multiple of patch_px {self.patch_px}")
        for name in ("lr", "depth_weight"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"GeomNetConfig.{name}: expected a number > 0, got {getattr(self, name)!r}")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_px

    @property
    def out_shape(self) -> tuple[int, int]:
        return (self.grid * self.grid, N_DEPTH + N_CLASSES)


class GeomNet(nn.Module):
    """uint8 images (B, S, S, 3) -> raw outputs (B, P, 13): depth logits (4), class logits (9)."""

    config: GeomNetConfig = GeomNetConfig()

    @nn.compact
    def __call__(self, images):
        c = self.config
        x = images.astype(jnp.float32) / 255.0
        mean = x.mean(axis=(1, 2, 3), keepdims=True)
        std = x.std(axis=(1, 2, 3), keepdims=True) + 1e-3
        x = (x - mean) / std
        b, g, k = x.shape[0], c.grid, c.patch_px
        x = x.reshape(b, g, k, g, k, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, g, g, k * k * 3)
        x = nn.relu(nn.Dense(c.width, name="embed")(x))
        r = jnp.linspace(-1.0, 1.0, g)
        pos = jnp.stack(jnp.meshgrid(r, r, indexing="ij"), -1)  # (g, g, 2): row, column
        x = jnp.concatenate([x, jnp.broadcast_to(pos, (b, g, g, 2))], -1)
        for i in range(c.context_layers):
            x = nn.relu(nn.Conv(c.width, (3, 3), name=f"context_{i}")(x))
        return nn.Dense(N_DEPTH + N_CLASSES, name="head")(x).reshape(b, g * g, N_DEPTH + N_CLASSES)


def features_of(outputs):
    """Raw outputs (..., 13) -> features in the privileged format: sigmoid depth, softmax classes."""
    return jnp.concatenate([jax.nn.sigmoid(outputs[..., :N_DEPTH]), jax.nn.softmax(outputs[..., N_DEPTH:])], -1)


def _loss(params, module: GeomNet, images, targets):
    out = module.apply({"params": params}, images)
    depth = jnp.mean((jax.nn.sigmoid(out[..., :N_DEPTH]) - targets[..., :N_DEPTH]) ** 2)
    classes = -jnp.mean(jnp.sum(targets[..., N_DEPTH:] * jax.nn.log_softmax(out[..., N_DEPTH:]), -1))
    return module.config.depth_weight * depth + classes, (depth, classes)


@functools.lru_cache(maxsize=4)
def _predict_fn(config: GeomNetConfig):
    module = GeomNet(config)
    return jax.jit(lambda params, images: features_of(module.apply({"params": params}, images)))


@functools.lru_cache(maxsize=4)
def _train_fns(config: GeomNetConfig):
    import optax  # training only: the encoder itself needs no optimiser

    module = GeomNet(config)
    opt = optax.adam(config.lr)

    @jax.jit
    def run_step(params, opt_state, key, images, targets):
        idx = jax.random.randint(key, (config.batch_size,), 0, images.shape[0])
        (loss, (depth, classes)), grads = jax.value_and_grad(_loss, has_aux=True)(
            params, module, images[idx], targets[idx])
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, jnp.stack([loss, depth, classes])

    return module, opt, run_step


def fit_geomnet(images, targets, config: GeomNetConfig = GeomNetConfig(), *, key=None,
                on_chunk: Callable[[int, dict], None] | None = None) -> tuple[dict, list[dict]]:
    """Train GeomNet on uint8 frames (N, S, S, 3) and their privileged features (N, P, 13).

    Returns (params, history): one row per `chunk` updates with the mean loss, depth error and
    class cross-entropy over them. `on_chunk(updates, row)` is called after each chunk."""
    images = np.asarray(images)
    targets = np.asarray(targets, np.float32)
    s = config.image_size
    check_images(images, s, batch="N")
    if targets.shape != (images.shape[0], *config.out_shape):
        raise ValueError(f"targets: expected {(images.shape[0], *config.out_shape)}, got {targets.shape}")
    module, opt, run_step = _train_fns(config)
    key = jax.random.key(0) if key is None else key
    init_key, key = jax.random.split(key)
    params = module.init(init_key, jnp.zeros((1, s, s, 3), jnp.uint8))["params"]
    opt_state = opt.init(params)
    imgs, tgts = jnp.asarray(images), jnp.asarray(targets)
    history = []
    t0 = time.perf_counter()
    # One compiled update per call: a `lax.scan` over the updates, with the data set a loop
    # invariant, ran tens of times slower on XLA:CPU (docs/encoder.md has the figures).
    for done in range(config.chunk, config.steps + 1, config.chunk):
        rows = []
        for k in jax.random.split(jax.random.fold_in(key, done), config.chunk):
            params, opt_state, row = run_step(params, opt_state, k, imgs, tgts)
            rows.append(row)
        row = np.asarray(jnp.stack(rows)).mean(0)
        row = {"updates": done, "loss": float(row[0]), "depth_mse": float(row[1]), "class_xent": float(row[2]),
               "wall_s": time.perf_counter() - t0}
        history.append(row)
        if on_chunk is not None:
            on_chunk(config.chunk, row)
    return jax.tree.map(np.asarray, params), history


def geomnet_metrics(predicted, targets, max_depth_m: float) -> dict:
    """Per-patch agreement of predicted and true privileged features (N, P, 13): the mean depth's
    absolute error (m), the share of patches whose largest class is the true one, and the glass
    patches' recall and precision (a patch is glass when glass is its largest class)."""
    p, t = np.asarray(predicted, np.float32), np.asarray(targets, np.float32)
    pc, tc = p[..., N_DEPTH:].argmax(-1), t[..., N_DEPTH:].argmax(-1)
    pg, tg = pc == GLASS, tc == GLASS
    return {"depth_mae_m": float(np.abs(p[..., 0] - t[..., 0]).mean() * max_depth_m),
            "class_accuracy": float((pc == tc).mean()),
            "glass_patches": int(tg.sum()),
            "glass_recall": float((pg & tg).sum() / tg.sum()) if tg.any() else None,
            "glass_precision": float((pg & tg).sum() / pg.sum()) if pg.any() else None}


class GeomNetEncoder:
    """A trained GeomNet as a frozen encoder: uint8 (B, S, S, 3) -> (B, P, 13) float32, jitted
    (the encoder protocol of `halo_jax.nn.encoders`)."""

    name = GEOMNET_ENCODER
    pos_interp = "none"

    def __init__(self, params, config: GeomNetConfig, weights_file: str | None = None):
        self.config = config
        self.params = jax.tree.map(jnp.asarray, params)
        self.weights_file = weights_file
        self._predict = _predict_fn(config)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def out_shape(self) -> tuple[int, int]:
        return self.config.out_shape

    @functools.cached_property
    def weights_sha256(self) -> str:
        h = hashlib.sha256(repr(dataclasses.asdict(self.config)).encode())
        for leaf in jax.tree.leaves(self.params):
            h.update(np.asarray(leaf, np.float32).tobytes())
        return h.hexdigest()

    def __call__(self, images):
        check_images(images, self.config.image_size)
        return self._predict(self.params, images)
