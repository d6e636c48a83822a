"""Pieces both offline-RL agents share: the batch, sampling from device arrays, Adam."""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import optax

from halo_jax.geometry import CameraConfig

from halo_jax.nn.policy import GaussianPolicy, NetworkConfig, PooledQNetwork, QNetwork, ValueNetwork

__all__ = ["Batch", "Networks", "adam_step", "sample_batch", "batch_actions", "critic_chunks", "dummy_batch", "mean_info",
           "network_bank"]


class Batch(flax.struct.PyTreeNode):
    """B transitions (all leading axis B), a pytree.

    features, next_features: (B, P, d_e) float16/32; goal, next_goal: (B, 2) (distance m, bearing
    rad); action: (B, 2) in [-1, 1]; reward, done: (B,); with grid augmentation grid_actions
    (B, G, 2) in [-1, 1] (the recorded action at index G // 2) and grid_rewards (B, G), else None.
    """

    features: jnp.ndarray
    next_features: jnp.ndarray
    goal: jnp.ndarray
    next_goal: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    grid_actions: jnp.ndarray | None = None
    grid_rewards: jnp.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.action.shape[0])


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
    def q(self) -> QNetwork | PooledQNetwork:
        if self.config.critic == "pooled":
            return PooledQNetwork(self.config, self.camera)
        return QNetwork(self.config, self.camera)


ADAM = optax.scale_by_adam()  # optax.adam's moments (b1 0.9, b2 0.999, eps 1e-8); the lr is applied below


def adam_step(params, grads, opt_state, lr):
    """One Adam step with a learning rate that may be traced (a swept hyperparameter):
    exactly `optax.adam(lr)`, whose last stage scales the moments' direction by -lr."""
    direction, opt_state = ADAM.update(grads, opt_state, params)
    return optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, direction)), opt_state


def network_bank(bank, config: NetworkConfig, chunk: int = 1024):
    """The feature bank the networks need: with pooled critics every network reads only the mean
    over patches, so the bank is pooled once to (F, 1, d_e) float32 (the networks' mean of one
    patch is that patch: the same inputs up to float rounding, and the batches gather 1/P of the
    bytes); with `NetworkConfig.pooling = 'grid'` or 'mean_grid' likewise to the grid's cells
    (F, cells, d_e), which the networks read as they are; with the trunk's critics the bank
    itself."""
    import numpy as np

    from halo_jax.nn.policy import grid_cells

    if config.critic != "pooled":
        return bank
    if config.pooling in ("grid", "mean_grid"):
        pool = lambda x: grid_cells(x, config.grid_side)  # noqa: E731
    else:
        pool = lambda x: jnp.mean(x, axis=-2, keepdims=True)  # noqa: E731
    bank = np.asarray(bank) if not isinstance(bank, jax.Array) else bank
    parts = [pool(jnp.asarray(bank[i:i + chunk], jnp.float32)) for i in range(0, bank.shape[0], chunk)]
    return jnp.concatenate(parts, axis=0)


def sample_batch(data: dict, bank, key, batch_size: int) -> Batch:
    """Uniformly sample B transitions (with replacement) from device arrays and gather features.

    data: `OfflineData.device_arrays()`; bank: (F, P, d_e) features. Jittable.
    """
    n = data["frame"].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    grid = data.get("grid_actions")
    return Batch(features=bank[data["frame"][idx]], next_features=bank[data["next_frame"][idx]],
                 goal=data["goal"][idx], next_goal=data["next_goal"][idx], action=data["action"][idx],
                 reward=data["reward"][idx], done=data["done"][idx],
                 grid_actions=None if grid is None else grid[idx],
                 grid_rewards=None if grid is None else data["grid_rewards"][idx])


def batch_actions(batch: Batch):
    """The actions the critic loss sees: (B, A, 2) and their rewards (B, A), and the index of the
    recorded action among them (A = 1 without grid augmentation, G with it)."""
    if batch.grid_actions is not None:
        g = batch.grid_actions.shape[1]
        return batch.grid_actions, batch.grid_rewards, g // 2
    return batch.action[:, None, :], batch.reward[:, None], 0


def critic_chunks(micro_batch, num_critics: int, nets: "Networks", batch: Batch) -> int:
    """How many chunks the critics' gradient of this batch is accumulated over
    (`halo_jax.training.microbatch`): `micro_batch` frames each, or None to size them from the twin
    critics' activation estimate on CPU (the whole batch on a GPU)."""
    from halo_jax.training.microbatch import auto_micro_batch, num_chunks
    from halo_jax.nn.reward_model import train_bytes_per_frame

    if nets.config.critic == "pooled" and micro_batch is None:  # MLP critics: a few KiB per frame, the whole batch at once
        return 1
    n_act = batch_actions(batch)[0].shape[1]
    rows = auto_micro_batch(micro_batch, num_critics * train_bytes_per_frame(nets.config.trunk, n_act))
    return num_chunks(batch.size, rows)


def dummy_batch(config: NetworkConfig, batch_size: int = 1, grid: int = 0) -> Batch:
    """A zero batch of the right shapes (for initialisation)."""
    t = config.trunk
    feats = jnp.zeros((batch_size, t.num_patches, t.feature_dim), jnp.float32)
    zeros = jnp.zeros((batch_size,), jnp.float32)
    return Batch(features=feats, next_features=feats, goal=jnp.ones((batch_size, 2), jnp.float32),
                 next_goal=jnp.ones((batch_size, 2), jnp.float32),
                 action=jnp.zeros((batch_size, config.action_dim), jnp.float32), reward=zeros, done=zeros,
                 grid_actions=jnp.zeros((batch_size, grid, config.action_dim), jnp.float32) if grid else None,
                 grid_rewards=jnp.zeros((batch_size, grid), jnp.float32) if grid else None)


def mean_info(info: dict) -> dict:
    """Scalars only (means of anything larger)."""
    return {k: jnp.mean(v) for k, v in info.items()}
