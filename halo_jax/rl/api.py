"""One call from episode directories to trained policies (what the CLI and experiments run)."""

from __future__ import annotations

from pathlib import Path


def train_policy_run(episodes, out_dir, config, *, reward: str = "halo", reward_bundle=None, robot: str = "jackal",
                     grid_augmentation: bool = False, network=None, algo_config=None, progress: bool = True,
                     on_step=None) -> dict:
    """Load + relabel episodes, train `config.seeds` agents, export one policy bundle per seed.

    network: a `NetworkConfig` (default: the paper's networks; with a reward bundle, its trunk
    and camera, so Q reads features the way the reward model does).
    on_step: the interruption hook (`halo_jax.training`).
    Returns fit_policy's dict plus "summary" (last validation metrics per seed, bundle paths).
    """
    import dataclasses

    from halo_jax.errors import InputError
    from halo_jax.nn.policy import NetworkConfig
    from halo_jax.rl.common import Networks
    from halo_jax.rl.train import fit_policy
    from halo_jax.rl.rewards import RewardConfig
    from halo_jax.rl.transitions import TransitionConfig, load_offline_data

    for e in episodes:
        if not Path(e).is_dir():
            raise InputError(f"{e}: not an episode directory")
    tconfig = TransitionConfig(robot=robot, grid_augmentation=grid_augmentation)
    rconfig = RewardConfig(kind=reward)
    camera = None
    if network is None:
        network = NetworkConfig(action_scale=tconfig.action_scale)
        if reward_bundle is not None:
            from halo_jax.export import read_reward_bundle

            b = read_reward_bundle(reward_bundle)
            network = dataclasses.replace(network, trunk=b["model"])
            camera = b["camera"]
    data = load_offline_data(episodes, tconfig, rconfig, reward_bundle=reward_bundle)
    out = fit_policy(data, out_dir, config, Networks(network, camera), algo_config,
              transition_meta=json_safe(dataclasses.asdict(tconfig)), progress=progress, on_step=on_step)
    last = {}
    for h in out["history"]:
        if "val/action_error" in h:
            last[h["seed"]] = {k: v for k, v in h.items() if k.startswith("val/")}
    out["summary"] = {"out": str(out_dir), "algo": config.algo, "reward": reward, "step": out["step"],
                      "train_transitions": len(data.train), "val_transitions": len(data.val),
                      "val": last, "bundles": [str(p) for p in out["bundles"]]}
    return out


def json_safe(d):
    import json

    return json.loads(json.dumps(d, default=str))
