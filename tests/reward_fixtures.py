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
