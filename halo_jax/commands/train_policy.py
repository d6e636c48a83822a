"""`halo-jax train-policy EPISODE... --algo iql|td3bc --reward halo|her --out DIR`."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("train-policy", help="train goal-conditioned offline policies (IQL / TD3-BC) on episodes",
                       description="Relabel episodes' transitions with the HALO reward (or the hand-engineered "
                                   "LiDAR reward) and train IQL or TD3-BC, several seeds in one vmap. Rerunning "
                                   "with the same OUT and flags resumes a stopped run; writes metrics.jsonl, curves.png, policy_seed*.msgpack.")
    p.add_argument("episodes", nargs="+", help="episode directories (with features.npy)")
    p.add_argument("--out", required=True, help="run directory; one that holds a checkpoint of the same configuration "
                                                "is resumed, of another refused")
    p.add_argument("--algo", choices=["iql", "td3bc"], default="iql")
    p.add_argument("--reward", choices=["halo", "her"], default="halo")
    p.add_argument("--reward-bundle", help="exported reward bundle (required for --reward halo)")
    p.add_argument("--robot", default="jackal", help="robot preset whose limits normalise actions (jackal|spot|husky)")
    p.add_argument("--steps", type=int, default=100_000, help="updates per seed")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--updates-per-call", type=int, default=100, help="K updates per jitted call (lax.scan)")
    p.add_argument("--eval-every", type=int, default=1000)
    p.add_argument("--checkpoint-every", type=int, default=5000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--micro-batch", type=int, default=None, metavar="N",
                   help="frames per chunk of the critics' gradient (default: sized for the CPU; 0 = whole batch)")
    p.add_argument("--alpha", type=float, default=2.5,
                   help="TD3-BC's weight of the Q term, lambda = alpha / mean|Q| (default: CORL's 2.5)")
    p.add_argument("--grid-augmentation", action="store_true", help="Q loss over all 25 grid actions per frame")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from halo_jax.errors import InputError
    from halo_jax.rl.train import PolicyTrainConfig
    from halo_jax.robots import RobotConfig

    try:
        RobotConfig.preset(args.robot)
    except ValueError as err:
        raise InputError(f"--robot: {err}") from None
    from halo_jax.training.run import check_out_dir

    check_out_dir(args.out)
    config = PolicyTrainConfig(algo=args.algo, steps=args.steps, batch_size=args.batch_size,
                         updates_per_call=args.updates_per_call, seeds=tuple(args.seeds),
                         eval_every=args.eval_every, checkpoint_every=args.checkpoint_every,
                         micro_batch=args.micro_batch, alpha=args.alpha)
    from halo_jax.rl.api import train_policy_run

    out = train_policy_run(args.episodes, args.out, config, reward=args.reward, reward_bundle=args.reward_bundle,
                           robot=args.robot, grid_augmentation=args.grid_augmentation, progress=not args.no_progress)
    print(json.dumps(out["summary"]))
    return 0
