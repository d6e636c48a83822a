"""The input checks of the scripts under experiments/ (their full runs are documented in docs/)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_grid_augmentation_without_a_finished_run_is_one_line_exit_2(tmp_path):
    run = tmp_path / "not_a_run"
    run.mkdir()
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "grid_augmentation.py"), "--run", str(run),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "reward.msgpack" in lines[0] and "halo-jax benchmark" in lines[0]
    assert not (tmp_path / "out").exists()


def _variant(*args):
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "preset_variant.py"), *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_preset_variant_bad_input_is_one_line_exit_2(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for args, needle in ((["--expert-drives", "0", "--out", tmp_path / "o"], "--expert-drives"),
                         (["--danger-drives", "two", "--out", tmp_path / "o"], "--danger-drives"),
                         (["--preset", "nope", "--out", tmp_path / "o"], "nope"),
                         (["--encoder", "dinov2_vits14", "--out", tmp_path / "o"], "--encoder"),
                         (["--policy-steps", "7", "--out", tmp_path / "o"], "--steps"),
                         (["--out", afile], str(afile))):
        p = _variant(*args)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], (args, p.stderr)
        assert "Traceback" not in p.stderr
    assert not (tmp_path / "o").exists() and afile.read_text() == "keep me"


def test_halo_dwa_influence_bad_input_is_one_line_exit_2(tmp_path):
    """No finished run, or a robot the run did not drive: one line naming it, exit 2 (the
    drive itself: test_benchmark_pipeline's test on the tiny run)."""
    script = str(ROOT / "experiments" / "halo_dwa_influence.py")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "manifest.json").write_text("{not json")
    (tmp_path / "half" / "eval").mkdir()
    for name in ("results.json", "worlds.npz"):
        (tmp_path / "half" / "eval" / name).write_text("{}")
    for args, needle in ((["--run", tmp_path / "none"], "manifest.json: missing"),
                         (["--run", tmp_path / "half"], "manifest.json: not a benchmark run"),
                         (["--run", tmp_path / "half", "--nope"], "--nope"),
                         (["--run", tmp_path / "half", "--lambda-halo", "-1"], "--lambda-halo"),
                         (["--run", tmp_path / "half", "--lambda-halo", "nan"], "--lambda-halo")):
        p = subprocess.run([sys.executable, script, *map(str, args)], capture_output=True, text=True, timeout=120)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], (args, p.stderr)
        assert "Traceback" not in p.stderr
