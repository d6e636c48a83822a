"""Two-stage reward training: the restart starts exactly from stage 1's best parameters with a
fresh optimiser and schedule, both paths agree, the curves show both stages, and a missing,
foreign or damaged --init-from run is one line, exit 2."""

import json
import shutil

import jax
import numpy as np
import pytest

from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.reward.dataset import DatasetConfig, load_preference_dataset
from halo_jax.reward.train import (RewardTrainConfig, default_reward_hparams, fit_reward, fit_reward_two_stage,
                                   load_init_params, make_reward_train, restart_config)

pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py
TINY = RewardModelConfig(d_model=8, num_heads=2, num_layers=1, mlp_dim=16)  # the CLI model of CLI_TINY
# curves.png is drawn once per run, at its last epoch (plot_every = epochs; restart_config keeps
# it): a redraw costs more CPU than a tiny run's steps.
RUN1 = RewardTrainConfig(model=TINY, data=DatasetConfig(val_fraction=0.5), batch_size=2, epochs=2,
                         warmup_epochs=1, t0_epochs=1, checkpoint_every=100, eval_batch_size=4, plot_every=2,
                         learning_rate=3e-3)
CLI_TINY = ["--d-model", "8", "--heads", "2", "--layers", "1", "--mlp-dim", "16"]


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.fixture(scope="module")
def stage1(tmp_path_factory, train_data):
    """Two answered episodes and a finished two-epoch first stage on them (a real orbax run)."""
    root = tmp_path_factory.mktemp("two_stage")
    eps = [train_data.make_episode(root, f"e{i}", t=5, seed=20 + i) for i in range(2)]
    ds = load_preference_dataset(eps, TINY, RUN1.data)
    out = fit_reward(RUN1, ds, root / "stage1", key=jax.random.key(1), progress=False)
    return root, eps, ds, out


def test_restart_starts_from_stage1_best_with_a_fresh_optimiser(stage1, tmp_path):
    root, _, ds, first = stage1
    best1 = first["state"].best_params
    params, digest = load_init_params(root / "stage1", RUN1, ds)
    for a, b in zip(_leaves(params), _leaves(best1)):
        np.testing.assert_array_equal(a, b)
    # At learning rate 0 nothing moves: the restart's parameters are stage 1's best, bit for bit,
    # and since no epoch beats the starting point's validation loss, the best stays the start.
    # (The rate is a traced hyperparameter: the frozen run and the real restart below share one
    # configuration, so their programs compile once.)
    cfg2 = restart_config(RUN1, root / "stage1", lr_scale=0.1, epochs=2)
    hp = dict(default_reward_hparams(cfg2), learning_rate=np.float32(0.0))
    out = fit_reward(cfg2, ds, tmp_path / "frozen", key=jax.random.key(5), hparams=hp, progress=False)
    st = out["state"]
    for a, b in zip(_leaves(st.params) + _leaves(st.best_params), _leaves(best1) * 2):
        np.testing.assert_array_equal(a, b)
    assert int(st.best_epoch) == -1
    # The starting point's validation loss is the bar the restart must beat: the epochs' own
    # validation loss of the unchanged parameters equals it.
    assert float(st.best_val) == pytest.approx(out["history"][0]["val/loss/total"], rel=1e-6)
    # A real restart: a fresh optimiser (step counts from 0) and a fresh schedule (the first
    # epoch runs at the new peak rate, no warm-up), and config.json records where it started.
    assert cfg2.learning_rate == pytest.approx(3e-4) and cfg2.warmup_epochs == 0
    second = fit_reward(cfg2, ds, tmp_path / "s2", key=jax.random.key(5), progress=False)
    spe = second["functions"].steps_per_epoch
    assert int(second["state"].step) == 2 * spe
    assert second["history"][0]["optim/lr"] == pytest.approx(3e-4 * float(second["functions"].schedule(spe - 1)))
    assert float(second["functions"].schedule(0)) == pytest.approx(1.0)
    saved = json.loads((tmp_path / "s2" / "config.json").read_text())
    assert saved["config"]["init_from"] == str(root / "stage1") and saved["init_params_sha256"] == digest
    moved = max(float(np.max(np.abs(a - b))) for a, b in zip(_leaves(second["state"].params), _leaves(best1)))
    assert moved > 0
    # The in-graph path, started from the same parameters, gives the same run.
    # The two programs round differently; on a parameter whose gradient is zero up to rounding
    # (an attention key bias), AdamW's first steps are +-lr whatever the rounding's sign, so such
    # elements agree to 2 lr per step; all but a few agree to float32 rounding.
    state, hist = jax.jit(make_reward_train(cfg2, ds))(jax.random.key(5), default_reward_hparams(cfg2), params)
    a, b = (np.concatenate([x.ravel() for x in _leaves(s.params)]) for s in (state, second["state"]))
    np.testing.assert_allclose(a, b, rtol=0, atol=2 * cfg2.learning_rate * int(state.step))
    assert np.mean(np.isclose(a, b, rtol=1e-4, atol=5e-5)) > 0.99
    np.testing.assert_allclose(np.asarray(hist["val/loss/total"]), [h["val/loss/total"] for h in second["history"]],
                               rtol=1e-5)
    assert float(state.best_val) == pytest.approx(float(second["state"].best_val), rel=1e-5)
    # Rerunning the same restart resumes (the resume rule): nothing more to do, same parameters.
    again = fit_reward(cfg2, ds, tmp_path / "s2", key=jax.random.key(5), progress=False)
    for a, b in zip(_leaves(again["state"].params), _leaves(second["state"].params)):
        np.testing.assert_array_equal(a, b)


