import csv
import io

import numpy as np

from halo_jax.benchmark.table import PAPER_TABLE1, MethodResult, cell_from_trials, to_csv, to_markdown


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
    assert "| Scenario 1 (outdoor crosswalk, pedestrians) | DWA (†) | 70 | 80 | 1.100 | 1.043 | 0.900 | – | 1.677 | 1 x 10 |" in md
    assert "| HER + IQL (†) | not run | 50 |" in md
    table = list(csv.DictReader(io.StringIO(to_csv(ours))))
    assert len(table) == 20  # no per-seed figures given: the `all` row alone
    row = next(r for r in table if r["scenario"] == "scenario1" and r["method"] == "halo_iql")
    assert float(row["success_pct"]) == 90.0 and float(row["paper_frechet_m"]) == 1.140
    vanp = next(r for r in table if r["method"] == "vanp")
    assert vanp["success_pct"] == "" and vanp["paper_success_pct"] == "60"


def test_cells_with_intervals_and_every_seed_in_the_csv():
    # 3 seeds x 10 trials: seed 0 succeeds 10 / 10, seed 1 5 / 10, seed 2 0 / 10.
    succ = np.zeros((3, 10), bool)
    succ[0] = True
    succ[1, :5] = True
    nl = np.tile(np.linspace(0.5, 1.5, 10), (3, 1))
    cell = cell_from_trials(succ, nl, 2 * nl)
    assert (cell.seeds, cell.trials, cell.success) == (3, 10, 50.0)
    lo, hi = cell.success_ci
    assert lo < 50.0 < hi and hi - lo > 40.0  # the seeds disagree: a wide interval
    md = to_markdown({"scenario1": {"halo_iql": cell}})
    row = next(l for l in md.splitlines() if "HALO + IQL" in l)
    assert f"| 50 [{lo:.0f}, {hi:.0f}] | 80 |" in row and row.endswith("| 3 x 10 |")
    table = list(csv.DictReader(io.StringIO(to_csv({"scenario1": {"halo_iql": cell}}))))
    mine = [r for r in table if r["method"] == "halo_iql" and r["scenario"] == "scenario1"]
    assert [r["seed"] for r in mine] == ["0", "1", "2", "all"]
    assert [float(r["success_pct"]) for r in mine] == [100.0, 50.0, 0.0, 50.0]
    assert float(mine[-1]["success_low"]) == lo and mine[-1]["trials"] == "30"
    # One seed: Wilson's interval (7 of 10: [39.7, 89.2] %).
    one = cell_from_trials(np.arange(10) < 7, np.ones(10), np.ones(10))
    assert [round(x, 1) for x in one.success_ci] == [39.7, 89.2]


def test_ladder_block_beneath_the_papers_rows_never_mixed():
    from halo_jax.benchmark.table import LADDER_READS

    succ = np.zeros((2, 4), bool)
    succ[0, :3] = True
    cell = cell_from_trials(succ, np.ones((2, 4)), np.ones((2, 4)))
    one = cell_from_trials(np.array([1, 1, 0, 0], bool), np.ones(4), np.ones(4))
    ours = {"scenario1": {"halo_iql": cell, "bc": cell, "oracle_dwa": one}, "scenario2": {"bc": cell}}
    md = to_markdown(ours)
    lines = md.splitlines()
    start = next(i for i, l in enumerate(lines) if "Diagnostic ladder" in l)
    paper_part, ladder_part = "\n".join(lines[:start]), "\n".join(lines[start:])
    assert "BC (diagnostic)" not in paper_part and "HALO + IQL |" in paper_part
    rows = [l for l in lines[start:] if l.startswith("| ") and "diagnostic" in l.lower() and "Reads" not in l]
    assert len(rows) == 3  # bc and oracle_dwa in scenario 1, bc in scenario 2, in that order
    assert "BC (diagnostic)" in rows[0] and "Oracle + DWA" in rows[1] and rows[2].startswith("| Scenario 2")
    assert LADDER_READS["oracle_dwa"] in rows[1] and "PRIVILEGED" in rows[1]  # it says what it reads
    # 3 of 8 successes over 2 seeds x 4 trials; one "seed" for the oracle: Wilson's interval.
    assert f"| 38 [{cell.success_ci[0]:.0f}, {cell.success_ci[1]:.0f}] |" in rows[0] and rows[0].endswith("| 2 x 4 |")
    assert rows[1].endswith("| 1 x 4 |") and "| 50 [15, 85] |" in rows[1]
    assert "Oracle" not in paper_part and "BC" in ladder_part
    table = list(csv.DictReader(io.StringIO(to_csv(ours))))
    blocks = [r["block"] for r in table]
    first_diag = blocks.index("diagnostic")
    assert set(blocks[:first_diag]) == {"paper"} and set(blocks[first_diag:]) == {"diagnostic"}
    diag = [(r["scenario"], r["method"], r["seed"]) for r in table[first_diag:]]
    assert diag == [("scenario1", "bc", "0"), ("scenario1", "bc", "1"), ("scenario1", "bc", "all"),
                    ("scenario1", "oracle_dwa", "0"), ("scenario1", "oracle_dwa", "all"),
                    ("scenario2", "bc", "0"), ("scenario2", "bc", "1"), ("scenario2", "bc", "all")]
    assert all(r["paper_success_pct"] == "" for r in table[first_diag:])
    assert [float(r["success_pct"]) for r in table[first_diag:first_diag + 3]] == [75.0, 0.0, 37.5]


