"""The preference dataset: episodes' features + answers + recorded actions -> ranked action grids.

For every answered frame t of every episode:

* reference a*_t = the recorded (v_t, omega_t), or on a danger frame the annotator's corrective
  action (a danger frame without one is skipped: its recorded action is what led into danger,
  so it cannot be ranked first);
* actions (25, 2) = `action_grid(a*_t)` (the 5 x 5 grid, reference at index 12);
* ranking (25,) = `preference_ranking(...)` (reference first, then P(v, omega | U) descending);
* targets (25,) = `preference_scores(...)` = lambda(U) P(v, omega | U), the focal term's target.

With `DatasetConfig.danger_recorded_last` (ours, off) a danger frame's least preferred candidate
is replaced by the recorded action, which the annotator flagged as leading into danger, and the
ranking and targets are those of the changed set; the reference still ranks first.

Features stay in their memory-mapped files (`features.npy`, float16 (T, 256, 384)); the dataset
holds only the index (episode, frame) of each usable frame. The validation split is by episode
(no frame of a validation episode is trained on), fixed by the seed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import flax.struct
import numpy as np

from halo_jax.data.split import split_episodes
from halo_jax.errors import InputError
from halo_jax.nn.reward_model import ActionGridConfig, RewardModelConfig

__all__ = ["DatasetConfig", "PreferenceDataset", "load_preference_dataset", "preference_targets"]


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """How episodes become a preference dataset.

    Attributes:
      val_fraction: share of episodes held out for validation (paper: 20%).
      seed: seed of the by-episode split (ours: 0).
      grid: the candidate action grid around each reference (see `ActionGridConfig`).
      nan_check_chunk: frames read at a time when scanning features for NaN (ours: 256).
      danger_recorded_last: on a danger frame, put the recorded action in place of the grid's
        least preferred candidate (ours, off: the paper's grid around the corrective action
        only). Its ranking and targets are the changed set's, so it ranks at or near the end.
        A frame whose recorded action lies within half a grid step of the corrective one on both
        axes keeps its grid.
    """

    val_fraction: float = 0.2
    seed: int = 0
    grid: ActionGridConfig = ActionGridConfig()
    nan_check_chunk: int = 256
    danger_recorded_last: bool = False

    def to_dict(self) -> dict:
        """As `dataclasses.asdict`, leaving `danger_recorded_last` out when off, so configs
        written before the option existed compare equal."""
        d = dataclasses.asdict(self)
        if not self.danger_recorded_last:
            del d["danger_recorded_last"]
        return d


def preference_targets(references, answers, grid: ActionGridConfig = ActionGridConfig(), recorded=None):
    """Action grids, rankings and Pref targets for a batch of frames (host call, jitted inside).

    Args:
      references: (N, 2) reference actions; answers: (N, 5) bool [left, right, dec, acc, danger].
      recorded: None, or (N, 2) recorded actions: on each danger frame whose recorded action is
        more than half a grid step from the reference on either axis, it replaces the grid's
        last-ranked candidate, and the frame's ranking and targets are the changed set's
        (`DatasetConfig.danger_recorded_last`).
    Returns:
      actions (N, A, 2) float32, rankings (N, A) int32, targets (N, A) float32 as NumPy arrays.
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.preferences import preference_ranking, preference_scores

    kw = dict(v_res=grid.v_res, w_res=grid.w_res)

    def ranked(acts, ref, ans):
        return (acts, preference_ranking(acts, ref, ans[:4], ans[4], **kw),
                preference_scores(acts, ref, ans[:4], ans[4], **kw))

    @jax.jit
    def one(ref, ans, rec):
        acts, rank, pref = ranked(grid.actions(ref), ref, ans)
        if rec is None:
            return acts, rank, pref
        apart = (jnp.abs(rec[0] - ref[0]) > 0.5 * grid.v_res) | (jnp.abs(rec[1] - ref[1]) > 0.5 * grid.w_res)
        changed = ranked(acts.at[rank[-1]].set(rec), ref, ans)
        return jax.tree.map(lambda c, a: jnp.where(ans[4] & apart, c, a), changed, (acts, rank, pref))

    if len(references) == 0:
        a = grid.size
        return (np.zeros((0, a, 2), np.float32), np.zeros((0, a), np.int32), np.zeros((0, a), np.float32))
    rec = None if recorded is None else jnp.asarray(recorded, jnp.float32)
    acts, rank, pref = jax.vmap(one, in_axes=(0, 0, None if rec is None else 0))(
        jnp.asarray(references, jnp.float32), jnp.asarray(answers, bool), rec)
    return np.asarray(acts), np.asarray(rank, np.int32), np.asarray(pref, np.float32)


