"""`halo-jax benchmark [--preset demo|standard|paper|tiny] [--out results/RUN]`: the whole pipeline, Table 1."""

from __future__ import annotations

PRESET_NAMES = ("demo", "standard", "paper", "tiny")  # kept here so registering does not import the presets (JAX)


def register(sub) -> None:
    p = sub.add_parser(
        "benchmark", help="Table 1: simulate drives, learn the HALO reward and policies, evaluate closed loop "
                          "(not the micro-benchmarks: those are `bench`)",
        description="Table 1 benchmark (for timing one kernel or step use `halo-jax bench`). Run the whole pipeline on simulated SCAND-style data: drives recorded as ROS 1 bags -> "
                    "extract -> oracle answers -> features -> reward model -> relabel -> IQL / TD3-BC on the "
                    "HALO and the hand-engineered rewards -> closed-loop evaluation in three unseen scenarios. "
                    "Writes table.md / table.csv beside the paper's Table 1, plots, heat-maps, curves, bundles "
                    "and manifest.json into --out. Rerunning with the same --out resumes: finished stages "
                    "are skipped.")
    p.add_argument("--preset", default="demo", choices=PRESET_NAMES,
                   help="sizes of every stage: demo (make demo; 3 seeds, the Husky, the BC diagnostic), "
                        "standard (5 seeds, more drives and updates, every diagnostic), paper (the paper's sizes, DINOv2 "
                        "ViT-S/14; needs --weights), tiny (the test suite); see docs/benchmark.md for their times")
    p.add_argument("--out", default=None, help="run directory (default results/<preset>)")
    p.add_argument("--ladder", default=None, metavar="RUNG,...",
                   help="the diagnostic rows to run in place of the preset's, comma-separated (bc, oracle_iql, "
                        "oracle_td3bc, oracle_dwa, privileged_iql; '' for none); the run's configuration "
                        "records them, so its --out is its own")
    p.add_argument("--weights", default=None,
                   help="DINOv2 weights file (.pth or model.safetensors) for the paper preset")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def benchmark_preset(args):
    """The preset `--preset` names, with `--ladder`'s rows in place of its own (unknown or repeated rungs refused)."""
    import dataclasses

    from halo_jax.benchmark.presets import get_preset
    from halo_jax.errors import InputError

    preset = get_preset(args.preset)
    if args.ladder is not None:
        rungs = tuple(r.strip() for r in args.ladder.split(",") if r.strip())
        try:  # the preset checks its rungs; its message names the field, the flag's is the same
            preset = dataclasses.replace(preset, ladder=rungs)
        except InputError as err:
            raise InputError(f"--{err}") from None
    return preset


def run(args) -> int:
    from halo_jax.benchmark.pipeline import run_benchmark

    preset = benchmark_preset(args)
    out = args.out or f"results/{preset.name}"
    run_benchmark(preset, out, weights=args.weights, progress=not args.no_progress)
    return 0
