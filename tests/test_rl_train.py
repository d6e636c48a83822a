"""The training loop: resume equality, policy-bundle round trip, CLI bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.nn.policy import NetworkConfig
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.rl.common import Networks
from halo_jax.rl.train import TrainConfig, fit
from halo_jax.rl.transitions import RewardConfig, TransitionConfig, build_offline_data

TINY = RewardModelConfig(num_patches=16, feature_dim=8, d_model=8, num_layers=1, num_heads=2, mlp_dim=16,
                         head_hidden=(16, 16), mask_hw=(8, 8))
NETS = Networks(NetworkConfig(trunk=TINY, hidden=(16, 16)))


def _data(tmp_path):
    from test_rl_transitions import _straight_episode

    eps = [_straight_episode(tmp_path, f"e{i}", n=30) for i in range(3)]
    feats = [np.random.default_rng(i).normal(size=(30, 16, 8)).astype(np.float16) for i in range(3)]
    return build_offline_data(eps, feats, TransitionConfig(), RewardConfig(kind="her"))


def test_resume_equals_uninterrupted_and_policy_bundle_round_trip(tmp_path):
    from halo_jax.export import load_policy

    data = _data(tmp_path)
    cfg = TrainConfig(algo="iql", steps=4, batch_size=8, updates_per_call=2, seeds=(0, 1), eval_every=2,
                      checkpoint_every=2)
    full = fit(data, tmp_path / "full", cfg, NETS, progress=False)
    fit(data, tmp_path / "resumed", cfg, NETS, progress=False, stop_after=2)
    resumed = fit(data, tmp_path / "resumed", cfg, NETS, progress=False)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), full["agents"], resumed["agents"])
    assert [r["critic/loss"] for r in full["history"]] == [r["critic/loss"] for r in resumed["history"]]
    rows = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert {r["seed"] for r in rows} == {0, 1} and "val/frechet" in rows[-1] and "value/loss" in rows[0]
    assert (tmp_path / "full" / "curves.png").stat().st_size > 1000

    # Export round trip: the bundle's mean action is the trained actor's, in physical units.
    actor = load_policy(tmp_path / "full" / "policy_seed1.msgpack")
    feats, goal = jnp.asarray(data.bank[:3], jnp.float32), jnp.asarray(data.train.goal[:3])
    params1 = jax.tree.map(lambda x: x[1], full["agents"].actor)
    mean, _ = NETS.policy.apply(params1, feats, goal)
    np.testing.assert_allclose(actor.act(feats, goal), NETS.config.action_scale.denormalize(mean), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(actor.act(feats[0], goal[0]), actor.act(feats, goal)[0], rtol=1e-6)
    sample = np.asarray(actor.act(feats, goal, key=jax.random.key(0)))
    assert sample.shape == (3, 2) and not np.allclose(sample, actor.act(feats, goal))
    assert np.all(sample[:, 0] >= 0.0) and np.all(sample[:, 0] <= 2.0)


def test_cli_bad_input_exit_2_one_line(tmp_path, capsys):
    from halo_jax.cli import main

    rc = main(["train-policy", str(tmp_path / "nope"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not an episode directory" in err[0]
    rc = main(["train-policy", str(tmp_path), "--out", str(tmp_path / "run"), "--steps", "7", "--updates-per-call", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--steps" in err[0]
    rc = main(["train-policy", str(tmp_path), "--out", str(tmp_path / "run"), "--micro-batch", "-1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--micro-batch" in err[0]
    assert not (tmp_path / "run").exists()
