"""Reward training: schedule, the two data paths vs the in-graph run, SIGKILL + resume, sharding,
the CLI. (The learning test is tests/test_reward_learning.py.)"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.reward.dataset import DatasetConfig, load_preference_dataset
from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, fit_reward, lr_schedule, make_reward_train

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py
# No Transformer layer: these tests are about the training loop (schedule, data paths, resume),
# the layers are test_reward_model.py's (and this module's sharded step keeps one).
TINY = RewardModelConfig(d_model=16, num_heads=2, num_layers=0, mlp_dim=32, head_hidden=(16, 16))
# One configuration for the module's runs (the host loop's and the resume test's), so their
# functions compile once. curves.png is redrawn once per run, at its last epoch (a redraw costs
# more CPU than the run's steps).
SMALL_RUN = RewardTrainConfig(model=TINY, data=DatasetConfig(val_fraction=0.5), batch_size=2, epochs=4,
                        warmup_epochs=1, t0_epochs=1, checkpoint_every=4, eval_batch_size=4, plot_every=4)


def _episodes(root, train_data, n=2, t=5):
    return [train_data.make_episode(root, f"e{i}", t=t, seed=10 + i) for i in range(n)]


def test_schedule_is_warmup_then_warm_restarts():
    cfg = RewardTrainConfig(warmup_epochs=3, t0_epochs=25, t_mult=2, epochs=200, warmup_start=0.01)
    s = lr_schedule(cfg, steps_per_epoch=10)
    assert float(s(0)) == pytest.approx(0.01)
    assert float(s(30)) == pytest.approx(1.0)  # warm-up done, first cycle starts at the peak
    assert float(s(30 + 125)) == pytest.approx(0.5, abs=1e-3)  # middle of the 250-step cycle
    assert float(s(30 + 249)) < 0.01 and float(s(30 + 250)) == pytest.approx(1.0)  # restart
    assert float(s(30 + 250 + 500)) == pytest.approx(1.0)  # second cycle is twice as long


def test_chunked_step_equals_the_whole_batch_step():
    """micro_batch chunks: the same update and metrics as one pass over the batch (dropout off,
    so both compute the same function; per-chunk dropout keys are `accumulate`'s j, tested in
    test_microbatch.py)."""
    import dataclasses

    from halo_jax.reward.dataset import RewardBatch, preference_targets
    from halo_jax.reward.train import make_functions

    rng = np.random.default_rng(0)
    refs = np.stack([rng.uniform(0.3, 1.2, 8), rng.uniform(-0.6, 0.6, 8)], -1)
    acts, ranks, targets = preference_targets(refs, rng.random((8, 5)) < 0.5)
    batch = RewardBatch(features=rng.normal(size=(8, 256, 384)).astype(np.float16), actions=acts, rankings=ranks,
                        targets=targets)
    no_drop = dataclasses.replace(TINY, transformer_dropout=0.0, head_dropout=0.0)
    out = {}
    for micro in (0, 2):
        cfg = dataclasses.replace(SMALL_RUN, model=no_drop, batch_size=8, micro_batch=micro)
        fns = make_functions(cfg, 8, 0)
        assert fns.micro_batch == micro
        state = jax.jit(fns.init)(jax.random.key(0), default_reward_hparams(cfg), batch)
        out[micro] = jax.jit(fns.step)(state, batch, fns.step_key(jax.random.key(1), 0))
    for x, y in zip(jax.tree.leaves(out[0]), jax.tree.leaves(out[2])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=2e-6)
    assert float(out[0][1]["optim/grad_norm"]) > 0


def test_host_loop_both_data_paths_equal_the_in_graph_run(tmp_path, train_data):
    ds = load_preference_dataset(_episodes(tmp_path, train_data), TINY, SMALL_RUN.data)
    key, hp = jax.random.key(3), default_reward_hparams(SMALL_RUN)
    state, hist = jax.jit(make_reward_train(SMALL_RUN, ds))(key, hp)
    a = fit_reward(SMALL_RUN, ds, tmp_path / "a", key=key, data_path="in_graph", progress=False)
    b = fit_reward(SMALL_RUN, ds, tmp_path / "b", key=key, data_path="streamed", progress=False)
    for run in (a, b):
        for x, y in zip(jax.tree.leaves(state.best_params), jax.tree.leaves(run["state"].best_params)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=5e-5)  # Adam amplifies 1e-7 noise on ~0 grads
        for k in ("val/loss/pl", "train/loss/total", "best_val", "optim/lr"):
            np.testing.assert_allclose([h[k] for h in run["history"]], np.asarray(hist[k]), rtol=1e-5, err_msg=k)
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    for k in ("train/loss/pl", "train/loss/div", "train/loss/l2", "train/loss/focal", "val/rank/top1",
              "val/rank/kendall_tau", "train/optim/grad_norm", "optim/lr"):
        assert np.isfinite(rows[-1][k]), k
    assert (tmp_path / "a" / "curves.png").stat().st_size > 1000
    assert int(a["state"].step) == 4 * a["functions"].steps_per_epoch


_KILL_SCRIPT = """
import json, time
import jax, numpy as np
from halo_jax.reward.dataset import load_preference_dataset
from halo_jax.reward.train import RewardTrainConfig, fit_reward
cfg = RewardTrainConfig.from_dict(json.loads({cfg!r}))
ds = load_preference_dataset({eps!r}, cfg.model, cfg.data)
slow = {slow!r}
r = fit_reward(cfg, ds, {out!r}, progress=False, on_step=(lambda s: time.sleep(slow)) if slow else None)
np.savez({out!r} + "/final.npz", *[np.asarray(x) for x in jax.tree.leaves(r["state"].params)])
"""


def _script(cfg, eps, out, slow):
    return _KILL_SCRIPT.format(cfg=json.dumps(cfg.to_dict()), eps=[str(e) for e in eps], out=str(out), slow=slow)


def test_sigkill_then_resume_equals_an_uninterrupted_run(tmp_path, train_data):
    eps = _episodes(tmp_path, train_data)
    env = dict(os.environ, JAX_PLATFORMS="cpu", **train_data.fast_compile_env)
    # Reference: never stopped (in this process).
    cfg = SMALL_RUN
    ds = load_preference_dataset(eps, TINY, cfg.data)
    ref = fit_reward(cfg, ds, tmp_path / "ref", progress=False)
    total = int(ref["state"].step)
    # Killed part-way with SIGKILL once a mid-run checkpoint is committed, then resumed.
    out = tmp_path / "run"
    train_data.kill_mid_run(_script(cfg, eps, out, 0.5), out, total, env)
    r = subprocess.run([sys.executable, "-c", _script(cfg, eps, out, 0.0)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    got = np.load(out / "final.npz")
    want = [np.asarray(x) for x in jax.tree.leaves(ref["state"].params)]
    assert len(got.files) == len(want)
    for i, w in enumerate(want):
        np.testing.assert_array_equal(got[f"arr_{i}"], w)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3]
    ref_rows = [json.loads(line) for line in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    assert [{k: v for k, v in r.items() if k != "time_s"} for r in rows] == \
        [{k: v for k, v in r.items() if k != "time_s"} for r in ref_rows]

    # The interruption hook: True stops after that step with a checkpoint; a rerun finishes the run.
    hooked = fit_reward(cfg, ds, tmp_path / "hooked", progress=False, on_step=lambda s: s >= 3)
    assert hooked["stopped_by_hook"] and int(hooked["state"].step) == 3
    done = fit_reward(cfg, ds, tmp_path / "hooked", progress=False)
    for x, y in zip(jax.tree.leaves(done["state"].params), jax.tree.leaves(ref["state"].params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


_SHARD_SCRIPT = """
import os
# Four host devices, with the suite's compiler setting (tests/conftest.py; the two programs
# compared below are compiled with the same emitters).
os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=4 --xla_cpu_use_fusion_emitters=false "
                           "--xla_cpu_parallel_codegen_split_count=1")
