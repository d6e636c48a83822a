"""Frozen patch features of an episode's frames: `features.npy` + `features.json`.

Computed once per episode (`halo-jax features`), so that every later stage is encoder-free::

    <episode>/
      features.npy    float16 (T, N, D) -- (T, 256, 384) for DINOv2 ViT-S/14 -- memory-mapped
      features.json   {"encoder": "dinov2_vits14", "pos_interp": "official", "shape": [T, N, D],
                       "dtype": "float16", "complete": true, "weights_file": ..., "weights_sha256": ...,
                       "transform": {...}, "num_frames": T}

Each frame goes through DINOv2's evaluation transform (it follows
`dinov2/data/transforms.py: make_classification_eval_transform`): resize the short side to 256
(bicubic, with PIL's antialiasing, as torchvision's `Resize(256)` on a PIL image; long side
`int(256 * long / short)`), then centre-crop 224 x 224 (offsets `round((size - 224) / 2)`), then
the encoder's ImageNet normalisation. A 1280 x 720 SCAND frame becomes 455 x 256, cropped at
(x, y) = (116, 16): `transformed_camera` gives the camera of the cropped image, for trajectory masks.

Writes are resumable and never leave a corrupt file: rows go into `features.partial.npy` (a
memory map) in batches; after each batch is flushed, `features.partial.json` records how many
rows are done (written to a temporary file, then `os.replace`d). A killed run resumes at that
count. Only when all rows are done is the partial file renamed to `features.npy` and
`features.json` written with `"complete": true`. `read_features` refuses anything else.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from halo_jax.data.episode import ARRAY_ERRORS
from halo_jax.errors import InputError

FEATURES_FILE = "features.npy"
META_FILE = "features.json"
PARTIAL_FILE = "features.partial.npy"
PROGRESS_FILE = "features.partial.json"
DTYPE = "float16"


@dataclasses.dataclass(frozen=True)
class EvalTransform:
    """DINOv2's evaluation transform (follows its make_classification_eval_transform)."""

    resize_short: int = 256
    """short side after the bicubic resize, pixels (DINOv2's eval transform: resize_size=256)."""
    crop: int = 224
    """side of the centre crop fed to the encoder, pixels (DINOv2's eval transform: crop_size=224)."""

    def geometry(self, height: int, width: int) -> dict:
        """Sizes and offsets for an (height, width) image: resized_hw, crop_top, crop_left."""
        short, long = (height, width) if height <= width else (width, height)
        new_long = int(self.resize_short * long / short)  # torchvision's rule (truncation)
        rh, rw = (self.resize_short, new_long) if height <= width else (new_long, self.resize_short)
        if min(rh, rw) < self.crop:
            raise InputError(f"transform: resize_short {self.resize_short} is smaller than crop {self.crop}")
        top, left = int(round((rh - self.crop) / 2.0)), int(round((rw - self.crop) / 2.0))
        return {"resized_hw": [rh, rw], "crop_top": top, "crop_left": left, "crop": self.crop}

    def to_json(self, height: int, width: int) -> dict:
        return {"name": "dinov2_eval", "resize_short": self.resize_short, "interpolation": "bicubic (PIL)",
                "image_hw": [int(height), int(width)], **self.geometry(height, width)}


def eval_transform(image: np.ndarray, transform: EvalTransform = EvalTransform()) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (crop, crop, 3) uint8: bicubic resize of the short side, centre crop."""
    from PIL import Image

    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    g = transform.geometry(image.shape[0], image.shape[1])
    rh, rw = g["resized_hw"]
    pil = Image.fromarray(image)
    if (rh, rw) != image.shape[:2]:
        pil = pil.resize((rw, rh), Image.Resampling.BICUBIC)
    out = np.asarray(pil)
    t, l, c = g["crop_top"], g["crop_left"], transform.crop
    return np.ascontiguousarray(out[t:t + c, l:l + c])


def transformed_camera(camera, transform: EvalTransform = EvalTransform()):
    """The CameraConfig of the encoder's input: `camera` after `eval_transform` of its image."""
    return camera.center_cropped(transform.crop, resize=transform.resize_short)


def _write_json(path: Path, obj: dict) -> None:
    from halo_jax.io import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=1), fsync=True)


def _read_json(path: Path) -> dict | None:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError, RecursionError) as err:
        raise InputError(f"{path}: unreadable ({str(err)[:160]})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: not a JSON object")
    return obj


def _feature_meta(encoder, num_frames: int, transform: dict) -> dict:
    """What a feature file's JSON records of its encoder, shape and transform."""
    n, d = encoder.out_shape
    return {"encoder": encoder.name, "pos_interp": encoder.pos_interp,
            "weights_file": os.path.basename(encoder.weights_file) if encoder.weights_file else None,
            "weights_sha256": encoder.weights_sha256, "shape": [int(num_frames), n, d], "dtype": DTYPE,
            "transform": transform, "num_frames": int(num_frames)}


