"""Results tables in the layout of the paper's Table 1, with the paper's numbers beside ours.

Rows are (scenario, method); columns are success rate (%), normalised trajectory length and
Frechet distance to the expert (m). The paper's real-robot numbers are reproduced verbatim
from its Table 1 (VANP and the paper's DWA-less rows are kept where the paper has them; VANP is
not reimplemented here, so it has no "ours" entry).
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
    """One (scenario, method) cell of our table.

    Attributes:
      success: success rate in percent (goal reached without collision within the time limit).
      norm_length: mean normalised trajectory length L_actual / L_expert over trials.
      frechet: mean discrete Frechet distance to the expert trajectory of the same trial (m).
      trials: number of trials.
    """

    success: float
    norm_length: float
    frechet: float
    trials: int


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{digits}f}"


def rows(results: dict[str, dict[str, MethodResult]]):
    """Flatten to table rows: (scenario, method, ours (s, l, f, n) or None, paper (s, l, f) or None)."""
    out = []
    for scenario in SCENARIOS:
        for method in METHODS:
            ours = results.get(scenario, {}).get(method)
            paper = PAPER_TABLE1.get(scenario, {}).get(method)
            if ours is None and paper is None:
                continue
            out.append((scenario, method, ours, paper))
    return out


def to_markdown(results: dict[str, dict[str, MethodResult]]) -> str:
    """Markdown table: ours and the paper's numbers side by side, in Table 1's layout."""
    head = ("| Scenario | Method | Success (%) ↑ ours | paper | Norm. length ↓ ours | paper "
            "| Fréchet (m) ↓ ours | paper | trials |")
    lines = [head, "|" + "---|" * 9]
    last = None
    for scenario, method, ours, paper in rows(results):
        name = SCENARIO_TITLES[scenario] if scenario != last else ""
        last = scenario
        o = (_fmt(ours.success, 0), _fmt(ours.norm_length), _fmt(ours.frechet), str(ours.trials)) if ours \
            else ("not run", "–", "–", "–")
        p = (_fmt(float(paper[0]), 0), _fmt(paper[1]), _fmt(paper[2])) if paper else ("–", "–", "–")
        lines.append(f"| {name} | {METHOD_TITLES[method]} | {o[0]} | {p[0]} | {o[1]} | {p[1]} | {o[2]} | {p[2]} | {o[3]} |")
    lines.append("")
    lines.append("(†) uses LiDAR. Paper: real Clearpath Husky, 10 trials per cell; ours: the shipped simulator. "
                 "VANP is not reimplemented.")
    return "\n".join(lines) + "\n"


def to_csv(results: dict[str, dict[str, MethodResult]]) -> str:
    """CSV with one row per (scenario, method): ours and the paper's numbers."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["scenario", "method", "success_pct", "norm_length", "frechet_m", "trials",
                "paper_success_pct", "paper_norm_length", "paper_frechet_m"])
    for scenario, method, ours, paper in rows(results):
        o = [ours.success, ours.norm_length, ours.frechet, ours.trials] if ours else ["", "", "", ""]
        p = list(paper) if paper else ["", "", ""]
        w.writerow([scenario, method, *o, *p])
    return buf.getvalue()
