"""Transitions: hindsight goals, goals in the robot frame, action normalisation, reward relabelling."""

import numpy as np
import pytest

from halo_jax.nn.policy import ActionScale
from halo_jax.rl.goals import goal_in_frame, hindsight_goals
from halo_jax.rl.rewards import RewardConfig
from halo_jax.rl.transitions import TransitionConfig, build_offline_data, episode_transitions


def test_goal_in_frame_hand_value():
    xy, polar = goal_in_frame(np.array([1.0, 3.0]), np.array([1.0, 1.0, np.pi / 2]))
    np.testing.assert_allclose(xy, [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(polar, [2.0, 0.0], atol=1e-6)
    _, polar = goal_in_frame(np.array([0.0, 1.0]), np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(polar, [1.0, np.pi / 2], atol=1e-6)


def test_hindsight_goals_ahead_held_and_done():
    n = 200
    pose = np.stack([np.arange(n) * 0.25, np.zeros(n), np.zeros(n)], -1)  # 0.25 m per frame
    cfg = TransitionConfig(hold_frames=(5, 20))
    goals, done = hindsight_goals(pose, cfg, np.random.default_rng(0))
    assert goals.shape == (n - 1, 2) and done.shape == (n - 1,)
    # Every goal is a recorded position at or ahead of its frame (straight path: x grows).
    assert np.all(goals[:, 0] >= pose[:-1, 0] - 1e-9)
    assert set(np.round(goals[:, 0] / 0.25, 6)).issubset(set(np.arange(n, dtype=float)))
    # Held for stretches of at most 20 frames; a stretch ends where its goal is reached.
    change = np.flatnonzero(np.any(np.diff(goals, axis=0) != 0, axis=1)) + 1
    lengths = np.diff(np.concatenate([[0], change, [n - 1]]))
    # (Near the end consecutive stretches share the truncated goal, the last pose: merged here.)
    assert lengths[:-1].max() <= 20 and np.all(goals[change[-1]:] == pose[-1, :2])
    reached = np.abs(pose[1:, 0] - goals[:, 0]) <= cfg.goal_tolerance_m
    np.testing.assert_array_equal(done, reached.astype(np.float32))
    assert done.sum() >= 1
    # Distances ~ N(10, 5) truncated: median near 10 m.
    d = goals[:, 0] - pose[:-1, 0]
    assert 2.0 < np.median(d[:100]) < 14.0


def test_action_normalisation_by_robot_limits():
    s = ActionScale.from_robot(__import__("halo_jax.robots", fromlist=["RobotConfig"]).RobotConfig.jackal())
    np.testing.assert_allclose(s.normalize(np.array([[1.0, 2.0], [0.0, -1.0], [3.0, 0.0]])),
                               [[0.0, 1.0], [-1.0, -0.5], [1.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(s.denormalize(s.normalize(np.array([0.4, -0.3]))), [0.4, -0.3], atol=1e-6)


def test_her_relabel_matches_the_planning_reward_and_grid(tmp_path, train_data):
    import jax.numpy as jnp

    from halo_jax.planning.costs import CostConfig, hand_engineered_reward
    from halo_jax.robots import RobotConfig

    eps = [train_data.straight_episode(tmp_path, f"e{i}") for i in range(3)]
    feats = [np.zeros((len(e), 16, 8), np.float16) for e in eps]
    data = build_offline_data(eps, feats, TransitionConfig(grid_augmentation=True), RewardConfig(kind="her"))
    assert len(data.train) + len(data.val) == 3 * 39 and len(data.val) == 39  # one validation episode
    assert set(np.unique(data.val.episode)).isdisjoint(np.unique(data.train.episode))
    t = data.train
    i = 5
    angles = np.asarray(eps[0].scan_angles)
    want = hand_engineered_reward(jnp.asarray(t.grid_actions[i]), jnp.asarray(t.goal_xy[i]), jnp.asarray(eps[0].scan[0]),
                                  jnp.asarray(angles), jnp.asarray(t.prev_action[i]),
                                  robot_width_m=RobotConfig.jackal().width_m, config=CostConfig(collision_cost=10.0))
    np.testing.assert_allclose(t.grid_rewards[i], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(t.reward, t.grid_rewards[:, 12])
    np.testing.assert_allclose(t.grid_actions[:, 12], t.action)
    assert t.grid_actions.shape[1:] == (25, 2)

    # The split is the shared by-episode rule, the reward dataset's: same seed, same episodes.
    from halo_jax.data.split import split_episodes

    val_eps = split_episodes(3, 0.2, 0)
    assert sorted(set(np.unique(data.val.episode).tolist())) == list(val_eps)
    assert data.meta["val_episodes"] == [str(eps[i].path) for i in val_eps]

    # save / load: every array and the meta come back; a damaged file is one InputError.
    from halo_jax.errors import InputError
    from halo_jax.rl.transitions import OfflineData

    data.save(tmp_path / "halo.npz")
    back = OfflineData.load(tmp_path / "halo.npz", data.bank, data.scale)
    assert back.meta == data.meta
    for part in ("train", "val"):
        for f in ("frame", "goal", "action", "reward", "grid_actions", "grid_rewards", "future", "has_future"):
            np.testing.assert_array_equal(getattr(getattr(back, part), f), getattr(getattr(data, part), f))
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputError, match="bad.npz: not a readable offline data set"):
        OfflineData.load(tmp_path / "bad.npz", data.bank, data.scale)
    with pytest.raises(InputError, match="frames point past the feature bank"):
        OfflineData.load(tmp_path / "halo.npz", data.bank[:10], data.scale)


def test_halo_relabel_geometric_part_plus_fifth_of_the_learned_reward(tmp_path, train_data):
    eps = [train_data.straight_episode(tmp_path, "e0", scan=False)]
    feats = [np.random.default_rng(0).normal(size=(len(eps[0]), 16, 8)).astype(np.float16)]

    def score(features, actions):  # a stand-in learned reward: mean feature + speed
        return np.asarray(features, np.float32).mean(axis=(1, 2))[:, None] + np.asarray(actions)[..., 0]

    data = build_offline_data(eps, feats, TransitionConfig(val_fraction=0.0), RewardConfig(kind="halo"), score=score)
    t = data.train
    # Straight at 1 m/s for the 1-s horizon: end point (1, 0); a goal straight ahead of it gives no
    # heading error, one behind it (the truncated goals near the end) a heading error of pi.
    d_goal = np.abs(t.goal_xy[:, 0] - 1.0)
    theta = np.where(t.goal_xy[:, 0] < 1.0, np.pi, 0.0)
    assert (theta > 0).any() and (theta == 0).any()
    learned = feats[0][t.frame].astype(np.float32).mean(axis=(1, 2)) + 1.0
    np.testing.assert_allclose(t.reward, -(0.2 * d_goal + theta) + 0.2 * learned, rtol=1e-4, atol=1e-4)


def test_bad_inputs_raise_input_errors(tmp_path, train_data):
    from halo_jax.errors import InputError

    ep = train_data.straight_episode(tmp_path, "noscan", scan=False)
    with pytest.raises(InputError, match="scan"):
        build_offline_data([ep], [np.zeros((len(ep), 16, 8), np.float16)], TransitionConfig(), RewardConfig(kind="her"))
    with pytest.raises(InputError, match="reward bundle"):
        build_offline_data([ep], [np.zeros((len(ep), 16, 8), np.float16)], TransitionConfig(), RewardConfig(kind="halo"))
    with pytest.raises(InputError, match="features have"):
        build_offline_data([ep], [np.zeros((3, 16, 8), np.float16)], TransitionConfig(), RewardConfig(kind="her"))


def test_the_action_is_the_twist_that_moves_the_robot_to_the_next_frame(tmp_path):
    # A drive recorded as odometry does it: the twist of frame t is the velocity that carried the
    # robot into frame t (pose[t] = rollout(pose[t-1], twist[t])). Transition t must hold the
    # action that takes frame t to t+1 (the twist of t+1), and the one before it as prev_action.
    from halo_jax.data.episode import read_episode, write_episode
    from halo_jax.geometry import rollout_from_pose

    n, dt = 12, 0.2
    twist = np.stack([np.linspace(0.2, 1.6, n), np.linspace(-0.8, 0.8, n)], -1)
    pose = np.zeros((n, 3))
    for t in range(1, n):
        pose[t] = np.asarray(rollout_from_pose(pose[t - 1], twist[t], dt, dt))[-1]
    write_episode(tmp_path / "ep", stamps=np.arange(n) * dt, pose=pose, v=twist[:, 0], omega=twist[:, 1],
                  images=[np.zeros((8, 8, 3), np.uint8)] * n, meta={})
    ep = read_episode(tmp_path / "ep")
    tr = episode_transitions(ep, 0, 0, TransitionConfig(), np.random.default_rng(0))
    np.testing.assert_allclose(tr.action, twist[1:], atol=1e-6)
    np.testing.assert_allclose(tr.prev_action, twist[:-1], atol=1e-6)
    # Holding transition t's action from frame t's pose for one step lands on frame t+1.
    for t in range(n - 1):
        nxt = np.asarray(rollout_from_pose(pose[t], tr.action[t], dt, dt))[-1]
        np.testing.assert_allclose(nxt, pose[t + 1], atol=1e-4)


def test_final_goal_share_aims_stretches_at_the_last_pose():
    n = 200
    pose = np.stack([np.arange(n) * 0.25, np.zeros(n), np.zeros(n)], -1)
    # A share of 0 draws nothing extra: the goals of the distance rule alone, bit for bit, against
    # a reference that makes only that rule's draws (one normal and one integer per stretch).
    rng = np.random.default_rng(0)
    ref, i = np.zeros((n - 1, 2)), 0
    while i < n - 1:
        left = (n - 1 - i) * 0.25
        dist = float(np.clip(rng.normal(10.0, 5.0), min(1.0, left), left))
        j = min(max(int(np.ceil(i + dist / 0.25 - 1e-6)), i + 1), n - 1)
        end, t = min(i + int(rng.integers(5, 21)), n - 1), i
        while t < end:
            ref[t] = pose[j, :2]
            t += 1
            if abs(pose[t, 0] - pose[j, 0]) <= 0.5:
                break
        i = t
    g0, _ = hindsight_goals(pose, TransitionConfig(hold_frames=(5, 20), final_goal_share=0.0),
                            np.random.default_rng(0))
    np.testing.assert_array_equal(g0, ref)
    # A share of 1: every goal is the last recorded position, reached (done) only at the last step.
    g1, d1 = hindsight_goals(pose, TransitionConfig(hold_frames=(5, 20), final_goal_share=1.0),
                             np.random.default_rng(0))
    np.testing.assert_array_equal(g1, np.broadcast_to(pose[-1, :2], g1.shape))
    np.testing.assert_array_equal(np.flatnonzero(d1), np.flatnonzero(np.abs(pose[1:, 0] - pose[-1, 0]) <= 0.5))
    # A share of 0.5: stretches of both kinds; each stretch's goal is either the last pose or
    # the N(10, 5) draw ahead (here within 30 m of its frame for the 10 +- 5 m draws).
    g5, _ = hindsight_goals(pose, TransitionConfig(hold_frames=(5, 20), final_goal_share=0.5),
                            np.random.default_rng(0))
    final = np.all(g5 == pose[-1, :2], axis=1)
    assert 0.2 < final[:150].mean() < 0.9
    ahead = g5[~final, 0] - pose[:-1][~final, 0]
    assert np.all((ahead >= 0) & (ahead <= 30.0))
    with pytest.raises(ValueError, match="final_goal_share"):
        TransitionConfig(final_goal_share=1.5)
