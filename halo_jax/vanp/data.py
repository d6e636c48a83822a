"""VANP's samples from episodes: image histories, future waypoints, goal frames and goals.

Every frame t of an episode with `pred_len` frames after it is one sample:

* history: the frames t - (H-1) s, ..., t - s, t (s = history_stride), rows of one frame bank;
  before the episode's first frame the first frame is repeated (the closed loop fills its
  history the same way at the start of a trial);
* waypoints: the recorded positions of frames t+1 .. t+P in the robot frame of t (m), VANP's
  'xy' actions;
* goal frame: frame t+P, the image the pre-training aligns the history with (VANP's future frame);
* goal: the hindsight goal of t (`halo_jax.rl.goals`, the policies' goals, same config and seed)
  in the robot frame as (distance m, bearing rad), what the downstream policy is given;
* temporal: the time from t until the recording first comes within the goal tolerance of that
  goal (or is nearest to it), in units of `temporal_scale_s` (VANP's temporal-distance target).

The validation split is by episode, with the rule every other training uses
(`halo_jax.data.split`). Frames are brought to the model's size by `resize_frames`, the same
jitted function the closed-loop policy applies to its camera image.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from halo_jax.data.split import validation_mask
from halo_jax.errors import InputError

__all__ = ["VANPData", "resize_frames", "build_vanp_data", "load_vanp_data"]

#: Fields of one split (host arrays, see the module docstring).
SAMPLE_FIELDS = ("history", "goal_frame", "waypoints", "goal", "temporal", "episode")


def resize_frames(frames, hw: tuple[int, int]):
    """(..., H, W, 3) uint8 -> (..., h, w, 3) uint8: antialiased bilinear resize, rounded.

    Used on the training frames and on the closed loop's camera image alike, so both see the
    same pixels for the same view.
    """
    import jax
    import jax.numpy as jnp

    frames = jnp.asarray(frames)
    if tuple(frames.shape[-3:-1]) == tuple(hw):
        return frames.astype(jnp.uint8)
    out = jax.image.resize(frames.astype(jnp.float32), frames.shape[:-3] + tuple(hw) + (3,), method="linear",
                           antialias=True)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


@dataclasses.dataclass(frozen=True, eq=False)
class VANPData:
    """A VANP data set: one frame bank and the train / validation samples over it.

    Attributes:
      frames: (F, h, w, 3) uint8, every frame of every episode at the model's size.
      train, val: dicts of host arrays, each with `SAMPLE_FIELDS`: history (N, H) int32 rows,
        goal_frame (N,) int32, waypoints (N, P, 2) float32 m, goal (N, 2) float32 (m, rad),
        temporal (N,) float32, episode (N,) int32.
      meta: provenance (episodes, validation episodes, sizes).
    """

    frames: np.ndarray
    train: dict
    val: dict
    meta: dict

    def __len__(self) -> int:
        return int(self.train["history"].shape[0] + self.val["history"].shape[0])


def _frame_period(episode) -> float:
    d = np.diff(np.asarray(episode.stamps, np.float64))
    return float(np.median(d)) if d.size else float("nan")


def _episode_samples(episode, e: int, offset: int, config, tconfig, rng) -> dict:
    from halo_jax.rl.goals import goal_in_frame, hindsight_goals

    t_len = len(episode)
    p, h, s = config.pred_len, config.history, config.history_stride
    pose = np.asarray(episode.pose, np.float64)
    stamps = np.asarray(episode.stamps, np.float64)
    if not (np.isfinite(pose).all() and np.isfinite(stamps).all()):
        raise InputError(f"{episode.path}: odometry has non-finite values")
    goals, _ = hindsight_goals(pose, tconfig, rng)  # (T-1, 2): drawn for every frame, as the policies'
    n = t_len - p
    if n <= 0:
        return {k: np.zeros((0,) + shape, dt) for k, shape, dt in (
            ("history", (h,), np.int32), ("goal_frame", (), np.int32), ("waypoints", (p, 2), np.float32),
            ("goal", (2,), np.float32), ("temporal", (), np.float32), ("episode", (), np.int32))}
    t = np.arange(n)
    back = s * (h - 1 - np.arange(h))
    history = offset + np.maximum(t[:, None] - back[None, :], 0)
    ahead = t[:, None] + 1 + np.arange(p)[None, :]  # (n, P) frames t+1 .. t+P
    wp, _ = goal_in_frame(pose[ahead, :2], np.broadcast_to(pose[t][:, None, :], (n, p, 3)))
    g = goals[t]
    _, polar = goal_in_frame(g, pose[t])
    # Time until the recording reaches the goal: its first frame after t within the tolerance,
    # else the frame after t nearest to it.
    dist = np.hypot(pose[None, :, 0] - g[:, 0:1], pose[None, :, 1] - g[:, 1:2])  # (n, T)
    after = np.arange(t_len)[None, :] > t[:, None]
    within = after & (dist <= tconfig.goal_tolerance_m)
    nearest = np.argmin(np.where(after, dist, np.inf), axis=1)
    first = np.where(within.any(1), np.argmax(within, axis=1), nearest)
    temporal = (stamps[first] - stamps[t]) / config.temporal_scale_s
    return {"history": history.astype(np.int32), "goal_frame": (offset + t + p).astype(np.int32),
            "waypoints": wp.astype(np.float32), "goal": polar.astype(np.float32),
            "temporal": temporal.astype(np.float32), "episode": np.full((n,), e, np.int32)}


def build_vanp_data(episodes: Sequence, config, tconfig=None, *, transform=None,
                    progress: Callable[[int], None] | None = None, batch: int = 64) -> VANPData:
    """Episodes (`halo_jax.data.episode.Episode`) -> `VANPData` for a `VANPConfig`.

    Args:
      episodes: the training drives.
      config: the `VANPConfig` (image size, history, pred_len, frame_dt_s).
      tconfig: the policies' `TransitionConfig` (hindsight goals, validation split; default its defaults).
      transform: a `halo_jax.data.features.EvalTransform` applied to every frame before the
        resize (the benchmark's encoder view, which its closed loop renders), or None for the
        whole frame.
      progress: called with the number of frames after each episode's frames are read.
    Raises:
      InputError when no episode yields a sample, when odometry is not finite, or when the
      frames' period differs from `config.frame_dt_s` by more than 20 %.
    """
    import jax

    from halo_jax.data.features import eval_transform
    from halo_jax.rl.transitions import TransitionConfig

    tconfig = TransitionConfig() if tconfig is None else tconfig
    if len(episodes) == 0:
        raise InputError("episodes: none given")
    rng = np.random.default_rng(tconfig.seed)
    resize = jax.jit(lambda x: resize_frames(x, config.image_hw))
    banks, parts, offset = [], [], 0
    for e, ep in enumerate(episodes):
        period = _frame_period(ep)
        if np.isfinite(period) and abs(period - config.frame_dt_s) > 0.2 * config.frame_dt_s:
            raise InputError(f"{ep.path}: frames are {period:.3g} s apart; the VANP config's frame_dt_s is "
                             f"{config.frame_dt_s:g} s")
        imgs = []
        for i in range(len(ep)):
            im = ep.image(i)
            imgs.append(eval_transform(im, transform) if transform is not None else im)
        if imgs:
            stack = np.stack(imgs)
            for i in range(0, len(stack), batch):
                # Every chunk padded to `batch` frames: one compiled resize, whatever the lengths.
                chunk = stack[i:i + batch]
                full = np.concatenate([chunk, np.zeros((batch - len(chunk),) + chunk.shape[1:], chunk.dtype)])
                banks.append(np.asarray(resize(full))[:len(chunk)])
        parts.append(_episode_samples(ep, e, offset, config, tconfig, rng))
        offset += len(ep)
        if progress is not None:
            progress(len(ep))
    allp = {k: np.concatenate([p[k] for p in parts], 0) for k in SAMPLE_FIELDS}
    if not len(allp["history"]):
        raise InputError(f"episodes: none has more than pred_len ({config.pred_len}) frames; no VANP sample")
    val_eps = validation_mask(len(episodes), tconfig.val_fraction, tconfig.seed)
    is_val = val_eps[allp["episode"]]
    frames = np.concatenate(banks, 0)
    meta = {"episodes": [str(ep.path) for ep in episodes],
            "val_episodes": [str(episodes[i].path) for i in np.flatnonzero(val_eps)],
            "frames": int(frames.shape[0]), "image_hw": list(config.image_hw),
            "transform": None if transform is None else dataclasses.asdict(transform)}
    return VANPData(frames=frames, train={k: v[~is_val] for k, v in allp.items()},
                    val={k: v[is_val] for k, v in allp.items()}, meta=meta)


def load_vanp_data(episode_dirs: Sequence, config, tconfig=None, *, transform=None,
                   progress: Callable[[int], None] | None = None) -> VANPData:
    """`build_vanp_data` of the episode directories (InputError on a damaged episode)."""
    from halo_jax.data.episode import read_episode

    return build_vanp_data([read_episode(d) for d in episode_dirs], config, tconfig, transform=transform,
                           progress=progress)
