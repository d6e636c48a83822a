import json
import re

import numpy as np
import pytest

from halo_jax.cli import COMMAND_MODULES, build_parser, main


def test_help_lists_registered_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ["grid", "grid-demo", "bench"]:
        assert cmd in out
    # Every listed module registers at least one parser and nothing crashes on import.
    assert len(build_parser()._subparsers._group_actions[0].choices) >= len(COMMAND_MODULES)


# The workload runs 17 calls of 25,600 masks: unoptimised, that takes ~10 s; optimised ~1 s.
@pytest.mark.usefixtures("xla_optimized_test")
def test_bench_masks_json(capsys):
    assert main(["bench", "masks", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(result) >= {"workload", "value", "unit", "shapes", "device", "jax_version"}
    assert result["workload"] == "masks" and result["unit"] == "masks/s" and result["value"] > 0
    assert result["shapes"]["actions"] == [1024, 25, 2]


def test_bench_unknown_workload_is_exit_2(capsys):
    assert main(["bench", "no-such-workload"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no-such-workload" in err


@pytest.mark.parametrize("argv,needle", [
    ([], "required: COMMAND"),
    (["no-such-command"], "invalid choice: 'no-such-command'"),
    (["features", "--batch", "x", "ep"], "argument --batch: invalid int value: 'x'"),
    (["presets", "paper", "--no-such-flag"], "unrecognized arguments: --no-such-flag"),
    (["features", "ep", "--pos-interp", "sideways"], "argument --pos-interp: invalid choice"),
])
def test_usage_errors_are_one_line_exit_2(bad_input, argv, needle):
    """argparse's own errors: one line naming the argument and pointing at --help, no usage block."""
    line = bad_input.check(argv, match=re.escape(needle))
    assert line.startswith("halo-jax") and line.endswith("--help)")


def test_grid_table_and_bad_answers(capsys):
    assert main(["grid", "--v", "1.0", "--omega", "0.0", "--answers", "RD"]) == 0
    out = capsys.readouterr().out
    assert "lambda=3.000" in out
    assert main(["grid", "--answers", "LZ"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--answers" in err and "Z" in err


def test_grid_demo_writes_figures(tmp_path, capsys):
    import cv2

    assert main(["grid-demo", "--out", str(tmp_path)]) == 0
    for name in ["preferences.png", "masks_straight.png", "masks_turning.png", "summary.json"]:
        assert (tmp_path / name).stat().st_size > 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    no_left = summary["patterns"]["no left turn"]
    assert no_left["lambda"] == pytest.approx(4.0)
    assert no_left["mass"]["left"] <= 0.05 + 1e-5
    danger = summary["patterns"]["danger (corrective action)"]
    assert danger["lambda"] == pytest.approx(-1 / 3)
    assert danger["ranking_top5"][0] == pytest.approx(summary["corrective"], abs=1e-6)
    img = cv2.imread(str(tmp_path / "preferences.png"))
    assert img is not None and img.shape[0] > 400 and np.std(img) > 10
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary files left behind
