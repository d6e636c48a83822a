"""Crashes and concurrency of extract and features, with real processes: stale temporaries of a
killed run are cleaned and never read as episodes; a second writer of the same --out or episode
is refused with one line (exit 2) while the first holds its lock."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np

from halo_jax.data.bagwrite import write_scand_like_bag
from halo_jax.data.episode import is_episode, write_episode

HOLD = """
import sys, time
from halo_jax.io import locked
with locked(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _hold(path):
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def _cli(*argv, timeout=300):
    return subprocess.run([sys.executable, "-m", "halo_jax.cli", *map(str, argv)], capture_output=True,
                          text=True, timeout=timeout)


def _episode(path, t=3):
    return write_episode(path, stamps=np.arange(t) * 0.2, pose=np.zeros((t, 3)), v=np.ones(t),
                         omega=np.zeros(t), images=[np.full((48, 64, 3), 90 + 20 * i, np.uint8) for i in range(t)])


def test_stale_temporary_is_no_episode_and_extract_cleans_it(tmp_path):
    bag = write_scand_like_bag(tmp_path / "bags" / "d_Jackal.bag", seconds=2.0, image_gap=(9, 9))
    out = tmp_path / "eps"
    r = _cli("extract", bag, "--out", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    # A kill during the final rename leaves the finished episode under its temporary name.
    stale = out / f".d_Jackal_seg00.tmp-{_dead_pid()}-0123abcd"
    shutil.copytree(out / "d_Jackal_seg00", stale)
    live = out / f".other.tmp-{subprocess.os.getpid()}-0123abcd"  # a live writer's: kept
    live.mkdir()
    assert not is_episode(stale)
    r = _cli("features", out, "--encoder", "patchproj", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "1 episode(s)" in r.stdout and not (stale / "features.json").exists()
    r = _cli("features", stale, "--encoder", "patchproj", "--no-progress")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    r = _cli("extract", bag, "--out", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    assert not stale.exists() and live.exists()


def test_second_extract_into_a_busy_out_is_refused(tmp_path):
    bag = write_scand_like_bag(tmp_path / "bags" / "d_Jackal.bag", seconds=2.0, image_gap=(9, 9))
    out = tmp_path / "eps"
    out.mkdir()
    holder = _hold(out)
    try:
        r = _cli("extract", bag, "--out", out, "--force", "--no-progress")
    finally:
        holder.kill()
        holder.wait()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr
    assert f"--out: {out} is in use by another `halo-jax extract`" in lines[0]
    assert list(out.iterdir()) == []
    # Two real extracts at once: each either finishes or is refused, and the result is whole.
    procs = [subprocess.Popen([sys.executable, "-m", "halo_jax.cli", "extract", str(bag), "--out", str(out),
                               "--force", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert any(code == 0 for code, _ in results)
    for code, err in results:
        assert code == 0 or (code == 2 and "is in use by another" in err and len(err.strip().splitlines()) == 1)
    assert [p.name for p in sorted(out.iterdir()) if is_episode(p)] == ["d_Jackal_seg00"]


def test_second_features_on_a_busy_episode_is_refused(tmp_path):
    ep = _episode(tmp_path / "ep")
    holder = _hold(ep)
    try:
        r = _cli("features", ep, "--encoder", "patchproj", "--no-progress")
    finally:
        holder.kill()
        holder.wait()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr
    assert "another `halo-jax features` is writing this episode's features" in lines[0]
    assert not (ep / "features.json").exists() and not (ep / "features.partial.npy").exists()
    # Two real runs at once: every run that exits 0 leaves complete features.
    procs = [subprocess.Popen([sys.executable, "-m", "halo_jax.cli", "features", str(ep), "--encoder", "patchproj",
                               "--batch", "1", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert any(code == 0 for code, _ in results)
    for code, err in results:
        assert code == 0 or (code == 2 and "another `halo-jax features`" in err and len(err.strip().splitlines()) == 1)
    assert json.loads((ep / "features.json").read_text())["complete"]
    assert not list(ep.glob(".features*"))
