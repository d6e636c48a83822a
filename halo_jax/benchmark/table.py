"""Results tables in the layout of the paper's Table 1, with the paper's numbers beside ours.

Rows are (scenario, method); columns are success rate (%), normalised trajectory length and
Frechet distance to the expert (m), discrete and continuous (the paper's definition). A run
evaluates several robots (`tables_markdown`, `tables_csv`): the headline table is the robot the
bundles were deployed on (the paper's Husky), the second the robot they were trained on. The
paper's real-robot numbers are reproduced verbatim from its Table 1 (the paper has no VANP row
in scenario 3, so that cell shows ours beside "–").
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass

SCENARIOS = ("scenario1", "scenario2", "scenario3")
SCENARIO_TITLES = {
    "scenario1": "Scenario 1 (outdoor crosswalk, pedestrians)",
    "scenario2": "Scenario 2 (low-light pavement, pedestrians)",
    "scenario3": "Scenario 3 (indoor hallway, glass walls, pedestrians)",
}
# Method keys in table order; the dagger marks methods that use LiDAR (as in the paper).
METHODS = ("dwa", "vanp", "her_td3bc", "her_iql", "halo_td3bc", "halo_iql", "halo_dwa")
METHOD_TITLES = {
    "dwa": "DWA (†)",
    "vanp": "VANP",
    "her_td3bc": "HER + TD3-BC (†)",
    "her_iql": "HER + IQL (†)",
    "halo_td3bc": "HALO + TD3-BC",
    "halo_iql": "HALO + IQL",
    "halo_dwa": "HALO + DWA",
}

# The diagnostic ladder: our rows, never the paper's methods, shown in their own block beneath
# them. Each says what it reads at test time (and what its training reward was).
LADDER = ("bc", "oracle_iql", "oracle_td3bc", "oracle_dwa", "privileged_iql")
LADDER_TITLES = {
    "bc": "BC (diagnostic)",
    "oracle_iql": "Oracle reward + IQL (diagnostic)",
    "oracle_td3bc": "Oracle reward + TD3-BC (diagnostic)",
    "oracle_dwa": "Oracle + DWA (diagnostic)",
    "privileged_iql": "Privileged features + IQL (diagnostic)",
}
LADDER_READS = {
    "bc": "camera + goal; trained on the recorded actions, no reward",
    "oracle_iql": "camera + goal; trained on the oracle's preference targets as the reward",
    "oracle_td3bc": "camera + goal; trained on the oracle's preference targets as the reward",
    "oracle_dwa": "PRIVILEGED world state (the oracle answers live) + goal; no camera, no LiDAR",
    "privileged_iql": "PRIVILEGED state: the renderer's per-patch depth and surface class (a perfect encoder) + "
                      "goal; trained on the HALO reward of a reward model learned on those features",
}
ALL_TITLES = {**METHOD_TITLES, **LADDER_TITLES}

# The paper's Table 1: (success %, normalised length, Frechet m).
PAPER_TABLE1 = {
    "scenario1": {
        "dwa": (80, 1.043, 1.677), "vanp": (60, 1.205, 1.216), "her_td3bc": (0, 0.420, 12.651),
        "her_iql": (50, 1.118, 3.665), "halo_td3bc": (10, 0.565, 6.758), "halo_iql": (80, 1.049, 1.140),
        "halo_dwa": (70, 1.212, 0.892),
    },
    "scenario2": {
        "dwa": (100, 1.157, 0.678), "vanp": (60, 1.294, 1.682), "her_td3bc": (0, 0.213, 10.724),
        "her_iql": (10, 1.271, 3.851), "halo_td3bc": (70, 1.269, 1.040), "halo_iql": (90, 1.030, 0.759),
        "halo_dwa": (70, 1.306, 1.573),
    },
    "scenario3": {
        "dwa": (0, 0.205, 6.783), "her_td3bc": (0, 0.265, 7.062), "her_iql": (0, 0.412, 5.324),
        "halo_td3bc": (10, 0.481, 4.022), "halo_iql": (80, 1.136, 1.263), "halo_dwa": (40, 0.687, 4.179),
    },
}


@dataclass(frozen=True)
class MethodResult:
    """One (scenario, method) cell of our table, over every training seed and trial.

    Attributes:
      success: success rate in percent (goal reached without collision within the time limit),
        over all seeds and trials.
      norm_length: mean normalised trajectory length L_actual / L_expert over seeds and trials.
      frechet: mean discrete Frechet distance to the expert trajectory of the same trial (m).
      trials: trials per seed.
      seeds: training seeds (each seed's policies drove the same trials).
      success_ci, norm_length_ci, frechet_ci: 95 % intervals (low, high) of the three means
        (`halo_jax.benchmark.intervals`: Wilson for one seed's success, else a bootstrap over
        seeds then trials); None where not computed.
      per_seed: each seed's (success %, norm. length, Frechet m), in seed order.
      frechet_cont: mean continuous Frechet distance (m; `halo_jax.metrics.continuous_frechet_bounded`),
        NaN where not computed; frechet_cont_ci its interval; per_seed_frechet_cont each seed's.
    """

    success: float
    norm_length: float
    frechet: float
    trials: int
    seeds: int = 1
    success_ci: tuple | None = None
    norm_length_ci: tuple | None = None
    frechet_ci: tuple | None = None
    per_seed: tuple = ()
    frechet_cont: float = math.nan
    frechet_cont_ci: tuple | None = None
    per_seed_frechet_cont: tuple = ()


def cell_from_trials(success, norm_length, frechet, frechet_cont=None, *, seed: int = 0) -> MethodResult:
    """A table cell from per-trial arrays of shape (seeds, trials) (or (trials,) for one seed);
    `frechet_cont` (optional, same shape): the continuous Frechet distances."""
    import numpy as np

    from halo_jax.benchmark.intervals import mean_interval, success_interval

    su = np.atleast_2d(np.asarray(success, bool))
    nl = np.atleast_2d(np.asarray(norm_length, np.float64))
    fr = np.atleast_2d(np.asarray(frechet, np.float64))
    if not su.shape == nl.shape == fr.shape:
        raise ValueError(f"per-trial arrays disagree in shape: {su.shape}, {nl.shape}, {fr.shape}")
    s_iv = success_interval(su, seed=seed).scaled(100.0)
    n_iv = mean_interval(nl, seed=seed + 1)
    f_iv = mean_interval(fr, seed=seed + 2)

    def mean(x):
        return float(np.mean(x)) if np.all(np.isfinite(x)) else math.nan

    per_seed = tuple((float(100.0 * su[i].mean()), mean(nl[i]), mean(fr[i])) for i in range(su.shape[0]))
    cont = {}
    if frechet_cont is not None:
        fc = np.atleast_2d(np.asarray(frechet_cont, np.float64))
        if fc.shape != su.shape:
            raise ValueError(f"per-trial arrays disagree in shape: {su.shape}, continuous Frechet {fc.shape}")
        c_iv = mean_interval(fc, seed=seed + 3)
        cont = {"frechet_cont": c_iv.mean, "frechet_cont_ci": (c_iv.low, c_iv.high),
                "per_seed_frechet_cont": tuple(mean(fc[i]) for i in range(fc.shape[0]))}
    return MethodResult(success=s_iv.mean, norm_length=n_iv.mean, frechet=f_iv.mean, trials=int(su.shape[1]),
                        seeds=int(su.shape[0]), success_ci=(s_iv.low, s_iv.high),
                        norm_length_ci=(n_iv.low, n_iv.high), frechet_ci=(f_iv.low, f_iv.high), per_seed=per_seed,
                        **cont)


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{digits}f}"


def _fmt_ci(x, ci, digits=3) -> str:
    """`mean [low, high]`, or the mean alone when no interval is known."""
    if ci is None or x is None or (isinstance(x, float) and math.isnan(x)):
        return _fmt(x, digits)
    return f"{_fmt(x, digits)} [{_fmt(ci[0], digits)}, {_fmt(ci[1], digits)}]"


def rows(results: dict[str, dict[str, MethodResult]]):
    """Flatten to table rows: (scenario, method, ours (MethodResult) or None, paper (s, l, f) or None)."""
    out = []
    for scenario in SCENARIOS:
        for method in METHODS:
            ours = results.get(scenario, {}).get(method)
            paper = PAPER_TABLE1.get(scenario, {}).get(method)
            if ours is None and paper is None:
                continue
            out.append((scenario, method, ours, paper))
    return out


def ladder_rows(results: dict[str, dict[str, MethodResult]]):
    """The diagnostic block: (scenario, rung, ours) for every rung that ran, scenario-major."""
    return [(scenario, m, results[scenario][m]) for scenario in SCENARIOS for m in LADDER
            if m in results.get(scenario, {})]


def to_markdown(results: dict[str, dict[str, MethodResult]]) -> str:
    """Markdown table: ours (mean [95 % interval]) and the paper's numbers side by side, Table 1's
    layout; our Fréchet distance discrete and continuous (the paper's is continuous)."""
    head = ("| Scenario | Method | Success (%) ↑ ours | paper | Norm. length ↓ ours | paper "
            "| Fréchet (m) ↓ ours, discrete | ours, continuous | paper | seeds x trials |")
    lines = [head, "|" + "---|" * 10]
    last = None
    for scenario, method, ours, paper in rows(results):
        name = SCENARIO_TITLES[scenario] if scenario != last else ""
        last = scenario
        o = (_fmt_ci(ours.success, ours.success_ci, 0), _fmt_ci(ours.norm_length, ours.norm_length_ci),
             _fmt_ci(ours.frechet, ours.frechet_ci), f"{ours.seeds} x {ours.trials}",
             _fmt_ci(ours.frechet_cont, ours.frechet_cont_ci)) if ours else ("not run", "–", "–", "–", "–")
        p = (_fmt(float(paper[0]), 0), _fmt(paper[1]), _fmt(paper[2])) if paper else ("–", "–", "–")
        lines.append(f"| {name} | {METHOD_TITLES[method]} | {o[0]} | {p[0]} | {o[1]} | {p[1]} | {o[2]} | {o[4]} "
                     f"| {p[2]} | {o[3]} |")
    lines.append("")
    lines.append("(†) uses LiDAR. Ours: mean [95 % interval] over training seeds and trials (Wilson for one seed's "
                 "success rate, else a bootstrap over seeds, then trials, never narrower than the pooled trials' Wilson "
                 "interval); the shipped simulator. Paper: a real "
                 "Clearpath Husky, 10 trials per cell, no intervals. VANP: reimplemented at smaller sizes, its encoder "
                 "trained from scratch (docs/vanp.md).")
    ladder = ladder_rows(results)
    if ladder:
        lines += ["", "**Diagnostic ladder** (ours, not the paper's methods; each row says what it reads at test "
                  "time):", "",
                  "| Scenario | Diagnostic | Reads at test time | Success (%) ↑ | Norm. length ↓ | Fréchet (m) ↓ "
                  "discrete | continuous | seeds x trials |", "|" + "---|" * 8]
        last = None
        for scenario, m, c in ladder:
            name = SCENARIO_TITLES[scenario] if scenario != last else ""
            last = scenario
            lines.append(f"| {name} | {LADDER_TITLES[m]} | {LADDER_READS[m]} | {_fmt_ci(c.success, c.success_ci, 0)} "
                         f"| {_fmt_ci(c.norm_length, c.norm_length_ci)} | {_fmt_ci(c.frechet, c.frechet_ci)} "
                         f"| {_fmt_ci(c.frechet_cont, c.frechet_cont_ci)} | {c.seeds} x {c.trials} |")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["robot", "scenario", "method", "seed", "success_pct", "success_low", "success_high", "norm_length",
              "norm_length_low", "norm_length_high", "frechet_m", "frechet_low", "frechet_high", "trials",
              "paper_success_pct", "paper_norm_length", "paper_frechet_m", "block", "frechet_cont_m",
              "frechet_cont_low", "frechet_cont_high"]


def to_csv(results: dict[str, dict[str, MethodResult]], robot: str = "") -> str:
    """CSV: per (scenario, method) one row per training seed, then an `all` row with the intervals;
    the paper's methods first (block `paper`), then the diagnostic ladder (block `diagnostic`);
    `robot` fills the robot column (the evaluation robot)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    _csv_rows(w, results, robot)
    return buf.getvalue()


def _csv_rows(w, results, robot: str) -> None:
    every = [(s, m, o, p, "paper") for s, m, o, p in rows(results)]
    every += [(s, m, o, None, "diagnostic") for s, m, o in ladder_rows(results)]
    for scenario, method, ours, paper, block in every:
        p = list(paper) if paper else ["", "", ""]
        if ours is None:
            w.writerow([robot, scenario, method, "all", *[""] * 10, *p, block, "", "", ""])
            continue
        conts = ours.per_seed_frechet_cont or ("",) * len(ours.per_seed)
        for i, ((su, nl, fr), fc) in enumerate(zip(ours.per_seed, conts)):
            w.writerow([robot, scenario, method, i, su, "", "", nl, "", "", fr, "", "", ours.trials, *p, block,
                        fc, "", ""])
        ci = [ours.success_ci, ours.norm_length_ci, ours.frechet_ci, ours.frechet_cont_ci]
        lo_hi = [("", "") if c is None else (c[0], c[1]) for c in ci]
        fc = "" if math.isnan(ours.frechet_cont) else ours.frechet_cont
        w.writerow([robot, scenario, method, "all", ours.success, *lo_hi[0], ours.norm_length, *lo_hi[1],
                    ours.frechet, *lo_hi[2], ours.seeds * ours.trials, *p, block, fc, *lo_hi[3]])


ROBOT_TITLES = {
    "husky": "Clearpath Husky with a RealSense D435i (the paper's deployment robot)",
    "jackal": "Clearpath Jackal (SCAND's robot)",
    "spot": "Boston Dynamics Spot (SCAND's legged robot)",
}

REFERENCE_NOTE = ("Reference paths: our normalised length and Fréchet distances compare each run with the "
                  "privileged expert's path in the same trial, driven by the same robot; the paper's compare "
                  "with a human teleoperator's path on the real robot. Our continuous Fréchet distance is the "
                  "paper's definition (an infimum over time reparameterisations), each trial's within "
                  "{err} m of the exact value (`halo_jax.metrics.continuous_frechet_bounded`); the discrete one "
                  "couples vertices only and is never smaller.")


def _robot_heading(robot: str, train_robot: str, headline: bool) -> str:
    title = ROBOT_TITLES.get(robot, robot)
    if robot == train_robot:
        return f"### Evaluated on the training robot: {title}"
    lead = "Headline: " if headline else ""
    return f"### {lead}trained on {train_robot.capitalize()} drives, driven by the {title}"


def tables_markdown(tables: dict[str, dict[str, dict[str, MethodResult]]], *, train_robot: str,
                    frechet_err_m: float | None = None) -> str:
    """table.md of a run: one Table 1 per evaluation robot, the first (the headline) first, each
    under a heading naming its robot, then the reference-path note."""
    parts = []
    for k, (robot, results) in enumerate(tables.items()):
        parts += [_robot_heading(robot, train_robot, k == 0), "", to_markdown(results)]
    err = "–" if frechet_err_m is None else f"{frechet_err_m:g}"
    parts.append(REFERENCE_NOTE.format(err=err) + "\n")
    return "\n".join(parts)


def tables_csv(tables: dict[str, dict[str, dict[str, MethodResult]]]) -> str:
    """table.csv of a run: `to_csv`'s rows of every evaluation robot (robot column), headline first."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for robot, results in tables.items():
        _csv_rows(w, results, robot)
    return buf.getvalue()
