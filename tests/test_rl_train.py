"""Policy training: the pure `train` vmapped over seeds and hyperparameters, the host run driving
the same functions, exact resume after SIGKILL, the policy bundle, the CLI's bad input."""

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.nn.policy import NetworkConfig
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.rl.common import Networks
from halo_jax.rl.train import PolicyTrainConfig, default_policy_hparams, fit_policy, make_policy_train
from halo_jax.rl.rewards import RewardConfig
from halo_jax.rl.transitions import TransitionConfig, build_offline_data

TINY = RewardModelConfig(num_patches=16, feature_dim=8, d_model=8, num_layers=1, num_heads=1, mlp_dim=8,
                         head_hidden=(8,), mask_hw=(8, 8))
NETS = Networks(NetworkConfig(trunk=TINY, hidden=(16,)))
# Checkpoints (each redraws curves.png) at 4 and at the end; the kill lands on the one at 4, the
# interruption hook makes its own.
CFG = PolicyTrainConfig(algo="iql", steps=6, batch_size=8, updates_per_call=2, seeds=(0, 1), eval_every=2,
                        checkpoint_every=4)
pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py


def _write_data(root, train_data):
    """Three straight episodes with random features on disk (features.npy beside each)."""
    dirs = []
    for i in range(3):
        ep = train_data.straight_episode(root, f"e{i}", n=30)
        np.save(ep.path / "feats.npy", np.random.default_rng(i).normal(size=(30, 16, 8)).astype(np.float16))
        dirs.append(str(ep.path))
    return dirs


def _load(dirs):
    from halo_jax.data.episode import read_episode

    eps = [read_episode(d) for d in dirs]
    return build_offline_data(eps, [np.load(Path(d) / "feats.npy") for d in dirs], TransitionConfig(),
                              RewardConfig(kind="her"))


@pytest.fixture(scope="module")
def rl_data(tmp_path_factory, train_data):
    dirs = _write_data(tmp_path_factory.mktemp("rl_episodes"), train_data)
    return dirs, _load(dirs)


@pytest.fixture(scope="module")
def ref_run(rl_data, tmp_path_factory):
    """One uninterrupted host run of CFG (its run directory holds the bundles): the reference of
    both the pure-run and the resume tests, trained once (each host run re-traces its programs)."""
    out = tmp_path_factory.mktemp("rl_ref") / "ref"
    return out, fit_policy(rl_data[1], out, CFG, NETS, progress=False)


def _leaves_close(a, b, **tol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


def test_train_vmapped_over_3_seeds_and_hparams_equals_3_runs_and_the_host_run(rl_data, ref_run):
    _, data = rl_data
    train = make_policy_train(CFG, NETS, data)
    base = default_policy_hparams(CFG)
    # Three runs at once: seeds 0, 1, 2, the third with another critic learning rate and tau.
    hps = [base, base, dict(base, critic_lr=jnp.float32(3e-3), tau=jnp.float32(0.05))]
    keys = jnp.stack([jax.random.key(s) for s in (0, 1, 2)])
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *hps)
    v_agent, v_metrics = jax.jit(jax.vmap(train))(keys, stacked)
    assert v_metrics["train"]["critic/loss"].shape == (3, 3) and v_metrics["val"]["val/frechet"].shape == (3, 3)
    single = jax.jit(train)
    separate = [single(keys[i], hps[i]) for i in range(3)]
    # vmap batches the matmuls differently; Adam turns that rounding on near-zero gradients into
    # steps of up to lr, so parameters agree to a few lr (3e-4), the metrics closely.
    for i, (agent, metrics) in enumerate(separate):
        _leaves_close(jax.tree.map(lambda x: x[i], v_agent.critic), agent.critic, atol=3e-3)
        _leaves_close(jax.tree.map(lambda x: x[i], v_metrics), metrics, rtol=1e-3, atol=1e-5)
    # The seeds and the hyperparameters really change the run.
    c = [np.asarray(jax.tree.leaves(s[0].critic)[0]) for s in separate]
    assert not np.allclose(c[0], c[1]) and not np.allclose(c[1], c[2])
    np.testing.assert_allclose(float(v_agent.hparams["tau"][2]), 0.05)

    # The host run drives the same init / call / evaluate: seed 0 and 1 as the pure runs.
    host = ref_run[1]
    for i in (0, 1):
        _leaves_close(jax.tree.map(lambda x: x[i], host["agents"].actor), separate[i][0].actor, atol=3e-3)
    rows = [r for r in host["history"] if r["seed"] == 0]
    np.testing.assert_allclose([r["critic/loss"] for r in rows], np.asarray(separate[0][1]["train"]["critic/loss"]),
                               rtol=1e-3)
    np.testing.assert_allclose(rows[-1]["val/frechet"], float(separate[0][1]["val"]["val/frechet"][-1]), rtol=1e-3)


