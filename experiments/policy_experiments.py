"""One-variable experiments on the learned path: train IQL / TD3-BC for several seeds at once
(vmapped) on a benchmark run's episodes, then drive every seed in the benchmark's closed loop.

    python experiments/policy_experiments.py --run results/demo --preset demo --algo iql --reward her \
        --steps 5000 --batch-size 256 --seeds 0 1 2 [--critic pooled] [--actor-lr 1e-3] \
        [--hold-frames 10 50] [--schedule warm_restarts] --tag NAME [--out experiments.jsonl]

The run directory is one `halo-jax benchmark` wrote (episodes with features; with `--reward halo`
also bundles/reward.msgpack). Every seed is driven in the very trial worlds of the preset's
evaluation (same layouts, same per-trial keys for every seed, the expert of each trial as the
reference), so seeds and settings differ only in the policy. One JSON line per seed is appended
to `--out`: the settings, training wall time, validation action error and, per scenario, success
(%), normalised length and Frechet distance (m). Bad input (a missing run directory, episodes
without features, an unknown preset) is one stderr line and exit code 2.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from halo_jax.errors import OneLineParser


def parse(argv=None):
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="benchmark run directory (episodes/ with features)")
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--algo", default="iql", choices=("iql", "td3bc"))
    ap.add_argument("--reward", default="her", choices=("her", "halo"))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--updates-per-call", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--critic", default=None, choices=("trunk", "pooled"))
    ap.add_argument("--hidden", type=int, nargs="+", default=None)
    ap.add_argument("--actor-lr", type=float, default=None)
    ap.add_argument("--critic-lr", type=float, default=None)
    ap.add_argument("--value-lr", type=float, default=None)
    ap.add_argument("--expectile", type=float, default=None)
    ap.add_argument("--beta", type=float, default=None)
    ap.add_argument("--alpha", type=float, default=None)
    ap.add_argument("--schedule", default=None, help="IQL actor schedule (IQLConfig.schedule)")
    ap.add_argument("--hold-frames", type=int, nargs=2, default=None)
    ap.add_argument("--goal-mean", type=float, default=None, help="hindsight goal distance mean (m)")
    ap.add_argument("--cache", default=None, help="directory for relabelled data (default: RUN/offline_cache)")
    ap.add_argument("--input-norm", default=None, choices=("imagenet", "per_image"),
                    help="patchproj's input normalisation (PatchProjConfig.input_norm): features are "
                         "recomputed in memory with it and the closed loop encodes with it")
    ap.add_argument("--no-eval", action="store_true", help="train and validate only (no closed loop)")
    ap.add_argument("--tag", default="")
    ap.add_argument("--out", default="experiments.jsonl")
    return ap.parse_args(argv)


def offline_data(a, preset, dirs, tconfig):
    """The relabelled transitions, built once per (reward, transition config) and cached."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features
    from halo_jax.rl.rewards import RewardConfig
    from halo_jax.rl.transitions import OfflineData, build_offline_data

    bank = np.concatenate([np.asarray(read_features(d)[0]) for d in dirs], 0)
    tag = hashlib.sha256(json.dumps([a.reward, dataclasses.asdict(tconfig)], sort_keys=True, default=str)
                         .encode()).hexdigest()[:12]
    cache = Path(a.cache or Path(a.run) / "offline_cache") / f"{a.reward}_{tag}.npz"
    if cache.exists():
        return OfflineData.load(cache, bank, tconfig.action_scale)
    score = None
    if a.reward == "halo":
        from halo_jax.export import load_reward

        score = load_reward(Path(a.run) / "bundles" / "reward.msgpack").score
    eps = [read_episode(d) for d in dirs]
    feats = [read_features(d)[0] for d in dirs]
    data = build_offline_data(eps, feats, tconfig, RewardConfig(kind=a.reward), score=score)
    cache.parent.mkdir(parents=True, exist_ok=True)
    data.save(cache)
    return data


def encoder_for(a, preset):
    """The preset's encoder, or patchproj with another input normalisation."""
    from halo_jax.benchmark.pipeline import make_encoder
    from halo_jax.nn.encoders import PatchProjConfig, PatchProjEncoder

    if a.input_norm is None:
        return make_encoder(preset)
    if preset.encoder != "patchproj":
        raise ValueError(f"--input-norm: the {preset.name} preset's encoder is {preset.encoder}, not patchproj")
    return PatchProjEncoder(PatchProjConfig(image_size=preset.image_px, input_norm=a.input_norm))


