"""Oracle annotator: the five questions answered from the simulator's ground truth.

For frame t with the recorded reference action (v*, omega*) and the world as it was then
(pedestrians predicted forward at their current velocity):

  left / right          is the `horizon_s` arc of (v*, omega* +- w_res) free?
  decelerate / accelerate  is the arc of (v* -+ v_res, omega*) free?
  danger                does the recorded action, held, collide within `danger_s`?

"Free" means the robot footprint stays clear of every obstacle and pedestrian along the arc and
the arc does not run onto forbidden terrain (road, by default) unless the robot already is on
it, the way a person judges from the image. A step beyond the robot's limits is not allowed
(at v_max the robot cannot accelerate). The grid steps are the preference grid's
(`halo_jax.preferences.action_grid` defaults, ours): v_res 0.3 m/s, w_res 0.24 rad/s.
Danger frames get a corrective reference action: reduced speed and a sharp turn to the freer side.

Like a person advancing through frames, the oracle keeps its previous answers until the scene
changes: a change of the four feasibility answers is taken up only once it has held for
`min_hold_frames` frames (a change of danger at once). Every frame counts as answered (the
annotator saw it and kept the answers), as in the paper's tool.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.geometry import rollout_from_pose
from halo_jax.robots import RobotConfig
from halo_jax.sim import world as W
from halo_jax.sim.dynamics import _rect_circle_gap, footprint_clearance

__all__ = ["OracleConfig", "arc_poses", "arc_free", "frame_answers", "time_to_collision", "trace_answers",
           "hold_answers", "annotate_episode"]


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """Oracle settings.

    Attributes:
      horizon_s: arc length in time (s; default 3.0: the paper's 3-second trajectories).
      danger_s: danger when the recorded action collides within this (s; default 1.5: ours).
      dt: arc sampling step (s; default 0.1: ours).
      v_res, w_res: one grid step (m/s, rad/s; defaults 0.3, 0.24: ours, the action grid's).
      margin_m: extra footprint margin (m; default 0.05: ours, a person's caution).
      forbidden_terrain: terrain types an arc must not enter unless already on one (default road).
      min_hold_frames: frames a changed answer must hold before it is taken up (default 3: ours).
      corrective_speed: speed factors tried for a corrective action (default (0.5, 0.25, 0.0): ours).
      corrective_turn: |omega| tried, as fractions of w_max (default (0.8, 0.5, 1.0): ours).
    """

    horizon_s: float = 3.0
    danger_s: float = 1.5
    dt: float = 0.1
    v_res: float = 0.3
    w_res: float = 0.24
    margin_m: float = 0.05
    forbidden_terrain: tuple[int, ...] = (W.ROAD,)
    min_hold_frames: int = 3
    corrective_speed: tuple[float, ...] = (0.5, 0.25, 0.0)
    corrective_turn: tuple[float, ...] = (0.8, 0.5, 1.0)


def arc_poses(pose, action, horizon_s: float, dt: float):
    """Poses (S, 3) at t = dt, 2 dt, ..., horizon_s holding `action` from `pose` (exact arcs)."""
    return rollout_from_pose(pose, action, horizon_s, dt)


def _terrain_at(world, xy):
    rows, cols = world.terrain.shape
    j = jnp.clip(jnp.floor((xy[..., 0] - world.origin[0]) / world.cell_m).astype(jnp.int32), 0, cols - 1)
    i = jnp.clip(jnp.floor((xy[..., 1] - world.origin[1]) / world.cell_m).astype(jnp.int32), 0, rows - 1)
    return world.terrain[i, j]


def _gaps_along(world, pose, action, ped_pos, ped_vel, robot, horizon_s, dt):
    """Footprint clearance (S,) along the arc, pedestrians moving at constant velocity; and the poses."""
    poses = arc_poses(pose, action, horizon_s, dt)
    t = (jnp.arange(poses.shape[0], dtype=jnp.float32) + 1.0) * dt
    half_r = jnp.asarray([0.5 * robot.length_m, 0.5 * robot.width_m], jnp.float32)

    def gap(p, tt):
        g = footprint_clearance(p, world, robot, pedestrians=False)
        gp = jnp.where(world.ped_valid, _rect_circle_gap(p, half_r, ped_pos + tt * ped_vel, world.ped_radius), jnp.inf)
        return jnp.minimum(g, jnp.min(gp, initial=jnp.inf))

    return jax.vmap(gap)(poses, t), poses


def arc_free(world, pose, action, ped_pos, ped_vel, robot: RobotConfig, config: OracleConfig = OracleConfig()):
    """() bool: the `horizon_s` arc of `action` from `pose` is free (see the module doc)."""
    gaps, poses = _gaps_along(world, pose, action, ped_pos, ped_vel, robot, config.horizon_s, config.dt)
    clear = jnp.all(gaps > config.margin_m)
    forb = jnp.asarray(config.forbidden_terrain, jnp.int32)
    on = lambda xy: jnp.any(_terrain_at(world, xy)[..., None] == forb, -1)  # noqa: E731
    enters = jnp.any(on(poses[:, :2])) & ~on(pose[:2])
    return clear & ~enters


def time_to_collision(world, pose, action, ped_pos, ped_vel, robot: RobotConfig, config: OracleConfig = OracleConfig()):
    """() seconds until the held action's footprint touches something (inf if not within horizon_s)."""
    gaps, _ = _gaps_along(world, pose, action, ped_pos, ped_vel, robot, config.horizon_s, config.dt)
    t = (jnp.arange(gaps.shape[0], dtype=jnp.float32) + 1.0) * config.dt
    return jnp.min(jnp.where(gaps <= 0.0, t, jnp.inf))


def frame_answers(world, pose, action, ped_pos, ped_vel, robot: RobotConfig, config: OracleConfig = OracleConfig()):
    """Ground-truth answers for one frame.

    Args:
      world: the World (static parts; pedestrians given separately);
      pose: (3,) robot pose; action: (2,) recorded reference (v, omega);
      ped_pos, ped_vel: (NP, 2) pedestrians at this frame.
    Returns:
      answers (5,) bool [left, right, decelerate, accelerate, danger], corrective (2,) float32
      (NaN unless danger), ttc () float32 seconds.
    """
    v, w = action[0], action[1]
    steps = jnp.asarray([[v, w + config.w_res], [v, w - config.w_res], [v - config.v_res, w], [v + config.v_res, w]])
    within = jnp.asarray([w + config.w_res <= robot.w_max + 1e-6, w - config.w_res >= -robot.w_max - 1e-6,
                          v - config.v_res >= robot.v_min - 1e-6, v + config.v_res <= robot.v_max + 1e-6])
    free = jax.vmap(lambda a: arc_free(world, pose, a, ped_pos, ped_vel, robot, config))(steps)
    ttc = time_to_collision(world, pose, action, ped_pos, ped_vel, robot, config)
    danger = ttc <= config.danger_s
    # Corrective: slower and turning sharply; the first free candidate in preference order,
    # else the one with the most clearance.
    cands = []
    for f in config.corrective_speed:
        for k in config.corrective_turn:
            for sgn in (1.0, -1.0):
                cands.append((f, sgn * k))
    fs = jnp.asarray([c[0] for c in cands], jnp.float32)
    ks = jnp.asarray([c[1] for c in cands], jnp.float32)
    cv = jnp.clip(jnp.maximum(v, 0.3) * fs, robot.v_min, robot.v_max)
    cw = ks * robot.w_max
    cacts = jnp.stack([cv, cw], -1)

    def clearance(a):
        g, _ = _gaps_along(world, pose, a, ped_pos, ped_vel, robot, config.horizon_s, config.dt)
        return jnp.min(g)

    cl = jax.vmap(clearance)(cacts)                                   # (2 n,) pairs (left, right)
    ok = cl > config.margin_m
    other = cl.reshape(-1, 2)[:, ::-1].reshape(-1)
    side_penalty = (cl < other).astype(jnp.float32)                  # the freer side first
    rank = jnp.arange(len(cands), dtype=jnp.float32) // 2 * 2 + side_penalty
    key_ = jnp.where(ok, rank, 1e3 - cl)
    corr = cacts[jnp.argmin(key_)]
    corrective = jnp.where(danger, corr, jnp.full((2,), jnp.nan))
    return jnp.concatenate([free & within, danger[None]]), corrective, ttc


def trace_answers(world, poses, actions, ped_pos, ped_vel, robot: RobotConfig, config: OracleConfig = OracleConfig()):
    """Raw per-frame answers for a recorded drive (vmapped over frames; jittable).

    Args: world; poses (T, 3); actions (T, 2); ped_pos, ped_vel (T, NP, 2).
    Returns: answers (T, 5) bool, corrective (T, 2) float32, ttc (T,) float32.
    """
    return jax.vmap(lambda p, a, pp, pv: frame_answers(world, p, a, pp, pv, robot, config))(poses, actions, ped_pos, ped_vel)


@functools.partial(jax.jit, static_argnames=("robot", "config"))
def _trace_answers_jit(world, poses, actions, ped_pos, ped_vel, robot, config):
    return trace_answers(world, poses, actions, ped_pos, ped_vel, robot, config)


def hold_answers(raw: np.ndarray, corrective: np.ndarray, min_hold_frames: int = 3):
    """Reuse answers across frames like a person does (host NumPy).

    A change of the feasibility answers is taken up at frame t only if the new answers hold for
    `min_hold_frames` frames from t; a change of danger is taken up at once. The corrective
    action is the one picked when danger was flagged, kept while danger holds.

    Returns: answers (T, 5) bool, corrective (T, 2) float32 (NaN where no danger), changed (T,)
    bool (frames where the annotator entered new answers).
    """
    raw = np.asarray(raw, bool)
    corrective = np.asarray(corrective, np.float32)
    T = raw.shape[0]
    out = np.zeros_like(raw)
    corr = np.full((T, 2), np.nan, np.float32)
    changed = np.zeros(T, bool)
    held = raw[0].copy() if T else None
    held_corr = corrective[0] if T else None
    for t in range(T):
        if t == 0:
            changed[0] = True
        elif not np.array_equal(raw[t], held):
            k = max(1, int(min_hold_frames))
            window = raw[t:t + k]
            stable = len(window) == k and np.all(window == raw[t])
            if raw[t, 4] != held[4] or stable:
                held = raw[t].copy()
                held_corr = corrective[t]
                changed[t] = True
        out[t] = held
        if held[4]:
            c = held_corr if np.all(np.isfinite(held_corr)) else corrective[t]
            corr[t] = c
    return out, corr, changed


def annotate_episode(episode_dir, world, poses, actions, ped_pos, ped_vel, robot: RobotConfig,
                     config: OracleConfig = OracleConfig()):
    """Answer every frame of a recorded drive and write `answers.json` into `episode_dir`.

    Args: as `trace_answers`, for the episode's T frames (e.g. a `Trace` cut to the episode).
    Returns: the written `halo_jax.data.answers.Answers`.
    """
    from halo_jax.data.answers import Answers, write_answers

    # Frames are padded (last frame repeated) to a multiple of 64 so episodes of similar length
    # share one compiled program; the padding is cut off again.
    n = len(poses)
    pad = (-n) % 64

    def padded(x):
        x = np.asarray(x, np.float32)
        return jnp.asarray(np.concatenate([x, np.repeat(x[-1:], pad, 0)]) if pad and n else x)

    raw, corrective, _ = _trace_answers_jit(world, padded(poses), padded(actions), padded(ped_pos), padded(ped_vel),
                                            robot, config)
    raw, corrective = np.asarray(raw)[:n], np.asarray(corrective)[:n]
    held, corr, _ = hold_answers(raw, corrective, config.min_hold_frames)
    ans = Answers(answered=np.ones(len(held), bool), answers=held, corrective=corr.astype(np.float32))
    write_answers(episode_dir, ans)
    return ans
