"""The whole benchmark as library stages: simulated SCAND-style drives to the paper's Table 1.

    simulate   expert drives in the training-world families + danger drives cut before the
               collision, each recorded as a ROS 1 Jackal bag (`halo_jax.sim.record`)
    extract    bags -> episodes (`halo_jax.data.extract.extract_bag`, the path real SCAND bags take)
    answer     the oracle answers the five questions for every frame (`annotate_extracted`)
    features   frozen patch features of every frame (`halo_jax.data.features.write_features`)
    reward     train the reward model (`halo_jax.reward.train.fit_reward`) and export its bundle
    relabel    transitions with hindsight goals, relabelled with the HALO and the HER reward
    policy_*   IQL and TD3-BC on each reward (`halo_jax.rl.train.fit_policy`), exported as bundles
    evaluate   closed loop in the three unseen scenarios (`halo_jax.benchmark.evaluate`)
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

__all__ = ["STAGES", "BenchmarkContext", "run_benchmark", "stage_done", "read_manifest"]

STAGES = ("simulate", "extract", "answer", "features", "reward", "relabel",
          "policy_halo_iql", "policy_halo_td3bc", "policy_her_iql", "policy_her_td3bc", "evaluate", "report")
POLICY_RUNS = {"policy_halo_iql": ("halo", "iql"), "policy_halo_td3bc": ("halo", "td3bc"),
               "policy_her_iql": ("her", "iql"), "policy_her_td3bc": ("her", "td3bc")}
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


# ----------------------------------------------------------------------------- stages


def stage_simulate(ctx: BenchmarkContext) -> dict:
    """Expert and danger drives in the training families, each recorded as a ROS 1 Jackal bag."""
    import jax

    from halo_jax.sim.expert import run_danger, run_expert
    from halo_jax.sim.loop import SimConfig
    from halo_jax.sim.record import record_drive
    from halo_jax.sim.families import make_world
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
    drives = []
    with ctx.bar("simulate: drive", 2, "runs") as advance:
        for kind in ("expert", "danger"):
            rows = [(i, fam, seed) for i, (k, fam, seed) in enumerate(plan) if k == kind]
            if not rows:
                advance()
                continue
            worlds = stack_worlds([make_world(fam, seed) for _, fam, seed in rows])
            if kind == "expert":
                final, trace = run_expert(worlds, _key(p.seed, 2), robot, cfg)
                n_keep = np.asarray(trace.active).sum(-1)
                reached, collided = np.asarray(final.reached), np.asarray(final.collided)
            else:
                trace, n_keep = run_danger(worlds, _key(p.seed, 3), robot, cfg, keep_s=d.danger_keep_s)
                reached = collided = np.zeros(len(rows), bool)  # cut before the collision
            for r, (i, fam, seed) in enumerate(rows):
                drives.append({"index": i, "kind": kind, "family": fam, "seed": seed, "steps": int(n_keep[r]),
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


def make_encoder(preset, weights: str | None = None):
    """The preset's frozen encoder: `patchproj` at `image_px`, or DINOv2 from `weights`."""
    from halo_jax.nn.encoders import DINOV2_ENCODERS, PatchProjConfig, PatchProjEncoder

    if preset.encoder == "patchproj":
        return PatchProjEncoder(PatchProjConfig(image_size=preset.image_px))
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
    enc = make_encoder(p, ctx.weights)
    transform = EvalTransform(resize_short=p.resize_px, crop=p.image_px)
    dirs = _episode_dirs(ctx)
    total = sum(len(read_episode(d)) for d in dirs)
    with ctx.bar(f"features: frames ({enc.name})", total, "frames") as advance:
        for d in dirs:
            write_features(d, enc, batch=p.feature_batch, transform=transform, force=True, on_frames=advance)
    return {"encoder": enc.name, "frames": total, "shape": list(enc.out_shape)}


