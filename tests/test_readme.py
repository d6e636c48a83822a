"""README.md's "pipeline on real bags" block, run as a user would: every command, in order, as
written, in a fresh folder, each with bash (so the README's loops and quoting are what runs).

The commands are read from the fenced block after the `<!-- readme-test ... -->` marker, so the
README and this test cannot drift apart. Two commands are not run exactly as written:

- the one that serves the annotation page (its line says `# serves http://...`) is started,
  asked for its state over HTTP and stopped with Ctrl-C (SIGINT), as a user would;
- step 7, the benchmark, is the shipped simulator's whole pipeline: it runs with `--preset tiny`
  when HALO_README_BENCH=1 is set (minutes on 2 CPU cores; tests/test_benchmark_pipeline.py runs
  the same tiny pipeline in the suite), else its arguments are parsed and its preset checked.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKER = "<!-- readme-test"


def readme_commands(text: str) -> list[str]:
    """The command lines of the fenced block after the marker (comments and blanks dropped)."""
    at = text.index(MARKER)
    block = re.search(r"```bash\n(.*?)```", text[at:], re.S)
    assert block, "no ```bash block after the readme-test marker"
    return [ln.strip() for ln in block.group(1).splitlines() if ln.strip() and not ln.strip().startswith("#")]


def test_readme_block_is_found_and_complete():
    text = (ROOT / "README.md").read_text()
    assert text.count(MARKER) == 1
    cmds = readme_commands(text)
    # The seven steps of the section, in order (the test below runs them).
    order = ["make_scand_like_bags.py", "halo-jax extract", "halo-jax annotate", "halo-jax features",
             "halo-jax train-reward", "sweep_reward.py", "halo-jax export-reward", "halo-jax show-reward",
             "halo-jax train-policy", "halo-jax benchmark"]
    pos = [next(i for i, c in enumerate(cmds) if key in c) for key in order]
    assert pos == sorted(pos)
    assert sum("# serves http://" in c for c in cmds) == 1


def _sandbox(tmp: Path) -> dict:
    """A folder where `.venv/bin/python`, `python` and `halo-jax` are this interpreter with this
    tree's halo_jax, and data_tools/ and experiments/ are the repository's."""
    bin_dir = tmp / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    # Wrappers, not symlinks: a venv's interpreter finds its packages only under its own path.
    for name, args in (("python", ""), ("python3", ""), ("halo-jax", " -m halo_jax.cli")):
        (bin_dir / name).write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)}{args} \"$@\"\n")
        (bin_dir / name).chmod(0o755)
    for name in ("data_tools", "experiments"):
        (tmp / name).symlink_to(ROOT / name)
    env = dict(os.environ)
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env['PYTHONPATH']}" if env.get("PYTHONPATH") else str(ROOT)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["MPLBACKEND"] = "Agg"
    return env


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _serve_and_stop(cmd: str, cwd: Path, env: dict) -> dict:
    """Start the serving command, read /api/state from the URL it prints, stop it with SIGINT."""
    port = re.search(r"http://127\.0\.0\.1:(\d+)", cmd)
    if port and not _port_free(int(port.group(1))):
        cmd = cmd.split("#")[0].strip() + " --port 0"  # another process holds the default port
    # Started from a background job (`make test &`) the server inherits SIGINT ignored; it sets
    # its own handler (halo_jax.commands.annotate), so SIGINT below stops it all the same.
    proc = subprocess.Popen(["bash", "-c", f"exec {cmd}"], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        url, lines, deadline = None, [], time.time() + 120
        while url is None and time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"open (http://\S+?)/ ", line)
            url = m.group(1) if m else None
        assert url, f"no URL printed: {''.join(lines)}{proc.stderr.read() if proc.poll() is not None else ''}"
        with urllib.request.urlopen(f"{url}/api/state", timeout=30) as r:
            state = json.loads(r.read())
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
        return state
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_readme_pipeline_runs_as_written(tmp_path):
    cmds = readme_commands((ROOT / "README.md").read_text())
    env = _sandbox(tmp_path)
    log = []
    for cmd in cmds:
        if "# serves http://" in cmd:
            state = _serve_and_stop(cmd, tmp_path, env)
            assert state["num_frames"] > 0 and state["camera"] == "jackal"
            continue
        if cmd.startswith("halo-jax benchmark"):
            argv = shlex.split(cmd)[1:]
            if os.environ.get("HALO_README_BENCH") == "1":
                argv = [a if a != "demo" else "tiny" for a in argv]
                argv = [a.replace("results/demo", "results/tiny") for a in argv]
                cmd = shlex.join(["halo-jax", *argv])
            else:
                from halo_jax.benchmark.presets import get_preset
                from halo_jax.cli import build_parser

                args = build_parser().parse_args(argv)
                assert get_preset(args.preset) and get_preset("tiny")
                continue
        t0 = time.perf_counter()
        r = subprocess.run(["bash", "-c", f"set -e -o pipefail\n{cmd}"], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=900)
        log.append((cmd, time.perf_counter() - t0))
        assert r.returncode == 0, f"{cmd}\nexit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
        assert "Traceback" not in r.stderr, r.stderr

    # What the steps promise, checked on disk.
    episodes = sorted(p for p in (tmp_path / "episodes").iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(episodes) == 8
    for ep in episodes:
        assert (ep / "answers.json").is_file()
        meta = json.loads((ep / "features.json").read_text())
        assert meta["complete"] and meta["encoder"] == "patchproj" and meta["dtype"] == "float16"
    assert (tmp_path / "runs" / "reward" / "metrics.jsonl").stat().st_size > 0
    assert (tmp_path / "runs" / "sweep" / "sweep.csv").is_file()
    assert (tmp_path / "reward.msgpack").stat().st_size > 0
    assert (tmp_path / "frames.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((tmp_path / "runs" / "iql_halo").glob("policy_seed*.msgpack"))
    print("\n".join(f"{dt:6.1f} s  {c[:90]}" for c, dt in log))



def test_scan_answers_rule_by_hand(load_script):
    """The stand-in annotator of step 2 (data_tools/scan_answers.py), on hand-made scans."""
    import numpy as np

    mod = load_script("data_tools/scan_answers.py")
    angles = np.radians([-45.0, 0.0, 45.0, 180.0])  # right, ahead, left, behind
    ranges = np.array([[3.0, 3.0, 3.0, 0.1],     # open: all but danger (behind does not count)
                       [0.5, 3.0, 3.0, 9.0],     # wall on the right
                       [3.0, 0.3, 0.8, 9.0],     # obstacle ahead: danger, no accelerate, no left
                       [np.nan] * 4])            # no scan: unanswered
    answered, ans = mod.scan_answers(ranges, angles, np.array([1.0, 1.0, 0.0, 1.0]))
    assert answered.tolist() == [True, True, True, False]
    assert ans.astype(int).tolist() == [[1, 1, 1, 1, 0], [1, 0, 1, 1, 0], [0, 1, 0, 0, 1], [0, 0, 0, 0, 0]]
    assert mod.answers_csv(answered[:1], ans[:1]).splitlines() == [
        "frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega", "0,1,1,1,1,0,,"]
