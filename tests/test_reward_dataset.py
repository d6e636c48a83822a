"""PreferenceDataset: grids/rankings/targets per answered frame, the by-episode split, bad inputs."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.preferences import action_grid, preference_ranking, preference_scores
from halo_jax.reward.dataset import DatasetConfig, load_preference_dataset


def test_frames_references_and_targets(tmp_path, train_data):
    answered = np.array([1, 1, 0, 1, 1, 0], bool)
    e0 = train_data.make_episode(tmp_path, "e0", answered=answered, danger=(3, 4), corrective={3: (0.3, -0.48)}, seed=1)
    e1 = train_data.make_episode(tmp_path, "e1", seed=2)
    ds = load_preference_dataset([e0, e1], config=DatasetConfig(val_fraction=0.5, seed=0))
    # e0: frames 0, 1, 3 (4 is danger without a corrective: skipped); e1: all 6.
    e0_rows = np.flatnonzero(ds.episode_index == 0)
    assert ds.frame_index[e0_rows].tolist() == [0, 1, 3]
    assert ds.skipped_danger == 1 and len(ds) == 9
    from halo_jax.data.episode import read_episode
    ep = read_episode(e0)
    np.testing.assert_allclose(ds.references[e0_rows[0]], [ep.v[0], ep.omega[0]], rtol=1e-6)
    np.testing.assert_allclose(ds.references[e0_rows[2]], [0.3, -0.48])  # the corrective action
    # Targets are the preference module's, row by row.
    r = e0_rows[2]
    acts = action_grid(jnp.asarray(ds.references[r]))
    np.testing.assert_allclose(ds.actions[r], np.asarray(acts), rtol=1e-6)
    ans = jnp.asarray(ds.answers[r])
    np.testing.assert_array_equal(ds.rankings[r], np.asarray(preference_ranking(acts, acts[12], ans[:4], ans[4])))
    np.testing.assert_allclose(ds.targets[r], np.asarray(preference_scores(acts, acts[12], ans[:4], ans[4])), rtol=1e-5)
    assert ds.actions.shape == (9, 25, 2) and ds.rankings.shape == (9, 25) and ds.targets.shape == (9, 25)
    assert np.all(ds.rankings[:, 0] == 12)
    assert ds.targets[r].sum() < 0  # danger: lambda < 0
    # Features are read from the memory map, by (episode, frame).
    from halo_jax.data.features import read_features
    f, _ = read_features(e1)
    rows = np.flatnonzero(ds.episode_index == 1)[[4, 1]]
    np.testing.assert_array_equal(ds.gather_features(rows), f[ds.frame_index[rows]])


def test_danger_recorded_last_puts_the_recorded_action_in_place_of_the_least_preferred(tmp_path, train_data):
    from halo_jax.data.episode import read_episode
    from halo_jax.reward.train import RewardTrainConfig

    # Frame 1: danger, corrective far from the recorded action; frame 4: danger, corrective within
    # half a grid step of it (keeps its grid); the rest are not danger frames.
    e0 = train_data.make_episode(tmp_path, "e0", danger=(1, 4), seed=3,
                                 corrective={1: (0.2, -1.2), 4: (0.0, 0.0)})
    ep = read_episode(e0)
    from halo_jax.data.answers import read_answers
    ans = read_answers(e0, num_frames=len(ep))
    ans.corrective[4] = (ep.v[4] + 0.1, ep.omega[4] - 0.1)  # 1/3 and 0.4 of a step away
    from halo_jax.data.answers import write_answers
    write_answers(e0, ans)
    e1 = train_data.make_episode(tmp_path, "e1", seed=4)
    plain = load_preference_dataset([e0, e1], config=DatasetConfig(val_fraction=0.5))
    on = load_preference_dataset([e0, e1], config=DatasetConfig(val_fraction=0.5, danger_recorded_last=True))
    rows = np.flatnonzero(on.episode_index == 0)
    r1, r4 = rows[1], rows[4]
    others = np.setdiff1d(np.arange(len(on)), [r1])
    for name in ("actions", "rankings", "targets", "references"):
        np.testing.assert_array_equal(getattr(on, name)[others], getattr(plain, name)[others])
    # Frame 1: the plain grid's last-ranked slot now holds the recorded action ...
    slot = int(plain.rankings[r1, -1])
    recorded = np.array([ep.v[1], ep.omega[1]], np.float32)
    np.testing.assert_allclose(on.actions[r1, slot], recorded)
    keep = np.arange(25) != slot
    np.testing.assert_array_equal(on.actions[r1, keep], plain.actions[r1, keep])
    # ... and its ranking and targets are the preference module's on the changed set, the
    # corrective action (the reference, index 12) first and the recorded action last.
    acts, ref, a = jnp.asarray(on.actions[r1]), jnp.asarray([0.2, -1.2]), jnp.asarray(on.answers[r1])
    np.testing.assert_array_equal(on.rankings[r1], np.asarray(preference_ranking(acts, ref, a[:4], a[4])))
    np.testing.assert_allclose(on.targets[r1], np.asarray(preference_scores(acts, ref, a[:4], a[4])), rtol=1e-5)
    assert on.rankings[r1, 0] == 12 and on.rankings[r1, -1] == slot
    # Off, the option stays out of the configs runs write; on, it is recorded.
    assert "danger_recorded_last" not in RewardTrainConfig().to_dict()["data"]
    cfg = RewardTrainConfig(data=DatasetConfig(danger_recorded_last=True))
    assert cfg.to_dict()["data"]["danger_recorded_last"] is True
    assert RewardTrainConfig.from_dict(cfg.to_dict()) == cfg


def test_split_is_by_episode_and_fixed_by_seed(tmp_path, train_data):
    eps = [train_data.make_episode(tmp_path, f"e{i}", t=3, seed=i, features=np.zeros((3, 256, 384))) for i in range(5)]
    a = load_preference_dataset(eps)
    b = load_preference_dataset(eps)
    assert a.val_episodes == b.val_episodes and len(a.val_episodes) == 1  # 20% of 5
    val_eps = set(np.unique(a.episode_index[a.is_val]).tolist())
    train_eps = set(np.unique(a.episode_index[~a.is_val]).tolist())
    assert val_eps == set(a.val_episodes) and not (val_eps & train_eps)
    seeds = {load_preference_dataset(eps, config=DatasetConfig(seed=s)).val_episodes for s in range(6)}
    assert len(seeds) > 1


def test_nan_features_are_refused(tmp_path, train_data):
    f = np.zeros((4, 256, 384), np.float16)
    f[2, 10, 3] = np.nan
    e0 = train_data.make_episode(tmp_path, "e0", t=4, features=f)
    e1 = train_data.make_episode(tmp_path, "e1", t=4)
    with pytest.raises(InputError, match=r"features.npy: NaN or inf features at frame 2"):
        load_preference_dataset([e0, e1])


def test_other_encoder_is_refused(tmp_path, train_data):
    e0 = train_data.make_episode(tmp_path, "e0", t=3, encoder="dinov2_vitb14", features=np.zeros((3, 256, 384)))
    with pytest.raises(InputError, match=r"features.json: .*dinov2_vitb14.*expects 'dinov2_vits14'"):
        load_preference_dataset([e0])


def test_mismatched_lengths_are_refused(tmp_path, train_data):
    e0 = train_data.make_episode(tmp_path, "e0", t=4)
    train_data.write_features_file(e0, np.zeros((3, 256, 384)))
    with pytest.raises(InputError, match=r"features.npy: 3 feature frames for an episode of 4 frames"):
        load_preference_dataset([e0])
    e1 = train_data.make_episode(tmp_path, "e1", t=4)
    train_data.write_features_file(e1, np.zeros((4, 256, 100)))
    with pytest.raises(InputError, match=r"patch features of shape \(256, 100\)"):
        load_preference_dataset([e1])
    e2 = train_data.make_episode(tmp_path, "e2", t=4)
    meta = json.loads((e2 / "answers.json").read_text())
    meta["num_frames"] = 5
    (e2 / "answers.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="answers"):
        load_preference_dataset([e2])


def test_empty_splits_are_refused(tmp_path, train_data):
    e0 = train_data.make_episode(tmp_path, "e0", t=3)
    with pytest.raises(InputError, match="at least 2 episodes"):
        load_preference_dataset([e0])
    e1 = train_data.make_episode(tmp_path, "e1", t=3, answered=np.zeros(3, bool))
    # Two episodes, 50% split: whichever is validation, one side has no answered frame.
    with pytest.raises(InputError, match="split is empty"):
        load_preference_dataset([e0, e1], config=DatasetConfig(val_fraction=0.5))
    with pytest.raises(InputError, match="none given"):
        load_preference_dataset([])
