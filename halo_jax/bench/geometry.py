"""Benchmark workloads of the geometry core."""

from __future__ import annotations

from halo_jax.bench import median, time_calls, workload


@workload("masks")
def bench_masks() -> dict:
    """1024 action grids x 25 actions -> trajectory masks (Jackal camera, 3 s horizon)."""
    import jax
    import jax.numpy as jnp

    from halo_jax.geometry import CameraConfig, trajectory_masks
    from halo_jax.preferences import action_grid

    camera = CameraConfig.scand_jackal()
    key = jax.random.key(0)
    refs = jax.random.uniform(key, (1024, 2), minval=jnp.array([0.2, -1.0]), maxval=jnp.array([1.8, 1.0]))
    grids = jax.vmap(action_grid)(refs)
    fn = jax.jit(lambda a: trajectory_masks(a, camera, horizon_s=3.0))
    times = time_calls(fn, grids, warmup=2, repeats=15)
    n = grids.shape[0] * grids.shape[1]
    return {
        "value": n / median(times),
        "unit": "masks/s",
        "shapes": {"actions": list(grids.shape), "masks": [1024, 25, 32, 32]},
        "median_s": median(times),
    }
