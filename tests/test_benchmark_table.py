import csv
import io

from halo_jax.benchmark.table import PAPER_TABLE1, MethodResult, to_csv, to_markdown


def test_paper_numbers_verbatim():
    # Spot checks against the paper's Table 1.
    assert PAPER_TABLE1["scenario1"]["halo_iql"] == (80, 1.049, 1.140)
    assert PAPER_TABLE1["scenario2"]["dwa"] == (100, 1.157, 0.678)
    assert PAPER_TABLE1["scenario3"]["halo_dwa"] == (40, 0.687, 4.179)
    assert "vanp" not in PAPER_TABLE1["scenario3"]
    assert sum(len(v) for v in PAPER_TABLE1.values()) == 7 + 7 + 6


def test_markdown_and_csv_layout():
    ours = {"scenario1": {"dwa": MethodResult(70.0, 1.1, 0.9, 10), "halo_iql": MethodResult(90.0, 1.0, 0.5, 10)}}
    md = to_markdown(ours)
    lines = [l for l in md.splitlines() if l.startswith("|")]
    assert len(lines) == 2 + 20  # header, rule, every paper row
    assert "| Scenario 1 (outdoor crosswalk, pedestrians) | DWA (†) | 70 | 80 | 1.100 | 1.043 | 0.900 | 1.677 | 10 |" in md
    assert "| HER + IQL (†) | not run | 50 |" in md
    table = list(csv.DictReader(io.StringIO(to_csv(ours))))
    assert len(table) == 20
    row = next(r for r in table if r["scenario"] == "scenario1" and r["method"] == "halo_iql")
    assert float(row["success_pct"]) == 90.0 and float(row["paper_frechet_m"]) == 1.140
    vanp = next(r for r in table if r["method"] == "vanp")
    assert vanp["success_pct"] == "" and vanp["paper_success_pct"] == "60"
