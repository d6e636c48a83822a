"""The whole benchmark as library stages: simulated SCAND-style drives to the paper's Table 1.

    simulate   expert drives in the training-world families + danger drives cut before the
               collision, each recorded as a ROS 1 Jackal bag (`halo_jax.sim.record`)
    extract    bags -> episodes (`halo_jax.data.extract.extract_bag`, the path real SCAND bags take)
    answer     the oracle answers the five questions for every frame (`annotate_extracted`)
    privileged_features  the renderer's per-patch depth and surface class of every frame, beside
               the features (`halo_jax.sim.privileged`; the `privileged_iql` rung and GeomNet)
    encoder    with the `geomnet` encoder only: GeomNet trained to predict the privileged features
               from the frames of the training episodes (`halo_jax.nn.geomnet`), its bundle exported
    features   frozen patch features of every frame (`halo_jax.data.features.write_features`)
    reward     train the reward model (`halo_jax.reward.train.fit_reward`) and export its bundle
    reward_privileged  the same training on the privileged features (the `privileged_iql` rung)
    relabel    transitions with hindsight goals, relabelled with the HALO and the HER reward
    policy_*   IQL and TD3-BC on each reward (`halo_jax.rl.train.fit_policy`), exported as bundles
    policy_vanp  VANP pre-trained and its policy trained on the same episodes (`halo_jax.benchmark.vanp_stage`)
    evaluate   closed loop in the three unseen scenarios, driven by the Husky (headline) and by
               the training robot, the Jackal (`halo_jax.benchmark.evaluate`)
    report     table.md / table.csv, plots, heat-maps, curves, summary (`halo_jax.benchmark.report`)

Each stage writes its outputs atomically (into `<name>.partial`, then `os.replace`) and then a
marker `.stages/<stage>.json`; a rerun with the same preset and output directory skips every
stage that has its marker, so an interrupted benchmark resumes where it stopped. `manifest.json`
records the preset's whole configuration, seeds, package versions and the wall time per stage.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import atomic_write_text

__all__ = ["STAGES", "BenchmarkContext", "run_benchmark", "stage_done", "read_manifest", "preset_stages"]

STAGES = ("simulate", "extract", "answer", "privileged_features", "encoder", "features", "reward", "reward_privileged",
          "relabel", "policy_halo_iql", "policy_halo_td3bc", "policy_her_iql", "policy_her_td3bc",
          "policy_bc", "policy_oracle_iql", "policy_oracle_td3bc", "policy_privileged_iql", "policy_vanp",
          "evaluate", "report")
LADDER_STAGES = {"policy_bc": "bc", "policy_oracle_iql": "oracle_iql", "policy_oracle_td3bc": "oracle_td3bc",
                 "privileged_features": "privileged_iql", "reward_privileged": "privileged_iql",
                 "policy_privileged_iql": "privileged_iql"}
MARKER_DIR = ".stages"
MANIFEST = "manifest.json"
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "chex", "numpy", "rosbags", "opencv-python-headless",
            "matplotlib", "rich", "msgpack", "pillow")


# ----------------------------------------------------------------------------- plumbing


def _write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, default=str) + "\n", fsync=True)


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for p in PACKAGES:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = None
    try:
        out["halo-jax"] = version("halo-jax")
    except PackageNotFoundError:
        out["halo-jax"] = None
    return out


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (all threads): on a machine shared
    with other work, CPU time / cores estimates what the wall time would be on an idle one."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def enable_compilation_cache() -> str | None:
    """Use JAX's persistent compilation cache (unless one is configured already).

    The benchmark compiles the same programs again and again: the HER runs the HALO runs'
    update steps, a resumed run everything it compiled before. Cached executables are loaded
    instead of recompiled (same programs, same numbers). Location: $JAX_COMPILATION_CACHE_DIR,
    else $XDG_CACHE_HOME/halo-jax/jax (default ~/.cache/halo-jax/jax); HALO_JAX_NO_CACHE=1 turns it off (0 or empty leaves it on).
    """
    import jax

    if os.environ.get("HALO_JAX_NO_CACHE", "") not in ("", "0"):
        return None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "halo-jax", "jax")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def read_manifest(out_dir) -> dict | None:
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: unreadable ({err})") from None


def stage_done(out_dir, stage: str) -> bool:
    return (Path(out_dir) / MARKER_DIR / f"{stage}.json").exists()


@dataclasses.dataclass
class BenchmarkContext:
    """What every stage gets: the run directory, the preset, the DINOv2 weights and the UI."""

    out: Path
    preset: object
    weights: str | None = None
    progress: bool = True
    log: Callable[[str], None] = print

    def path(self, *parts) -> Path:
        return self.out.joinpath(*parts)

    @contextmanager
    def bar(self, description: str, total: int, unit: str = "items"):
        """A rich progress bar (rate and ETA) for one stage's loop; yields `advance(n=1)`."""
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                   TimeRemainingColumn)

        columns = [TextColumn(f"[bold]{description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn()]
        t0 = time.perf_counter()
        with Progress(*columns, disable=not self.progress, transient=False) as bar:
            task = bar.add_task(description, total=max(int(total), 1), rate="")
            done = [0]

            def advance(n: int = 1):
                done[0] += n
                rate = done[0] / max(time.perf_counter() - t0, 1e-9)
                bar.update(task, advance=n, rate=f"{rate:.2f} {unit}/s")

            yield advance


@dataclasses.dataclass(frozen=True)
class FeatureSource:
    """The features a reward model and the policies on its reward read, and where their files go.

    Attributes:
      features: the feature file of every episode (`<episode>/<features>.npy`, `read_features`' name).
      reward: the reward models' directory and bundle stem (`<reward>/seed<s>/`,
        `bundles/<reward>_seed<s>.msgpack`).
      relabel: the stem of each seed's relabelled transitions (`offline/<relabel>_seed<s>.npz`),
        also the `POLICY_METHODS` data-set name of the policies on them.
      privileged: the preset's `privileged_view` reads these features (encoder, reward model, trunk).
    """

    features: str
    reward: str
    relabel: str
    privileged: bool = False

    def view(self, preset):
        """The preset whose encoder, reward model and networks read these features."""
        return preset.privileged_view() if self.privileged else preset


LEARNED_SOURCE = FeatureSource(features="features", reward="reward", relabel="halo")
PRIVILEGED_SOURCE = FeatureSource(features="privileged_features", reward="reward_privileged", relabel="privileged",
                                  privileged=True)
SOURCES = {src.relabel: src for src in (LEARNED_SOURCE, PRIVILEGED_SOURCE)}


@contextmanager
def _atomic_dir(final: Path):
    """Yield a fresh `<final>.partial` directory; on success it replaces `final`."""
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    yield partial
    if final.exists():
        shutil.rmtree(final)
    os.replace(partial, final)


def _episode_dirs(ctx: BenchmarkContext) -> list[Path]:
    info = json.loads(ctx.path("episodes", "index.json").read_text())
    return [ctx.path("episodes", e["episode"]) for e in info["episodes"]]


def _key(seed: int, *fold: int):
    import jax

    k = jax.random.key(int(seed))
    for f in fold:
        k = jax.random.fold_in(k, int(f))
    return k


def evaluation_key(eval_config):
    """The closed loops' key (`jax.random.split(key, N)[i]` is trial i's): every method, and any
    script that drives the benchmark's trials again, draws the same noise from it."""
    return _key(eval_config.seed, 20)


# ----------------------------------------------------------------------------- stages


def _drive_world(d, robot, world, seed: int):
    """The world of one training drive: its start pose jittered as `DriveConfig` says (drawn from
    the drive's world seed), unchanged without a jitter."""
    if not (d.start_jitter_m or d.start_jitter_rad):
        return world
    import jax.numpy as jnp

    from halo_jax.benchmark.evaluate import jittered_start

    rng = np.random.default_rng([int(seed), 1])
    start = jittered_start(world, rng, d.start_jitter_m, d.start_jitter_rad, robot)
    return world.replace(start=jnp.asarray(start, jnp.float32))


def _with_oncoming_walkers(d, worlds, trace, seeds):
    """The stacked expert worlds with `d.oncoming_walkers` walkers added to each, towards the robot
    along the path its expert drove there (`trace`: the first drives), drawn from the world seed."""
    from halo_jax.sim.families import add_oncoming_walkers
    from halo_jax.sim.world import stack_worlds, unstack_world

    pose, active = np.asarray(trace.pose), np.asarray(trace.active)
    return stack_worlds([add_oncoming_walkers(unstack_world(worlds, r), pose[r, active[r], :2], d.oncoming_walkers,
                                              np.random.default_rng([int(seed), 2]), d.dt)
                         for r, seed in enumerate(seeds)])


def stage_simulate(ctx: BenchmarkContext) -> dict:
    """Expert and danger drives in the training families, each recorded as a ROS 1 Jackal bag."""
    import jax

    from halo_jax.sim.expert import ExpertConfig, run_danger, run_expert
    from halo_jax.sim.loop import SimConfig
    from halo_jax.sim.record import record_drive
    from halo_jax.sim.families import relight, time_of_day, training_worlds
    from halo_jax.sim.world import TRAIN_FAMILIES, stack_worlds, unstack_world

    p = ctx.preset
    d = p.drives
    robot = p.robot_config
    for fam in d.families:
        if fam not in TRAIN_FAMILIES:
            raise InputError(f"drives.families: {fam!r} is not a training family ({', '.join(TRAIN_FAMILIES)})")
    cfg = SimConfig(robot=robot, camera=None, dt=d.dt, max_steps=d.max_steps)
    plan = [("expert", d.families[i % len(d.families)], d.seed + i) for i in range(d.expert_drives)]
    plan += [("danger", d.families[j % len(d.families)], d.seed + 10_000 + j) for j in range(d.danger_drives)]
    hour = time_of_day if d.lighting == "varied" else (lambda seed: 0.0)
    expert = ExpertConfig(steer_noise=float(d.steer_noise))
    drives = []
    with ctx.bar("simulate: drive", 2, "runs") as advance:
        for kind in ("expert", "danger"):
            rows = [(i, fam, seed) for i, (k, fam, seed) in enumerate(plan) if k == kind]
            if not rows:
                advance()
                continue
            # Every second bent sidewalk and corridor of the kind mirrored: bends both ways.
            layouts = training_worlds([(fam, seed) for _, fam, seed in rows])
            worlds = stack_worlds([_drive_world(d, robot, relight(w, hour(seed)), seed)
                                   for w, (_, _, seed) in zip(layouts, rows)])
            if kind == "expert":
                final, trace = run_expert(worlds, _key(p.seed, 2), robot, cfg, expert)
                if d.oncoming_walkers:
                    worlds = _with_oncoming_walkers(d, worlds, trace, [seed for _, _, seed in rows])
                    final, trace = run_expert(worlds, _key(p.seed, 2), robot, cfg, expert)
                n_keep = np.asarray(trace.active).sum(-1)
                reached, collided = np.asarray(final.reached), np.asarray(final.collided)
            else:
                trace, n_keep = run_danger(worlds, _key(p.seed, 3), robot, cfg, keep_s=d.danger_keep_s)
                reached = collided = np.zeros(len(rows), bool)  # cut before the collision
            for r, (i, fam, seed) in enumerate(rows):
                drives.append({"index": i, "kind": kind, "family": fam, "seed": seed, "time_of_day": hour(seed),
                               "steps": int(n_keep[r]),
                               "world": unstack_world(worlds, r), "trace": jax.tree.map(lambda x: x[r], trace),
                               "reached": bool(reached[r]), "collided": bool(collided[r])})
            advance()
    drives.sort(key=lambda x: x["index"])
    kept = [dr for dr in drives if dr["steps"] >= 2]
    with _atomic_dir(ctx.path("bags")) as tmp:
        with ctx.bar("simulate: record bags", len(kept), "bags") as advance:
            for dr in kept:
                name = f"drive{dr['index']:03d}_{dr['kind']}_{dr['family']}_Jackal.bag"
                key = _key(p.seed, 4, dr["index"]) if d.frame_noise else None
                record_drive(tmp / name, dr["world"], dr["trace"], dr["steps"], p.record_camera, robot, dt=d.dt, key=key)
                dr["bag"] = name
                advance()
        index = [{k: v for k, v in dr.items() if k not in ("world", "trace")} for dr in kept]
        _write_json(tmp / "index.json", {"drives": index})
    n_exp = sum(1 for x in index if x["kind"] == "expert")
    return {"bags": len(index), "expert_drives": n_exp, "danger_drives": len(index) - n_exp,
            "expert_reached": sum(1 for x in index if x["kind"] == "expert" and x["reached"]),
            "frames": int(sum(x["steps"] for x in index))}


def stage_extract(ctx: BenchmarkContext) -> dict:
    """Every recorded bag -> episodes, exactly as a user's SCAND bags."""
    from halo_jax.data.extract import extract_bag

    drives = json.loads(ctx.path("bags", "index.json").read_text())["drives"]
    episodes = []
    frames = 0
    with _atomic_dir(ctx.path("episodes")) as tmp:
        with ctx.bar("extract: bags", len(drives), "bags") as advance:
            for dr in drives:
                res = extract_bag(ctx.path("bags", dr["bag"]), tmp, ctx.preset.extract, robot="jackal", force=True)
                if res.status != "done":
                    raise InputError(f"{dr['bag']}: extraction failed ({res.error})")
                for e in res.episodes:
                    episodes.append({"episode": e, "bag": dr["bag"], "kind": dr["kind"], "family": dr["family"]})
                frames += res.kept
                advance()
        _write_json(tmp / "index.json", {"episodes": episodes})
    return {"episodes": len(episodes), "frames": frames}


def stage_answer(ctx: BenchmarkContext) -> dict:
    """The oracle answers every frame of every episode (answers.json, atomic per episode)."""
    from halo_jax.sim.record import annotate_extracted

    info = json.loads(ctx.path("episodes", "index.json").read_text())["episodes"]
    counts = np.zeros(5, np.int64)
    frames = corrective = 0
    with ctx.bar("answer: episodes (oracle)", len(info), "episodes") as advance:
        for e in info:
            ans = annotate_extracted(ctx.path("episodes", e["episode"]), ctx.path("bags", e["bag"]),
                                     ctx.preset.robot_config)
            counts += np.asarray(ans.answers, bool).sum(0)
            frames += len(ans.answers)
            corrective += int(np.all(np.isfinite(ans.corrective), -1).sum())
            advance()
    names = ("left", "right", "decelerate", "accelerate", "danger")
    return {"frames": frames, "yes_counts": {n: int(c) for n, c in zip(names, counts)},
            "corrective_actions": corrective}


GEOMNET_BUNDLE = ("bundles", "geomnet.msgpack")


def _reads_geomnet(preset) -> bool:
    """Whether the preset's encoder is a GeomNet the run trains (imported here: the module pulls in flax)."""
    from halo_jax.nn.geomnet import GEOMNET_ENCODER

    return preset.encoder == GEOMNET_ENCODER


def encoder_weights(ctx: BenchmarkContext) -> str | None:
    """The weights the preset's encoder reads: the run's own GeomNet bundle, else `--weights`."""
    return str(ctx.path(*GEOMNET_BUNDLE)) if _reads_geomnet(ctx.preset) else ctx.weights


def make_encoder(preset, weights: str | None = None):
    """The preset's frozen encoder: `patchproj` at `image_px`, DINOv2 from `weights`, a trained
    GeomNet from its bundle (`weights`), or the `privileged` one (`BenchmarkPreset.privileged_view`:
    the renderer's geometry pooled per patch)."""
    from halo_jax.benchmark.presets import PRIVILEGED_ENCODER
    from halo_jax.nn.encoders import DINOV2_ENCODERS, PATCHPROJ_ENCODERS, PatchProjEncoder, patchproj_config

    if _reads_geomnet(preset):
        from halo_jax.export import load_encoder_bundle

        enc = load_encoder_bundle(weights)
        if enc.config != preset.geomnet_config:
            raise InputError(f"{weights}: GeomNet config differs from the preset's")
        return enc
    if preset.encoder == PRIVILEGED_ENCODER:
        from halo_jax.sim.privileged import PrivilegedConfig, PrivilegedEncoder

        return PrivilegedEncoder(PrivilegedConfig(image_size=preset.image_px))
    if preset.encoder in PATCHPROJ_ENCODERS:
        return PatchProjEncoder(patchproj_config(preset.encoder, preset.image_px))
    if preset.encoder in DINOV2_ENCODERS:
        if weights is None:
            raise InputError(f"--weights: the {preset.name} preset encodes frames with {preset.encoder}, which needs "
                             f"its weights file (the official dinov2_vits14_pretrain.pth or a Hugging Face "
                             f"model.safetensors); none can be downloaded here, so pass --weights PATH")
        if not Path(weights).exists():
            raise InputError(f"--weights: {weights}: no such file (the {preset.encoder} weights: "
                             f"dinov2_vits14_pretrain.pth or model.safetensors)")
        from halo_jax.nn.encoders import load

        enc = load(preset.encoder, weights)
        if enc.image_size != preset.image_px:
            raise InputError(f"--weights: encoder input {enc.image_size} px differs from the preset's {preset.image_px}")
        return enc
    raise InputError(f"encoder: unknown encoder {preset.encoder!r}")


def stage_features(ctx: BenchmarkContext) -> dict:
    """Frozen patch features of every frame on the encoder's view (resumable per episode)."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, write_features

    p = ctx.preset
    enc = make_encoder(p, encoder_weights(ctx))
    transform = EvalTransform(resize_short=p.resize_px, crop=p.image_px)
    dirs = _episode_dirs(ctx)
    total = sum(len(read_episode(d)) for d in dirs)
    with ctx.bar(f"features: frames ({enc.name})", total, "frames") as advance:
        for d in dirs:
            write_features(d, enc, batch=p.feature_batch, transform=transform, force=True, on_frames=advance)
    return {"encoder": enc.name, "frames": total, "shape": list(enc.out_shape)}


def stage_privileged_features(ctx: BenchmarkContext) -> dict:
    """Privileged features of every frame: the renderer's per-patch depth and surface class, beside the features."""
    from halo_jax.data.features import write_feature_array
    from halo_jax.sim.privileged import episode_privileged_features

    p = ctx.preset
    enc = make_encoder(PRIVILEGED_SOURCE.view(p))
    camera = p.encoder_camera
    transform = {"name": "render_geometry", "camera": dataclasses.asdict(camera),
                 "config": dataclasses.asdict(enc.config)}
    info = json.loads(ctx.path("episodes", "index.json").read_text())["episodes"]
    frames = 0
    with ctx.bar("privileged features: episodes (renderer geometry)", len(info), "episodes") as advance:
        for e in info:
            d = ctx.path("episodes", e["episode"])
            f = episode_privileged_features(d, ctx.path("bags", e["bag"]), camera, enc.config)
            write_feature_array(d, f, enc, name=PRIVILEGED_SOURCE.features, transform=transform)
            frames += len(f)
            advance()
    return {"encoder": enc.name, "file": f"{PRIVILEGED_SOURCE.features}.npy", "frames": frames,
            "shape": list(enc.out_shape)}


def stage_encoder(ctx: BenchmarkContext) -> dict:
    """Train GeomNet on the training episodes' frames and privileged features; export its bundle."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, eval_transform, read_features
    from halo_jax.data.split import validation_mask
    from halo_jax.export import export_encoder
    from halo_jax.io import write_jsonl
    from halo_jax.nn.geomnet import GeomNetEncoder, fit_geomnet, geomnet_metrics
    from halo_jax.sim.privileged import PrivilegedConfig
    from halo_jax.viz.curves import plot_geomnet_curves

    p = ctx.preset
    cfg = p.geomnet_config
    transform = EvalTransform(resize_short=p.resize_px, crop=p.image_px)
    dirs = _episode_dirs(ctx)
    # The reward model's split: GeomNet never trains on the episodes the reward model and the
    # policies are validated on, and is scored on them.
    held_out = validation_mask(len(dirs), p.reward.data.val_fraction, p.reward.data.seed)
    images, targets, val = [], [], []
    episodes = [read_episode(d) for d in dirs]
    with ctx.bar("encoder: frames (crops and privileged features)", sum(map(len, episodes)), "frames") as advance:
        for d, ep, out in zip(dirs, episodes, held_out):
            images += [eval_transform(ep.image(i), transform) for i in range(len(ep))]
            targets.append(np.asarray(read_features(d, name=PRIVILEGED_SOURCE.features)[0], np.float32))
            val += [bool(out)] * len(ep)
            advance(len(ep))
    images, targets, val = np.stack(images), np.concatenate(targets), np.asarray(val)
    with ctx.bar(f"encoder: GeomNet updates ({int((~val).sum())} training frames)", cfg.steps, "updates") as advance:
        params, hist = fit_geomnet(images[~val], targets[~val], cfg, key=_key(p.seed, 30),
                                   on_chunk=lambda n, row: advance(n))
    metrics = None  # a preset that holds no episode out has nothing to score GeomNet on
    if val.any():
        enc, held = GeomNetEncoder(params, cfg), images[val]
        pred = np.concatenate([np.asarray(enc(held[i:i + 256])) for i in range(0, len(held), 256)])
        metrics = geomnet_metrics(pred, targets[val], PrivilegedConfig().max_depth_m)
    meta = {"source": "halo-jax benchmark", "preset": p.name, "training_frames": int((~val).sum()),
            "validation_frames": int(val.sum()), "validation": metrics}
    with _atomic_dir(ctx.path("encoder")) as tmp:
        write_jsonl(tmp / "history.jsonl", hist)
        plot_geomnet_curves(hist, tmp / "curves.png", metrics)
    export_encoder(ctx.path(*GEOMNET_BUNDLE), params, cfg, meta=meta)
    return {**meta, "final": hist[-1], "bundle": "/".join(GEOMNET_BUNDLE),
            "curves": "encoder/curves.png", "history": "encoder/history.jsonl"}


def _reward_metrics(hist: list[dict]) -> dict:
    """Train and validation top-1 / Kendall tau of the best (lowest validation loss) epoch."""
    best = min((h for h in hist if "val/loss/total" in h), key=lambda h: h["val/loss/total"], default=None)
    if best is None and hist:
        best = hist[-1]
    pick = (lambda k: None if best is None or best.get(k) is None else float(best[k]))  # noqa: E731
    return {"train_top1": pick("train/rank/top1"), "train_kendall_tau": pick("train/rank/kendall_tau"),
            "val_top1": pick("val/rank/top1"), "val_kendall_tau": pick("val/rank/kendall_tau")}


def stage_reward(ctx: BenchmarkContext, source: FeatureSource = LEARNED_SOURCE) -> dict:
    """Train the reward model once per seed on the oracle's answers and export each bundle."""
    from halo_jax.export import export_reward
    from halo_jax.reward.dataset import load_preference_dataset
    from halo_jax.reward.train import fit_reward, fit_reward_two_stage, restart_config

    p = source.view(ctx.preset)
    cfg = p.reward
    ds = load_preference_dataset(_episode_dirs(ctx), cfg.model, cfg.data, features=source.features)
    per_seed = []
    restart = p.reward_restart
    # One model per seed: its own initialisation and batch order (the key), the same split.
    # Sequential, not vmapped: `fit_reward` is a host loop with early stopping per run.
    with _atomic_dir(ctx.path(source.reward)) as tmp:
        for i, seed in enumerate(p.seed_list):
            sub = tmp / f"seed{seed}"
            if restart is None:
                out = fit_reward(cfg, ds, sub, key=_key(seed, 10), progress=ctx.progress)
                stages = {}
            else:
                # The appendix's two stages: sub/stage1, then the restart from its best
                # parameters in sub/stage2; sub/curves.png draws both.
                cfg2 = restart_config(cfg, sub / "stage1", lr_scale=restart.lr_scale, epochs=restart.epochs,
                                      patience_epochs=restart.patience_epochs)
                out = fit_reward_two_stage(cfg, cfg2, ds, sub, key=_key(seed, 10), progress=ctx.progress)
                s1 = out["stage1"]["state"]
                stages = {"stages": 2, "stage1_epochs": len(out["stage1"]["history"]),
                          "stage1_best_val_loss": float(s1.best_val),
                          "stage2_epochs": len(out["stage2"]["history"])}
            state, hist = out["state"], out["history"]
            meta = {"source": "halo-jax benchmark", "preset": p.name, "seed": seed, "epochs_run": len(hist),
                    "best_epoch": int(state.best_epoch), "best_val_loss": float(state.best_val), **stages,
                    **_reward_metrics(hist)}
            export_reward(sub / "reward.msgpack", state.best_params, cfg.model, camera=p.encoder_camera,
                          grid=cfg.data.grid, meta=meta)
            _write_json(sub / "summary.json", {"dataset": ds.summary(), **meta, "last": hist[-1] if hist else None})
            per_seed.append(meta)
    bundles = ctx.path("bundles")
    bundles.mkdir(exist_ok=True)
    for i, seed in enumerate(p.seed_list):
        r = source.reward  # <r>.msgpack: seed 0's
        names = [f"{r}_seed{seed}.msgpack"] + ([f"{r}.msgpack"] if i == 0 else [])
        for name in names:
            tmpb = bundles / f".{name}.tmp"
            shutil.copyfile(ctx.path(r, f"seed{seed}", "reward.msgpack"), tmpb)
            os.replace(tmpb, bundles / name)
    mean = {k: _mean_or_none([m[k] for m in per_seed]) for k in _reward_metrics([])}
    return {"frames": len(ds), "train_frames": int((~ds.is_val).sum()), "seeds": per_seed, "mean": mean}


def stage_reward_privileged(ctx: BenchmarkContext) -> dict:
    """Train the reward model once per seed on the privileged features (same split, answers, epochs), export."""
    return stage_reward(ctx, PRIVILEGED_SOURCE)


def _mean_or_none(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _bank(ctx: BenchmarkContext, features: str = "features"):
    from halo_jax.data.features import read_features

    return np.concatenate([np.asarray(read_features(d, name=features)[0]) for d in _episode_dirs(ctx)], 0)


def _load_offline(ctx: BenchmarkContext, name: str, bank=None):
    """The relabelled transitions `offline/<name>.npz` over the feature bank of all episodes."""
    from halo_jax.rl.transitions import OfflineData

    bank = _bank(ctx) if bank is None else bank
    return OfflineData.load(ctx.path("offline", f"{name}.npz"), bank, ctx.preset.transitions.action_scale)


def _with_oracle_reward(data, frame_actions, frame_targets, weight: float, grid):
    """`data` (relabelled with the goal terms only) plus weight x the oracle's score of each action."""
    from halo_jax.benchmark.oracle import oracle_scores

    parts = {}
    for part in ("train", "val"):
        t = getattr(data, part)
        if len(t) == 0:
            parts[part] = t
            continue
        r = t.reward + weight * oracle_scores(frame_actions, frame_targets, t.frame, t.action[:, None], grid)[:, 0]
        g = None
        if t.grid_actions is not None:
            g = t.grid_rewards + weight * oracle_scores(frame_actions, frame_targets, t.frame, t.grid_actions, grid)
        parts[part] = dataclasses.replace(t, reward=r.astype(np.float32), grid_rewards=g)
    return dataclasses.replace(data, train=parts["train"], val=parts["val"], meta={**data.meta, "reward": "oracle"})


def stage_relabel(ctx: BenchmarkContext) -> dict:
    """Hindsight-goal transitions relabelled with each seed's HALO reward, with HER and the oracle.

    The ladder's `privileged_iql` adds each seed's HALO relabelling by the reward model on the
    privileged features (`offline/privileged_seed<s>.npz`): the same transitions, another reward."""
    import jax.numpy as jnp

    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features
    from halo_jax.export import load_reward
    from halo_jax.rl.transitions import build_offline_data

    p = ctx.preset
    dirs = _episode_dirs(ctx)
    episodes = [read_episode(d) for d in dirs]
    oracle = any(r.startswith("oracle_") and r != "oracle_dwa" for r in p.ladder)
    sources = [LEARNED_SOURCE] + ([PRIVILEGED_SOURCE] if "privileged_iql" in p.ladder else [])
    feats = {src.features: [read_features(d, name=src.features)[0] for d in dirs] for src in sources}
    jobs = [("her", "her", None)] + [(f"{src.relabel}_seed{s}", src.relabel, s) for src in sources
                                     for s in p.seed_list]
    if oracle:
        jobs.append(("oracle", "oracle", None))
    info = {}
    with _atomic_dir(ctx.path("offline")) as tmp:
        with ctx.bar("relabel: rewards", len(jobs), "rewards") as advance:
            for name, kind, seed in jobs:
                source = SOURCES.get(kind, LEARNED_SOURCE)
                if kind in SOURCES:
                    bundle = f"bundles/{source.reward}_seed{seed}.msgpack"
                    score, meta = load_reward(ctx.path(bundle)).score, {"reward_bundle": bundle, "seed": seed}
                elif kind == "oracle":
                    # The goal terms of the HALO reward, then lambda_halo x the oracle's targets
                    # in place of the learned model's output.
                    score, meta = (lambda f, a: jnp.zeros(a.shape[:2], jnp.float32)), {"reward_bundle": None}
                else:
                    score, meta = None, {"reward_bundle": None}
                rcfg = p.reward_config("her" if kind == "her" else "halo")
                data = build_offline_data(episodes, feats[source.features], p.transitions, rcfg, score=score,
                                          meta=meta)
                if kind == "oracle":
                    from halo_jax.benchmark.oracle import oracle_frame_targets

                    fa, ft = oracle_frame_targets(dirs, p.transitions.grid)
                    data = _with_oracle_reward(data, fa, ft, rcfg.halo_weight, p.transitions.grid)
                data.save(tmp / f"{name}.npz")
                r = np.asarray(data.train.reward)
                info[name] = {"train": len(data.train), "val": len(data.val), "reward_mean": float(r.mean()),
                              "reward_std": float(r.std())}
                advance()
    return info


# method -> (offline data set, algorithm); 'halo' and 'privileged' (`SOURCES`) are one data set
# per seed, over their source's feature bank. BC reads no reward: it learns from the HER file's
# transitions (the same transitions as every other file).
POLICY_METHODS = {"halo_iql": ("halo", "iql"), "halo_td3bc": ("halo", "td3bc"), "her_iql": ("her", "iql"),
                  "her_td3bc": ("her", "td3bc"), "bc": ("her", "bc"), "oracle_iql": ("oracle", "iql"),
                  "oracle_td3bc": ("oracle", "td3bc"), "privileged_iql": ("privileged", "iql")}


def _policy_stage(name: str):
    method = name[len("policy_"):]
    kind, algo = POLICY_METHODS[method]

    def stage(ctx: BenchmarkContext) -> dict:
        from halo_jax.rl.common import Networks
        from halo_jax.rl.train import fit_policy

        source = SOURCES.get(kind, LEARNED_SOURCE)
        p = source.view(ctx.preset)
        seeds = p.seed_list
        bank = _bank(ctx, source.features)
        if kind in SOURCES:  # seed s learns from reward model s's relabelling of the same transitions
            sets = [_load_offline(ctx, f"{kind}_seed{s}", bank) for s in seeds]
        else:
            sets = [_load_offline(ctx, kind, bank)] * len(seeds)
        data = sets[0]
        rewards = np.stack([d.train.reward for d in sets])
        grid_rewards = None if data.train.grid_rewards is None else np.stack([d.train.grid_rewards for d in sets])
        cfg = p.policy_config(algo)
        nets = Networks(p.networks, camera=p.encoder_camera)
        with _atomic_dir(ctx.path("policies", method)) as tmp:
            # Every run passes per-seed rewards (HER's repeated), so all runs of one algorithm
            # share one compiled update.
            out = fit_policy(data, tmp, cfg, nets, transition_meta={"reward": kind, "preset": p.name},
                             progress=ctx.progress, rewards=rewards, grid_rewards=grid_rewards)
            hist = out["history"]
            if len(out.get("bundles", ())) != len(seeds):
                raise InputError(f"policies/{method}: training stopped before its last update; no bundle")
        bundles = ctx.path("bundles")
        bundles.mkdir(exist_ok=True)
        for i, s in enumerate(seeds):
            names = [f"{method}_seed{s}.msgpack"] + ([f"{method}.msgpack"] if i == 0 else [])
            for nm in names:
                tmpb = bundles / f".{nm}.tmp"
                shutil.copyfile(ctx.path("policies", method, f"policy_seed{s}.msgpack"), tmpb)
                os.replace(tmpb, bundles / nm)
        keep = ("critic/loss", "actor/loss", "value/loss", "val/action_error", "val/frechet")
        last = {s: {k: h.get(k) for k in keep if k in h} for s in seeds
                for h in [([r for r in hist if r["seed"] == s] or [{}])[-1]]}
        return {"steps": int(out["step"]), "seeds": list(seeds), "last": {str(s): v for s, v in last.items()}}

    stage.__name__ = f"stage_{name}"
    stage.__doc__ = f"Train {algo.upper()} on the {kind.upper()} reward for every seed (one vmap), export the bundles."
    if algo == "bc":
        stage.__doc__ = "Behaviour cloning of the recorded actions for every seed (one vmap), export the bundles."
    return stage


LEARNED = ("her_td3bc", "her_iql", "halo_td3bc", "halo_iql", "bc", "oracle_iql", "oracle_td3bc", "privileged_iql")


def _stacked_params(paths, read):
    import jax

    trees = [read(p)["params"] for p in paths]
    return jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *trees)


def _evaluate_on(ctx: BenchmarkContext, robot_name: str, worlds, encoder, key, methods, seeds) -> dict:
    """Every method (and the expert) driven by `robot_name` in `worlds`: {method: [record per seed]}.

    The bundles are the training robot's; on another robot the closed loop renders that robot's
    camera in the bundles' encoder view and HALO + DWA draws its masks on that rendering camera
    (`evaluate.robot_cameras`); DWA, the expert and the simulator use that robot's limits and
    footprint. The `privileged_iql` rung's closed loop renders the geometry (depth, surface class:
    `SimConfig.image_mode` "geometry") in place of the image and its policy encodes it with the
    privileged encoder."""
    from halo_jax.benchmark import evaluate as E
    from halo_jax.export import read_policy_bundle, read_reward_bundle
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.expert import run_expert

    p = ctx.preset
    ev = p.eval
    robot = RobotConfig.preset(robot_name)
    n = int(worlds.start.shape[0])
    rb = read_reward_bundle(ctx.path("bundles", "reward.msgpack"))
    render_cam, mask_cam = E.robot_cameras(robot, rb["camera"], resize_short=rb["model"].resize_short)
    runs = {}
    cam_cfg = E.sim_config(ev, robot, render_cam)
    lidar_cfg = E.sim_config(ev, robot, None)
    # One factory for every learned policy (same network): one compiled loop serves them all.
    learned = E.learned_policy_factory(p.networks, encoder)
    halo_dwa = E.halo_dwa_factory(rb["model"], mask_cam, robot=robot, dwa_config=p.dwa, encoder=encoder)
    with ctx.bar(f"evaluate on {robot_name}: methods ({n} trials x {len(seeds)} seeds each)", len(methods),
                 "methods") as advance:
        for m in methods:
            t0 = time.perf_counter()
            if m == "expert":
                runs[m] = [E.trial_record(*run_expert(worlds, key, robot, lidar_cfg), lidar_cfg)]
            elif m == "dwa":
                pol, _ = E.make_policy(m, robot=robot, dwa_config=p.dwa, dt=ev.dt)
                runs[m] = [E.run_method(pol, worlds, np.zeros((n,), np.float32), key, lidar_cfg)]
            elif m == "oracle_dwa":  # the oracle is deterministic: one "seed"
                pol = E.oracle_dwa_policy(robot=robot, dwa_config=p.dwa, grid=p.reward.data.grid, dt=ev.dt)
                runs[m] = [E.run_method(pol, worlds, E.oracle_dwa_carries(worlds, robot), key, lidar_cfg)]
            elif m == "halo_dwa":
                params = _stacked_params([ctx.path("bundles", f"reward_seed{s}.msgpack") for s in seeds],
                                         read_reward_bundle)
                runs[m] = E.seed_records(*E.run_seeds(halo_dwa, params, worlds, key, cam_cfg), cam_cfg)
            elif m == "vanp":  # its own network and an image-history carry: its own program
                from halo_jax.benchmark.vanp_stage import vanp_records

                runs[m] = vanp_records(ctx, worlds, key, cam_cfg, seeds)
            elif m in LEARNED:
                factory, cfg = learned, cam_cfg
                if SOURCES.get(POLICY_METHODS[m][0]) is PRIVILEGED_SOURCE:
                    view = PRIVILEGED_SOURCE.view(p)
                    factory = E.learned_policy_factory(view.networks, make_encoder(view))
                    cfg = dataclasses.replace(cam_cfg, image_mode="geometry")
                params = _stacked_params([ctx.path("bundles", f"{m}_seed{s}.msgpack") for s in seeds],
                                         read_policy_bundle)
                runs[m] = E.seed_records(*E.run_seeds(factory, params, worlds, key, cfg), cfg)
            else:
                raise InputError(f"eval.methods: unknown method {m!r}")
            wall = time.perf_counter() - t0
            for r in runs[m]:
                r["wall_s"] = wall
            advance()
    return {"runs": runs, "render_camera": dataclasses.asdict(render_cam), "mask_camera": dataclasses.asdict(mask_cam),
            "robot": dataclasses.asdict(robot)}


def stage_evaluate(ctx: BenchmarkContext) -> dict:
    """Closed loop: every method, seed and the expert in the same trials, on every evaluation robot.

    The same randomised trials of every scenario for every robot; the headline robot's first."""
    from halo_jax.benchmark import evaluate as E
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.world import save_world

    p = ctx.preset
    ev = p.eval
    robots = tuple(ev.robots)
    # One set of trial worlds for every robot: a start jitter is kept only if it is free for all.
    worlds = E.evaluation_worlds(ev, tuple(RobotConfig.preset(r) for r in robots))
    n = int(worlds.start.shape[0])
    encoder = make_encoder(p, encoder_weights(ctx))
    methods = ("expert",) + tuple(ev.methods) + tuple(p.ladder)
    seeds = p.seed_list
    key = evaluation_key(ev)
    # The headline robot drives every seed; the others the first `other_robot_seeds` (all: None).
    n_other = len(seeds) if ev.other_robot_seeds is None else min(ev.other_robot_seeds, len(seeds))
    robot_seeds = {r: seeds if i == 0 else seeds[:n_other] for i, r in enumerate(robots)}
    per_robot = {r: _evaluate_on(ctx, r, worlds, encoder, key, methods, robot_seeds[r]) for r in robots}
    tables, metrics_by, cont_wall = {}, {}, {}
    for r in robots:
        runs = per_robot[r]["runs"]
        ref = runs["expert"][0]
        t0 = time.perf_counter()
        ref_simple = E.simplified_paths(ref["path"], ev.frechet_tol_m)  # the reference, simplified once
        metrics = {}
        for m in methods:
            per = [E.trial_metrics(x, ref, frechet_tol=ev.frechet_tol_m, expert_simple=ref_simple) for x in runs[m]]
            metrics[m] = {k: np.stack([x[k] for x in per]) for k in per[0]}  # (seeds, trials)
        cont_wall[r] = time.perf_counter() - t0
        metrics_by[r] = metrics
        tables[r] = E.EvalResult(scenarios=tuple(ev.scenarios), trials=ev.trials, metrics=metrics).table()
    head = robots[0]

    def expert_pct(r):
        su = metrics_by[r]["expert"]["success"][0]
        return [float(100 * np.mean(su[i * ev.trials:(i + 1) * ev.trials])) for i in range(len(ev.scenarios))]

    def cells(table):
        return {s: {m: dataclasses.asdict(c) for m, c in cs.items()} for s, cs in table.items()}

    with _atomic_dir(ctx.path("eval")) as tmp:
        save_world(tmp / "worlds.npz", worlds)
        for r in robots:
            arrays = {}
            for m in methods:
                for k in ("path", "reached", "collided", "steps", "hit"):
                    arrays[f"{m}/{k}"] = np.stack([x[k] for x in per_robot[r]["runs"][m]])  # (seeds, trials, ...)
                for k, v in metrics_by[r][m].items():
                    arrays[f"{m}/metric/{k}"] = v
            # trials.npz: the headline robot's; trials_<robot>.npz: every other robot's.
            with open(tmp / ("trials.npz" if r == head else f"trials_{r}.npz"), "wb") as fh:
                np.savez(fh, **arrays)
        _write_json(tmp / "results.json", {
            "scenarios": list(ev.scenarios), "trials": ev.trials, "methods": list(methods),
            "paper_methods": list(ev.methods), "ladder": list(p.ladder), "seeds": list(seeds),
            "robots": list(robots), "robot_seeds": {r: list(v) for r, v in robot_seeds.items()},
            "train_robot": p.robot, "table": cells(tables[head]),
            "tables": {r: cells(tables[r]) for r in robots},
            "frechet_tol_m": ev.frechet_tol_m,
            "frechet_cont_max_err_m": {r: float(max(np.max(metrics_by[r][m]["frechet_cont_err"]) for m in methods))
                                       for r in robots},
            "cameras": {r: {k: per_robot[r][k] for k in ("render_camera", "mask_camera")} for r in robots},
            "expert_success_pct": expert_pct(head),
            "expert_success_pct_by_robot": {r: expert_pct(r) for r in robots},
            "wall_s": {m: per_robot[head]["runs"][m][0]["wall_s"] for m in methods},
            "wall_s_by_robot": {r: {m: per_robot[r]["runs"][m][0]["wall_s"] for m in methods} for r in robots},
            "frechet_cont_wall_s": cont_wall,
            # How the trials end (% of each cell's trials, every seed pooled; `evaluate.OUTCOMES`).
            "outcomes": {r: {m: E.outcome_shares(per_robot[r]["runs"][m], ev.scenarios, ev.trials) for m in methods}
                         for r in robots}})
    return {"trials": n, "seeds": list(seeds), "methods": list(methods), "robots": list(robots),
            "wall_s": {r: {m: round(per_robot[r]["runs"][m][0]["wall_s"], 2) for m in methods} for r in robots},
            "frechet_cont_wall_s": {r: round(v, 2) for r, v in cont_wall.items()}}


def _vanp_stage(ctx: BenchmarkContext) -> dict:
    """Pre-train VANP and train its policy for every seed on the same episodes, export the bundles."""
    from halo_jax.benchmark.vanp_stage import stage_policy_vanp

    return stage_policy_vanp(ctx)


def stage_report(ctx: BenchmarkContext) -> dict:
    """Table 1 beside the paper's, trajectory plots, reward heat-maps, curves and the summary."""
    from halo_jax.benchmark.report import write_report

    return write_report(ctx)


STAGE_FUNCTIONS: dict[str, Callable[[BenchmarkContext], dict]] = {
    "simulate": stage_simulate, "extract": stage_extract, "answer": stage_answer, "features": stage_features,
    "privileged_features": stage_privileged_features, "encoder": stage_encoder, "reward": stage_reward,
    "reward_privileged": stage_reward_privileged, "relabel": stage_relabel,
    **{name: _policy_stage(name) for name in STAGES if name in ("policy_" + m for m in POLICY_METHODS)},
    "policy_vanp": _vanp_stage,
    "evaluate": stage_evaluate, "report": stage_report,
}


# ----------------------------------------------------------------------------- driver


def preset_stages(preset) -> tuple[str, ...]:
    """The stages a preset runs: every stage but the ladder's policy runs it does not list (and
    VANP's when its evaluation does not run it, and the `encoder` stage but with GeomNet, whose
    training reads the privileged features)."""
    geomnet = _reads_geomnet(preset)
    return tuple(s for s in STAGES if (s not in LADDER_STAGES or LADDER_STAGES[s] in preset.ladder
                                       or (s == "privileged_features" and geomnet))
                 and (s != "policy_vanp" or "vanp" in preset.eval.methods) and (s != "encoder" or geomnet))


def run_benchmark(preset, out_dir, *, weights: str | None = None, progress: bool = True,
                  stop_after: str | None = None, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) the whole benchmark for `preset` into `out_dir`; returns the manifest.

    Args:
      preset: a `BenchmarkPreset` (`halo_jax.benchmark.presets.get_preset`).
      out_dir: run directory (created); a directory holding another preset's run is refused.
      weights: DINOv2 weights file (presets with a DINOv2 encoder).
      stop_after: stop after this stage (simulates an interruption; tests use it).
    """
    out = Path(out_dir)
    stages = preset_stages(preset)
    if stop_after is not None and stop_after not in stages:
        raise InputError(f"stop_after: unknown stage {stop_after!r}")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    config = json.loads(json.dumps(preset.to_dict(), default=str))
    manifest = read_manifest(out)
    if manifest is not None and manifest.get("config") != config:
        raise InputError(f"--out: {out} holds a run of another configuration (preset "
                         f"{manifest.get('preset')!r}); use a new --out")
    if manifest is None and out.exists() and any(out.iterdir()):
        raise InputError(f"--out: {out} is not empty and holds no benchmark manifest; use a new --out")
    if not preset.encoder.startswith("patchproj") and not _reads_geomnet(preset):  # GeomNet: the run trains it
        make_encoder(preset, weights)  # fail before any work on a missing weights file
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER_DIR).mkdir(exist_ok=True)
    import jax

    enable_compilation_cache()

    if manifest is None:
        manifest = {"preset": preset.name, "config": config,
                    "seeds": {"master": preset.seed, "drives": preset.drives.seed,
                              "reward_split": preset.reward.data.seed, "transitions": preset.transitions.seed,
                              "training": list(preset.seed_list),
                              "eval_worlds": list(preset.eval.world_seeds), "eval_trials": preset.eval.seed},
                    "versions": _versions(),
                    "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                "devices": [str(d) for d in jax.devices()]},
                    "stages": {}}
    ctx = BenchmarkContext(out=out, preset=preset, weights=weights, progress=progress, log=log)
    t_all = time.perf_counter()
    for stage in stages:
        marker = out / MARKER_DIR / f"{stage}.json"
        if marker.exists():
            log(f"[benchmark] {stage}: done before, skipped")
            manifest["stages"].setdefault(stage, json.loads(marker.read_text()))
            manifest["stages"][stage]["skipped_last_run"] = True
        else:
            log(f"[benchmark] {stage}: {(STAGE_FUNCTIONS[stage].__doc__ or '').strip().splitlines()[0]}")
            t0, c0 = time.perf_counter(), _cpu_s()
            info = STAGE_FUNCTIONS[stage](ctx)
            rec = {"wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(_cpu_s() - c0, 2),
                   "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "info": info}
            _write_json(marker, rec)
            manifest["stages"][stage] = dict(rec, skipped_last_run=False)
            log(f"[benchmark] {stage}: {rec['wall_s']:.1f} s")
        manifest["total_wall_s_this_run"] = round(time.perf_counter() - t_all, 2)
        _write_json(out / MANIFEST, manifest)
        if stop_after == stage:
            break
    if stop_after is None and (out / MARKER_DIR / "report.json").exists() and manifest["stages"]["report"].get(
            "skipped_last_run") and (out / "summary.txt").exists():
        log((out / "summary.txt").read_text().rstrip())  # nothing was left to do: say where to look
    return manifest
