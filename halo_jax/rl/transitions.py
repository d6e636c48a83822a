"""Offline transitions from episodes: the containers, and episodes -> relabelled transitions.

Every frame t < T-1 of an episode yields one transition (s_t, a_t, r_t, s_t+1, done_t):

* state: the frame's patch features (an index into a feature bank) + the goal in the robot frame
  at t as (distance m, bearing rad); s_t+1 carries the same world goal in the frame of t+1.
  The goals are hindsight goals (`halo_jax.rl.goals`).
* action: the recorded (v, omega) that moved the robot from frame t to t+1 (the odometry twist
  of frame t+1: a twist is the velocity that carried the robot into its frame), clipped and
  normalised to [-1, 1] by the robot's limits; the twist of frame t is the previous action.
* reward: the HALO or the hand-engineered reward (`halo_jax.rl.rewards`).
* grid augmentation (optional, ours; off by default): each
  frame also carries its whole action grid (reference = recorded action at index 12) and each
  grid action's reward; s_t+1 is the recorded next frame for all of them.

The validation split is by episode (no frame of a validation episode is trained on), with the
reward model's rule (`halo_jax.data.split`). `OfflineData.save` / `load` keep a relabelled set
on disk.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from halo_jax.data.split import validation_mask
from halo_jax.errors import InputError
from halo_jax.nn.policy import ActionScale
from halo_jax.nn.reward_model import ActionGridConfig
from halo_jax.rl.goals import future_paths, goal_in_frame, hindsight_goals
from halo_jax.rl.rewards import RewardConfig, make_reward_fn, relabel

__all__ = [
    "TransitionConfig",
    "Transitions",
    "OfflineData",
    "episode_transitions",
    "build_offline_data",
    "load_offline_data",
]


@dataclasses.dataclass(frozen=True)
class TransitionConfig:
    """How episodes become transitions.

    Attributes:
      robot: robot preset whose limits normalise the actions ('jackal', 'spot', 'husky'; ours:
        'jackal', SCAND's wheeled robot).
      goal_distance_mean_m, goal_distance_std_m: hindsight goal distance ~ N(mean, std) of path
        ahead (m; ours: 10 +- 5).
      goal_distance_min_m: lower truncation of that distance (m; ours: 1.0).
      final_goal_share: probability that a stretch's goal is the episode's last recorded position
        instead (the drive's own destination, HER's "final" strategy; ours: 0, every goal at
        that distance ahead).
      hold_frames: (min, max) frames a goal is held, sampled uniformly (ours: 10..50, 2-10 s at
        SCAND's 5 Hz frames).
      goal_tolerance_m: s_t+1 this close to the goal ends the stretch with done = 1 (m; ours: 0.5).
      grid_augmentation: also store every frame's 25 grid actions and their rewards (ours:
        off by default, see docs/rl.md for the measured difference).
      grid: the action grid around the recorded action (the reward model's `ActionGridConfig`).
      val_fraction: share of episodes held out for validation (ours: 0.2, as the reward model).
      seed: seed of the goal sampling and of the split by episode (ours: 0; the split is
        `halo_jax.data.split`'s rule, so the same seed and fraction hold out the same episodes as
        the reward model's `DatasetConfig`).
      future_horizon_s: length of the recorded future path kept for the open-loop Frechet
        metric (s; paper: 3-second trajectories).
      future_dt_s: spacing of that path's samples (s; ours: 0.1, as the rollouts).
    """

    robot: str = "jackal"
    goal_distance_mean_m: float = 10.0
    goal_distance_std_m: float = 5.0
    goal_distance_min_m: float = 1.0
    final_goal_share: float = 0.0
    hold_frames: tuple[int, int] = (10, 50)
    goal_tolerance_m: float = 0.5
    grid_augmentation: bool = False
    grid: ActionGridConfig = ActionGridConfig()
    val_fraction: float = 0.2
    seed: int = 0
    future_horizon_s: float = 3.0
    future_dt_s: float = 0.1

    def __post_init__(self):
        object.__setattr__(self, "hold_frames", tuple(int(h) for h in self.hold_frames))
        if not 1 <= self.hold_frames[0] <= self.hold_frames[1]:
            raise ValueError(f"TransitionConfig.hold_frames: need 1 <= min <= max, got {self.hold_frames}")
        if not (isinstance(self.final_goal_share, (int, float)) and 0.0 <= self.final_goal_share <= 1.0):
            raise ValueError(f"TransitionConfig.final_goal_share: a probability in [0, 1], got {self.final_goal_share!r}")

    @property
    def action_scale(self) -> ActionScale:
        from halo_jax.robots import RobotConfig

        return ActionScale.from_robot(RobotConfig.preset(self.robot))

    @property
    def future_steps(self) -> int:
        return int(round(self.future_horizon_s / self.future_dt_s))


@dataclasses.dataclass(frozen=True, eq=False)
class Transitions:
    """N transitions as host arrays (physical units; the trainer normalises actions).

    Attributes:
      episode: (N,) int32 episode number; frame, next_frame: (N,) int64 rows of the feature bank.
      goal, next_goal: (N, 2) float32 (distance m, bearing rad) in the frames of t and t+1.
      goal_xy: (N, 2) float32 goal position in the robot frame at t (m), for the rewards.
      action, prev_action: (N, 2) float32 recorded (v, omega) at t and t-1 (t-1 = t at t = 0).
      done: (N,) float32, 1 where s_t+1 reaches the goal.
      reward: (N,) float32 (0 until relabelled).
      grid_actions: (N, G, 2) float32 or None (grid augmentation); grid_rewards: (N, G) or None.
      future: (N, S+1, 2) float32 recorded path of the next future_horizon_s in the frame of t.
      has_future: (N,) bool, False where the episode ends before the horizon.
    """

    episode: np.ndarray
    frame: np.ndarray
    next_frame: np.ndarray
    goal: np.ndarray
    next_goal: np.ndarray
    goal_xy: np.ndarray
    action: np.ndarray
    prev_action: np.ndarray
    done: np.ndarray
    reward: np.ndarray
    future: np.ndarray
    has_future: np.ndarray
    grid_actions: np.ndarray | None = None
    grid_rewards: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    def select(self, mask) -> "Transitions":
        return dataclasses.replace(self, **{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[mask])
                                            for f in dataclasses.fields(self)})

    @staticmethod
    def concatenate(parts: Sequence["Transitions"]) -> "Transitions":
        out = {}
        for f in dataclasses.fields(Transitions):
            vals = [getattr(p, f.name) for p in parts]
            out[f.name] = None if any(v is None for v in vals) else np.concatenate(vals, axis=0)
        return Transitions(**out)


@dataclasses.dataclass(frozen=True, eq=False)
class OfflineData:
    """A relabelled offline data set: train / validation transitions over one feature bank.

    Attributes:
      bank: (F, P, d_e) float16 patch features of every frame of every episode (or a memmap).
      train, val: `Transitions` (val may be empty).
      scale: the action normalisation.
      meta: provenance (episodes, reward kind, config) for the logs and the policy bundle.
    """

    bank: np.ndarray
    train: Transitions
    val: Transitions
    scale: ActionScale
    meta: dict

    def save(self, path) -> Path:
        """Write the transitions and `meta` to one .npz (atomically; the bank is not stored: it is
        the episodes' features, which `load` is given back)."""
        import io
        import json

        from halo_jax.io import atomic_write_bytes

        arrays = {}
        for part in ("train", "val"):
            t = getattr(self, part)
            for f in dataclasses.fields(t):
                v = getattr(t, f.name)
                if v is not None:
                    arrays[f"{part}/{f.name}"] = v
        buf = io.BytesIO()
        np.savez(buf, **arrays, meta=np.asarray(json.dumps(self.meta, default=str)))
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path, bank, scale: ActionScale) -> "OfflineData":
        """Read what `save` wrote, over the feature `bank` it was built on (InputError, naming
        the file, when it is missing, damaged or its frames point outside the bank)."""
        import json
        import zipfile

        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(str(arrays.pop("meta")))
            parts = {part: Transitions(**{f.name: arrays.get(f"{part}/{f.name}") for f in dataclasses.fields(Transitions)})
                     for part in ("train", "val")}
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile) as err:
            raise InputError(f"{path}: not a readable offline data set ({type(err).__name__}: {err})") from None
        for part, t in parts.items():
            if t.frame is None or t.next_frame is None:
                raise InputError(f"{path}: {part} transitions lack their frames")
            if len(t) and max(int(t.frame.max()), int(t.next_frame.max())) >= len(bank):
                raise InputError(f"{path}: {part} frames point past the feature bank's {len(bank)} frames")
        return cls(bank=bank, train=parts["train"], val=parts["val"], scale=scale, meta=meta)

    def device_arrays(self, part: str = "train") -> dict:
        """The trainer's view: a dict of arrays (actions normalised) for jitted sampling."""
        import jax.numpy as jnp

        t = self.train if part == "train" else self.val
        d = {
            "frame": jnp.asarray(t.frame, jnp.int32),
            "next_frame": jnp.asarray(t.next_frame, jnp.int32),
            "goal": jnp.asarray(t.goal),
            "next_goal": jnp.asarray(t.next_goal),
            "action": self.scale.normalize(t.action),
            "reward": jnp.asarray(t.reward),
            "done": jnp.asarray(t.done),
        }
        if t.grid_actions is not None:
            d["grid_actions"] = self.scale.normalize(t.grid_actions)
            d["grid_rewards"] = jnp.asarray(t.grid_rewards)
        return d


def episode_transitions(episode, episode_id: int, frame_offset: int, config: TransitionConfig,
                        rng: np.random.Generator) -> Transitions:
    """Transitions of one `halo_jax.data.episode.Episode` (rewards zero until `relabel`)."""
    t_len = len(episode)
    if t_len < 2:
        raise InputError(f"{episode.path}: an episode needs at least 2 frames for a transition")
    pose = np.asarray(episode.pose, np.float64)
    stamps = np.asarray(episode.stamps, np.float64)
    action = np.stack([episode.v, episode.omega], -1).astype(np.float32)
    if not np.isfinite(action).all() or not np.isfinite(pose).all():
        raise InputError(f"{episode.path}: odometry has non-finite values")
    scale = config.action_scale
    action = np.clip(action, scale.low, scale.high).astype(np.float32)
    goals, done = hindsight_goals(pose, config, rng)
    n = t_len - 1
    xy, polar = goal_in_frame(goals, pose[:n])
    _, next_polar = goal_in_frame(goals, pose[1:])
    future, has_future = future_paths(stamps, pose, config)
    tr = Transitions(
        episode=np.full((n,), episode_id, np.int32),
        frame=frame_offset + np.arange(n, dtype=np.int64),
        next_frame=frame_offset + np.arange(1, n + 1, dtype=np.int64),
        goal=polar, next_goal=next_polar, goal_xy=xy,
        # The odometry twist of frame t is the velocity that carried the robot INTO frame t; the
        # motion t -> t+1 is the twist of frame t+1. So transition t's action is the twist of
        # t+1, and the twist of t is the action before it.
        action=action[1: n + 1], prev_action=action[:n],
        done=done, reward=np.zeros((n,), np.float32),
        future=future[:n], has_future=has_future[:n],
    )
    if config.grid_augmentation:
        import jax
        import jax.numpy as jnp

        grid = np.asarray(jax.jit(jax.vmap(config.grid.actions))(jnp.asarray(tr.action)), np.float32)
        grid = np.clip(grid, scale.low, scale.high).astype(np.float32)
        tr = dataclasses.replace(tr, grid_actions=grid, grid_rewards=np.zeros(grid.shape[:2], np.float32))
    return tr


def build_offline_data(episodes: Sequence, features: Sequence[np.ndarray], tconfig: TransitionConfig,
                       rconfig: RewardConfig, *, score: Callable | None = None, progress: Callable | None = None,
                       meta: dict | None = None) -> OfflineData:
    """Episodes (`Episode` objects) and their (T, P, d) features -> relabelled `OfflineData`."""
    from halo_jax.robots import RobotConfig

    if len(episodes) == 0:
        raise InputError("episodes: none given")
    rng = np.random.default_rng(tconfig.seed)
    parts, offset = [], 0
    scans, angles = [], None
    for e, (ep, feats) in enumerate(zip(episodes, features)):
        if feats.shape[0] != len(ep):
            raise InputError(f"{ep.path}: features have {feats.shape[0]} frames, the episode {len(ep)}")
        if len(ep) >= 2:
            parts.append(episode_transitions(ep, e, offset, tconfig, rng))
        if rconfig.kind == "her":
            if ep.scan is None:
                raise InputError(f"{ep.path}: reward 'her' needs a LiDAR scan (scan.npz) in every episode")
            if angles is None:
                angles = np.asarray(ep.scan_angles, np.float32)
            elif ep.scan_angles.shape != angles.shape or not np.allclose(ep.scan_angles, angles):
                raise InputError(f"{ep.path}: scan_angles differ from the first episode's")
            scans.append(np.asarray(ep.scan, np.float32))
        offset += len(ep)
    if not parts:
        raise InputError("episodes: every episode has fewer than 2 frames")
    bank = np.concatenate([np.asarray(f, np.float16) for f in features], 0) if len(features) > 1 else np.asarray(features[0])
    robot = RobotConfig.preset(tconfig.robot)
    allt = Transitions.concatenate(parts)
    reward_fn = make_reward_fn(rconfig, robot_width_m=robot.width_m, score=score)
    allt = relabel(allt, bank, reward_fn, rconfig, scans=np.concatenate(scans, 0) if scans else None,
                   scan_angles=angles, progress=progress)
    val_eps = validation_mask(len(episodes), tconfig.val_fraction, tconfig.seed)
    is_val = val_eps[allt.episode]
    m = {"episodes": [str(ep.path) for ep in episodes], "reward": rconfig.kind, "robot": tconfig.robot,
         "grid_augmentation": tconfig.grid_augmentation,
         "val_episodes": [str(episodes[i].path) for i in np.flatnonzero(val_eps)]}
    m.update(meta or {})
    return OfflineData(bank=bank, train=allt.select(~is_val), val=allt.select(is_val),
                       scale=tconfig.action_scale, meta=m)


def load_offline_data(episode_dirs: Sequence[str | Path], tconfig: TransitionConfig, rconfig: RewardConfig, *,
                      reward_bundle: str | Path | None = None, progress: Callable | None = None) -> OfflineData:
    """Read episodes and their features, relabel with the chosen reward. Raises InputError on bad input."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features

    score = None
    if rconfig.kind == "halo":
        if reward_bundle is None:
            raise InputError("--reward-bundle: required for --reward halo")
        from halo_jax.export import load_reward

        score = load_reward(reward_bundle)
    episodes, feats = [], []
    for d in episode_dirs:
        episodes.append(read_episode(d))
        f, _ = read_features(d)
        feats.append(f)
    return build_offline_data(episodes, feats, tconfig, rconfig, score=score, progress=progress,
                              meta={"reward_bundle": None if reward_bundle is None else str(reward_bundle)})
