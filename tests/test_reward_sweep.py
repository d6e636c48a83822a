"""The sweep: K configurations in one jax.jit(jax.vmap(train)) equal K separate runs, and the
experiment script writes its table and plot (a one-step smoke run of experiments/sweep_reward.py)."""

import csv

import jax
import numpy as np

from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.reward.dataset import DatasetConfig, load_preference_dataset
from halo_jax.reward.sweep import run_sweep, stack_runs, sweep_grid
from halo_jax.reward.train import RewardTrainConfig, make_reward_train

MODEL = RewardModelConfig(d_model=16, num_heads=2, num_layers=0, mlp_dim=32, head_hidden=(16, 16),
                          transformer_dropout=0.0, head_dropout=0.0)


def _episodes(root, train_data):
    return [train_data.write_free_side_episode(root, "a", 12, 0, MODEL), train_data.write_free_side_episode(root, "b", 8, 1, MODEL)]


def test_vmapped_sweep_equals_separate_runs_and_writes_report(tmp_path, train_data):
    eps = _episodes(tmp_path, train_data)
    data_cfg = DatasetConfig(val_fraction=0.5, seed=0)
    ds = load_preference_dataset(eps, MODEL, data_cfg)
    cfg = RewardTrainConfig(model=MODEL, data=data_cfg, batch_size=4, epochs=2, warmup_epochs=1, t0_epochs=2,
                      eval_batch_size=8, patience_epochs=2)
    runs = sweep_grid(cfg, [1e-3, 5e-3], [0.0, 2.0], [0])
    assert len(runs) == 4
    rows, history, _ = run_sweep(cfg, ds, runs, tmp_path / "sweep")
    keys, hp = stack_runs(cfg, runs)
    train = jax.jit(make_reward_train(cfg, ds))
    for i in (0, 3):
        _, h = train(keys[i], jax.tree.map(lambda x: x[i], hp))
        np.testing.assert_allclose(history["val/loss/total"][i], np.asarray(h["val/loss/total"]), rtol=1e-4, atol=1e-5)
    # Different hyperparameters really give different runs.
    assert not np.allclose(history["train/loss/total"][0], history["train/loss/total"][3])
    table = list(csv.DictReader(open(tmp_path / "sweep" / "sweep.csv")))
    assert len(table) == 4 and float(table[1]["diversity_weight"]) == 2.0
    assert (tmp_path / "sweep" / "sweep.md").read_text().count("\n") >= 6
    assert (tmp_path / "sweep" / "sweep_curves.png").stat().st_size > 0


def test_sweep_experiment_script_smoke(tmp_path, capsys, train_data, load_script):
    eps = _episodes(tmp_path, train_data)
    mod = load_script("experiments/sweep_reward.py")
    out = tmp_path / "runs"
    rc = mod.main([*map(str, eps), "--out", str(out), "--epochs", "1", "--batch-size", "4", "--warmup-epochs", "0",
                   "--t0", "1", "--val-fraction", "0.5", "--d-model", "16", "--layers", "0", "--heads", "2",
                   "--mlp-dim", "32", "--lrs", "1e-3", "--lambda1s", "0,2", "--seeds", "0"])
    assert rc == 0
    assert len(list(csv.DictReader(open(out / "sweep.csv")))) == 2
    assert "learning_rate" in capsys.readouterr().out
    assert mod.main([str(eps[0]), "--out", str(out), "--lrs", ""]) == 2
