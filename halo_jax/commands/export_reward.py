"""`halo-jax export-reward CHECKPOINT OUT`."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "export-reward", help="write a trained reward model as one self-contained bundle file",
        description="Read a train-reward run (its directory or its checkpoints/ folder; the newest "
                    "checkpoint, or --step) and write OUT: one msgpack file holding the best "
                    "validation parameters, the model config, the camera and the action grid. "
                    "Load it with halo_jax.export.load_reward (no training code, no orbax).")
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="run directory of halo-jax train-reward")
    p.add_argument("out", metavar="OUT", help="bundle file to write (e.g. reward.msgpack)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest)")
    p.add_argument("--last", action="store_true", help="export the last parameters instead of the best")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    from pathlib import Path

    from halo_jax.errors import InputError
    from halo_jax.export import export_reward
    from halo_jax.reward.train import RewardTrainConfig, load_checkpoint

    out = Path(args.out)
    if out.is_dir():
        raise InputError(f"OUT: {out} is a directory; expected the bundle file to write")
    state, meta = load_checkpoint(args.checkpoint, args.step)
    try:
        config = RewardTrainConfig.from_dict(meta["config"])
        params = state["params" if args.last else "best_params"]
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(f"{args.checkpoint}: checkpoint lacks its config or parameters ({err})") from None
    history = meta.get("history") or []
    info = {"source": str(Path(args.checkpoint).resolve()), "step": int(meta.get("step", -1)),
            "which": "last" if args.last else "best", "best_val_loss": float(state["best_val"]),
            "best_epoch": int(state["best_epoch"]), "epochs": len(history)}
    export_reward(out, params, config.model, grid=config.data.grid, meta=info)
    print(json.dumps({"out": str(out), **info}))
    return 0
