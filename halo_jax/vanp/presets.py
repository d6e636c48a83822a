"""VANP's sizes per benchmark preset ('tiny', 'demo', 'paper'), scaled from VANP's own.

VANP (its public configuration) pre-trains a ResNet-50 on 98 x 126 frames, 6 frames of history,
20 future waypoints, 512-wide tokens, 4-layer Transformers with 1024 hidden units, a 1024-1024
projector, batch 128 for 200 epochs. `paper` keeps its history, horizon and widths with a small
CNN (no ImageNet weights are at hand, so nothing here starts from a ResNet's); `demo` and `tiny`
are scaled down for a 2-core CPU budget. docs/vanp.md lists each size against VANP's.
"""

from __future__ import annotations

import dataclasses

from halo_jax.errors import InputError
from halo_jax.vanp.model import VANPConfig
from halo_jax.vanp.train import VANPTrainConfig

__all__ = ["vanp_preset", "VANP_PRESET_NAMES"]

VANP_PRESET_NAMES = ("tiny", "demo", "paper")


def _sizes(name: str) -> tuple[VANPConfig, VANPTrainConfig]:
    if name == "tiny":
        return (VANPConfig(image_hw=(16, 16), history=3, pred_len=4, cnn_channels=(8, 16), feature_size=16,
                           num_layers=1, num_heads=2, mlp_dim=32, n_registers=2, action_d_model=8,
                           projector_dims=(32, 32), goal_hidden=(8,), controller_hidden=(16,)),
                VANPTrainConfig(pretrain_steps=20, policy_steps=40, batch_size=16, learning_rate=2e-3,
                                steps_per_call=10, eval_every=20, checkpoint_every=40))
    if name == "demo":
        return (VANPConfig(),
                # 50 + 300 updates of 32 (were 500 + 1000 of 64): the benchmark trains three seeds of
                # it inside the demo's budget (docs/vanp.md, "In the benchmark").
                VANPTrainConfig(pretrain_steps=50, policy_steps=300, batch_size=32, steps_per_call=50,
                                eval_every=50, checkpoint_every=300))
    if name == "paper":
        return (VANPConfig(image_hw=(98, 126), history=6, pred_len=20, cnn_channels=(32, 64, 128, 256),
                           feature_size=512, num_layers=4, num_heads=4, mlp_dim=1024, n_registers=4, dropout=0.4,
                           action_d_model=128, action_layers=4, projector_dims=(1024, 1024), goal_hidden=(64, 256),
                           controller_hidden=(256, 64), track_steps=2),
                VANPTrainConfig(pretrain_steps=20_000, policy_steps=10_000, batch_size=128, steps_per_call=100,
                                eval_every=1000, checkpoint_every=5000))
    raise InputError(f"vanp preset: unknown {name!r}; known: {', '.join(VANP_PRESET_NAMES)}")


def vanp_preset(name: str, *, action_scale=None, frame_dt_s: float | None = None) -> tuple[VANPConfig, VANPTrainConfig]:
    """(VANPConfig, VANPTrainConfig) of preset `name`, with the robot's limits (`ActionScale`) and
    the episodes' frame period (s) set when given (a benchmark preset's robot and drive step)."""
    mc, tc = _sizes(name)
    over = {}
    if action_scale is not None:
        over["action_scale"] = action_scale
    if frame_dt_s is not None:
        over["frame_dt_s"] = float(frame_dt_s)
    return dataclasses.replace(mc, **over), tc
