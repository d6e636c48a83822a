"""experiments/policy_experiments.py and experiments/lowlight_features.py: bad input is one stderr
line and exit code 2, nothing written (their full runs are documented in docs/benchmark.md; each
script's `--help` from the command line: test_experiments.py)."""

import json

import pytest


@pytest.mark.parametrize("script", ["policy_experiments.py", "lowlight_features.py"])
def test_no_run_directory_is_one_line_exit_2(tmp_path, script, bad_input):
    out = tmp_path / "out.jsonl"
    bad_input.check(["--run", tmp_path / "missing", *(["--out", out] if script.startswith("policy") else [])],
                    script=f"experiments/{script}", outputs=[out], match="index.json")


def test_bad_flag_values_are_one_line_exit_2(tmp_path, bad_input):
    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    (run / "episodes" / "index.json").write_text(json.dumps({"episodes": []}))
    out = tmp_path / "out.jsonl"
    for args, word in ((["--hold-frames", "9", "3"], "hold_frames"), (["--preset", "nope"], "--preset"),
                       (["--algo", "td3bc", "--beta", "2"], "--beta")):
        bad_input.check(["--run", run, "--out", out, *args], script="experiments/policy_experiments.py",
                        inputs=[run], outputs=[out], match=word)
