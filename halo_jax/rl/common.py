"""Pieces both offline-RL agents share: batches, sampling from device arrays, target updates.

A batch is a dict of arrays (all leading axis B):
  features, next_features (B, P, d_e) float16/32; goal, next_goal (B, 2) (distance m, bearing rad);
  action (B, 2) in [-1, 1]; reward (B,); done (B,); and with grid augmentation
  grid_actions (B, G, 2) in [-1, 1] (the recorded action at index G // 2), grid_rewards (B, G).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from halo_jax.geometry import CameraConfig

from halo_jax.nn.policy import GaussianPolicy, NetworkConfig, QNetwork, ValueNetwork

__all__ = ["Networks", "soft_update", "sample_batch", "batch_actions", "critic_chunks", "dummy_batch", "mean_info"]


@dataclasses.dataclass(frozen=True)
class Networks:
    """The three Flax modules of a `NetworkConfig` (hashable, equal when the configs are: a
    static field of the agents, so equal configs never retrace)."""

    config: NetworkConfig = NetworkConfig()
    camera: CameraConfig | None = None

    @property
    def policy(self) -> GaussianPolicy:
        return GaussianPolicy(self.config)

    @property
    def value(self) -> ValueNetwork:
        return ValueNetwork(self.config)

    @property
    def q(self) -> QNetwork:
        return QNetwork(self.config, self.camera)


def soft_update(target, online, tau):
    """Polyak averaging target <- (1 - tau) target + tau online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def sample_batch(data: dict, bank, key, batch_size: int) -> dict:
    """Uniformly sample B transitions (with replacement) from device arrays and gather features.

    data: `OfflineData.device_arrays()`; bank: (F, P, d_e) features. Jittable.
    """
    n = data["frame"].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    batch = {k: v[idx] for k, v in data.items() if k not in ("frame", "next_frame")}
    batch["features"] = bank[data["frame"][idx]]
    batch["next_features"] = bank[data["next_frame"][idx]]
    return batch


def batch_actions(batch: dict):
    """The actions the critic loss sees: (B, A, 2) and their rewards (B, A), and the index of the
    recorded action among them (A = 1 without grid augmentation, G with it)."""
    if "grid_actions" in batch:
        g = batch["grid_actions"].shape[1]
        return batch["grid_actions"], batch["grid_rewards"], g // 2
    return batch["action"][:, None, :], batch["reward"][:, None], 0


def critic_chunks(micro_batch, num_critics: int, nets: "Networks", batch: dict) -> int:
    """How many chunks the critics' gradient of this batch is accumulated over
    (`halo_jax.microbatch`): `micro_batch` frames each, or None to size them from the twin
    critics' activation estimate on CPU (the whole batch on a GPU)."""
    from halo_jax.microbatch import auto_micro_batch, num_chunks
    from halo_jax.nn.reward_model import train_bytes_per_frame

    n_act = batch_actions(batch)[0].shape[1]
    rows = auto_micro_batch(micro_batch, num_critics * train_bytes_per_frame(nets.config.trunk, n_act))
    return num_chunks(batch["action"].shape[0], rows)


def dummy_batch(config: NetworkConfig, batch_size: int = 1, grid: int = 0) -> dict:
    """A zero batch of the right shapes (for initialisation)."""
    t = config.trunk
    b = {
        "features": jnp.zeros((batch_size, t.num_patches, t.feature_dim), jnp.float32),
        "next_features": jnp.zeros((batch_size, t.num_patches, t.feature_dim), jnp.float32),
        "goal": jnp.ones((batch_size, 2), jnp.float32),
        "next_goal": jnp.ones((batch_size, 2), jnp.float32),
        "action": jnp.zeros((batch_size, config.action_dim), jnp.float32),
        "reward": jnp.zeros((batch_size,), jnp.float32),
        "done": jnp.zeros((batch_size,), jnp.float32),
    }
    if grid:
        b["grid_actions"] = jnp.zeros((batch_size, grid, config.action_dim), jnp.float32)
        b["grid_rewards"] = jnp.zeros((batch_size, grid), jnp.float32)
    return b


def mean_info(info: dict) -> dict:
    """Scalars only (means of anything larger)."""
    return {k: jnp.mean(v) for k, v in info.items()}
