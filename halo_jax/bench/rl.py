"""Benchmark workloads of the offline-RL agents."""

from __future__ import annotations

from halo_jax.bench import compiled_flops, median, time_calls, workload


def _iql_rate(grid: int) -> dict:
    import dataclasses

    import jax
    import jax.numpy as jnp

    from halo_jax.rl.common import Networks, critic_chunks, dummy_batch
    from halo_jax.rl.iql import IQLConfig, init_iql, iql_update

    on_gpu = jax.devices()[0].platform == "gpu"
    batch_size = 256 if on_gpu else 32
    nets = Networks()  # the paper's full networks: each Q with two 384-wide Transformer layers
    agent = init_iql(jax.random.key(0), IQLConfig(), nets, grid)
    b = dummy_batch(nets.config, batch_size, grid)
    k = jax.random.split(jax.random.key(1), 4)
    b = b.replace(features=jax.random.normal(k[0], b.features.shape).astype(jnp.float16))
    b = b.replace(next_features=jax.random.normal(k[1], b.features.shape).astype(jnp.float16))
    b = b.replace(action=jax.random.uniform(k[2], b.action.shape, minval=-1, maxval=1))
    if grid:
        b = b.replace(grid_actions=jax.random.uniform(k[3], b.grid_actions.shape, minval=-1, maxval=1))
    step = jax.jit(iql_update, donate_argnums=0)
    # XLA's cost analysis counts a loop body once, so the FLOPs come from the one-chunk update.
    whole = agent.replace(config=dataclasses.replace(agent.config, micro_batch=0))
    flops = compiled_flops(jax.jit(iql_update).lower(whole, b).compile())
    state = {"agent": agent}

    def call(batch):
        state["agent"], info = step(state["agent"], batch)
        return info["critic/loss"]

    times = time_calls(call, b, warmup=2, repeats=3 if not on_gpu else 20)
    return {"value": 1.0 / median(times), "unit": "updates/s",
            "shapes": {"batch": batch_size, "features": [batch_size, 256, 384], "grid": grid,
                       "q_layers": nets.config.trunk.num_layers, "d_model": nets.config.trunk.d_model},
            "median_s": median(times), "gflop_per_update": flops / 1e9, "gflop_s": flops / median(times) / 1e9,
            "micro_batch": batch_size // critic_chunks(agent.config.micro_batch, agent.config.num_critics, nets, b)}


@workload("iql_update")
def bench_iql_update() -> dict:
    """One IQL update (twin Q + target, V, policy; full networks), batch 32 on CPU / 256 on GPU."""
    return _iql_rate(0)


@workload("iql_update_grid")
def bench_iql_update_grid() -> dict:
    """iql_update with grid augmentation: the Q loss over all 25 grid actions of every frame."""
    return _iql_rate(25)
