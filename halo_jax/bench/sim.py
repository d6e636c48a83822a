"""Benchmark workload of the simulator: `sim_step`."""

from __future__ import annotations

from halo_jax.bench import median, time_calls, workload


@workload("sim_step")
def bench_sim_step() -> dict:
    """Render (224 x 224) + LiDAR (360 beams) + pedestrians + dynamics for 10 vmapped trials.

    Ten evaluation worlds (the three paper scenarios, round robin), a constant-command policy so
    that only the simulator is timed; 10 closed-loop steps per call (one `lax.scan`).
    """
    import jax
    import jax.numpy as jnp

    from halo_jax.sim import families as F
    from halo_jax.sim import world as W
    from halo_jax.sim.loop import SimConfig, batched_episodes

    n_trials, n_steps = 10, 10
    cfg = SimConfig(max_steps=n_steps)
    worlds = W.stack_worlds([F.make_world(W.EVAL_SCENARIOS[i % 3], i) for i in range(n_trials)])

    def policy(obs, carry):
        # Touch the image so that rendering is not optimised away.
        bump = jnp.mean(obs.image.astype(jnp.float32)) * 0.0
        return jnp.stack([0.8 + bump, 0.1 * jnp.sin(carry)]), carry + 1.0

    # The closed loop `run_trials` and the benchmark's evaluation run: one scan of a vmapped step.
    episodes = jax.jit(batched_episodes(lambda _: policy, cfg))
    keys = jax.random.split(jax.random.key(0), n_trials)
    carry = jnp.zeros(n_trials)
    fn = lambda: episodes(worlds, carry, None, keys)[0].robot.pose  # noqa: E731
    times = time_calls(fn, warmup=1, repeats=3)
    t = median(times)
    return {
        "value": n_trials * n_steps / t,
        "unit": "trial-steps/s",
        "shapes": {"trials": n_trials, "steps_per_call": n_steps, "image": [224, 224, 3], "beams": cfg.lidar.beams},
        "median_s": t,
        "batch_steps_per_s": n_steps / t,
    }
