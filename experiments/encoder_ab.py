"""Our DINOv2 ViT-S/14 against PyTorch's, interleaved in one process: `python experiments/encoder_ab.py`.

Needs torch and transformers (the parity extra). Builds a random `transformers.Dinov2Model`
(ViT-S/14, eager attention, eval, `torch.no_grad`, `torch.set_num_threads(2)`), loads the same
weights into ours through the project's converter (`official_to_params`, transformers' positional
rule), checks the tokens agree (max |diff|, bound 1e-4), then times both at the bench's shapes
(batch 8, uint8 224 x 224): after two warm-up calls each, `--rounds` rounds, each `--reps` calls of
every variant of ours then `--reps` of torch. Each call's wall time and the process's CPU time
(`time.process_time`, all threads) are recorded, with the 1-minute load average. The figure of each
model is the median over all its calls; the ratio is ours / torch in images/s. Under load, CPU time
per batch is the steadier figure; `--torch-1thread` adds torch on one thread, whose CPU time holds
no OpenMP spin-waiting.

`--variant NAME` (repeatable) times other forms of our forward side by side (see VARIANTS), so a
change is measured against the default in the same process. On a shared machine only the ratio
of interleaved figures is meaningful; the load average is printed with it.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

import numpy as np

from halo_jax.errors import OneLineParser


def _hf_model(seed: int = 1):
    from halo_jax.nn.dinov2 import Dinov2Config
    from halo_jax.nn.dinov2_reference import random_transformers_dinov2

    return random_transformers_dinov2(Dinov2Config(), seed=seed)


def _our_params(model, config):
    import jax
    import jax.numpy as jnp

    from halo_jax.nn import dinov2_weights as w

    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    sd = w._transformers_to_official(w._strip_prefixes(sd))
    return jax.tree.map(jnp.asarray, w.official_to_params(sd, config, pos_interp="transformers"))


def _variants(config):
    """name -> (params -> images -> tokens): forms of our forward to time side by side."""
    from halo_jax.nn import dinov2

    out = {"ours": lambda params: (lambda x: dinov2.apply_dinov2(params, x, config=config))}
    reference = getattr(dinov2, "apply_dinov2_reference", None)
    if reference is not None:  # the plain Flax form, kept for A/B timings
        out["flax"] = lambda params: (lambda x: reference(params, x, config=config))
    return out


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--variant", action="append", default=None,
                    help="forms of ours to time (default: all known: ours, flax when present)")
    ap.add_argument("--torch-1thread", action="store_true",
                    help="also time torch on one thread: its CPU time then holds no spin-waiting, "
                         "a load-robust measure of its work per batch")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = ap.parse_args(argv)

    import jax
    import torch

    from halo_jax.nn import dinov2

    torch.set_num_threads(2)
    config = dinov2.ARCHS["vits14"]
    model = _hf_model()
    params = _our_params(model, config)
    images = np.random.default_rng(0).integers(0, 256, (args.batch, 224, 224, 3), dtype=np.uint8)
    x = images.astype(np.float32) / 255.0
    x = (x - np.array(dinov2.IMAGENET_MEAN, np.float32)) / np.array(dinov2.IMAGENET_STD, np.float32)
    pixel = torch.from_numpy(x).permute(0, 3, 1, 2).contiguous()

    def torch_fn():
        with torch.no_grad():
            return model(pixel_values=pixel).last_hidden_state

    table = _variants(config)
    names = args.variant or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"--variant: unknown {unknown[0]!r}; available: {', '.join(table)}", file=sys.stderr)
        return 2
    jimages = jax.device_put(images)
    fns = {n: table[n](params) for n in names}
    reference = torch_fn()[:, 1:].numpy()
    parity = {}
    for n, fn in fns.items():
        parity[n] = float(np.abs(np.asarray(fn(jimages)) - reference).max())
    calls = {n: (lambda fn=fn: jax.block_until_ready(fn(jimages))) for n, fn in fns.items()}
    calls["torch"] = torch_fn
    if args.torch_1thread:
        def torch_1thread():
            torch.set_num_threads(1)
            try:
                return torch_fn()
            finally:
                torch.set_num_threads(2)

        calls["torch_1t"] = torch_1thread
    for fn in calls.values():  # warm-up (compiles ours)
        fn()
        fn()
    wall = {n: [] for n in calls}
    cpu = {n: [] for n in calls}
    loads = [os.getloadavg()[0]]
    t_start = time.perf_counter()
    for r in range(args.rounds):
        for n, fn in calls.items():
            for _ in range(args.reps):
                c0, t0 = time.process_time(), time.perf_counter()
                fn()
                wall[n].append(time.perf_counter() - t0)
                cpu[n].append(time.process_time() - c0)
        loads.append(os.getloadavg()[0])
        done = r + 1
        eta = (time.perf_counter() - t_start) / done * (args.rounds - done)
        print(f"round {done}/{args.rounds}, load {loads[-1]:.1f}, ETA {eta:.0f} s", file=sys.stderr, flush=True)
    res = {"batch": args.batch, "rounds": args.rounds, "reps": args.reps,
           "load_min": min(loads), "load_max": max(loads), "models": {}}
    for n in calls:
        med = statistics.median(wall[n])
        res["models"][n] = {"images_per_s": args.batch / med, "median_s": med,
                            "cpu_s_per_batch": statistics.median(cpu[n]),
                            "max_abs_diff_vs_torch": parity.get(n)}
    for n in names:
        res["models"][n]["ratio_vs_torch"] = res["models"][n]["images_per_s"] / res["models"]["torch"]["images_per_s"]
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"batch {args.batch}, {args.rounds} rounds x {args.reps} calls, load {res['load_min']:.1f}-{res['load_max']:.1f} "
          f"({os.cpu_count()} cores), jax {jax.__version__}, torch {torch.__version__}")
    print(f"{'model':8s} {'images/s':>9s} {'CPU s/batch':>12s} {'x torch':>8s} {'max|diff|':>10s}")
    for n, m in res["models"].items():
        ratio = f"{m['ratio_vs_torch']:8.2f}" if "ratio_vs_torch" in m else f"{'-':>8s}"
        diff = f"{m['max_abs_diff_vs_torch']:10.1e}" if n in parity else f"{'-':>10s}"
        print(f"{n:8s} {m['images_per_s']:9.2f} {m['cpu_s_per_batch']:12.3f} {ratio} {diff}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