def test_two_stage_function_runs_both_and_draws_both(stage1, tmp_path):
    _, _, ds, _ = stage1
    cfg1 = RUN1  # the module's stage 1 configuration: its programs are compiled already
    cfg2 = restart_config(cfg1, "ignored", lr_scale=0.1, epochs=2)
    out = fit_reward_two_stage(cfg1, cfg2, ds, tmp_path / "two", key=jax.random.key(2), progress=False)
    best1 = out["stage1"]["state"].best_params
    again, _ = load_init_params(tmp_path / "two" / "stage1", cfg2, ds)
    for a, b in zip(_leaves(again), _leaves(best1)):
        np.testing.assert_array_equal(a, b)
    assert json.loads((tmp_path / "two" / "stage2" / "config.json").read_text())["config"]["init_from"] == \
        str(tmp_path / "two" / "stage1")
    h = out["history"]
    assert [r["stage"] for r in h] == [1, 1, 2, 2] and [r["epoch"] for r in h] == [0, 1, 2, 3]
    assert [r["stage_epoch"] for r in h] == [0, 1, 0, 1]
    assert (tmp_path / "two" / "curves.png").stat().st_size > 1000
    assert (tmp_path / "two" / "stage2" / "curves.png").stat().st_size > 1000


def _argv(eps, out, init):
    return ["train-reward", *map(str, eps), "--out", str(out), "--epochs", "1", "--batch-size", "2",
            "--val-fraction", "0.5", "--no-progress", "--init-from", str(init), *CLI_TINY]


def test_cli_init_from(stage1, tmp_path, capsys):
    from halo_jax.cli import main

    root, eps, _, _ = stage1
    # The module's stage 1 was trained with another learning rate: the CLI only needs its model.
    assert main(_argv(eps, tmp_path / "ok", root / "stage1") + ["--lr", "1e-4"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["init_from"] == str(root / "stage1")


def _damaged(src, dst, how):
    shutil.copytree(src, dst)
    if how == "checkpoint":
        files = [p for p in (dst / "checkpoints").rglob("*") if p.is_file() and "state" in p.parts]
        assert files
        for p in files:
            p.write_bytes(b"\x00garbage" * 7)
    elif how == "config":
        (dst / "config.json").write_text("{not json")
    elif how == "policy":  # a run of another kind: a policy run's config has no reward model
        (dst / "config.json").write_text(json.dumps({"config": {"algo": "iql", "steps": 40}}))
    elif how == "no_checkpoint":
        shutil.rmtree(dst / "checkpoints")
    return dst


@pytest.mark.parametrize("how, match", [
    ("missing", r"--init-from: .*nowhere is not a directory"),
    ("no_checkpoint", r"holds no finished checkpoint"),
    ("checkpoint", r"checkpoints/\d+: unreadable checkpoint"),
    ("config", r"config\.json: not the configuration of a train-reward run"),
    ("policy", r"config\.json: not a train-reward run"),
    ("model", r"config\.json: config\.model\.d_model differs"),
])
def test_cli_bad_init_from(stage1, tmp_path, bad_input, how, match):
    root, eps, _, _ = stage1
    out = tmp_path / "out"
    if how == "missing":
        init = tmp_path / "nowhere"
    elif how == "model":
        init = root / "stage1"  # d_model 8 there, 16 asked for here
    else:
        init = _damaged(root / "stage1", tmp_path / how, how)
    argv = _argv(eps, out, init)
    if how == "model":
        argv = argv[:-len(CLI_TINY)] + ["--d-model", "16", "--heads", "2", "--layers", "1", "--mlp-dim", "16"]
    inputs = [*eps] + ([init] if init.exists() else [])
    bad_input.check(argv, inputs=inputs, outputs=[out], match=match)
