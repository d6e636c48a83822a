"""A benchmark preset with some of its sizes changed, run end to end like `halo-jax benchmark`.

    python experiments/preset_variant.py --preset demo --expert-drives 24 --danger-drives 12 \
        --out results/demo_drives24

`--encoder patchproj_lcn` swaps the built-in encoder (features, reward model and policies);
`--encoder geomnet` trains GeomNet in the run and reads its features (`halo_jax.nn.geomnet`);
`--lighting varied` records each outdoor training drive at its own time of day (`DriveConfig.lighting`);
`--td3bc-alpha 0.1` sets every TD3-BC run's alpha (`PolicyTrainConfig.alpha`);
`--start-jitter 0.4 0.25` starts each training drive up to 0.4 m and 0.25 rad off its world's start;
`--oncoming-walkers 2` adds two walkers to each expert drive, towards the robot (`DriveConfig.oncoming_walkers`);
`--danger-keep 0.2` cuts each danger drive 0.2 s before its collision instead of 1 s (`DriveConfig.danger_keep_s`);
`--steer-noise 0.5` makes the training drives' expert an unsteady driver (`DriveConfig.steer_noise`, rad/s);
`--final-goal-share 0.5` aims half the hindsight stretches at the drive's own destination (`TransitionConfig.final_goal_share`);
`--goal-clip 0` gives the policy, V and Q networks the goal's distance unclipped (`NetworkConfig.goal_clip_m`);
`--pooling grid` lets them read the patches in their grid order instead of their mean (`NetworkConfig.pooling`),
`--pooling mean_grid` in their grid order beside their mean;
`--grid-side 2` sets how many cells per side that grid keeps (`NetworkConfig.grid_side`);
`--halo-weight 1` sets lambda_halo of the offline policies' HALO and oracle rewards (`BenchmarkPreset.halo_weight`,
paper: 1/5; HALO + DWA keeps its own);
`--iql-beta 10` sets every IQL run's inverse temperature (`PolicyTrainConfig.beta`; CORL: 3);
`--grid-augmentation` stores every frame's grid actions with their rewards for the critics
(`TransitionConfig.grid_augmentation`), and with it `--iql-grid-actor` lets every IQL actor regress on each
candidate, weighted by its own advantage (`PolicyTrainConfig.grid_actor`);
`--danger-recorded-last` puts each danger frame's recorded action in the reward model's candidates, in
place of the least preferred one (`DatasetConfig.danger_recorded_last`; the privileged rung's models too);
`--reward-schedule 12 2 10` trains the reward models 12 epochs: a 2-epoch warm-up, then a 10-epoch
cosine cycle (the standard preset's schedule on its previous 24 + 12 drives).
Changes only what is asked (every other value is the preset's), records the changes in the run's
`variant.json` and runs the whole pipeline into `--out` (resumable as `halo-jax benchmark` is: the
same command again skips the finished stages). For experiments that isolate one difference
between two presets (docs/benchmark.md). Bad input (an unknown preset, a count below 1, a size
the preset's configs refuse, an `--out` that is a file) is one stderr line and exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from halo_jax.errors import OneLineParser, count, non_negative


def _variant(p, a):
    """(the preset with `a`'s changes, {changed field: value}); InputError for a bad combination."""
    from halo_jax.errors import InputError

    changes = {}
    drives = {k: v for k, v in (("expert_drives", a.expert_drives), ("danger_drives", a.danger_drives)) if v}
    if a.lighting:
        drives["lighting"] = a.lighting
    if a.start_jitter:
        drives["start_jitter_m"], drives["start_jitter_rad"] = a.start_jitter
    if a.oncoming_walkers is not None:
        drives["oncoming_walkers"] = a.oncoming_walkers
    if a.steer_noise is not None:
        drives["steer_noise"] = a.steer_noise
    if a.danger_keep is not None:
        drives["danger_keep_s"] = a.danger_keep
    if drives:
        p = dataclasses.replace(p, drives=dataclasses.replace(p.drives, **drives))
        changes.update({f"drives.{k}": v for k, v in drives.items()})
    if a.policy_steps:
        p = dataclasses.replace(p, iql=dataclasses.replace(p.iql, steps=a.policy_steps),
                                td3bc=dataclasses.replace(p.td3bc, steps=a.policy_steps))
        changes.update({"iql.steps": a.policy_steps, "td3bc.steps": a.policy_steps})
    if a.td3bc_alpha is not None:  # every TD3-BC run: HALO's, HER's and the oracle reward rung's
        p = dataclasses.replace(p, td3bc=dataclasses.replace(p.td3bc, alpha=a.td3bc_alpha))
        changes["td3bc.alpha"] = a.td3bc_alpha
    if a.encoder:
        from halo_jax.nn.encoders import PATCHPROJ_ENCODERS
        from halo_jax.nn.geomnet import GEOMNET_ENCODER, GeomNetConfig

        if a.encoder not in (*PATCHPROJ_ENCODERS, GEOMNET_ENCODER) or not p.encoder.startswith("patchproj"):
            raise InputError(f"--encoder: one of {', '.join(PATCHPROJ_ENCODERS)}, {GEOMNET_ENCODER} on a patchproj "
                             f"preset, got {a.encoder!r}")
        # GeomNet's features are the privileged features' estimates: (P, 13) in place of (P, 384).
        dim = GeomNetConfig(image_size=p.image_px).out_shape[1] if a.encoder == GEOMNET_ENCODER else None
        model = dataclasses.replace(p.reward.model, encoder=a.encoder, feature_dim=dim or p.reward.model.feature_dim)
        trunk = dataclasses.replace(p.networks.trunk, encoder=a.encoder, feature_dim=dim or p.networks.trunk.feature_dim)
        p = dataclasses.replace(p, encoder=a.encoder, reward=dataclasses.replace(p.reward, model=model),
                                networks=dataclasses.replace(p.networks, trunk=trunk))
        changes["encoder"] = a.encoder
    if a.reward_epochs and a.reward_schedule:
        raise InputError("--reward-epochs: give it or --reward-schedule, not both")
    if a.reward_epochs:
        p = dataclasses.replace(p, reward=dataclasses.replace(p.reward, epochs=a.reward_epochs))
        changes["reward.epochs"] = a.reward_epochs
    if a.reward_schedule:
        epochs, warmup, cycle = a.reward_schedule
        if warmup >= epochs or cycle < 1:
            raise InputError(f"--reward-schedule: expected a warm-up shorter than the epochs and a cycle of at "
                             f"least 1 epoch, got {epochs} {warmup} {cycle}")
        sched = {"epochs": epochs, "warmup_epochs": warmup, "t0_epochs": cycle, "patience_epochs": epochs,
                 "plot_every": epochs}
        p = dataclasses.replace(p, reward=dataclasses.replace(p.reward, **sched))
        changes.update({f"reward.{k}": v for k, v in sched.items()})
    if a.final_goal_share is not None:  # every policy's and VANP's hindsight goals
        p = dataclasses.replace(p, transitions=dataclasses.replace(p.transitions, final_goal_share=a.final_goal_share))
        changes["transitions.final_goal_share"] = a.final_goal_share
    if a.goal_clip is not None:
        p = dataclasses.replace(p, networks=dataclasses.replace(p.networks, goal_clip_m=a.goal_clip))
        changes["networks.goal_clip_m"] = a.goal_clip
    if a.pooling is not None:
        p = dataclasses.replace(p, networks=dataclasses.replace(p.networks, pooling=a.pooling))
        changes["networks.pooling"] = a.pooling
    if a.grid_side is not None:
        p = dataclasses.replace(p, networks=dataclasses.replace(p.networks, grid_side=a.grid_side))
        changes["networks.grid_side"] = a.grid_side
    if a.iql_beta is not None:  # every IQL run: HALO's, HER's and the ladder's
        p = dataclasses.replace(p, iql=dataclasses.replace(p.iql, beta=a.iql_beta))
        changes["iql.beta"] = a.iql_beta
    if a.halo_weight is not None:
        p = dataclasses.replace(p, halo_weight=a.halo_weight)
        changes["halo_weight"] = a.halo_weight
    if a.grid_augmentation:
        p = dataclasses.replace(p, transitions=dataclasses.replace(p.transitions, grid_augmentation=True))
        changes["transitions.grid_augmentation"] = True
    if a.iql_grid_actor:  # every IQL run's actor, over the candidates the grid augmentation stores
        if not p.transitions.grid_augmentation:
            raise InputError("--iql-grid-actor: needs --grid-augmentation (the grid's candidates and their rewards)")
        p = dataclasses.replace(p, iql=dataclasses.replace(p.iql, grid_actor=True))
        changes["iql.grid_actor"] = True
    if a.danger_recorded_last:  # every reward model's dataset, the privileged rung's included
        data = dataclasses.replace(p.reward.data, danger_recorded_last=True)
        p = dataclasses.replace(p, reward=dataclasses.replace(p.reward, data=data))
        changes["reward.data.danger_recorded_last"] = True
    return p, changes


def _parser() -> OneLineParser:
    ap = OneLineParser(prog="preset_variant.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--out", required=True)
    ap.add_argument("--expert-drives", type=count, default=None, help="DriveConfig.expert_drives")
    ap.add_argument("--danger-drives", type=count, default=None, help="DriveConfig.danger_drives")
    ap.add_argument("--danger-keep", type=float, default=None, metavar="S",
                    help="DriveConfig.danger_keep_s: a danger drive keeps its frames until its held action "
                    "would collide within S s")
    ap.add_argument("--policy-steps", type=count, default=None, help="the IQL and TD3-BC runs' updates")
    ap.add_argument("--td3bc-alpha", type=float, default=None, help="the TD3-BC runs' alpha (PolicyTrainConfig.alpha)")
    ap.add_argument("--reward-epochs", type=count, default=None, help="RewardTrainConfig.epochs")
    ap.add_argument("--reward-schedule", type=non_negative, nargs=3, metavar=("EPOCHS", "WARMUP", "CYCLE"),
                    default=None, help="the reward models' epochs, warm-up epochs and first cosine cycle "
                    "(RewardTrainConfig.epochs, warmup_epochs, t0_epochs; patience_epochs and plot_every = EPOCHS)")
    ap.add_argument("--encoder", default=None, help="a built-in patchproj encoder (halo_jax.nn.encoders), or "
                    "geomnet (trained in the run on the training drives' geometry), for the features, the "
                    "reward model's and the policies' configs alike")
    ap.add_argument("--lighting", choices=("day", "varied"), default=None, help="DriveConfig.lighting")
    ap.add_argument("--start-jitter", type=float, nargs=2, metavar=("M", "RAD"), default=None,
                    help="DriveConfig.start_jitter_m and start_jitter_rad: each training drive's start jitter")
    ap.add_argument("--oncoming-walkers", type=int, default=None, metavar="N",
                    help="DriveConfig.oncoming_walkers: walkers added to each expert drive, towards the robot")
    ap.add_argument("--steer-noise", type=float, default=None, metavar="RAD_S",
                    help="DriveConfig.steer_noise: the training drives' expert steers this unsteadily")
    ap.add_argument("--final-goal-share", type=float, default=None, metavar="P",
                    help="TransitionConfig.final_goal_share: the share of hindsight stretches whose goal is "
                    "the drive's own destination")
    ap.add_argument("--goal-clip", type=float, default=None, metavar="M",
                    help="NetworkConfig.goal_clip_m: the networks read the goal's distance clipped at M m "
                    "(0: unclipped)")
    ap.add_argument("--pooling", choices=("mean", "grid", "mean_grid"), default=None,
                    help="NetworkConfig.pooling: how the policy, V and pooled-Q networks read the patches")
    ap.add_argument("--grid-side", type=count, default=None, metavar="N",
                    help="NetworkConfig.grid_side: cells per side of the grid with --pooling grid or mean_grid")
    ap.add_argument("--iql-beta", type=float, default=None, metavar="B",
                    help="the IQL runs' inverse temperature (PolicyTrainConfig.beta; CORL: 3)")
    ap.add_argument("--halo-weight", type=float, default=None, metavar="W",
                    help="BenchmarkPreset.halo_weight: lambda_halo of the offline policies' HALO and oracle "
                    "rewards (paper: 1/5)")
    ap.add_argument("--grid-augmentation", action="store_true",
                    help="TransitionConfig.grid_augmentation: the critics also learn every frame's grid actions")
    ap.add_argument("--iql-grid-actor", action="store_true",
                    help="PolicyTrainConfig.grid_actor: the IQL actors regress on every grid candidate, each "
                    "weighted by its own advantage (with --grid-augmentation)")
    ap.add_argument("--danger-recorded-last", action="store_true",
                    help="DatasetConfig.danger_recorded_last: each danger frame's recorded action replaces the "
                    "reward model's least preferred candidate")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    a = _parser().parse_args(argv)

    from halo_jax.benchmark.pipeline import run_benchmark
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.errors import InputError
    from halo_jax.io import atomic_write_text

    out = Path(a.out)
    if out.exists() and not out.is_dir():
        print(f"{out}: exists and is not a directory", file=sys.stderr)
        return 2
    try:
        p = get_preset(a.preset)
    except InputError as err:
        print(err, file=sys.stderr)
        return 2
    try:
        p, changes = _variant(p, a)  # the configs check themselves (e.g. steps per call)
    except (InputError, ValueError) as err:
        print(err, file=sys.stderr)
        return 2
    try:
        run_benchmark(p, out, progress=not a.no_progress, log=print)
    except InputError as err:
        print(err, file=sys.stderr)
        return 2
    atomic_write_text(out / "variant.json", json.dumps({"preset": a.preset, "changes": changes}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