def stage_reward(ctx: BenchmarkContext) -> dict:
    """Train the reward model on the oracle's answers and export its bundle."""
    from halo_jax.export import export_reward
    from halo_jax.reward.dataset import load_preference_dataset
    from halo_jax.reward.train import fit_reward

    p = ctx.preset
    cfg = p.reward
    ds = load_preference_dataset(_episode_dirs(ctx), cfg.model, cfg.data)
    with _atomic_dir(ctx.path("reward")) as tmp:
        out = fit_reward(cfg, ds, tmp, key=_key(p.seed, 10), progress=ctx.progress)
        state = out["state"]
        hist = out["history"]
        best = min((h for h in hist if "val/loss/total" in h), key=lambda h: h["val/loss/total"], default=None)
        meta = {"source": "halo-jax benchmark", "preset": p.name, "epochs_run": len(hist),
                "best_epoch": int(state.best_epoch), "best_val_loss": float(state.best_val),
                "val_top1": None if best is None else best.get("val/rank/top1"),
                "val_kendall_tau": None if best is None else best.get("val/rank/kendall_tau")}
        export_reward(tmp / "reward.msgpack", state.best_params, cfg.model, camera=p.encoder_camera,
                      grid=cfg.data.grid, meta=meta)
        _write_json(tmp / "summary.json", {"dataset": ds.summary(), **meta,
                                           "last": hist[-1] if hist else None})
    bundles = ctx.path("bundles")
    bundles.mkdir(exist_ok=True)
    tmpb = bundles / ".reward.msgpack.tmp"
    shutil.copyfile(ctx.path("reward", "reward.msgpack"), tmpb)
    os.replace(tmpb, bundles / "reward.msgpack")
    return {**meta, "frames": len(ds), "train_frames": int((~ds.is_val).sum())}


def _load_offline(ctx: BenchmarkContext, kind: str):
    """The relabelled transitions of `kind` over the feature bank of all episodes, in index order."""
    from halo_jax.data.features import read_features
    from halo_jax.rl.transitions import OfflineData

    bank = np.concatenate([np.asarray(read_features(d)[0]) for d in _episode_dirs(ctx)], 0)
    return OfflineData.load(ctx.path("offline", f"{kind}.npz"), bank, ctx.preset.transitions.action_scale)


def stage_relabel(ctx: BenchmarkContext) -> dict:
    """Hindsight-goal transitions relabelled with the HALO reward (the bundle) and with HER."""
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features
    from halo_jax.export import load_reward
    from halo_jax.rl.rewards import RewardConfig
    from halo_jax.rl.transitions import build_offline_data

    p = ctx.preset
    dirs = _episode_dirs(ctx)
    episodes = [read_episode(d) for d in dirs]
    feats = [read_features(d)[0] for d in dirs]
    score = load_reward(ctx.path("bundles", "reward.msgpack"))
    info = {}
    with _atomic_dir(ctx.path("offline")) as tmp:
        with ctx.bar("relabel: rewards", 2, "rewards") as advance:
            for kind in ("halo", "her"):
                data = build_offline_data(episodes, feats, p.transitions, RewardConfig(kind=kind),
                                          score=score.score if kind == "halo" else None,
                                          meta={"reward_bundle": "bundles/reward.msgpack" if kind == "halo" else None})
                data.save(tmp / f"{kind}.npz")
                r = np.asarray(data.train.reward)
                info[kind] = {"train": len(data.train), "val": len(data.val), "reward_mean": float(r.mean()),
                              "reward_std": float(r.std())}
                advance()
    return info


def _policy_stage(name: str):
    kind, algo = POLICY_RUNS[name]

    def stage(ctx: BenchmarkContext) -> dict:
        from halo_jax.rl.common import Networks
        from halo_jax.rl.train import fit_policy

        p = ctx.preset
        data = _load_offline(ctx, kind)
        cfg = p.iql if algo == "iql" else p.td3bc
        nets = Networks(p.networks, camera=p.encoder_camera)
        with _atomic_dir(ctx.path("policies", f"{kind}_{algo}")) as tmp:
            out = fit_policy(data, tmp, cfg, nets, transition_meta={"reward": kind, "preset": p.name}, progress=ctx.progress)
            hist = out["history"]
            last = hist[-1] if hist else {}
            if not out.get("bundles"):
                raise InputError(f"policies/{kind}_{algo}: training stopped before its last update; no bundle")
            bundle_name = Path(out["bundles"][0]).name  # the first seed's policy bundle, exported by fit_policy
        bundles = ctx.path("bundles")
        bundles.mkdir(exist_ok=True)
        tmpb = bundles / f".{kind}_{algo}.msgpack.tmp"
        shutil.copyfile(ctx.path("policies", f"{kind}_{algo}", bundle_name), tmpb)
        os.replace(tmpb, bundles / f"{kind}_{algo}.msgpack")
        keep = ("critic/loss", "actor/loss", "value/loss", "val/action_error", "val/frechet")
        return {"steps": int(out["step"]), "last": {k: last.get(k) for k in keep if k in last}}

    stage.__name__ = f"stage_{name}"
    stage.__doc__ = f"Train {algo.upper()} on the {kind.upper()} reward and export the policy bundle."
    return stage


