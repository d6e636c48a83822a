"""Benchmark workload of the planners: one DWA control step, as a robot's control loop calls it."""

from __future__ import annotations

from halo_jax.bench import median, percentile, time_calls, workload


def _scene():
    """A Jackal cruising at 1 m/s among three discs (some candidates collide), 360-beam scan."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from halo_jax.planning.dwa import circle_world_scan

    angles = np.linspace(-np.pi, np.pi, 360, endpoint=False).astype(np.float32)
    state = jnp.asarray([0.0, 0.0, 0.1, 1.0, 0.1], jnp.float32)
    goal = jnp.asarray([6.0, 1.0], jnp.float32)
    world = circle_world_scan([[1.6, 0.1], [1.0, -1.5], [3.0, 2.0]], [0.4, 0.3, 0.5], angles, 10.0)
    ranges = jax.block_until_ready(jax.jit(world)(state[:3]))
    return angles, state, ranges, goal


def _stats(times) -> dict:
    return {"p50_ms": median(times) * 1e3, "p10_ms": percentile(times, 10) * 1e3,
            "p90_ms": percentile(times, 90) * 1e3, "calls": len(times)}


@workload("dwa_plan")
def bench_dwa_plan() -> dict:
    """One plain-DWA control step (window, rollouts, (A, 10, 360) corridor distances, arg-min).

    Timed from Python on device arrays, each call ended by block_until_ready, so dispatch is
    included: an ahead-of-time executable (`compile_step`) for 25 (the appendix's 5 x 5) and
    625 (25 x 25) candidates; the plain `jax.jit` call and HALO+DWA with a hand-made reward
    for 25 are reported beside it.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from halo_jax.planning.dwa import DWAConfig, compile_step, make_dwa, make_halo_dwa
    from halo_jax.robots import RobotConfig

    robot = RobotConfig.jackal()
    angles, state, ranges, goal = _scene()
    out: dict = {}
    for n, repeats in ((5, 2000), (25, 200)):
        cfg = DWAConfig(n_v=n, n_w=n)
        step = make_dwa(cfg, robot, angles)
        compiled = compile_step(step, state, ranges, goal)
        _, info = compiled(state, ranges, goal)
        out[f"aot_{n * n}"] = _stats(time_calls(compiled, state, ranges, goal, warmup=50, repeats=repeats))
        out[f"aot_{n * n}"]["collision_free"] = int(np.isfinite(np.asarray(info["costs"])).sum())
        if n == 5:
            jitted = jax.jit(step)
            out["jit_25"] = _stats(time_calls(jitted, state, ranges, goal, warmup=50, repeats=repeats))
            halo = compile_step(make_halo_dwa(cfg, robot, lambda obs, a: obs * a[:, 1]), state,
                                jnp.float32(1.0), goal)
            out["halo_aot_25"] = _stats(time_calls(halo, state, jnp.float32(1.0), goal, warmup=50, repeats=repeats))
    noop = jax.jit(lambda x: x + 1)
    out["dispatch_floor_ms"] = median(time_calls(noop, state, warmup=50, repeats=2000)) * 1e3
    return {
        "value": out["aot_25"]["p50_ms"],
        "unit": "ms p50 per control step (25 candidates)",
        "shapes": {"candidates": [25, 2], "scan": [360], "distances": [25, 10, 360],
                   "candidates_625": [625, 2], "distances_625": [625, 10, 360]},
        "p50_ms_625": out["aot_625"]["p50_ms"],
        **out,
    }
