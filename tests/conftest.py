"""Shared test setup: small, deterministic, CPU-only.

Compilation dominates this suite on a 2-core CPU, so it runs on two xdist workers (pyproject's
addopts) and shares one persistent XLA compilation cache between the workers and the
subprocesses some tests start: the same jitted function built in several tests compiles once.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
_CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

import jax  # noqa: E402
from hypothesis import settings  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True, database=None)
settings.load_profile("ci")


# --- bad input: one line, exit 2, no traceback, nothing written, inputs unchanged -------------

import hashlib  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402


def tree_digest(path) -> str:
    """A digest of a file or a whole directory tree (names, modes and bytes); 'absent' if missing."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return "absent"
    h = hashlib.sha256()
    items = [path] if path.is_file() else sorted(p for p in path.rglob("*"))
    for p in items:
        h.update(str(p.relative_to(path) if p != path else ".").encode())
        h.update(str(p.stat().st_mode).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


class BadInputChecker:
    """Run one `halo-jax` command that must refuse its input, and check how it refused.

    `check(argv, inputs=[...], outputs=[...], match=REGEX)`: exit code 2; stderr is exactly one
    line, it matches `match` (the file or field it names) and holds no traceback; every path in
    `inputs` is byte-for-byte unchanged; every path in `outputs` is as it was before (absent if
    it was absent). In-process by default (fast); `subprocess=True` for crashes that would take
    the test process down (segfaults) or need a fresh interpreter.
    """

    def __init__(self, capsys):
        self.capsys = capsys

    def check(self, argv, *, inputs=(), outputs=(), match=None, subprocess_run=False, cwd=None,
              timeout=120) -> str:
        argv = [str(a) for a in argv]
        before = {str(p): tree_digest(p) for p in (*inputs, *outputs)}
        if subprocess_run:
            r = subprocess.run([sys.executable, "-m", "halo_jax.cli", *argv], capture_output=True,
                               text=True, cwd=cwd, timeout=timeout)
            code, err = r.returncode, r.stderr
        else:
            from halo_jax.cli import main
            self.capsys.readouterr()
            try:
                code = main(argv)
            except SystemExit as e:  # argparse errors
                code = e.code
            err = self.capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2, f"exit {code}, stderr:\n{err}"
        assert "Traceback" not in err, err
        assert len(lines) == 1, f"expected one stderr line, got {len(lines)}:\n{err}"
        if match is not None:
            assert re.search(match, lines[0]), f"{lines[0]!r} does not match {match!r}"
        for p, d in before.items():
            assert tree_digest(p) == d, f"{p} changed"
        return lines[0]


@pytest.fixture
def bad_input(capsys) -> BadInputChecker:
    """`bad_input.check(argv, inputs=..., outputs=..., match=...)`: see BadInputChecker."""
    return BadInputChecker(capsys)