def test_continuous_frechet_column_beside_the_discrete_one():
    from halo_jax.benchmark.table import CSV_FIELDS

    fr = np.array([[1.0, 2.0, 3.0, 4.0]])
    cont = np.array([[0.5, 1.5, 2.5, 3.5]])
    cell = cell_from_trials(np.ones((1, 4), bool), np.ones((1, 4)), fr, cont)
    assert cell.frechet == 2.5 and cell.frechet_cont == 2.0 and cell.per_seed_frechet_cont == (2.0,)
    lo, hi = cell.frechet_cont_ci
    assert 0.5 <= lo < 2.0 < hi <= 3.5
    row = next(l for l in to_markdown({"scenario1": {"dwa": cell}}).splitlines() if "DWA (†)" in l)
    # discrete, then continuous, then the paper's (continuous by its definition)
    assert f"| 2.500 [{cell.frechet_ci[0]:.3f}, {cell.frechet_ci[1]:.3f}] | 2.000 [{lo:.3f}, {hi:.3f}] | 1.677 |" in row
    rows = list(csv.DictReader(io.StringIO(to_csv({"scenario1": {"dwa": cell}}, robot="husky"))))
    mine = [r for r in rows if r["method"] == "dwa" and r["scenario"] == "scenario1"]
    assert [float(r["frechet_cont_m"]) for r in mine] == [2.0, 2.0] and float(mine[-1]["frechet_cont_low"]) == lo
    assert {r["robot"] for r in rows} == {"husky"} and CSV_FIELDS[0] == "robot"
    # No continuous distances given: the column says so ("–", empty in the CSV).
    bare = cell_from_trials(np.ones(4, bool), np.ones(4), np.ones(4))
    assert np.isnan(bare.frechet_cont) and bare.frechet_cont_ci is None
    row = next(l for l in to_csv({"scenario1": {"dwa": bare}}).splitlines() if l.startswith(",scenario1,dwa,all"))
    assert row.endswith(",,,")
    try:
        cell_from_trials(np.ones(4, bool), np.ones(4), np.ones(4), np.ones(3))
    except ValueError as err:
        assert "continuous Frechet" in str(err)
    else:
        raise AssertionError("a mis-shaped continuous column was accepted")


def test_two_robot_tables_headline_first_with_robot_column():
    from halo_jax.benchmark.table import tables_csv, tables_markdown

    husky = {"scenario1": {"dwa": MethodResult(40.0, 1.2, 2.0, 10, frechet_cont=1.9)}}
    jackal = {"scenario1": {"dwa": MethodResult(70.0, 1.1, 0.9, 10, frechet_cont=0.8)}}
    md = tables_markdown({"husky": husky, "jackal": jackal}, train_robot="jackal", frechet_err_m=0.1)
    h, j = md.index("Headline: trained on Jackal drives, driven by the Clearpath Husky"), \
        md.index("Evaluated on the training robot: Clearpath Jackal")
    assert h < j and md.count("| Scenario | Method |") == 2
    assert md.index("| 40 | 80 | 1.200 | 1.043 | 2.000 | 1.900 | 1.677 |") < j < md.index("| 70 | 80 |")
    # The reference-path note: ours vs the expert, the paper's vs a teleoperator; the bound.
    assert "privileged expert's path" in md and "teleoperator" in md and "within 0.1 m" in md
    rows = list(csv.DictReader(io.StringIO(tables_csv({"husky": husky, "jackal": jackal}))))
    assert len(rows) == 2 * 20 and [r["robot"] for r in rows] == ["husky"] * 20 + ["jackal"] * 20
    dwa = [(r["robot"], float(r["success_pct"]), float(r["frechet_cont_m"])) for r in rows
           if r["method"] == "dwa" and r["scenario"] == "scenario1"]
    assert dwa == [("husky", 40.0, 1.9), ("jackal", 70.0, 0.8)]
