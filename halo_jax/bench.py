"""Benchmark workloads for `halo-jax bench`.

A workload is a function returning {"value", "unit", "shapes", ...}; it is registered with
`@workload(name)` in any module listed in `WORKLOAD_MODULES`. Timings use `time_calls`:
warm-up, then the median of repeated calls, each ended by `block_until_ready`.
"""

from __future__ import annotations

import importlib
import statistics
import time
from typing import Callable

WORKLOAD_MODULES = [
    "halo_jax.geometry_bench",
    "halo_jax.encoder_bench",
    "halo_jax.rl_bench",
    "halo_jax.extract_bench",
    "halo_jax.sim_bench",
    "halo_jax.planning_bench",
    "halo_jax.reward_bench",
    "halo_jax.robot.bench",
]

_WORKLOADS: dict[str, Callable[[], dict]] = {}


def workload(name: str):
    """Register a benchmark workload under `name`."""

    def deco(fn):
        _WORKLOADS[name] = fn
        return fn

    return deco


def workloads() -> dict[str, Callable[[], dict]]:
    for mod in WORKLOAD_MODULES:
        importlib.import_module(mod)
    return dict(_WORKLOADS)


def _block(x):
    import jax

    return jax.block_until_ready(x)


def time_calls(fn: Callable, *args, warmup: int = 3, repeats: int = 20, min_time_s: float = 0.0) -> list[float]:
    """Seconds per call of `fn(*args)` (each ended by block_until_ready), after `warmup` calls.

    Repeats at least `repeats` times and until `min_time_s` of timed work has accumulated.
    """
    for _ in range(warmup):
        _block(fn(*args))
    times: list[float] = []
    total = 0.0
    while len(times) < repeats or total < min_time_s:
        t0 = time.perf_counter()
        _block(fn(*args))
        dt = time.perf_counter() - t0
        times.append(dt)
        total += dt
    return times


def median(times: list[float]) -> float:
    return float(statistics.median(times))


def percentile(times: list[float], q: float) -> float:
    s = sorted(times)
    k = min(len(s) - 1, max(0, int(round(q / 100 * (len(s) - 1)))))
    return float(s[k])


def compiled_flops(compiled) -> float:
    """FLOPs of a compiled executable by XLA's cost analysis (NaN when it reports none). It counts
    a loop body once, so measure loops on their unrolled or one-chunk form."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan")))


def device_description() -> str:
    import os

    import jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}:{kind} x{jax.device_count()} ({os.cpu_count()} host cores)"


def run_workload(name: str) -> dict:
    import jax

    table = workloads()
    if name not in table:
        from halo_jax.errors import InputError

        raise InputError(f"unknown workload {name!r}; available: {', '.join(sorted(table))}")
    result = table[name]()
    out = {"workload": name}
    out.update(result)
    out["device"] = device_description()
    out["jax_version"] = jax.__version__
    return out
