"""Reward bundle: identical rewards after the round trip, a loader free of training code and orbax,
and the train-reward -> export-reward -> show-reward command chain with its bad-input errors."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.cli import main
from halo_jax.errors import InputError
from halo_jax.export import export_reward, load_reward, read_reward_bundle
from halo_jax.nn.reward_model import ActionGridConfig, RewardModel, RewardModelConfig, model_camera

TINY = RewardModelConfig(d_model=16, num_heads=2, num_layers=1, mlp_dim=32, head_hidden=(16, 16), camera="spot")


@pytest.fixture(scope="module")
def model_params():
    """TINY's parameters, features and actions: initialised once for the module, in one jitted
    program (eagerly, Flax's init compiles op by op)."""
    f = jax.random.normal(jax.random.key(0), (2, 256, 384)).astype(jnp.float16)
    a = jnp.stack([jnp.linspace(0.2, 1.4, 25), jnp.linspace(-0.8, 0.8, 25)], -1)[None].repeat(2, 0)
    return jax.jit(RewardModel(TINY).init)(jax.random.key(1), f, a)["params"], f, a


def test_round_trip_gives_identical_rewards(tmp_path, model_params):
    params, f, a = model_params
    grid = ActionGridConfig(v_res=0.25)
    path = export_reward(tmp_path / "r.msgpack", params, TINY, grid=grid, meta={"step": 7})
    b = read_reward_bundle(path)
    assert b["model"] == TINY and b["grid"] == grid and b["camera"] == model_camera(TINY) and b["meta"]["step"] == 7
    scorer = load_reward(path)
    want = jax.jit(lambda p, f, a: RewardModel(TINY).apply({"params": p}, f, a, train=False))(params, f, a)
    np.testing.assert_array_equal(np.asarray(scorer.score(f, a)), np.asarray(want))
    np.testing.assert_allclose(np.asarray(scorer(f[0], a[0])), np.asarray(want[0]), rtol=1e-5)  # batch of 1: another program


def test_bundle_without_aggregation_field_keeps_the_weighted_mean(tmp_path, model_params):
    """Bundles written before `RewardModelConfig.aggregation` existed load with the pooling they
    were trained with; a bundle that names the other pooling scores with it."""
    import msgpack

    params, f, a = model_params
    path = export_reward(tmp_path / "r.msgpack", params, TINY)
    raw = msgpack.unpackb(path.read_bytes(), raw=False)
    del raw["model"]["aggregation"]
    old = tmp_path / "old.msgpack"
    old.write_bytes(msgpack.packb(raw, use_bin_type=True))
    assert read_reward_bundle(old)["model"].aggregation == "weighted_mean"
    np.testing.assert_array_equal(np.asarray(load_reward(old).score(f, a)), np.asarray(load_reward(path).score(f, a)))
    mod = dataclasses.replace(TINY, aggregation="modulated_mean")
    scorer = load_reward(export_reward(tmp_path / "m.msgpack", params, mod))
    want = jax.jit(lambda p, f, a: RewardModel(mod).apply({"params": p}, f, a, train=False))(params, f, a)
    np.testing.assert_array_equal(np.asarray(scorer.score(f, a)), np.asarray(want))
    assert not np.allclose(np.asarray(want), np.asarray(load_reward(path).score(f, a)))


def test_loader_needs_no_training_code(tmp_path, model_params):
    params, f, a = model_params
    path = export_reward(tmp_path / "r.msgpack", params, TINY)
    np.save(tmp_path / "f.npy", np.asarray(f))
    np.save(tmp_path / "a.npy", np.asarray(a))
    code = (f"import sys, numpy as np\nfrom halo_jax.export import load_reward\n"
            f"s = load_reward({str(path)!r})\nr = s.score(np.load({str(tmp_path / 'f.npy')!r}), np.load({str(tmp_path / 'a.npy')!r}))\n"
            "bad = [m for m in sys.modules if m.startswith(('orbax', 'optax', 'halo_jax.reward', 'halo_jax.losses'))]\n"
            "assert not bad, bad\nprint(r.shape)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0 and "(2, 25)" in r.stdout, r.stdout + r.stderr


def test_corrupt_bundles_are_refused(tmp_path):
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not msgpack at all \xff\x00")
    with pytest.raises(InputError, match="bad.msgpack"):
        load_reward(bad)
    import msgpack
    other = tmp_path / "other.msgpack"
    other.write_bytes(msgpack.packb({"format": "something-else"}))
    with pytest.raises(InputError, match="not a halo-jax/reward-bundle"):
        load_reward(other)
    with pytest.raises(InputError, match="no such bundle"):
        load_reward(tmp_path / "missing.msgpack")


def test_train_export_show_commands(tmp_path, capsys, train_data):
    eps = [str(train_data.make_episode(tmp_path, f"e{i}", t=5, seed=i)) for i in range(2)]
    out = tmp_path / "run"
    tiny = ["--d-model", "16", "--heads", "2", "--layers", "1", "--mlp-dim", "32"]
    assert main(["train-reward", *eps, "--out", str(out), "--epochs", "2", "--batch-size", "2",
                 "--val-fraction", "0.5", "--checkpoint-every", "1", "--no-progress", "--warmup-epochs", "1",
                 *tiny]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["epochs"] == 2 and (out / "curves.png").exists() and (out / "metrics.jsonl").exists()
    # A second run into the same directory with another configuration is refused, nothing changed.
    before = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert main(["train-reward", *eps, "--out", str(out), "--epochs", "2", "--no-progress", *tiny]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config.json: config.data.val_fraction is 0.5 in this run, 0.2 now" in err[0]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == before

    bundle = tmp_path / "reward.msgpack"
    assert main(["export-reward", str(out), str(bundle)]) == 0
    capsys.readouterr()
    scorer = load_reward(bundle)
    assert scorer.model.d_model == 16
    png = tmp_path / "frames.png"
    assert main(["show-reward", str(bundle), eps[0], "--frames", "0,3", "--out", str(png)]) == 0
    assert png.stat().st_size > 5000

    # Bad inputs: one line on stderr, exit code 2, nothing written.
    for argv, needle in [
        (["export-reward", str(tmp_path / "nope"), str(tmp_path / "x.msgpack")], "nope"),
        (["show-reward", str(bundle), eps[0], "--frames", "9"], "out of range"),
        (["train-reward", eps[0], "--out", str(tmp_path / "solo"), "--no-progress", *tiny], "at least 2 episodes"),
        (["train-reward", *eps, "--out", str(tmp_path / "z"), "--lr", "-1", "--no-progress"], "--lr"),
        (["train-reward", *eps, "--out", str(tmp_path / "z"), "--micro-batch", "-2", "--no-progress"], "--micro-batch"),
    ]:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x.msgpack").exists() and not (tmp_path / "solo").exists() and not (tmp_path / "z").exists()
