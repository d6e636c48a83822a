"""Benchmark workloads of the reward model: training step, inference, vmapped sweep.

FLOP counts come from XLA: `jax.jit(f).lower(...).compile().cost_analysis()['flops']`.
"""

from __future__ import annotations

from halo_jax.bench import compiled_flops, median, percentile, time_calls, workload


def _batch(b: int, seed: int = 0):
    import jax.numpy as jnp
    import numpy as np

    from halo_jax.reward.dataset import preference_targets

    rng = np.random.default_rng(seed)
    refs = np.stack([rng.uniform(0.3, 1.5, b), rng.uniform(-0.8, 0.8, b)], -1)
    answers = rng.random((b, 5)) < 0.5
    answers[:, 4] = False
    acts, ranks, targets = preference_targets(refs, answers)
    from halo_jax.reward.dataset import RewardBatch

    return RewardBatch(features=jnp.asarray(rng.normal(size=(b, 256, 384)).astype(np.float16)),
                       actions=jnp.asarray(acts), rankings=jnp.asarray(ranks), targets=jnp.asarray(targets))


@workload("reward_train_step")
def bench_train_step() -> dict:
    """Reward-model training step, B = 64 frames x 25 actions (4-frame gradient chunks on CPU), masks in-graph, dropout on -> frames/s."""
    import dataclasses

    import jax

    from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_functions

    cfg = RewardTrainConfig(batch_size=64)
    batch = _batch(64)
    fns = make_functions(cfg, 64, 0)
    state = jax.jit(fns.init)(jax.random.key(0), default_reward_hparams(cfg), batch)
    key = fns.step_key(jax.random.key(1), 0)
    step = jax.jit(fns.step)
    # XLA's cost analysis counts a loop body once, so the FLOPs come from the one-chunk step.
    whole = make_functions(dataclasses.replace(cfg, micro_batch=0), 64, 0)
    flops = compiled_flops(jax.jit(whole.step).lower(state, batch, key).compile())
    times = time_calls(lambda s: step(s, batch, key)[1], state, warmup=1, repeats=3)
    t = median(times)
    return {"value": 64 / t, "unit": "frames/s", "shapes": {"features": [64, 256, 384], "actions": [64, 25, 2]},
            "median_s": t, "gflop_per_step": flops / 1e9, "gflop_s": flops / t / 1e9,
            "dropout_rng": cfg.dropout_rng, "micro_batch": fns.micro_batch}


@workload("reward_infer")
def bench_infer() -> dict:
    """Reward-model inference, 1 frame x 25 actions, eval mode -> ms p50."""
    import jax

    from halo_jax.nn.reward_model import RewardModel

    model = RewardModel()
    batch = _batch(1)
    params = jax.jit(model.init)(jax.random.key(0), batch.features, batch.actions)

    @jax.jit
    def score(params, f, a):
        return model.apply(params, f, a, train=False)

    flops = compiled_flops(score.lower(params, batch.features, batch.actions).compile())
    times = time_calls(score, params, batch.features, batch.actions, warmup=3, repeats=30)
    p50 = percentile(times, 50)
    return {"value": p50 * 1e3, "unit": "ms p50", "shapes": {"features": [1, 256, 384], "actions": [1, 25, 2]},
            "p90_ms": percentile(times, 90) * 1e3, "gflop": flops / 1e9, "gflop_s": flops / p50 / 1e9}


@workload("sweep")
def bench_sweep() -> dict:
    """8 configurations x 50 steps at B = 16 (small model: d 64, 1 layer): one vmapped program vs 8 sequential runs -> speedup."""
    import time

    import jax
    import jax.numpy as jnp

    from halo_jax.nn.reward_model import RewardModelConfig
    from halo_jax.reward.sweep import stack_runs, sweep_grid
    from halo_jax.reward.train import RewardTrainConfig, default_reward_hparams, make_reward_train

    model = RewardModelConfig(d_model=64, num_heads=2, num_layers=1, mlp_dim=128, head_hidden=(64, 64))
    cfg = RewardTrainConfig(model=model, batch_size=16, epochs=1, warmup_epochs=0, eval_batch_size=16)
    data = {"train": _batch(16 * 50, 1), "val": _batch(16, 2)}
    train = make_reward_train(cfg, data)
    runs = sweep_grid(cfg, [1e-4, 2e-4, 4e-4, 8e-4], [1.0, 2.0], [0])
    keys, hp = stack_runs(cfg, runs)
    vm = jax.jit(jax.vmap(train))
    one = jax.jit(train)
    # XLA's cost analysis counts each loop body once, so count one step and one validation chunk
    # and multiply by how often a run takes them.
    fns = train.functions
    b0 = jax.tree.map(lambda x: x[:fns.batch_size], data["train"])
    state = jax.eval_shape(fns.init, keys[0], default_reward_hparams(cfg), b0)
    step_flops = compiled_flops(jax.jit(fns.step).lower(state, b0, fns.step_key(keys[0], 0)).compile())
    v0 = jax.tree.map(lambda x: x[:fns.eval_batch_size], data["val"])
    eval_flops = compiled_flops(jax.jit(fns.eval_sums).lower(state.params, state.hparams, v0,
                                                              jnp.ones(fns.eval_batch_size, bool)).compile())
    vflops = len(runs) * cfg.epochs * (fns.steps_per_epoch * step_flops + fns.n_eval_chunks * eval_flops)
    jax.block_until_ready(vm(keys, hp))
    jax.block_until_ready(one(keys[0], jax.tree.map(lambda x: x[0], hp)))
    t0 = time.perf_counter()
    jax.block_until_ready(vm(keys, hp))
    t_vmap = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(len(runs)):
        jax.block_until_ready(one(keys[i], jax.tree.map(lambda x, i=i: x[i], hp)))
    t_seq = time.perf_counter() - t0
    return {"value": t_seq / t_vmap, "unit": "x speedup", "shapes": {"configs": len(runs), "steps": 50, "batch": 16,
            "model": "d_model 64, 1 layer, 2 heads"}, "vmapped_s": t_vmap, "sequential_s": t_seq,
            "gflop": vflops / 1e9, "gflop_s_vmapped": vflops / t_vmap / 1e9, "gflop_s_sequential": vflops / t_seq / 1e9}
