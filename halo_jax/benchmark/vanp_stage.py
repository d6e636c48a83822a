"""VANP as a row of the benchmark: its training stage, its closed-loop records and its curves.

    stage_policy_vanp(ctx)                      pre-train + train VANP for every training seed on the
                                                drives' episodes; bundles/vanp_seed<s>.msgpack
    vanp_records(ctx, worlds, key, cam_cfg)     every seed (or `seeds`) x every trial in one closed-loop program
    vanp_curves(run, out)                       the curves of both phases of every seed, for the report

VANP learns from the same training episodes as every other learned method (`_episode_dirs`), with
the same hindsight goals (`preset.transitions`), on the frames' encoder view (the feature stage's
`EvalTransform`, the view the closed loop renders), and is driven in the same trials with the
same key and the same camera as the other learned rows. Its frame encoder trains from scratch
(docs/vanp.md). The sizes are `vanp_preset(preset.vanp)`.

The seeds run one after the other (`fit_vanp` is a host loop with checkpoints per run); every
seed's configuration differs only in its seed, which enters the programs as an argument, so the
second and later seeds reuse the first seed's compiled steps.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

import jax
import numpy as np

from halo_jax.errors import InputError

__all__ = ["vanp_configs", "stage_policy_vanp", "vanp_records", "vanp_curves"]

METHOD = "vanp"


def vanp_configs(preset):
    """(VANPConfig, VANPTrainConfig) of a benchmark preset: `vanp_preset(preset.vanp)` with the
    preset's robot limits and drive period."""
    from halo_jax.vanp.presets import vanp_preset

    return vanp_preset(preset.vanp, action_scale=preset.transitions.action_scale, frame_dt_s=preset.drives.dt)


def stage_policy_vanp(ctx) -> dict:
    """Pre-train VANP and train its navigation policy for every seed, export the bundles."""
    from halo_jax.benchmark.pipeline import _atomic_dir, _episode_dirs
    from halo_jax.data.features import EvalTransform
    from halo_jax.vanp.data import load_vanp_data
    from halo_jax.vanp.train import fit_vanp

    p = ctx.preset
    seeds = p.seed_list
    mc, tc = vanp_configs(p)
    transform = EvalTransform(resize_short=p.resize_px, crop=p.image_px)
    dirs = _episode_dirs(ctx)
    with ctx.bar("policy_vanp: read frames", len(dirs), "episodes") as advance:
        data = load_vanp_data(dirs, mc, p.transitions, transform=transform, progress=lambda n: advance())
    last = {}
    with _atomic_dir(ctx.path("policies", METHOD)) as tmp:
        for s in seeds:
            out = fit_vanp(data, tmp / f"seed{s}", mc, dataclasses.replace(tc, seed=int(s)), progress=ctx.progress,
                           meta={"preset": p.name, "vanp_preset": p.vanp}, camera=p.encoder_camera)
            if out["bundle"] is None:
                raise InputError(f"policies/{METHOD}: seed {s} stopped before its last update; no bundle")
            rows = [r for r in out["policy"] if "val/ade" in r]
            last[str(s)] = {k: v for k, v in (rows[-1] if rows else out["policy"][-1]).items() if k != "step"}
    bundles = ctx.path("bundles")
    bundles.mkdir(exist_ok=True)
    for i, s in enumerate(seeds):
        for nm in [f"{METHOD}_seed{s}.msgpack"] + ([f"{METHOD}.msgpack"] if i == 0 else []):
            tmpb = bundles / f".{nm}.tmp"
            shutil.copyfile(ctx.path("policies", METHOD, f"seed{s}", "vanp.msgpack"), tmpb)
            os.replace(tmpb, bundles / nm)
    return {"vanp_preset": p.vanp, "pretrain_steps": tc.pretrain_steps, "policy_steps": tc.policy_steps,
            "batch_size": tc.batch_size, "samples": {"train": int(len(data.train["history"])),
                                                      "val": int(len(data.val["history"]))},
            "frames": int(data.frames.shape[0]), "seeds": list(seeds), "last": last}


def run_vanp_seeds(bundles, worlds, key, sim_config):
    """Every seed's VANP bundle (`VANPBundle`s of one config) in every trial: (final, trace) with
    leading (S, N). Trial i's key is the one `run_trials` gives it, so seed s's run equals
    `run_trials(make_vanp_policy(bundles[s]), worlds, vanp_initial_carry(...), key, sim_config)`."""
    from halo_jax.benchmark.evaluate import run_seeds
    from halo_jax.vanp.bundle import vanp_initial_carry, vanp_policy_factory

    config = bundles[0].config
    for b in bundles[1:]:
        if b.config != config:
            raise InputError("bundles/vanp_seed*.msgpack: the seeds' VANP configs differ")
    # Stacked on the host: one transfer, no per-leaf compiled stack.
    params = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]),
                          *[{"encoder": b.encoder, "policy": b.policy} for b in bundles])
    n = int(worlds.start.shape[0])
    carries = vanp_initial_carry(bundles[0], n, control_dt_s=sim_config.dt)
    return run_seeds(vanp_policy_factory(config, control_dt_s=sim_config.dt), params, worlds, key, sim_config,
                     carries=carries)


def vanp_records(ctx, worlds, key, cam_cfg, seeds=None) -> list[dict]:
    """Per-seed trial records (`halo_jax.benchmark.evaluate.seed_records`) of the run's VANP bundles
    of `seeds` (default: every training seed)."""
    from halo_jax.benchmark import evaluate as E
    from halo_jax.vanp.bundle import load_vanp

    seeds = ctx.preset.seed_list if seeds is None else seeds
    bundles = [load_vanp(ctx.path("bundles", f"{METHOD}_seed{s}.msgpack")) for s in seeds]
    return E.seed_records(*run_vanp_seeds(bundles, worlds, key, cam_cfg), cam_cfg)


def vanp_curves(run, out) -> list[str]:
    """Copy every seed's pre-training and policy curves into the report's `out` directory:
    vanp_pretrain_seed<s>.png, vanp_policy_seed<s>.png, and vanp.png / vanp_pretrain.png (the first
    seed's). Returns the written paths relative to `run`."""
    root = run / "policies" / METHOD
    seeds = sorted(root.glob("seed*"), key=lambda d: int(d.name[4:]) if d.name[4:].isdigit() else 0)
    written = []
    for i, d in enumerate(seeds):
        for phase in ("pretrain", "policy"):
            src = d / phase / "curves.png"
            if not src.exists():
                continue
            names = [f"{METHOD}_{phase}_{d.name}.png"]
            if i == 0:
                names.append(f"{METHOD}.png" if phase == "policy" else f"{METHOD}_pretrain.png")
            for nm in names:
                shutil.copyfile(src, out / nm)
                written.append(str((out / nm).relative_to(run)))
    return written