os.environ["JAX_PLATFORMS"] = "cpu"
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.reward.dataset import DatasetConfig
from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_functions
TINY = RewardModelConfig(d_model=16, num_heads=2, num_layers=1, mlp_dim=32, head_hidden=(16, 16))
SMALL_RUN = RewardTrainConfig(model=TINY, data=DatasetConfig(val_fraction=0.5), batch_size=2, epochs=2,
                              warmup_epochs=1, t0_epochs=1, checkpoint_every=2, eval_batch_size=4, plot_every=1)
assert jax.device_count() == 4
rng = np.random.default_rng(0)
from halo_jax.reward.dataset import RewardBatch, preference_targets
refs = np.stack([rng.uniform(0.3, 1.2, 8), rng.uniform(-0.6, 0.6, 8)], -1)
acts, ranks, targets = preference_targets(refs, rng.random((8, 5)) < 0.5)
batch = RewardBatch(features=rng.normal(size=(8, 256, 384)).astype(np.float16), actions=acts, rankings=ranks,
                    targets=targets)
import dataclasses
cfg = dataclasses.replace(SMALL_RUN, batch_size=8, micro_batch=4)  # 2 chunks of 4, one row per device
fns = make_functions(cfg, 8, 0, 4)
assert fns.batch_size == 8
state = jax.jit(fns.init)(jax.random.key(0), default_reward_hparams(cfg), batch)
key = fns.step_key(jax.random.key(1), 0)
single = jax.jit(fns.step)(state, jax.device_put(batch, jax.devices()[0]), key)
mesh = Mesh(np.asarray(jax.devices()), ("data",))
repl, shard = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
sb = jax.device_put(batch, shard)
assert len(sb.features.sharding.device_set) == 4
sharded = jax.jit(fns.step, out_shardings=(repl, repl))(jax.device_put(state, repl), sb, key)
for x, y in zip(jax.tree.leaves(single), jax.tree.leaves(sharded)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-5, atol=2e-6)
print("sharded-ok", float(single[1]["loss/total"]), float(sharded[1]["loss/total"]))
"""


def test_sharded_step_equals_single_device_step():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    r = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "sharded-ok" in r.stdout, r.stdout + r.stderr
