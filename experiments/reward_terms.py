"""What the learned term adds to the goal terms of the HALO reward, in a finished run's data.

    python experiments/reward_terms.py --run results/standard [--frames 1024]

The HALO reward that relabels the policies' transitions is r = -(w_goal d_goal + w_head theta_err)
+ lambda_halo R_HALO(s, a) (`halo_jax.rl.rewards`, the paper's weights; lambda_halo the run's own,
1/5 unless a variant set `BenchmarkPreset.halo_weight`). For each seed's relabelled
set (`offline/halo_seed<s>.npz`, its training part) this splits r into the goal terms and the
learned term and prints (JSON):

- over the transitions: each term's standard deviation, the share of r's variance that the goal
  terms carry, and r's correlation with the hand-engineered reward (`offline/her.npz`) and the
  oracle reward (`offline/oracle.npz`) of the same transitions;
- within a frame, over the reward model's candidate grid around the recorded action (`--frames`
  frames drawn without replacement, the same for every seed): each term's standard deviation
  across the candidates (mean over the frames) and the share of frames whose best candidate is
  the same with and without the learned term;
- on the frames the oracle answered "danger" (with the corrective action it gave), what the
  learned term says about the recorded action, which led into the danger, against the corrective
  one: the mean of R_HALO(s, corrective) - R_HALO(s, recorded) in units of R_HALO's standard
  deviation over the set, and the share of those frames where the corrective action scores
  higher (the training set's danger frames: the reward model was trained on them).

The split is checked: the goal terms plus lambda_halo R_HALO of the seed's reward bundle give the
relabelled reward back (`max_abs_error`, float rounding). Bad input (no finished run, a missing or
damaged offline set or bundle, `--frames` below 1) is one stderr line and exit code 2.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from halo_jax.errors import InputError, OneLineParser, count


def load_run(run) -> dict:
    """The run's relabelled HALO sets, their feature bank and bundles: -> dict; InputError names
    what is missing or unreadable."""
    from halo_jax.benchmark.report import read_finished_run
    from halo_jax.data.features import read_features
    from halo_jax.rl.transitions import OfflineData

    run = Path(run)
    manifest, _ = read_finished_run(run)
    seeds = sorted(int(p.stem.removeprefix("halo_seed")) for p in (run / "offline").glob("halo_seed*.npz")
                   if p.stem.removeprefix("halo_seed").isdigit())
    if not seeds:
        raise InputError(f"{run / 'offline'}: no halo_seed<s>.npz (the run has no HALO relabelling)")
    index = run / "episodes" / "index.json"
    try:
        dirs = [run / "episodes" / e["episode"] for e in json.loads(index.read_text())["episodes"]]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{index}: not the run's episode index ({type(err).__name__}: {err})") from None
    feats = [np.asarray(read_features(d)[0], np.float32) for d in dirs]
    bank = np.concatenate(feats, 0)
    danger, corrective = _danger_frames(dirs, [len(f) for f in feats])
    from halo_jax.benchmark.presets import get_preset

    preset = get_preset(manifest["preset"])
    scale = preset.transitions.action_scale
    sets = {s: OfflineData.load(run / "offline" / f"halo_seed{s}.npz", bank, scale).train for s in seeds}
    others = {}
    for name in ("her", "oracle"):
        path = run / "offline" / f"{name}.npz"
        if path.is_file():
            others[name] = OfflineData.load(path, bank, scale).train
    bundles = {s: run / "bundles" / f"reward_seed{s}.msgpack" for s in seeds}
    for path in bundles.values():
        if not path.is_file():
            raise InputError(f"{path}: missing (the run's reward bundle of that seed)")
    # The weight the run relabelled with (a variant's, or the paper's when its config leaves it out).
    weight = manifest["config"].get("halo_weight", preset.halo_weight)
    return {"run": run, "bank": bank, "sets": sets, "others": others, "bundles": bundles,
            "danger": danger, "corrective": corrective,
            "reward_config": dataclasses.replace(preset.reward_config("halo"), halo_weight=weight)}


def _danger_frames(dirs, lengths):
    """Per frame of the bank (the episodes' frames, `lengths` of them each, concatenated in
    order): whether the oracle answered "danger" and gave a corrective action, and that action
    ((N, 2), NaN elsewhere)."""
    from halo_jax.data.answers import read_answers

    flags, actions = [], []
    for d, n in zip(dirs, lengths):
        ans = read_answers(d, num_frames=n)
        ok = ans.answered & ans.answers[:, 4] & np.all(np.isfinite(ans.corrective), axis=-1)
        flags.append(ok)
        actions.append(np.where(ok[:, None], ans.corrective, np.nan).astype(np.float32))
    return np.concatenate(flags), np.concatenate(actions)


def _same_transitions(a, b) -> bool:
    return (len(a) == len(b) and np.array_equal(a.frame, b.frame) and np.array_equal(a.goal_xy, b.goal_xy)
            and np.array_equal(a.action, b.action))


def goal_terms_fn(cfg):
    """The HALO reward of `cfg` without its learned term, -(w_goal d_goal + w_head theta_err) of
    each action's rollout, as a `make_reward_fn` reward for `relabel`."""
    import jax.numpy as jnp

    from halo_jax.rl.rewards import make_reward_fn

    return make_reward_fn(cfg, robot_width_m=0.0, score=lambda f, a: jnp.zeros(a.shape[:2], jnp.float32))