_KILL_SCRIPT = """
import sys, time
sys.path.insert(0, {tests!r})
import jax, numpy as np
from test_rl_train import CFG, NETS, _load
from halo_jax.rl.train import fit_policy
cfg = CFG
slow = {slow!r}
r = fit_policy(_load({dirs!r}), {out!r}, cfg, NETS, progress=False,
               on_step=(lambda s: time.sleep(slow)) if slow else None)
np.savez({out!r} + "/final.npz", *[np.asarray(x) for x in jax.tree.leaves(r["agents"])])
"""


def test_sigkill_then_resume_equals_an_uninterrupted_run_and_bundle_round_trip(rl_data, ref_run, tmp_path,
                                                                               train_data):
    from halo_jax.export import load_policy

    dirs, data = rl_data
    cfg = CFG
    ref_dir, ref = ref_run
    out = tmp_path / "run"
    env = dict(os.environ, JAX_PLATFORMS="cpu", **train_data.fast_compile_env)
    tests = str(Path(__file__).resolve().parent)
    train_data.kill_mid_run(_KILL_SCRIPT.format(tests=tests, dirs=dirs, out=str(out), slow=1.0), out, 6, env)
    # The resume runs in this process (the killed one was another): it restores only what the
    # killed process committed to disk.
    resumed_run = fit_policy(data, out, cfg, NETS, progress=False)
    assert resumed_run["step"] == 6
    got = [np.asarray(x) for x in jax.tree.leaves(resumed_run["agents"])]
    want = [np.asarray(x) for x in jax.tree.leaves(ref["agents"])]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows == json.loads(json.dumps(ref["history"]))
    assert {r["seed"] for r in rows} == {0, 1} and "val/frechet" in rows[-1] and "value/loss" in rows[0]
    assert (out / "curves.png").stat().st_size > 1000

    # Export round trip: the bundle's mean action is the trained actor's, in physical units.
    actor = load_policy(ref_dir / "policy_seed1.msgpack")
    feats, goal = jnp.asarray(data.bank[:3], jnp.float32), jnp.asarray(data.train.goal[:3])
    params1 = jax.tree.map(lambda x: x[1], ref["agents"].actor)
    mean, _ = jax.jit(NETS.policy.apply)(params1, feats, goal)  # one compile, not op by op
    np.testing.assert_allclose(actor.act(feats, goal), NETS.config.action_scale.denormalize(mean), rtol=1e-6, atol=1e-6)
    sample = np.asarray(actor.act(feats, goal, key=jax.random.key(0)))
    assert sample.shape == (3, 2) and not np.allclose(sample, actor.act(feats, goal))
    assert np.all(sample[:, 0] >= 0.0) and np.all(sample[:, 0] <= 2.0)

    # The interruption hook: True stops with a checkpoint; the rerun resumes to the end.
    hooked = fit_policy(data, tmp_path / "hooked", cfg, NETS, progress=False, on_step=lambda s: s >= 2)
    assert hooked["step"] == 2 and not hooked["bundles"]
    resumed = fit_policy(data, tmp_path / "hooked", cfg, NETS, progress=False)
    assert resumed["step"] == 6 and resumed["history"] == ref["history"]


def test_grid_actor_without_grid_actions_is_refused_before_anything_is_written(rl_data, tmp_path):
    import dataclasses

    from halo_jax.errors import InputError

    cfg = dataclasses.replace(CFG, grid_actor=True)
    with pytest.raises(InputError, match="grid_actor.*grid_augmentation"):
        fit_policy(rl_data[1], tmp_path / "run", cfg, NETS, progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(InputError, match="grid_actor.*grid_augmentation"):  # the pure run alike
        make_policy_train(cfg, NETS, rl_data[1])


def test_cli_bad_input_exit_2_one_line(tmp_path, bad_input):
    run = tmp_path / "run"
    bad_input.check(["train-policy", tmp_path / "nope", "--out", run], outputs=[run], match="not an episode directory")
    bad_input.check(["train-policy", tmp_path, "--out", run, "--steps", "7", "--updates-per-call", "2"], outputs=[run],
                    match="--steps")
    bad_input.check(["train-policy", tmp_path, "--out", run, "--micro-batch", "-1"], outputs=[run], match="--micro-batch")
