"""Benchmark workload of the drive node: `drive_tick`, one tick on a 1280 x 720 JPEG (SCAND's camera size).

Decode (OpenCV), resize the short side to 256 and centre-crop 224 (PIL bicubic, the feature
stage's transform), encode, then act (a policy bundle) or score the 25 DWA candidates and plan
(HALO+DWA), each method with the built-in `patchproj` encoder and with DINOv2 ViT-S/14 (random
weights: the cost does not depend on them). Bundles are random-initialised at the paper's sizes
(reward model: 2 layers, d 384; policy: 256-256). p50 / p99 per stage over the timed ticks.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from halo_jax.bench import percentile, workload

__all__ = ["bench_drive_tick", "tick_times"]


def _frame_jpeg() -> bytes:
    """A 1280 x 720 frame with texture and mild noise: about 128 kB at quality 90, the size of a
    SCAND frame (a flat image would decode unrealistically fast, pure noise unrealistically slowly)."""
    from halo_jax.data.episode import encode_jpeg

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:720, 0:1280]
    base = np.stack([(x // 7) % 256, (y // 5) % 256, ((x + y) // 11) % 256], -1).astype(np.float32)
    img = np.clip(base * 0.7 + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)
    return encode_jpeg(img)


def tick_times(controller, jpeg: bytes, ticks: int, warmup: int = 3) -> dict:
    """{stage: [seconds]} of `ticks` ticks (after `warmup`), goal 3 m ahead and 1 m left."""
    for _ in range(warmup):
        controller.tick(jpeg, None, (0.5, 0.0), (3.0, 1.0))
    out = {k: [] for k in ("decode_s", "encode_s", "act_s", "total_s")}
    for _ in range(ticks):
        t0 = time.perf_counter()
        _, times = controller.tick(jpeg, None, (0.5, 0.0), (3.0, 1.0))
        times["total_s"] = time.perf_counter() - t0
        for k in out:
            out[k].append(times[k])
    return out


def _bundles(tmp: Path):
    import jax
    import jax.numpy as jnp

    from halo_jax.export import export_policy, export_reward
    from halo_jax.nn.policy import ActionScale, GaussianPolicy, NetworkConfig
    from halo_jax.nn.reward_model import RewardModel, RewardModelConfig
    from halo_jax.robots import RobotConfig

    model = RewardModelConfig(camera="jackal")
    f, a = jnp.zeros((1, 256, 384), jnp.float16), jnp.zeros((1, 25, 2))
    export_reward(tmp / "r.msgpack", jax.jit(RewardModel(model).init)(jax.random.key(0), f, a)["params"], model)
    net = NetworkConfig(trunk=model, action_scale=ActionScale.from_robot(RobotConfig.jackal()))
    export_policy(tmp / "p.msgpack", jax.jit(GaussianPolicy(net).init)(jax.random.key(1), f, jnp.zeros((1, 2))), net)
    return tmp / "p.msgpack", tmp / "r.msgpack"


@workload("drive_tick")
def bench_drive_tick(ticks: int = 30) -> dict:
    """One tick (decode, resize, encode, act / score) on a 1280x720 JPEG: p50 / p99 ms per stage,
    patchproj and ViT-S/14 x policy and HALO+DWA. value: the slower built-in (patchproj) p50."""
    from halo_jax.nn.dinov2 import ARCHS, Dinov2Encoder, init_params
    from halo_jax.robot.controller import build_controller
    from halo_jax.robot.presets import node_preset

    preset = node_preset("jackal")
    jpeg = _frame_jpeg()
    cfg = ARCHS["vits14"]
    vit = Dinov2Encoder(config=cfg, params=init_params(cfg, seed=0), pos_interp="official", weights_file="(random)",
                        weights_format="none", weights_layout="none", weights_sha256="")
    cases = {}
    with tempfile.TemporaryDirectory() as d:
        policy, reward = _bundles(Path(d))
        for enc_name, enc in (("patchproj", None), ("dinov2_vits14", vit)):
            for method, kw in (("policy", {"bundle": str(policy)}), ("halo_dwa", {"reward": str(reward), "dwa": True})):
                ctl = build_controller(preset=preset, encoder="patchproj" if enc is None else None, encoder_fn=enc, **kw)
                ctl.warmup()
                times = tick_times(ctl, jpeg, ticks if enc is None else max(5, ticks // 3))
                cases[f"{enc_name}/{method}"] = {
                    k.replace("_s", "_ms"): {"p50": round(1e3 * percentile(v, 50), 3), "p99": round(1e3 * percentile(v, 99), 3)}
                    for k, v in times.items()} | {"ticks": len(times["total_s"])}
    builtin = max(cases[f"patchproj/{m}"]["total_ms"]["p50"] for m in ("policy", "halo_dwa"))
    return {"value": builtin, "unit": "ms (p50 tick, built-in encoder, slower method)",
            "shapes": {"jpeg": [720, 1280, 3], "crop": [224, 224, 3], "features": [256, 384], "candidates": 25},
            "jpeg_bytes": len(jpeg), "cases": cases}
