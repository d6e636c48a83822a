"""The oracle's own preference scores as a reward: the diagnostic ceiling of reward learning.

The reward model is trained to reproduce, on every answered frame, the targets
`halo_jax.reward.dataset.preference_targets` gives the frame's 5 x 5 action grid:
Pref(v, omega | U) = lambda(U) P(v, omega | U) around the frame's reference action (the recorded
twist, or on a danger frame the oracle's corrective action). The oracle reward of an action on a
frame is the target of the grid cell nearest to it (distance in grid steps, v / v_res and
omega / w_res), i.e. what a reward model that fitted its targets exactly would give on that grid.

Two uses:

* relabelling (`oracle_frame_targets` + `oracle_scores`): the offline transitions' rewards with
  the oracle's targets in place of the learned reward model (the `oracle_*` rungs of the ladder);
* at test time (`oracle_reward_fn`, the `oracle_dwa` rung): the targets a reward model that fitted
  its training targets exactly would give in the current state, from the PRIVILEGED simulator
  state. In training every frame's targets are centred on the twist the expert drove there
  (the recorded twist of an expert drive); so here the reference is the expert's own command in
  the current state (`halo_jax.sim.expert`'s policy on its plan of the trial's world), the oracle
  answers the five questions for it (`halo_jax.sim.oracle.frame_answers`) and HALO + DWA scores
  its candidates with those targets. It reads ground truth; it is a diagnostic, never one of the
  paper's methods. The training annotation's hold filter (an answer must hold
  `min_hold_frames` frames) is not applied in the loop: each step answers afresh.
"""

from __future__ import annotations

import numpy as np

from halo_jax.nn.reward_model import ActionGridConfig

__all__ = ["oracle_frame_targets", "oracle_scores", "nearest_cell", "oracle_reward_fn"]


def nearest_cell(grid_actions, actions, grid: ActionGridConfig):
    """Index of the grid cell nearest each action, in grid steps: (..., G, 2), (..., A, 2) -> (..., A).

    Works on NumPy and JAX arrays alike (ties go to the lower index)."""
    import jax.numpy as jnp

    xp = np if isinstance(grid_actions, np.ndarray) and isinstance(actions, np.ndarray) else jnp
    res = xp.asarray([grid.v_res, grid.w_res], dtype=xp.float32)
    d = (actions[..., :, None, :] - grid_actions[..., None, :, :]) / res
    return xp.argmin(xp.sum(d * d, axis=-1), axis=-1)


def oracle_frame_targets(episode_dirs, grid: ActionGridConfig = ActionGridConfig()):
    """Every frame's grid and preference targets, in feature-bank order (episodes concatenated).

    The reference is the dataset's (`load_preference_dataset`): the recorded twist, or on a
    danger frame with a finite corrective action that action. A frame the dataset skips (danger
    without a corrective) keeps its recorded twist as the reference.
    Returns: actions (F, G, 2) float32, targets (F, G) float32.
    """
    from halo_jax.data.answers import read_answers
    from halo_jax.data.episode import read_episode
    from halo_jax.reward.dataset import preference_targets

    refs, answers = [], []
    for d in episode_dirs:
        ep = read_episode(d)
        ans = read_answers(d, num_frames=len(ep))
        rec = np.stack([ep.v, ep.omega], -1).astype(np.float32)
        corr_ok = ans.answers[:, 4] & np.all(np.isfinite(ans.corrective), -1)
        refs.append(np.where(corr_ok[:, None], np.nan_to_num(ans.corrective), rec))
        answers.append(np.asarray(ans.answers, bool))
    actions, _, targets = preference_targets(np.concatenate(refs), np.concatenate(answers), grid)
    return actions, targets


def oracle_scores(frame_actions, frame_targets, frames, actions, grid: ActionGridConfig = ActionGridConfig()):
    """The oracle reward of `actions` (N, A, 2) physical on the bank rows `frames` (N,) -> (N, A)."""
    fa = np.asarray(frame_actions)[frames]
    idx = nearest_cell(fa, np.asarray(actions, np.float32), grid)
    return np.take_along_axis(np.asarray(frame_targets)[frames], idx, axis=-1).astype(np.float32)


def oracle_reward_fn(robot, grid: ActionGridConfig = ActionGridConfig(), oracle_config=None, *, dt: float = 0.2):
    """`reward_fn((obs, expert_carry), candidates (A, 2)) -> (A,)` for HALO + DWA from the privileged world.

    The reference is the expert's command in the current state (`make_expert_policy(robot,
    dt=dt)` on `expert_carry`, its plan of the trial's world: `expert_init`), as the training
    targets are centred on the expert's twist; the oracle answers for that command in the
    current world (pedestrians where they are now); in danger the reference is the corrective
    action; each candidate gets the target of its nearest cell of the reference's grid.
    Jittable.
    """
    import jax.numpy as jnp

    from halo_jax.preferences import preference_scores
    from halo_jax.sim.expert import make_expert_policy
    from halo_jax.sim.oracle import OracleConfig, frame_answers

    oc = oracle_config or OracleConfig()
    expert = make_expert_policy(robot, dt=dt)

    def reward_fn(observation, candidates):
        obs, expert_carry = observation
        world = obs.privileged
        command, _ = expert(obs, expert_carry)
        command = command.astype(jnp.float32)
        answers, corrective, _ = frame_answers(world, obs.pose, command, world.ped_pos, world.ped_vel, robot, oc)
        ok = answers[4] & jnp.all(jnp.isfinite(corrective))
        reference = jnp.where(ok, jnp.nan_to_num(corrective), command)
        cells = grid.actions(reference)
        targets = preference_scores(cells, reference, answers[:4], answers[4], v_res=grid.v_res, w_res=grid.w_res)
        return targets[nearest_cell(cells, candidates, grid)]

    return reward_fn
