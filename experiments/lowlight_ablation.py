"""Which part of the low-light scenario defeats the camera policies? Its light, its noise, its sky.

    python experiments/lowlight_ablation.py --run results/demo [--robot husky]
                                            [--methods bc,her_iql,halo_iql]

The low-light pavement differs from the training families' day-lit renderings in three ways:
the light level (0.3 of full), Gaussian sensor noise (0.05) and a night sky (darker than the
ground, where the day sky is brighter; `DriveConfig.lighting = 'varied'` records training drives
at night too). This drives a finished run's own policy bundles (every
seed) in the run's own low-light trials (its trial worlds and trial keys, on `--robot`) as they
are, and again with one or two of the three taken away: no noise; the training families' day
sky (`halo_jax.sim.families`' default, under the same light); both; and full light without
noise, where only the night sky is left. Printed (JSON) per variant and method: the success
rate and the shares of the seed-trials that collide and that reach the goal. The first variant
is the run's own closed loop compiled for the low-light trials alone (the run's batches every
scenario's trials): XLA:CPU rounds a batch of another size differently, and a trajectory that
branches on it can end differently, so its success is the run's table (printed beside it) to
within a trial or so. Every variant is the same program, so they compare with each other
exactly. A diagnostic of the scenario, not a result: the benchmark's low-light
scenario stays as it is.

Bad input (no finished run, a robot the run did not drive, a method the run did not train) is
one stderr line and exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from halo_jax.errors import InputError, OneLineParser
from halo_jax.sim.families import DAY_SKY

SCENARIO = "eval_lowlight"
# name -> (light, noise, sky): None keeps the scenario's own.
VARIANTS = {
    "as_run": (None, None, None),
    "no_noise": (None, 0.0, None),
    "day_sky": (None, None, DAY_SKY),
    "no_noise_day_sky": (None, 0.0, DAY_SKY),
    "full_light_no_noise": (1.0, 0.0, None),
}


def variant_worlds(worlds, light=None, noise=None, sky=None):
    """`worlds` (stacked) with the light level, the sensor noise and the sky (2 x RGB 0-255) replaced
    where given."""
    import jax.numpy as jnp

    n = worlds.start.shape[0]
    out = worlds
    if light is not None:
        out = out.replace(light=jnp.full((n,), light, jnp.float32))
    if noise is not None:
        out = out.replace(noise=jnp.full((n,), noise, jnp.float32))
    if sky is not None:
        out = out.replace(sky_rgb=jnp.broadcast_to(jnp.asarray(sky, jnp.float32) / 255.0, (n, 2, 3)))
    return out


def load_run(run, robot_name=None, methods=("bc", "her_iql", "halo_iql")) -> dict:
    """The run's low-light trials, keys and the methods' stacked bundles; InputError names what is wrong."""
    from halo_jax.benchmark.report import read_finished_run

    run = Path(run)
    manifest, results = read_finished_run(run)
    scenarios, trials = list(results["scenarios"]), int(results["trials"])
    robots, robot_seeds = list(results["robots"]), results["robot_seeds"]
    manifest_path, results_path = run / "manifest.json", run / "eval" / "results.json"
    robot_name = robot_name or robots[0]
    if robot_name not in robots:
        raise InputError(f"--robot: the run drove {', '.join(robots)}, not {robot_name!r}")
    if SCENARIO not in scenarios:
        raise InputError(f"{results_path}: the run drove no {SCENARIO} trials")
    seeds = list(robot_seeds[robot_name])
    from halo_jax.benchmark.pipeline import LEARNED

    camera_policies = [m for m in LEARNED if m != "privileged_iql"]  # that one reads the renderer's geometry
    unknown = [m for m in methods if m not in camera_policies]
    if unknown:
        raise InputError(f"--methods: {unknown[0]!r} is not one of {', '.join(camera_policies)}")
    missing = [f"{m}_seed{s}.msgpack" for m in methods for s in seeds if not (run / "bundles" / f"{m}_seed{s}.msgpack").is_file()]
    if missing:
        raise InputError(f"--methods: {run / 'bundles' / missing[0]}: missing (the run trained no such policy)")

    import jax

    from halo_jax.benchmark import evaluate as E
    from halo_jax.benchmark.pipeline import _stacked_params, evaluation_key, make_encoder
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.export import read_policy_bundle, read_reward_bundle
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.world import load_world

    p = dataclasses.replace(get_preset(manifest["preset"]), encoder=manifest["config"].get("encoder"))
    if json.loads(json.dumps(p.to_dict()["eval"])) != manifest["config"]["eval"]:
        raise InputError(f"{manifest_path}: config.eval: the run's differs from the {p.name} preset's")
    robot = RobotConfig.preset(robot_name)
    rb = read_reward_bundle(run / "bundles" / "reward.msgpack")
    render_cam, _ = E.robot_cameras(robot, rb["camera"], resize_short=rb["model"].resize_short)
    worlds = load_world(run / "eval" / "worlds.npz")
    n = int(worlds.start.shape[0])
    i = scenarios.index(SCENARIO)
    sl = slice(i * trials, (i + 1) * trials)
    keys = jax.random.split(evaluation_key(p.eval), n)[sl]
    paths = {m: [run / "bundles" / f"{m}_seed{s}.msgpack" for s in seeds] for m in methods}
    bundles = {path: read_policy_bundle(path) for ps in paths.values() for path in ps}  # each file read once
    trials_npz = run / "eval" / ("trials.npz" if robot_name == robots[0] else f"trials_{robot_name}.npz")
    try:
        with np.load(trials_npz) as z:
            table = {m: float(100 * np.atleast_2d(z[f"{m}/metric/success"])[:, sl].mean()) for m in methods}
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"{trials_npz}: not the run's trial records ({err})") from None
    return {"run": run, "preset": p, "robot": robot_name, "seeds": seeds, "slice": sl, "keys": keys,
            "worlds": jax.tree.map(lambda x: x[sl], worlds), "encoder": make_encoder(p),
            "config": E.sim_config(p.eval, robot, render_cam), "table": table,
            "networks": {m: bundles[ps[0]]["network"] for m, ps in paths.items()},
            "params": {m: _stacked_params(ps, bundles.__getitem__) for m, ps in paths.items()}}


def ablate(ctx: dict, variants=tuple(VARIANTS)) -> dict:
    """Drive every method of `ctx` (`load_run`) in every variant: {variant: {method: figures}}."""
    import jax.numpy as jnp

    from halo_jax.benchmark import evaluate as E

    out = {"run": str(ctx["run"]), "robot": ctx["robot"], "seeds": ctx["seeds"], "success_pct_in_the_run": ctx["table"],
           "variants": {}}
    n = int(ctx["worlds"].start.shape[0])
    for name in variants:
        light, noise, sky = VARIANTS[name]
        worlds = variant_worlds(ctx["worlds"], light, noise, sky)
        res = {}
        for m, params in ctx["params"].items():
            factory = E.learned_policy_factory(ctx["networks"][m], ctx["encoder"])
            final, _ = E._seed_runner(factory, ctx["config"])(worlds, jnp.zeros((n,), jnp.float32), params, ctx["keys"])
            reached, collided = np.asarray(final.reached), np.asarray(final.collided)
            res[m] = {"success_pct": float(100 * np.mean(reached & ~collided)),
                      "collided_pct": float(100 * np.mean(collided)), "reached_pct": float(100 * np.mean(reached))}
        out["variants"][name] = res
    return out


def main(argv=None) -> int:
    ap = OneLineParser(prog="lowlight_ablation.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a finished benchmark run directory")
    ap.add_argument("--robot", default=None, help="an evaluation robot of the run (default: the headline one)")
    ap.add_argument("--methods", default="bc,her_iql,halo_iql", help="learned policies of the run, comma-separated")
    a = ap.parse_args(argv)
    methods = tuple(m.strip() for m in a.methods.split(",") if m.strip())
    try:
        if not methods:
            raise InputError("--methods: give at least one learned policy (bc, her_iql, halo_iql, ...)")
        ctx = load_run(a.run, a.robot, methods)
    except InputError as err:
        print(f"lowlight_ablation.py: {err}", file=sys.stderr)
        return 2
    print(json.dumps(ablate(ctx), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