def stage_evaluate(ctx: BenchmarkContext) -> dict:
    """Closed loop: every method and the expert in the same randomised trials of every scenario."""
    from halo_jax.benchmark import evaluate as E
    from halo_jax.export import load_policy, load_reward
    from halo_jax.sim.expert import run_expert
    from halo_jax.sim.world import save_world

    p = ctx.preset
    ev = p.eval
    robot = p.robot_config
    worlds = E.evaluation_worlds(ev, robot)
    n = int(worlds.start.shape[0])
    encoder = make_encoder(p, ctx.weights)
    methods = ("expert",) + tuple(ev.methods)
    runs, metrics = {}, {}
    key = _key(ev.seed, 20)
    with ctx.bar(f"evaluate: methods ({n} trials each)", len(methods), "methods") as advance:
        for m in methods:
            act = score = None
            if m in ("her_td3bc", "her_iql", "halo_td3bc", "halo_iql"):
                act = load_policy(ctx.path("bundles", f"{m}.msgpack")).act
            if m == "halo_dwa":
                score = load_reward(ctx.path("bundles", "reward.msgpack")).score
            policy, camera = E.make_policy(m, robot=robot, dwa_config=p.dwa, dt=ev.dt, encoder=encoder, act=act,
                                           score=score)
            cfg = E.sim_config(ev, robot, p.encoder_camera if camera else None)
            t0 = time.perf_counter()
            if m == "expert":
                runs[m] = E.trial_record(*run_expert(worlds, key, robot, cfg), cfg)
            else:
                runs[m] = E.run_method(policy, worlds, np.zeros((n,), np.float32), key, cfg)
            runs[m]["wall_s"] = time.perf_counter() - t0
            advance()
    for m in methods:
        metrics[m] = E.trial_metrics(runs[m], runs["expert"])
    result = E.EvalResult(scenarios=tuple(ev.scenarios), trials=ev.trials, metrics=metrics)
    table = result.table()
    with _atomic_dir(ctx.path("eval")) as tmp:
        save_world(tmp / "worlds.npz", worlds)
        arrays = {}
        for m in methods:
            for k in ("path", "reached", "collided", "steps"):
                arrays[f"{m}/{k}"] = runs[m][k]
            for k, v in metrics[m].items():
                arrays[f"{m}/metric/{k}"] = v
        with open(tmp / "trials.npz", "wb") as fh:
            np.savez(fh, **arrays)
        cells = {s: {m: dataclasses.asdict(r) for m, r in c.items()} for s, c in table.items()}
        _write_json(tmp / "results.json", {
            "scenarios": list(ev.scenarios), "trials": ev.trials, "methods": list(methods), "table": cells,
            "expert_success_pct": [float(100 * np.mean(metrics["expert"]["success"][i * ev.trials:(i + 1) * ev.trials]))
                                   for i in range(len(ev.scenarios))],
            "wall_s": {m: runs[m]["wall_s"] for m in methods}})
    return {"trials": n, "methods": list(methods), "wall_s": {m: round(runs[m]["wall_s"], 2) for m in methods}}


def stage_report(ctx: BenchmarkContext) -> dict:
    """Table 1 beside the paper's, trajectory plots, reward heat-maps, curves and the summary."""
    from halo_jax.benchmark.report import write_report

    return write_report(ctx)


STAGE_FUNCTIONS: dict[str, Callable[[BenchmarkContext], dict]] = {
    "simulate": stage_simulate, "extract": stage_extract, "answer": stage_answer, "features": stage_features,
    "reward": stage_reward, "relabel": stage_relabel,
    **{name: _policy_stage(name) for name in POLICY_RUNS},
    "evaluate": stage_evaluate, "report": stage_report,
}


# ----------------------------------------------------------------------------- driver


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
    if stop_after is not None and stop_after not in STAGES:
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
    if preset.encoder != "patchproj":
        make_encoder(preset, weights)  # fail before any work on a missing weights file
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER_DIR).mkdir(exist_ok=True)
    import jax

    enable_compilation_cache()

    if manifest is None:
        manifest = {"preset": preset.name, "config": config,
                    "seeds": {"master": preset.seed, "drives": preset.drives.seed,
                              "reward_split": preset.reward.data.seed, "transitions": preset.transitions.seed,
                              "iql": list(preset.iql.seeds), "td3bc": list(preset.td3bc.seeds),
                              "eval_worlds": list(preset.eval.world_seeds), "eval_trials": preset.eval.seed},
                    "versions": _versions(),
                    "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                "devices": [str(d) for d in jax.devices()]},
                    "stages": {}}
    ctx = BenchmarkContext(out=out, preset=preset, weights=weights, progress=progress, log=log)
    t_all = time.perf_counter()
    for stage in STAGES:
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
