"""Atomic file writes shared by every stage that leaves files behind.

A reader never sees a half-written file: each writer fills a temporary file in the target's
directory and `os.replace`s it, removing the temporary on any failure.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import uuid
from pathlib import Path

from halo_jax.errors import InputError

__all__ = ["read_input_bytes", "atomic_write_bytes", "atomic_write_text", "write_jsonl", "save_figure", "atomic_save_npy",
           "temp_dir_beside", "remove_stale_temporaries", "locked", "Busy"]


def read_input_bytes(path, expected: str, *, missing: str = "not found") -> bytes:
    """The bytes of an input file, or one InputError line naming it: a directory (`expected`
    says what should be there), missing (`missing`), or unreadable (the OS's reason)."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected {expected}")
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {missing}") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from None


def atomic_write_bytes(path, data: bytes, *, fsync: bool = False) -> Path:
    """Write `data` to `path` atomically (parent directories are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path, text: str, *, fsync: bool = False) -> Path:
    """Write UTF-8 `text` to `path` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def write_jsonl(path, rows) -> Path:
    """Write one JSON object per line, atomically."""
    return atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def save_figure(fig, path, *, dpi: int = 90, close: bool = True, **savefig_kwargs) -> Path:
    """Save a matplotlib figure as PNG atomically (and close it)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kwargs)
    if close:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_save_npy(path, array) -> Path:
    """`np.save` to `path` atomically (a unique temporary beside it, 0644, removed on failure)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def temp_dir_beside(path, tag: str = "tmp") -> Path:
    """A fresh hidden directory `.<name>.<tag>-<pid>-<random>` beside `path` (same filesystem, so
    a rename into place is atomic). The pid in the name lets `remove_stale_temporaries` tell a
    crashed writer's leftovers from a live writer's."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    os.chmod(tmp, 0o755)
    return tmp


_TEMP_NAME = re.compile(r"\..+\.(?:tmp|old)-(\d+)-[0-9a-f]{8}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(directory) -> list[Path]:
    """Remove the `temp_dir_beside` directories (and files) in `directory` whose writer process
    is gone (killed mid-write); returns what was removed. Live writers' temporaries are kept."""
    removed = []
    directory = Path(directory)
    if not directory.is_dir():
        return removed
    for child in directory.iterdir():
        m = _TEMP_NAME.fullmatch(child.name)
        if not m or int(m.group(1)) == os.getpid() or _alive(int(m.group(1))):
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)
        removed.append(child)
    return removed


class Busy(Exception):
    """`locked(path)` found the lock held by another process."""


@contextlib.contextmanager
def locked(path, *, wait: bool = False):
    """Hold an exclusive `fcntl.flock` on the directory `path` (no lock file is created).

    Raises `Busy` at once when another process holds it, unless `wait`. The lock goes with the
    process, so a killed holder never leaves it stuck."""
    import fcntl

    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise Busy(str(path)) from None
        yield
    finally:
        os.close(fd)  # closing releases the lock