def _identity(meta: dict) -> tuple:
    """What must agree for rows to belong to the same feature array."""
    return (meta.get("encoder"), meta.get("pos_interp"), meta.get("weights_sha256"),
            list(meta.get("shape", [])), meta.get("dtype"), meta.get("transform"))


def _open_partial(path: Path, shape: tuple[int, ...]) -> np.memmap | None:
    try:
        mm = np.lib.format.open_memmap(path, mode="r+")
    except ARRAY_ERRORS:
        return None
    if mm.shape != shape or mm.dtype != np.float16:
        del mm
        return None
    return mm


def write_features(episode, encoder, *, batch: int = 8, transform: EvalTransform = EvalTransform(),
                   force: bool = False, on_frames: Callable[[int], None] | None = None) -> dict:
    """Encode every frame of `episode` (a path or an Episode) into `features.npy`; returns the meta.

    Holds an exclusive lock on the episode directory while it works: a second writer of the same
    episode (another `halo-jax features`) is refused with one line instead of sharing the files.
    See `_write_features` for the rest.
    """
    from halo_jax.data.episode import Episode, read_episode
    from halo_jax.io import Busy, locked

    ep = episode if isinstance(episode, Episode) else read_episode(episode)
    try:
        with locked(ep.path):
            _remove_stale_writes(Path(ep.path))
            return _write_features(ep, encoder, batch=batch, transform=transform, force=force,
                                   on_frames=on_frames)
    except Busy:
        raise InputError(f"{ep.path}: another `halo-jax features` is writing this episode's features; "
                         f"wait for it to finish") from None


def _remove_stale_writes(root: Path) -> None:
    """Temporaries of a killed writer's atomic JSON writes (`.features*.tmp`): under the lock,
    no live writer owns one."""
    for p in root.glob(".features*.tmp"):
        p.unlink(missing_ok=True)


def _write_features(ep, encoder, *, batch: int, transform: EvalTransform, force: bool,
                    on_frames: Callable[[int], None] | None) -> dict:
    """Encode every frame of `ep` into `features.npy` (the lock held); returns the meta.

    Resumes an interrupted run with the same encoder, weights and transform; skips an episode
    whose complete features already match. Complete features of another encoder are replaced
    only with `force`. `on_frames(n)` is called after each batch with the number of frames done.
    Frames are padded to full batches so the encoder compiles once.
    """
    if batch < 1:
        raise InputError(f"--batch: must be >= 1, got {batch}")
    root = Path(ep.path)
    t = len(ep)
    if t == 0:
        raise InputError(f"{root}: episode has no frames")
    h, w = ep.image_hw
    n, d = encoder.out_shape
    if transform.crop != encoder.image_size:
        raise InputError(f"transform: crop {transform.crop} differs from the encoder's input size {encoder.image_size}")
    want = _feature_meta(encoder, t, transform.to_json(h, w))
    final, meta_path = root / FEATURES_FILE, root / META_FILE
    partial, progress_path = root / PARTIAL_FILE, root / PROGRESS_FILE

    old = _read_json(meta_path)
    if old is not None and old.get("complete"):
        if _identity(old) == _identity(want) and final.exists():
            if on_frames:
                on_frames(t)
            return {**old, "skipped": True}
        if not force:
            raise InputError(f"{meta_path}: holds complete {old.get('encoder')} features "
                             f"({old.get('pos_interp')}, weights {str(old.get('weights_sha256'))[:12]}); "
                             f"pass --force to replace them")

    start, mm = 0, None
    try:
        progress = _read_json(progress_path) if partial.exists() else None
    except InputError:  # only ever written via os.replace; treat anything odd as "start over"
        progress = None
    if progress is not None and _identity(progress) == _identity(want):
        mm = _open_partial(partial, (t, n, d))
        if mm is not None:
            start = min(max(int(progress.get("done", 0)), 0), t)
    if mm is None:
        mm = np.lib.format.open_memmap(partial, mode="w+", dtype=np.float16, shape=(t, n, d))
        _write_json(progress_path, {**want, "done": 0})
    if on_frames and start:
        on_frames(start)

    s = encoder.image_size

    def load(lo: int, hi: int) -> np.ndarray:
        imgs = np.zeros((batch, s, s, 3), np.uint8)  # padded: one compiled shape for every batch
        for j, i in enumerate(range(lo, hi)):
            imgs[j] = eval_transform(ep.image(i), transform)
        return imgs

    def finish(lo: int, hi: int, out) -> None:
        with np.errstate(over="ignore"):  # overflow -> inf, reported just below
            rows = np.asarray(out)[: hi - lo].astype(np.float16)
        if not np.all(np.isfinite(rows)):
            raise InputError(f"{want['weights_file'] or encoder.name}: encoder produced non-finite "
                             f"features (frames {lo}-{hi - 1} of {root}); are the weights right?")
        mm[lo:hi] = rows
        mm.flush()
        _write_json(progress_path, {**want, "done": hi})
        if on_frames:
            on_frames(hi - lo)

    try:
        pending = None
        for lo in range(start, t, batch):
            hi = min(lo + batch, t)
            out = encoder(load(lo, hi))  # dispatched asynchronously: the next batch decodes meanwhile
            if pending is not None:
                finish(*pending)
            pending = (lo, hi, out)
        if pending is not None:
            finish(*pending)
    except InputError:
        del mm
        for f in (partial, progress_path):
            f.unlink(missing_ok=True)
        raise
    del mm

    meta = {**want, "complete": True}
    # Order: old meta out, data in, new meta in. A kill between leaves "no meta" (= incomplete).
    meta_path.unlink(missing_ok=True)
    os.replace(partial, final)
    _write_json(meta_path, meta)
    progress_path.unlink(missing_ok=True)
    return meta