def _rewards(t, bank, reward_fn, cfg, grid_actions=None) -> np.ndarray:
    """`reward_fn`'s rewards of t's recorded actions (N,), or of `grid_actions` (N, G, 2) around
    them (N, G), through `halo_jax.rl.rewards.relabel` (its fixed-size chunks)."""
    from halo_jax.rl.rewards import relabel

    if grid_actions is None:
        return relabel(t, bank, reward_fn, cfg).reward
    return relabel(dataclasses.replace(t, grid_actions=grid_actions), bank, reward_fn, cfg).grid_rewards


def reward_terms(ctx: dict, frames: int = 1024) -> dict:
    """The split of every seed's HALO reward (see the module docstring)."""
    from halo_jax.export import load_reward

    cfg = ctx["reward_config"]  # the relabel stage's
    goal_terms = goal_terms_fn(cfg)
    out = {"run": str(ctx["run"]), "halo_weight": cfg.halo_weight, "frames_in_the_grid_check": None, "seeds": {}}
    for s, t in ctx["sets"].items():
        scorer = load_reward(ctx["bundles"][s])  # its model's score and its candidate grid
        score = scorer.score

        def raw(feats, actions, *_):
            return np.asarray(score(feats, actions), np.float32)

        def learned_term(feats, actions, *_):
            return cfg.halo_weight * raw(feats, actions)

        goal = _rewards(t, ctx["bank"], goal_terms, cfg)
        scores = _rewards(t, ctx["bank"], raw, cfg)  # R_HALO of the recorded actions
        learned = cfg.halo_weight * scores
        row = {"transitions": len(t), "max_abs_error": float(np.max(np.abs(goal + learned - t.reward))),
               "std_goal_terms": float(goal.std()), "std_learned_term": float(learned.std()),
               "goal_terms_share_of_variance": float(goal.var() / t.reward.var())}
        for name, other in ctx["others"].items():
            row[f"corr_with_{name}"] = (float(np.corrcoef(t.reward, other.reward)[0, 1])
                                        if _same_transitions(t, other) else None)
        # Within a frame: the candidate grid the reward model ranks, around the recorded action.
        idx = np.random.default_rng(0).choice(len(t), min(frames, len(t)), replace=False)
        sub = t.select(idx)
        cand = np.stack([np.asarray(scorer.grid.actions(a), np.float32) for a in sub.action])
        g = _rewards(sub, ctx["bank"], goal_terms, cfg, cand)
        h = _rewards(sub, ctx["bank"], learned_term, cfg, cand)
        row.update({"grid_std_goal_terms": float(g.std(1).mean()), "grid_std_learned_term": float(h.std(1).mean()),
                    "grid_same_best_candidate": float(np.mean(np.argmax(g, 1) == np.argmax(g + h, 1)))})
        out["frames_in_the_grid_check"] = int(len(idx))
        on = np.flatnonzero(ctx["danger"][t.frame])
        row["danger_transitions"] = int(len(on))
        if len(on):
            sub = t.select(on)
            both = np.stack([sub.action, ctx["corrective"][sub.frame]], axis=1)  # (n, 2 actions, 2)
            gap = np.diff(_rewards(sub, ctx["bank"], raw, cfg, both), axis=1)[:, 0]
            row.update({"danger_corrective_minus_recorded_sd": float(gap.mean() / scores.std()),
                        "danger_corrective_above_recorded": float(np.mean(gap > 0))})
        out["seeds"][str(s)] = row
    keys = [k for k, v in next(iter(out["seeds"].values())).items() if isinstance(v, float)]
    out["mean"] = {k: float(np.mean([r[k] for r in out["seeds"].values()])) for k in keys
                   if all(r.get(k) is not None for r in out["seeds"].values())}
    return out


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a finished benchmark run directory")
    ap.add_argument("--frames", type=count, default=1024, help="frames of the within-a-frame check")
    a = ap.parse_args(argv)
    try:
        ctx = load_run(a.run)
        print(json.dumps(reward_terms(ctx, a.frames), indent=1))
    except InputError as err:
        print(err, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