def encode_bank(dirs, enc, preset, batch: int = 64):
    """Every frame of every episode through `enc` (the features stage's transform), in index order."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, eval_transform

    tr = EvalTransform(resize_short=preset.resize_px, crop=preset.image_px)
    out = []
    for d in dirs:
        ep = read_episode(d)
        imgs = np.stack([eval_transform(ep.image(i), tr) for i in range(len(ep))])
        out += [np.asarray(enc(imgs[i:i + batch]), np.float16) for i in range(0, len(imgs), batch)]
    return np.concatenate(out, 0)


def configs(a, preset):
    from halo_jax.rl.iql import IQLConfig
    from halo_jax.rl.td3bc import TD3BCConfig

    base = preset.iql if a.algo == "iql" else preset.td3bc
    cfg = dataclasses.replace(base, steps=a.steps, seeds=tuple(a.seeds), updates_per_call=a.updates_per_call,
                              eval_every=a.steps, checkpoint_every=a.steps,
                              batch_size=a.batch_size or base.batch_size)
    net = preset.networks
    if a.critic:
        net = dataclasses.replace(net, critic=a.critic)
    if a.hidden:
        net = dataclasses.replace(net, hidden=tuple(a.hidden))
    over = {k: v for k, v in {"actor_lr": a.actor_lr, "critic_lr": a.critic_lr, "value_lr": a.value_lr,
                              "expectile": a.expectile, "beta": a.beta, "alpha": a.alpha,
                              "schedule": a.schedule}.items() if v is not None}
    if a.algo == "iql":
        algo = IQLConfig(max_steps=cfg.steps, micro_batch=cfg.micro_batch)
    else:
        algo = TD3BCConfig(micro_batch=cfg.micro_batch)
    names = {f.name for f in dataclasses.fields(algo)}
    bad = sorted(set(over) - names)
    if bad:
        raise ValueError(f"--{bad[0].replace('_', '-')}: not a field of {type(algo).__name__}")
    algo = dataclasses.replace(algo, **over)
    tconfig = preset.transitions
    if a.hold_frames:
        tconfig = dataclasses.replace(tconfig, hold_frames=tuple(a.hold_frames))
    if a.goal_mean:
        tconfig = dataclasses.replace(tconfig, goal_distance_mean_m=a.goal_mean,
                                      goal_distance_std_m=a.goal_mean / 2)
    return cfg, net, algo, tconfig, over


def closed_loop(preset, nets, actors, n_seeds, enc):
    """Every seed's actor in the preset's evaluation trials, one jitted program: per seed
    {scenario: {success, norm_length, frechet}} and the wall time."""
    import jax
    import jax.numpy as jnp

    from halo_jax.benchmark import evaluate as E
    from halo_jax.benchmark.pipeline import evaluation_key
    from halo_jax.sim.expert import run_expert
    from halo_jax.sim.loop import _trial_runner
    from halo_jax.sim.world import stack_worlds, unstack_world

    ev, robot = preset.eval, preset.robot_config
    worlds = E.evaluation_worlds(ev, robot)
    n = int(worlds.start.shape[0])
    key = evaluation_key(ev)  # the same trials as the benchmark's table
    ecfg = E.sim_config(ev, robot, None)
    expert = E.trial_record(*run_expert(worlds, key, robot, ecfg), ecfg)
    scale = nets.config.action_scale
    policy_net = nets.policy

    def policy(obs, params):  # the benchmark's learned policy: camera + polar goal, mean action
        mean, _ = policy_net.apply(params, enc(obs.image[None]), E.polar_goal(obs.goal)[None])
        return scale.denormalize(mean)[0], params

    cfg = E.sim_config(ev, robot, preset.encoder_camera)
    tiled = stack_worlds([unstack_world(worlds, i) for _ in range(n_seeds) for i in range(n)])
    carries = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), actors)
    keys = jnp.tile(jax.random.split(key, n), (n_seeds,))  # run_trials' per-trial keys, for every seed
    t0 = time.perf_counter()
    final, trace, _ = _trial_runner(policy, cfg)(tiled, carries, keys)
    run = E.trial_record(final, trace, cfg)
    wall = time.perf_counter() - t0
    out = []
    for s in range(n_seeds):
        sl = slice(s * n, (s + 1) * n)
        r = {k: v[sl] for k, v in run.items() if isinstance(v, np.ndarray)}
        m = E.trial_metrics(r, expert)
        per = {}
        for i, sc in enumerate(ev.scenarios):
            t = slice(i * ev.trials, (i + 1) * ev.trials)
            per[sc] = {"success": float(100 * m["success"][t].mean()), "norm_length": float(np.nanmean(m["norm_length"][t])),
                       "frechet": float(m["frechet"][t].mean()), "collided": float(100 * r["collided"][t].mean())}
        out.append(per)
    return out, wall


def main(argv=None) -> int:
    a = parse(argv)
    run = Path(a.run)
    idx = run / "episodes" / "index.json"
    if not idx.is_file():
        print(f"{idx}: missing (give a benchmark run directory with --run)", file=sys.stderr)
        return 2
    from halo_jax.errors import InputError

    try:
        import jax

        from halo_jax.benchmark.presets import get_preset
        from halo_jax.rl.common import Networks, network_bank
        from halo_jax.rl.train import make_policy_train

        preset = get_preset(a.preset)
        dirs = [run / "episodes" / e["episode"] for e in json.loads(idx.read_text())["episodes"]]
        cfg, net, algo, tconfig, over = configs(a, preset)
        enc = encoder_for(a, preset)
        data = offline_data(a, preset, dirs, tconfig)
    except (InputError, ValueError) as err:  # a bad flag value: the config's own message, one line
        print(str(err).splitlines()[0], file=sys.stderr)
        return 2
    nets = Networks(net, camera=preset.encoder_camera)
    if a.input_norm is not None:
        data = dataclasses.replace(data, bank=encode_bank(dirs, enc, preset))
    data = dataclasses.replace(data, bank=np.asarray(network_bank(data.bank, net)))  # pooled once if the critics are
    train = make_policy_train(cfg, nets, data, algo)
    hp = algo.hparams()
    keys = jax.vmap(jax.random.key)(np.asarray(a.seeds))
    fn = jax.jit(jax.vmap(train, in_axes=(0, None)))
    t0 = time.perf_counter()
    compiled = fn.lower(keys, hp).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    agents, metrics = compiled(keys, hp)
    jax.block_until_ready(agents)
    t_train = time.perf_counter() - t0
    val = np.asarray(metrics["val"]["val/action_error"])[:, -1] if metrics["val"] else [None] * len(a.seeds)
    print(json.dumps({"tag": a.tag, "compile_s": round(t_compile, 1), "train_s": round(t_train, 1),
                      "val_action_error": [round(float(v), 4) for v in val]}), flush=True)
    if a.no_eval:
        per_seed, wall = [{} for _ in a.seeds], 0.0
    else:
        per_seed, wall = closed_loop(preset, nets, agents.actor, len(a.seeds), enc)
    with open(a.out, "a") as fh:
        for i, s in enumerate(a.seeds):
            rec = {"tag": a.tag, "algo": a.algo, "reward": a.reward, "seed": s, "steps": cfg.steps,
                   "batch_size": cfg.batch_size, "critic": net.critic, "hidden": list(net.hidden), **over,
                   "hold_frames": list(tconfig.hold_frames), "input_norm": a.input_norm or "imagenet", "goal_mean": tconfig.goal_distance_mean_m,
                   "train_s_all_seeds": round(t_train, 1), "compile_s": round(t_compile, 1),
                   "eval_s_all_seeds": round(wall, 1), "val_action_error": None if val[i] is None else float(val[i]),
                   "eval": per_seed[i]}
            fh.write(json.dumps(rec) + "\n")
            print(json.dumps({"tag": a.tag, "seed": s, **{k: v["success"] for k, v in per_seed[i].items()}}), flush=True)
    print(f"train {t_train:.1f} s (+ compile {t_compile:.1f} s), closed loop {wall:.1f} s, {len(a.seeds)} seeds",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
