"""Small synthetic episodes for the reward tests: frames, odometry, answers and features on disk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from halo_jax.data.answers import Answers, write_answers
from halo_jax.data.episode import write_episode


def write_features_file(episode_dir, features, encoder="dinov2_vits14") -> None:
    """features.npy + features.json in `halo_jax.data.features`' documented format."""
    d = Path(episode_dir)
    feats = np.asarray(features, np.float16)
    np.save(d / "features.npy", feats)
    (d / "features.json").write_text(json.dumps({
        "encoder": encoder, "pos_interp": "official", "shape": list(feats.shape), "dtype": "float16",
        "complete": True, "num_frames": int(feats.shape[0])}))


def make_episode(root, name, t=6, *, seed=0, answered=None, danger=(), corrective=None, features=None,
                 encoder="dinov2_vits14", image_hw=(72, 128)) -> Path:
    """An episode of `t` frames with recorded v/omega, answers and random (or given) features."""
    rng = np.random.default_rng(seed)
    d = Path(root) / name
    stamps = np.arange(t) * 0.1
    v = rng.uniform(0.4, 1.2, t)
    omega = rng.uniform(-0.5, 0.5, t)
    pose = np.zeros((t, 3))
    images = [np.full(image_hw + (3,), 40 + 10 * i % 200, np.uint8) for i in range(t)]
    write_episode(d, stamps=stamps, pose=pose, v=v, omega=omega, images=images, meta={"source": "test"})
    ans = Answers.empty(t)
    answered = np.ones(t, bool) if answered is None else np.asarray(answered, bool)
    a = rng.random((t, 5)) < 0.5
    a[:, 4] = False
    for i in danger:
        a[i, 4] = True
    a[~answered] = False
    corr = np.full((t, 2), np.nan, np.float32)
    if corrective is not None:
        for i, c in corrective.items():
            corr[i] = c
    write_answers(d, Answers(answered=answered, answers=a, corrective=corr))
    if features is None:
        features = rng.normal(size=(t, 256, 384)).astype(np.float16)
    write_features_file(d, features, encoder)
    return d


def free_side_frames(n, seed, model, *, speeds=(0.45,), yaw_rate=0.15, noise=0.6):
    """Synthetic frames whose patch features say which side is free, as arrays for a dataset.

    Each frame's reference turns right / goes straight / turns left (omega = -yaw_rate, 0,
    +yaw_rate rad/s, chosen at random) at a speed from `speeds`. The patches its trajectory mask
    covers (the 32 x 32 mask max-pooled 2 x 2 onto the 16 x 16 patch grid, row-major, as the mask
    CNN pools it) carry a 'free' code plus a 'far' code growing with distance up the image; every
    other patch carries a 'blocked' code; then Gaussian noise. The defaults keep every other
    candidate's pooled mask >= 12 patches away from the reference's (sharper turns leave the view
    and make several candidates' masks identical, which no model could tell apart).

    Returns (references (n, 2) float32, features (n, 256, feature_dim) float16).
    """
    import jax.numpy as jnp

    from halo_jax.geometry import trajectory_masks
    from halo_jax.nn.reward_model import model_camera

    rng = np.random.default_rng(seed)
    side = rng.integers(0, 3, n)
    v = rng.choice(np.asarray(speeds, np.float64), n)
    refs = np.stack([v, (side - 1) * yaw_rate], -1).astype(np.float32)
    m = np.asarray(trajectory_masks(jnp.asarray(refs), model_camera(model)))
    gh, gw = m.shape[1] // 2, m.shape[2] // 2
    free = m.reshape(n, gh, 2, gw, 2).max(axis=(2, 4)).reshape(n, gh * gw)
    far = free * (1.0 - np.repeat(np.arange(gh), gw)[None] / gh)
    basis = np.random.default_rng(7).normal(size=(3, model.feature_dim))
    basis /= np.linalg.norm(basis, axis=1, keepdims=True)
    feats = 3 * (free[..., None] * basis[0] + 3 * far[..., None] * basis[1] + 3 * (1 - free)[..., None] * basis[2])
    feats += noise * rng.normal(size=feats.shape) / np.sqrt(model.feature_dim)
    return refs, feats.astype(np.float16)


def write_free_side_episode(root, name, n, seed, model, **kw) -> Path:
    """An episode of `free_side_frames`: recorded v/omega = the references, no answers given."""
    refs, feats = free_side_frames(n, seed, model, **kw)
    d = Path(root) / name
    write_episode(d, stamps=np.arange(n) * 0.1, pose=np.zeros((n, 3)), v=refs[:, 0], omega=refs[:, 1],
                  images=[np.zeros((36, 64, 3), np.uint8)] * n, meta={"source": "test"})
    write_answers(d, Answers(np.ones(n, bool), np.zeros((n, 5), bool), np.full((n, 2), np.nan, np.float32)))
    write_features_file(d, feats)
    return d