def read_features(episode_dir, expect_encoder: str | None = None, *, name: str = "features") -> tuple[np.ndarray, dict]:
    """(features (T, N, D) float16 read-only memmap, meta dict) of a complete feature file.

    `name`: the file stem, `features` (the encoder's, `write_features`) or a feature file written
    beside them (`write_feature_array`, e.g. the benchmark's `privileged_features`).
    Raises InputError naming the file when it is missing, incomplete, inconsistent, or made with
    an encoder other than `expect_encoder` (when given).
    """
    root = Path(episode_dir)
    meta_path = root / f"{name}.json"
    meta = _read_json(meta_path)
    if meta is None:
        if name == "features" and (root / PROGRESS_FILE).exists():
            raise InputError(f"{meta_path}: missing: features are incomplete (an interrupted run; "
                             f"rerun `halo-jax features {root}` to finish)")
        raise InputError(f"{meta_path}: missing (run `halo-jax features {root}` first)")
    if not meta.get("complete"):
        raise InputError(f"{meta_path}: features are incomplete")
    if expect_encoder is not None and meta.get("encoder") != expect_encoder:
        raise InputError(f"{meta_path}: features were made with encoder {meta.get('encoder')!r}, "
                         f"expected {expect_encoder!r}")
    path = root / f"{name}.npy"
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{path}: missing (features.json says complete)") from None
    except ARRAY_ERRORS as err:
        raise InputError(f"{path}: unreadable ({str(err).strip()[:160] or type(err).__name__})") from None
    if arr.dtype != np.float16:
        # The format is float16 (half the disk of float32, DINOv2's own precision is not lost
        # for a frozen-feature reader); anything else was not written by `write_features`.
        raise InputError(f"{path}: {arr.dtype} features; expected {DTYPE} (rerun `halo-jax features "
                         f"{root} --force`)")
    if arr.ndim != 3 or list(arr.shape) != list(meta.get("shape") or []) or str(arr.dtype) != meta.get("dtype"):
        raise InputError(f"{path}: {arr.dtype} {list(arr.shape)} does not match features.json "
                         f"({meta.get('dtype')} {meta.get('shape')})")
    if meta.get("num_frames") is not None and meta.get("num_frames") != arr.shape[0]:
        raise InputError(f"{path}: {arr.shape[0]} rows, features.json says num_frames={meta.get('num_frames')!r}")
    return arr, meta


def write_feature_array(episode_dir, features, encoder, *, name: str, transform: dict) -> dict:
    """Write a whole (T, N, D) feature array computed elsewhere as `<name>.npy` + `<name>.json` in
    `episode_dir`, in `read_features`' format (float16, `complete` meta naming `encoder`);
    returns the meta. A file beside the encoder's own features: `name` "features" is refused.

    Each file is written atomically; the order (old meta out, array in, new meta in) means a
    kill in between leaves no meta, which `read_features` reports as missing.
    """
    from halo_jax.io import atomic_save_npy

    if name == "features":
        raise ValueError("name: 'features' is the encoder's own file (write_features writes it)")
    root = Path(episode_dir)
    arr = np.asarray(features)
    if arr.ndim != 3 or tuple(arr.shape[1:]) != tuple(encoder.out_shape):
        raise InputError(f"{root / (name + '.npy')}: expected (T, {', '.join(map(str, encoder.out_shape))}) "
                         f"features, got {tuple(arr.shape)}")
    with np.errstate(over="ignore"):
        rows = arr.astype(np.float16)
    if not np.all(np.isfinite(rows)):
        raise InputError(f"{root / (name + '.npy')}: non-finite features from {encoder.name}")
    meta = {**_feature_meta(encoder, rows.shape[0], transform), "complete": True}
    meta_path = root / f"{name}.json"
    meta_path.unlink(missing_ok=True)
    atomic_save_npy(root / f"{name}.npy", rows)
    _write_json(meta_path, meta)
    return meta
