"""Benchmark workload of the frozen encoder: DINOv2 ViT-S/14, batch 8, 224 x 224 -> images/s."""

from __future__ import annotations

from halo_jax.bench import median, time_calls, workload


@workload("encoder")
def bench_encoder() -> dict:
    """DINOv2 ViT-S/14 (random weights), batch 8, uint8 224x224 RGB -> (8,256,384) tokens: images/s."""
    import jax
    import numpy as np

    from halo_jax.nn.dinov2 import ARCHS, apply_dinov2, init_params

    config = ARCHS["vits14"]
    params = init_params(config, seed=0)
    images = np.random.default_rng(0).integers(0, 256, (8, 224, 224, 3), dtype=np.uint8)
    images = jax.device_put(images)
    fn = lambda x: apply_dinov2(params, x, config=config)  # noqa: E731 (jitted inside)
    times = time_calls(fn, images, warmup=2, repeats=8)
    return {
        "value": images.shape[0] / median(times),
        "unit": "images/s",
        "shapes": {"images": list(images.shape), "tokens": [8, config.num_patches, config.embed_dim]},
        "median_s": median(times),
        "min_s": min(times),
    }
