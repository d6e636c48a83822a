"""Offline transitions from episodes: hindsight goals, normalised actions, relabelled rewards.

Every frame t < T-1 of an episode yields one transition (s_t, a_t, r_t, s_t+1, done_t):

* state: the frame's patch features (an index into a feature bank) + the goal in the robot frame
  at t as (distance m, bearing rad); s_t+1 carries the same world goal in the frame of t+1.
* goals (hindsight, host side, seeded NumPy): the episode is cut into stretches; a stretch
  starting at frame i lasts L ~ U{hold_frames} frames and its goal is the recorded position
  D ~ N(goal_distance_mean_m, goal_distance_std_m) metres of path ahead of frame i, D truncated
  to [goal_distance_min_m, path left in the episode]. A stretch also ends where its goal is
  reached (s_t+1 within goal_tolerance_m: done = 1 there).
* action: the recorded (v, omega), clipped and normalised to [-1, 1] by the robot's limits.
* reward (jitted, batched over frames and candidate actions):
    halo = -(w_goal d_goal + w_head theta_err) + lambda_halo R_HALO(s, a)
    her  = hand_engineered_reward(a, goal, the frame's LiDAR scan, a_prev)
  with d_goal / theta_err of the action's exact-arc rollout (`halo_jax.planning.costs`).
* grid augmentation (optional, ours; off by default): each
  frame also carries its whole action grid (reference = recorded action at index 12) and each
  grid action's reward; s_t+1 is the recorded next frame for all of them.

The validation split is by episode (no frame of a validation episode is trained on).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from halo_jax.errors import InputError
from halo_jax.nn.policy import ActionScale
from halo_jax.nn.reward_model import ActionGridConfig
from halo_jax.planning.costs import CostConfig, RewardWeights

__all__ = [
    "TransitionConfig",
    "RewardConfig",
    "Transitions",
    "OfflineData",
    "hindsight_goals",
    "goal_in_frame",
    "episode_transitions",
    "build_offline_data",
    "load_offline_data",
    "make_reward_fn",
    "relabel",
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
      hold_frames: (min, max) frames a goal is held, sampled uniformly (ours: 10..50, 2-10 s at
        SCAND's 5 Hz frames).
      goal_tolerance_m: s_t+1 this close to the goal ends the stretch with done = 1 (m; ours: 0.5).
      grid_augmentation: also store every frame's 25 grid actions and their rewards (ours:
        off by default, see docs/rl.md for the measured difference).
      grid: the action grid around the recorded action (the reward model's `ActionGridConfig`).
      val_fraction: share of episodes held out for validation (ours: 0.2, as the reward model).
      seed: seed of the goal sampling and the split (ours: 0).
      future_horizon_s: length of the recorded future path kept for the open-loop Frechet
        metric (s; paper: 3-second trajectories).
      future_dt_s: spacing of that path's samples (s; ours: 0.1, as the rollouts).
    """

    robot: str = "jackal"
    goal_distance_mean_m: float = 10.0
    goal_distance_std_m: float = 5.0
    goal_distance_min_m: float = 1.0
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

    @property
    def action_scale(self) -> ActionScale:
        from halo_jax.robots import RobotConfig

        return ActionScale.from_robot(RobotConfig.preset(self.robot))

    @property
    def future_steps(self) -> int:
        return int(round(self.future_horizon_s / self.future_dt_s))


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Which reward relabels the transitions, with the paper appendix's weights.

    Attributes:
      kind: 'halo' (learned reward + goal terms) or 'her' (hand-engineered with the LiDAR scan).
      weights: lambda_goal 1/5, lambda_head 1.0, lambda_obs 1/8, lambda_smooth 1.0 (paper).
      halo_weight: lambda_halo (paper: 1/5).
      costs: rollout horizon / spacing and obstacle shaping of the geometric terms (defaults of
        `CostConfig`: 1 s, the appendix's DWA horizon), except a finite collision cost (ours:
        10, so that Q targets stay finite: a colliding action gets -1/8 * 10 = -1.25).
      chunk: frames relabelled per jitted call (ours: 256).
    """

    kind: str = "halo"
    weights: RewardWeights = RewardWeights()
    halo_weight: float = 1.0 / 5.0
    costs: CostConfig = CostConfig(collision_cost=10.0)
    chunk: int = 256

    def __post_init__(self):
        if self.kind not in ("halo", "her"):
            raise ValueError(f"RewardConfig.kind: expected 'halo' or 'her', got {self.kind!r}")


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


def goal_in_frame(goal_world, pose):
    """World goal (..., 2) seen from pose (..., 3) -> (xy (..., 2) robot frame, (distance, bearing) (..., 2))."""
    dx = goal_world[..., 0] - pose[..., 0]
    dy = goal_world[..., 1] - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    xy = np.stack([lx, ly], axis=-1)
    polar = np.stack([np.hypot(lx, ly), np.arctan2(ly, lx)], axis=-1)
    return xy.astype(np.float32), polar.astype(np.float32)


def hindsight_goals(pose, config: TransitionConfig, rng: np.random.Generator):
    """One world goal per transition t = 0..T-2 of an episode, and done flags.

    Args:
      pose: (T, 3) x, y, yaw of the recording.
      config: goal distance and hold parameters.
      rng: NumPy generator (host-side data preparation).
    Returns:
      goal_world (T-1, 2) float64 and done (T-1,) float32 (1 where pose t+1 reaches the goal).
    """
    pose = np.asarray(pose, np.float64)
    t_len = pose.shape[0]
    step = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
    arc = np.concatenate([[0.0], np.cumsum(step)])
    goals = np.zeros((max(t_len - 1, 0), 2))
    done = np.zeros((max(t_len - 1, 0),), np.float32)
    i = 0
    lo_h, hi_h = config.hold_frames
    while i < t_len - 1:
        left = arc[-1] - arc[i]
        dist = rng.normal(config.goal_distance_mean_m, config.goal_distance_std_m)
        dist = float(np.clip(dist, min(config.goal_distance_min_m, left), left))
        j = int(np.searchsorted(arc, arc[i] + dist - 1e-9, side="left"))
        j = min(max(j, i + 1), t_len - 1)
        g = pose[j, :2]
        hold = int(rng.integers(lo_h, hi_h + 1))
        end = min(i + hold, t_len - 1)
        t = i
        while t < end:
            goals[t] = g
            if np.hypot(*(pose[t + 1, :2] - g)) <= config.goal_tolerance_m:
                done[t] = 1.0
                t += 1
                break
            t += 1
        i = t
    return goals, done


def _future_paths(stamps, pose, config: TransitionConfig):
    """Recorded path of the next horizon seconds in each frame's robot frame: (T, S+1, 2), (T,) bool."""
    s = config.future_steps
    t_rel = np.arange(s + 1) * config.future_dt_s
    out = np.zeros((len(stamps), s + 1, 2), np.float32)
    has = stamps + config.future_horizon_s <= stamps[-1] + 1e-6
    for t in range(len(stamps)):
        q = stamps[t] + t_rel
        x = np.interp(q, stamps, pose[:, 0])
        y = np.interp(q, stamps, pose[:, 1])
        xy, _ = goal_in_frame(np.stack([x, y], -1), np.broadcast_to(pose[t], (s + 1, 3)))
        out[t] = xy
    return out, has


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
    future, has_future = _future_paths(stamps, pose, config)
    tr = Transitions(
        episode=np.full((n,), episode_id, np.int32),
        frame=frame_offset + np.arange(n, dtype=np.int64),
        next_frame=frame_offset + np.arange(1, n + 1, dtype=np.int64),
        goal=polar, next_goal=next_polar, goal_xy=xy,
        action=action[:n], prev_action=np.concatenate([action[:1], action[: n - 1]], 0),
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


def make_reward_fn(config: RewardConfig, *, robot_width_m: float, score: Callable | None = None):
    """Jitted batched reward: (features (B,P,d), actions (B,A,2) physical, goal_xy (B,2),
    scan (B,NB), angles (NB,), prev_action (B,2)) -> (B, A) float32.

    `score(features, actions) -> (B, A)` is the exported HALO reward (`halo_jax.export.load_reward`);
    required for kind 'halo'. `features` / `scan` may be None for the kind that does not read them.
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.planning.costs import goal_distance, hand_engineered_reward, heading_error, rollout_candidates

    w = config.weights
    if config.kind == "halo":
        if score is None:
            raise InputError("reward: kind 'halo' needs a reward bundle (--reward-bundle)")

        @jax.jit
        def geometric(actions, goal_xy):
            def one(a, g):
                end = rollout_candidates(a, config.costs)[:, -1, :]
                return -(w.goal * goal_distance(end, g) + w.head * heading_error(end, g))

            return jax.vmap(one)(actions, goal_xy)

        def fn(features, actions, goal_xy, scan, angles, prev_action):
            return geometric(actions, goal_xy) + config.halo_weight * jnp.asarray(score(features, actions), jnp.float32)

        return fn

    @jax.jit
    def fn_her(actions, goal_xy, scan, angles, prev_action):
        def one(a, g, r, p):
            return hand_engineered_reward(a, g, r, angles, p, robot_width_m=robot_width_m, weights=w, config=config.costs)

        return jax.vmap(one)(actions, goal_xy, scan, prev_action)

    def fn(features, actions, goal_xy, scan, angles, prev_action):
        if scan is None:
            raise InputError("reward: kind 'her' needs LiDAR scans (scan.npz) in every episode")
        return fn_her(actions, goal_xy, scan, angles, prev_action)

    return fn


def relabel(transitions: Transitions, bank, reward_fn, config: RewardConfig, *, scans=None, scan_angles=None,
            progress: Callable | None = None) -> Transitions:
    """Fill `reward` (and `grid_rewards`) chunk by chunk with `reward_fn` (see `make_reward_fn`).

    bank: (F, P, d) features; scans: (F, NB) ranges per bank row or None; scan_angles: (NB,).
    """
    n = len(transitions)
    grid = transitions.grid_actions is not None
    reward = np.zeros((n,), np.float32)
    grid_rewards = np.zeros(transitions.grid_actions.shape[:2], np.float32) if grid else None
    for start in range(0, n, config.chunk):
        sl = slice(start, min(n, start + config.chunk))
        rows = transitions.frame[sl]
        actions = transitions.grid_actions[sl] if grid else transitions.action[sl][:, None, :]
        # Pad to a fixed chunk so the jitted function compiles once.
        m = actions.shape[0]
        pad = config.chunk - m

        def padded(x):
            return None if x is None else np.concatenate([x, np.repeat(x[-1:], pad, 0)], 0) if pad else x

        feats = padded(np.asarray(bank[rows])) if config.kind == "halo" else None
        scan = padded(np.asarray(scans[rows], np.float32)) if scans is not None else None
        r = np.asarray(reward_fn(feats, padded(actions), padded(transitions.goal_xy[sl]), scan,
                                 None if scan_angles is None else np.asarray(scan_angles, np.float32),
                                 padded(transitions.prev_action[sl])))[:m]
        if not np.isfinite(r).all():
            raise InputError("reward: relabelling produced non-finite rewards (check the reward bundle and scans)")
        if grid:
            grid_rewards[sl] = r
            # The recorded action is the grid's reference (index size // 2).
            reward[sl] = r[:, r.shape[1] // 2]
        else:
            reward[sl] = r[:, 0]
        if progress is not None:
            progress(m)
    return dataclasses.replace(transitions, reward=reward, grid_rewards=grid_rewards)


def _split_episodes(n_episodes: int, config: TransitionConfig) -> np.ndarray:
    """(E,) bool: True for validation episodes (at least one when there are >= 2 episodes)."""
    rng = np.random.default_rng(config.seed + 1)
    n_val = int(round(config.val_fraction * n_episodes))
    if n_episodes >= 2 and config.val_fraction > 0:
        n_val = min(max(n_val, 1), n_episodes - 1)
    else:
        n_val = 0
    val = np.zeros((n_episodes,), bool)
    val[rng.permutation(n_episodes)[:n_val]] = True
    return val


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
    val_eps = _split_episodes(len(episodes), tconfig)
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