class RewardBatch(flax.struct.PyTreeNode):
    """B frames of preference data, a pytree (host or device arrays).

    features: (B, P, d_e) float16 patch features; actions: (B, A, 2) the action grid (v m/s,
    omega rad/s); rankings: (B, A) int32 best first; targets: (B, A) float32 lambda x P.
    """

    features: Any
    actions: Any
    rankings: Any
    targets: Any

    @property
    def size(self) -> int:
        return int(self.actions.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class PreferenceDataset:
    """Usable frames of a set of episodes, with their supervision.

    Attributes:
      episodes: the episode directories, in the order given.
      features: per episode, its (T_e, 256, 384) float16 memory-mapped feature array.
      encoder: the encoder name every episode's features.json records.
      episode_index: (N,) int32, which episode each usable frame is from.
      frame_index: (N,) int32, the frame within that episode.
      references: (N, 2) float32 reference actions.
      answers: (N, 5) bool.
      actions: (N, A, 2) float32 candidate grids; rankings (N, A) int32; targets (N, A) float32.
      is_val: (N,) bool, True for frames of validation episodes.
      val_episodes: indices of the validation episodes.
      skipped_danger: danger frames skipped for want of a corrective action.
    """

    episodes: tuple[Path, ...]
    features: tuple[np.ndarray, ...]
    encoder: str
    episode_index: np.ndarray
    frame_index: np.ndarray
    references: np.ndarray
    answers: np.ndarray
    actions: np.ndarray
    rankings: np.ndarray
    targets: np.ndarray
    is_val: np.ndarray
    val_episodes: tuple[int, ...]
    skipped_danger: int = 0

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])

    @property
    def train_indices(self) -> np.ndarray:
        return np.flatnonzero(~self.is_val)

    @property
    def val_indices(self) -> np.ndarray:
        return np.flatnonzero(self.is_val)

    def gather_features(self, rows) -> np.ndarray:
        """(k,) dataset rows -> (k, 256, 384) float16, read from the memory maps."""
        rows = np.asarray(rows)
        out = np.empty((rows.shape[0],) + self.features[0].shape[1:], self.features[0].dtype)
        ep, fr = self.episode_index[rows], self.frame_index[rows]
        for e in np.unique(ep):
            sel = np.flatnonzero(ep == e)
            order = np.argsort(fr[sel])  # ascending reads are kinder to the page cache
            out[sel[order]] = self.features[e][fr[sel][order]]
        return out

    def batch(self, rows) -> "RewardBatch":
        """Host batch for dataset rows."""
        rows = np.asarray(rows)
        return RewardBatch(features=self.gather_features(rows), actions=self.actions[rows],
                           rankings=self.rankings[rows], targets=self.targets[rows])

    def split_arrays(self, split: str) -> "RewardBatch":
        """The whole 'train' or 'val' split as host arrays (for the in-graph data path)."""
        rows = self.train_indices if split == "train" else self.val_indices
        return self.batch(rows)

    def summary(self) -> dict:
        return {"episodes": len(self.episodes), "frames": len(self), "train_frames": int((~self.is_val).sum()),
                "val_frames": int(self.is_val.sum()), "val_episodes": [str(self.episodes[i]) for i in self.val_episodes],
                "skipped_danger_without_corrective": self.skipped_danger, "encoder": self.encoder}


