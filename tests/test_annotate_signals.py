"""`halo-jax annotate` stops cleanly on SIGINT and SIGTERM, even when started with SIGINT ignored
(as a script's background job starts it): exit 0, the "stopped" line, the episode's lock freed."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request

import pytest


def _serve(episode, ignore_int: bool):
    # `trap '' INT` makes the shell ignore SIGINT; `exec` hands that disposition to the server.
    trap = "trap '' INT; " if ignore_int else ""
    cmd = f"{trap}exec {sys.executable} -m halo_jax.cli annotate {episode} --port 0"
    proc = subprocess.Popen(["bash", "-c", cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})
    deadline, url = time.time() + 120, None
    while url is None and time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        m = re.search(r"open (http://\S+?)/ ", line)
        url = m.group(1) if m else None
    assert url, proc.stderr.read() if proc.poll() is not None else "no URL printed"
    with urllib.request.urlopen(f"{url}/api/state", timeout=30) as r:
        assert r.status == 200
    return proc


@pytest.mark.parametrize("sig,ignore_int", [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_server_stops_cleanly(tmp_path, train_data, sig, ignore_int):
    episode = train_data.make_episode(tmp_path, "e0", t=3, seed=1)
    proc = _serve(episode, ignore_int)
    try:
        proc.send_signal(sig)
        assert proc.wait(timeout=60) == 0
        assert "stopped; answers are in" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    # The lock is released: a second server on the same episode starts.
    again = _serve(episode, False)
    again.send_signal(signal.SIGINT)
    assert again.wait(timeout=60) == 0
