"""Does the learned reward steer HALO + DWA? How often it changes the planner's choice, per scenario.

    python experiments/halo_dwa_influence.py --run results/demo [--robot husky] [--lambda-halo 1.0]

HALO + DWA picks the candidate of least J = J_DWA(without obstacle) + k_v (1 - v / v_max)
- lambda_halo R_HALO (`halo_jax.planning.dwa.make_halo_dwa`). This drives the run's own HALO + DWA
again (its reward bundles, trial worlds, trial keys and closed loop) and, at every step of every
trial, also asks the same planner with lambda_halo = 0 which candidate it would pick without the
reward. Printed per scenario (JSON): the success rate of this drive (the run's own table beside it:
the drive is the same computation, so they agree unless a float rounding differs), the share of
steps where the reward changed the choice, the mean over steps of lambda_halo times the spread of
the candidates' rewards (max - min) and of the cost gap between the best and second-best candidate
without the reward. A reward whose spread stays below that gap cannot change any choice: the
planner is then goal-seeking DWA without obstacles, whatever the reward model learned.
`--lambda-halo` drives with another weight of the reward than the run's (an experiment on the
planner, not the benchmark's HALO + DWA: the run's own success is printed beside it).

Bad input (no finished run, a robot the run did not drive, a run of another evaluation or planner
configuration than its preset's) is one stderr line and exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from halo_jax.errors import InputError, OneLineParser


def _weight(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (x >= 0.0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite weight >= 0, got {text}")
    return x


def counting_factory(model_config, camera, *, robot, dwa_config, encoder):
    """`factory(reward_params) -> policy(obs, carry)`: HALO + DWA exactly as the benchmark drives it
    (`evaluate.halo_dwa_factory`), its carry (4,) float32 summing over the running steps [steps
    where the reward changed the choice, steps, lambda_halo x reward spread, the no-reward cost
    gap between the best and second-best candidate]."""
    import jax.numpy as jnp

    from halo_jax.benchmark import evaluate as E
    from halo_jax.nn.reward_model import RewardModel
    from halo_jax.planning.dwa import make_halo_dwa

    model = RewardModel(model_config, camera=camera)
    no_reward = make_halo_dwa(dataclasses.replace(dwa_config, lambda_halo=0.0), robot,
                              lambda obs, actions: jnp.zeros(actions.shape[0], jnp.float32))

    def factory(params):
        def reward_fn(image, actions):
            return model.apply({"params": params}, encoder(image[None]), actions[None], train=False)[0]

        step = make_halo_dwa(dwa_config, robot, reward_fn)

        def policy(obs, carry):
            state = E._planner_state(obs)
            action, info = step(state, obs.image, obs.goal)
            _, info0 = no_reward(state, obs.image, obs.goal)
            costs0 = jnp.sort(jnp.where(jnp.isfinite(info0["costs"]), info0["costs"], jnp.inf))
            gap = jnp.where(jnp.isfinite(costs0[1]), costs0[1] - costs0[0], 0.0)
            spread = dwa_config.lambda_halo * (jnp.max(info["reward"]) - jnp.min(info["reward"]))
            changed = (info["index"] != info0["index"]).astype(jnp.float32)
            return action, carry + jnp.stack([changed, 1.0, spread, gap]).astype(jnp.float32)

        return policy

    return factory


def load_run(run, robot_name=None, lambda_halo=None):
    """What the drive needs from a finished run: -> dict (preset, robot, worlds, seeds, stacked reward
    parameters, the jitted seeds x trials closed loop, ...); InputError names what is wrong."""
    from halo_jax.benchmark.report import read_finished_run

    run = Path(run)
    manifest, results = read_finished_run(run)
    manifest_path = run / "manifest.json"
    name, config = manifest["preset"], manifest["config"]
    robots, robot_seeds = list(results["robots"]), results["robot_seeds"]
    robot_name = robot_name or robots[0]
    if robot_name not in robots:
        raise InputError(f"--robot: the run drove {', '.join(robots)}, not {robot_name!r}")

    import jax

    from halo_jax.benchmark import evaluate as E
    from halo_jax.benchmark.pipeline import _stacked_params, make_encoder
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.export import read_reward_bundle
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.loop import batched_episodes
    from halo_jax.sim.world import load_world

    p = dataclasses.replace(get_preset(name), encoder=config.get("encoder"))
    for field in ("eval", "dwa"):
        if json.loads(json.dumps(p.to_dict()[field])) != config.get(field):
            raise InputError(f"{manifest_path}: config.{field}: the run's differs from the {name} preset's")
    if lambda_halo is not None:
        p = dataclasses.replace(p, dwa=dataclasses.replace(p.dwa, lambda_halo=float(lambda_halo)))
    seeds = list(robot_seeds[robot_name])
    bundles = [run / "bundles" / f"reward_seed{s}.msgpack" for s in seeds]
    rb = read_reward_bundle(bundles[0])
    robot = RobotConfig.preset(robot_name)
    render_cam, mask_cam = E.robot_cameras(robot, rb["camera"], resize_short=rb["model"].resize_short)
    factory = counting_factory(rb["model"], mask_cam, robot=robot, dwa_config=p.dwa, encoder=make_encoder(p))
    trials = run / "eval" / ("trials.npz" if robot_name == robots[0] else f"trials_{robot_name}.npz")
    try:
        with np.load(trials) as z:
            table = {k: np.asarray(z[f"halo_dwa/{k}"]) for k in ("metric/success", "steps")}
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"{trials}: not the run's trial records ({err})") from None
    return {"run": run, "preset": p, "robot": robot_name, "seeds": seeds, "worlds": load_world(run / "eval" / "worlds.npz"),
            "params": _stacked_params(bundles, read_reward_bundle), "table": table,
            "drive": jax.jit(batched_episodes(factory, E.sim_config(p.eval, robot, render_cam), seeded=True))}


def influence(ctx: dict, params=None) -> dict:
    """Drive the run's HALO + DWA (reward parameters `params`, default the run's own, leading
    axis one per seed) in the run's trials and count, per scenario (see the module docstring)."""
    import jax
    import jax.numpy as jnp

    from halo_jax.benchmark.pipeline import evaluation_key

    p, worlds = ctx["preset"], ctx["worlds"]
    ev = p.eval
    n = int(worlds.start.shape[0])
    keys = jax.random.split(evaluation_key(ev), n)
    params = ctx["params"] if params is None else params
    final, _, counts = ctx["drive"](worlds, jnp.zeros((n, 4), jnp.float32), params, keys)
    reached, counts, steps = np.asarray(final.reached), np.asarray(counts), np.asarray(final.step)  # (S, N, ...)
    out = {"run": str(ctx["run"]), "robot": ctx["robot"], "seeds": ctx["seeds"], "lambda_halo": p.dwa.lambda_halo,
           "same_steps_as_the_run": float(np.mean(steps == ctx["table"]["steps"])), "scenarios": {}}
    for i, s in enumerate(ev.scenarios):
        sl = slice(i * ev.trials, (i + 1) * ev.trials)
        c = counts[:, sl].reshape(-1, 4)
        active = max(float(c[:, 1].sum()), 1.0)
        out["scenarios"][s] = {
            "success_pct": float(100 * reached[:, sl].mean()),
            "success_pct_in_the_run": float(100 * ctx["table"]["metric/success"][:, sl].mean()),
            "steps_where_the_reward_changed_the_choice_pct": float(100 * c[:, 0].sum() / active),
            "mean_lambda_reward_spread": float(c[:, 2].sum() / active),
            "mean_cost_gap_without_reward": float(c[:, 3].sum() / active),
            "steps": int(c[:, 1].sum())}
    return out


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a finished benchmark run directory")
    ap.add_argument("--robot", default=None, help="an evaluation robot of the run (default: the headline one)")
    ap.add_argument("--lambda-halo", type=_weight, default=None,
                    help="drive with this weight of the reward instead of the run's (an experiment)")
    a = ap.parse_args(argv)
    try:
        ctx = load_run(a.run, a.robot, a.lambda_halo)
    except InputError as err:
        print(err, file=sys.stderr)
        return 2
    print(json.dumps(influence(ctx), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