def load_preference_dataset(episode_dirs: Sequence, model: RewardModelConfig = RewardModelConfig(),
                            config: DatasetConfig = DatasetConfig(), *, features: str = "features") -> PreferenceDataset:
    """Assemble the preference dataset from episode directories.

    Each episode needs `meta.json` + odometry (read_episode), `answers.json` (read_answers; an
    episode without answers contributes no frames) and `features.npy`/`features.json`
    (read_features) made by the encoder `model.encoder` names; `features` names another feature
    file of the episodes (`<features>.npy`, e.g. the benchmark's `privileged_features`).

    Raises:
      InputError (naming the file) for features from another encoder, feature/answer/episode
      lengths that disagree, wrong feature shapes, NaN features or actions on a used frame, and an
      empty train or validation split.
    """
    from halo_jax.data.answers import read_answers
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features

    dirs = tuple(Path(d) for d in episode_dirs)
    if not dirs:
        raise InputError("episodes: none given")
    feats, ep_idx, fr_idx, refs, answers, recs = [], [], [], [], [], []
    skipped = 0
    for e, d in enumerate(dirs):
        episode = read_episode(d)
        t = len(episode)
        ans = read_answers(d, num_frames=t)
        f, meta = read_features(d, name=features)
        where, npy = d / f"{features}.json", d / f"{features}.npy"
        enc = meta.get("encoder")
        if enc != model.encoder:
            raise InputError(f"{where}: features were made by encoder {enc!r}, but the model expects {model.encoder!r}")
        if f.ndim != 3 or f.shape[0] != t:
            raise InputError(f"{npy}: {f.shape[0] if f.ndim else 0} feature frames for an episode of {t} frames")
        if f.shape[1:] != (model.num_patches, model.feature_dim):
            raise InputError(f"{npy}: patch features of shape {tuple(f.shape[1:])}, the model expects "
                             f"({model.num_patches}, {model.feature_dim})")
        danger = ans.answers[:, 4]
        corr_ok = np.all(np.isfinite(ans.corrective), axis=-1)
        use = ans.answered & (~danger | corr_ok)
        skipped += int(np.sum(ans.answered & danger & ~corr_ok))
        frames = np.flatnonzero(use)
        recorded = np.stack([episode.v, episode.omega], axis=-1).astype(np.float32)
        ref = np.where((danger & corr_ok)[:, None], np.nan_to_num(ans.corrective), recorded)[frames]
        bad = ~np.all(np.isfinite(ref), axis=-1)
        if bad.any():
            raise InputError(f"{d / 'odometry.npz'}: v/omega is NaN or inf at answered frame {int(frames[bad][0])}")
        for s in range(0, len(frames), config.nan_check_chunk):
            chunk = frames[s:s + config.nan_check_chunk]
            finite = np.isfinite(np.asarray(f[chunk], np.float32)).reshape(len(chunk), -1).all(axis=1)
            if not finite.all():
                raise InputError(f"{npy}: NaN or inf features at frame {int(chunk[~finite][0])}")
        feats.append(f)
        ep_idx.append(np.full(len(frames), e, np.int32))
        fr_idx.append(frames.astype(np.int32))
        refs.append(ref)
        recs.append(recorded[frames])
        answers.append(ans.answers[frames])

    val_eps = split_episodes(len(dirs), config.val_fraction, config.seed)
    if config.val_fraction > 0 and len(dirs) < 2:
        raise InputError(f"episodes: a {config.val_fraction:.0%} validation split by episode needs at least 2 "
                         f"episodes, got {len(dirs)}")
    ep_idx = np.concatenate(ep_idx)
    is_val = np.isin(ep_idx, np.asarray(val_eps, np.int32))
    if not (~is_val).any():
        raise InputError("episodes: the training split is empty (no answered frame in the training episodes)")
    if val_eps and not is_val.any():
        raise InputError("episodes: the validation split is empty (no answered frame in the validation episodes "
                         + ", ".join(str(dirs[i]) for i in val_eps) + ")")
    refs = np.concatenate(refs).astype(np.float32)
    answers = np.concatenate(answers).astype(bool)
    recorded = np.concatenate(recs).astype(np.float32) if config.danger_recorded_last else None
    actions, rankings, targets = preference_targets(refs, answers, config.grid, recorded)
    return PreferenceDataset(
        episodes=dirs, features=tuple(feats), encoder=model.encoder, episode_index=ep_idx,
        frame_index=np.concatenate(fr_idx), references=refs, answers=answers, actions=actions,
        rankings=rankings, targets=targets, is_val=is_val, val_episodes=val_eps, skipped_danger=skipped)
