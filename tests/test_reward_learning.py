"""The learning test: on a small synthetic preference set whose features encode which
side is free, validation top-1 rises above 0.8 (chance 1/25 = 0.04) and Kendall tau rises.

The data (`free_side_frames` in tests/conftest.py): each frame's reference goes right, straight or
left; the patches under its trajectory mask (pooled onto the 16 x 16 patch grid the way the mask
CNN pools) look 'free', all others 'blocked'. So the reference is the one candidate whose
corridor is entirely free and reaches furthest: the information is in the features, exactly
where the masks look, and the model must find it through its own mask CNN and aggregation.
(References turning sharper than ~0.3 rad/s are avoided: their arcs leave the camera view and
several grid candidates then have identical masks, which caps any model's top-1.)

Training is the in-graph path (`make_reward_train`, one jitted program) on episodes written to disk and
loaded as a `PreferenceDataset` with its by-episode split; only hyperparameters are tuned for the
test's budget: a tiny model (d 32, no Transformer layer), batch 4, peak lr 1e-2 with one cosine
cycle, lambda_1 (diversity) 0.5 through the traced hparams.
"""

import jax
import jax.numpy as jnp
import numpy as np

from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.reward.dataset import DatasetConfig, load_preference_dataset
from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_reward_train

MODEL = RewardModelConfig(d_model=32, num_heads=2, num_layers=0, mlp_dim=64, head_hidden=(64, 64),
                          transformer_dropout=0.0, head_dropout=0.0)


def test_validation_top1_rises_above_0_8(tmp_path, train_data):
    eps = [train_data.write_free_side_episode(tmp_path, "train", 96, 0, MODEL),
           train_data.write_free_side_episode(tmp_path, "val", 48, 1, MODEL)]
    ds = load_preference_dataset(eps, MODEL, DatasetConfig(val_fraction=0.5, seed=3))
    assert ds.val_episodes == (1,)  # 96 frames to train on, 48 frames of another episode to validate
    epochs = 10
    cfg = RewardTrainConfig(model=MODEL, data=DatasetConfig(val_fraction=0.5, seed=3), batch_size=4,
                      epochs=epochs, warmup_epochs=1, t0_epochs=epochs, learning_rate=1e-2,
                      eval_batch_size=48, patience_epochs=epochs)
    hp = dict(default_reward_hparams(cfg), diversity_weight=jnp.float32(0.5))
    state, h = jax.jit(make_reward_train(cfg, ds))(jax.random.key(0), hp)
    top1 = np.asarray(h["val/rank/top1"])
    tau = np.asarray(h["val/rank/kendall_tau"])
    pl = np.asarray(h["val/loss/pl"])
    print("val top1", top1.round(3), "tau", tau.round(3))
    # Measured here: top-1 0.0 -> 1.0 (from epoch 2 on), tau 0.16 -> 0.74, PL NLL 57.3 -> 38.5; the same
    # setup with training keys / data seeds 1, 2, 3 also ends at top-1 1.0 (tau 0.66-0.72).
    assert top1[0] < 0.3
    assert top1[-1] > 0.8
    assert tau[-1] > tau[0] + 0.3 and tau[-1] > 0.5
    assert pl[-1] < pl[0] - 5.0
    assert not bool(np.any(np.asarray(h["stopped"])))
