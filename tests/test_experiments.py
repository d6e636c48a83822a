"""experiments/grid_augmentation.py's input checks (its full run is documented in docs/rl.md)."""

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
