"""An episode's answer files: the write-ahead log, the write lock, the server lock, the live store.

File layout: the `halo_jax.data.answers` package docstring; the format itself is
`halo_jax.data.answers.codec`.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from halo_jax.data.answers.codec import (
    DANGER, MAX_FRAMES, Answers, _is_int, _parse_corrective, answers_from_json, answers_to_json,
    loads_json, read_json_file, validate_answers)
from halo_jax.errors import InputError
from halo_jax.io import atomic_write_text

__all__ = ["ANSWERS_FILE", "LOG_FILE", "LOCK_FILE", "SESSION_LOCK_FILE", "read_answers", "write_answers",
           "compact_answers", "AnswerStore", "SessionLock"]

ANSWERS_FILE = "answers.json"
LOG_FILE = "answers.log.jsonl"
LOCK_FILE = "answers.lock"
SESSION_LOCK_FILE = "annotate.lock"

# ----------------------------------------------------------------------------- files

def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write_text(path: Path, text: str) -> None:
    """Durable atomic write (file fsynced, renamed, directory fsynced), mode 0644."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected the answers file")
    try:
        atomic_write_text(path, text, fsync=True)
    except PermissionError as err:
        raise InputError(f"{path}: cannot write ({err.strerror})") from None
    _fsync_dir(path.parent)


def _parse_log_entry(line: str, where: str) -> dict:
    e = loads_json(line, where)
    if not isinstance(e, dict):
        raise InputError(f"{where}: expected a JSON object")
    for key in ("seq", "num_frames", "frame"):
        if not _is_int(e.get(key)) or e[key] < 0:
            raise InputError(f"{where}.{key}: expected a non-negative integer, got {e.get(key)!r}")
    if e["num_frames"] > MAX_FRAMES:
        raise InputError(f"{where}.num_frames: {e['num_frames']} exceeds {MAX_FRAMES}")
    ans = e.get("answers")
    if ans is not None and (not isinstance(ans, list) or len(ans) != 5
                            or not all(isinstance(a, bool) for a in ans)):
        raise InputError(f"{where}.answers: expected null or a list of 5 booleans")
    corr = _parse_corrective(e.get("corrective"), f"{where}.corrective")
    if corr is not None and not (ans is not None and ans[DANGER]):
        raise InputError(f"{where}.corrective: set but danger is not")
    e["corrective"] = corr
    return e


def _read_log(path: Path, start: int = 0) -> tuple[list[dict], int]:
    """Entries of the log from byte offset `start`; returns (entries, end offset of the last full line)."""
    entries: list[dict] = []
    try:
        with open(path, "rb") as f:
            f.seek(start)
            data = f.read()
    except FileNotFoundError:
        return entries, start
    except OSError as err:  # a directory in its place, no permission
        raise InputError(f"{path}: cannot read the answers log ({err.strerror})") from None
    end = start
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break  # a line cut short by a crash: not yet written, ignore
        raw = data[pos:nl]
        pos = nl + 1
        if raw.strip():
            where = f"{path}: entry at byte {start + (pos - len(raw) - 1)}"
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise InputError(f"{where}: not UTF-8 text") from None
            entries.append(_parse_log_entry(line, where))
        end = start + pos
    return entries, end


def _apply_entry(state: Answers, e: dict, where: str) -> None:
    t = len(state)
    if e["num_frames"] != t:
        raise InputError(f"{where}: num_frames {e['num_frames']} does not match {t}")
    i = e["frame"]
    if i >= t:
        raise InputError(f"{where}: frame {i} out of range [0, {t})")
    if e["answers"] is None:
        state.answered[i] = False
        state.answers[i] = False
        state.corrective[i] = np.nan
    else:
        state.answered[i] = True
        state.answers[i] = e["answers"]
        state.corrective[i] = np.nan if e["corrective"] is None else e["corrective"]


def _load(episode_dir: Path, num_frames: int | None) -> tuple[Answers | None, int, int]:
    """(answers or None when nothing stored, last seq, log byte offset after replay)."""
    episode_dir = Path(episode_dir)
    if not episode_dir.is_dir():
        raise InputError(f"{episode_dir}: not a directory")
    path = episode_dir / ANSWERS_FILE
    log_path = episode_dir / LOG_FILE
    state: Answers | None = None
    seq, offset = 0, 0
    if path.exists():
        state, header = answers_from_json(read_json_file(path), str(path))
        seq, offset = header["log_seq"], header["log_bytes"]
    log_size = log_path.stat().st_size if log_path.exists() else 0
    if offset > log_size:
        offset = 0  # the log was truncated or replaced: rescan it by seq
    entries, end = _read_log(log_path, offset)
    for e in entries:
        if e["seq"] <= seq:
            continue
        where = f"{log_path}: seq {e['seq']}"
        if state is None:
            state = Answers.empty(e["num_frames"])
        _apply_entry(state, e, where)
        seq = e["seq"]
    if state is not None and num_frames is not None and len(state) != num_frames:
        raise InputError(f"{path}: num_frames {len(state)} does not match the episode's {num_frames} frames")
    return state, seq, end


def read_answers(episode_dir, num_frames: int | None = None) -> Answers:
    """Read an episode's answers: answers.json with the log's newer entries replayed over it.

    Args:
      episode_dir: the episode directory.
      num_frames: the episode's frame count. When given, a stored count that differs is an error
        and a directory with no answers yet gives `Answers.empty(num_frames)`; when None, a
        directory with no answers is an error.
    Returns:
      Answers with answered (T,) bool, answers (T,5) bool, corrective (T,2) float32.
    Raises:
      InputError naming the file and field for a missing, corrupt or inconsistent file.
    """
    state, _, _ = _load(Path(episode_dir), num_frames)
    if state is None:
        if num_frames is None:
            raise InputError(f"{Path(episode_dir) / ANSWERS_FILE}: not found (the episode has no answers yet)")
        return Answers.empty(num_frames)
    return state


class _FileLock:
    """fcntl.flock on the episode's answers.lock (a no-op where fcntl is missing)."""

    def __init__(self, episode_dir: Path):
        self.path = Path(episode_dir) / LOCK_FILE
        self._fd = None

    def __enter__(self):
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:  # read-only episode, a directory in its place
            raise InputError(f"{self.path}: cannot open the write lock ({err.strerror})") from None
        try:
            import fcntl
            fcntl.flock(self._fd, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - non-POSIX
            pass
        return self

    def __exit__(self, *exc):
        try:
            import fcntl
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        except ImportError:  # pragma: no cover
            pass
        os.close(self._fd)
        self._fd = None


def _log_size(episode_dir: Path) -> int:
    p = Path(episode_dir) / LOG_FILE
    return p.stat().st_size if p.exists() else 0


def write_answers(episode_dir, answers: Answers) -> None:
    """Write `answers` as the episode's answers.json, atomically.

    The stored answers become exactly `answers`: log entries already in answers.log.jsonl are
    marked as folded in (they are not replayed over what you wrote).
    """
    episode_dir = Path(episode_dir)
    if not episode_dir.is_dir():
        raise InputError(f"{episode_dir}: not a directory")
    answers = validate_answers(answers)
    with _FileLock(episode_dir):
        _, seq, _ = _load_log_tail_only(episode_dir)
        obj = answers_to_json(answers, log_seq=seq, log_bytes=_log_size(episode_dir))
        _atomic_write_text(episode_dir / ANSWERS_FILE, json.dumps(obj, separators=(",", ":")) + "\n")


def _load_log_tail_only(episode_dir: Path):
    """Last seq in the log (whatever answers.json says), without validating answers.json."""
    entries, end = _read_log(Path(episode_dir) / LOG_FILE, 0)
    seq = max((e["seq"] for e in entries), default=0)
    path = Path(episode_dir) / ANSWERS_FILE
    if path.is_file():
        try:
            obj = read_json_file(path)
            if isinstance(obj, dict) and _is_int(obj.get("log_seq")):
                seq = max(seq, obj["log_seq"])
        except InputError:
            pass  # being overwritten anyway
    return None, seq, end


def compact_answers(episode_dir, *, truncate_log: bool = False, num_frames: int | None = None) -> Answers:
    """Fold the log into answers.json (atomically); optionally empty the log afterwards.

    Returns the compacted answers. The sequence numbering continues after a truncation.
    """
    episode_dir = Path(episode_dir)
    with _FileLock(episode_dir):
        state, seq, end = _load(episode_dir, num_frames)
        if state is None:
            if num_frames is None:
                raise InputError(f"{episode_dir / ANSWERS_FILE}: not found (the episode has no answers yet)")
            state = Answers.empty(num_frames)
        log_path = episode_dir / LOG_FILE
        keep_bytes = 0 if truncate_log else end
        _atomic_write_text(episode_dir / ANSWERS_FILE,
                           json.dumps(answers_to_json(state, log_seq=seq, log_bytes=keep_bytes),
                                      separators=(",", ":")) + "\n")
        if truncate_log and log_path.exists():
            _atomic_write_text(log_path, "")
    return state



# ----------------------------------------------------------------------------- the server lock

class SessionLock:
    """The episode's annotate.lock, held for a whole annotation session: one server per episode.

    `acquire()` takes an exclusive, non-blocking ``fcntl.flock`` and records `owner` (a line such
    as "pid 123 on http://127.0.0.1:8765/") in the file; a second session on the same episode,
    in this process or another, gets an InputError naming the file and the holder. The kernel
    releases the lock when the holder dies, so a killed server never blocks the next one.
    """

    def __init__(self, episode_dir, owner: str = ""):
        self.path = Path(episode_dir) / SESSION_LOCK_FILE
        self.owner = owner or f"pid {os.getpid()}"
        self._fd: int | None = None

    def acquire(self) -> "SessionLock":
        try:
            import fcntl
        except ImportError:  # pragma: no cover - non-POSIX: no cross-process guard
            return self
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise InputError(f"{self.path}: cannot open the annotation lock ({err.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                holder = os.read(fd, 200).decode("utf-8", "replace").strip().splitlines()
            finally:
                os.close(fd)
            who = holder[0] if holder else "another process"
            raise InputError(f"{self.path}: the episode is already being annotated ({who}); "
                             "stop that server first") from None
        os.ftruncate(fd, 0)
        os.write(fd, (self.owner + "\n").encode("utf-8"))
        self._fd = fd
        return self

    def set_owner(self, owner: str) -> None:
        """Rewrite the holder line (e.g. once the server knows its port)."""
        self.owner = owner
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, (owner + "\n").encode("utf-8"), 0)

    def release(self) -> None:
        if self._fd is None:
            return
        import fcntl

        fd, self._fd = self._fd, None
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


# ----------------------------------------------------------------------------- the live store

class AnswerStore:
    """Crash-safe, lock-protected answers of one episode, as the annotation server keeps them.

    Every change is appended to answers.log.jsonl (fsync) and then answers.json is rewritten
    atomically, both under a thread lock and the episode's file lock. Changes another process
    made in the meantime are read from the log before each write, so two servers on one episode
    stay consistent.
    """

    def __init__(self, episode_dir, num_frames: int, *, source: str = "annotate",
                 compact_interval_s: float = 0.0):
        """Args:
          episode_dir: the episode directory.
          num_frames: T; stored answers with another count are an error.
          source: recorded in each log entry.
          compact_interval_s: rewrite answers.json at most this often (s; default 0: after every
            change). The log is durable either way; a positive value keeps holding a key down
            cheap on long episodes, and `flush()` (or the next change after the interval)
            brings answers.json up to date.
        """
        self.episode_dir = Path(episode_dir)
        self.num_frames = int(num_frames)
        self.source = source
        self.compact_interval_s = float(compact_interval_s)
        self._last_compact = -math.inf  # the first change compacts
        self._dirty = False
        self._lock = threading.Lock()
        with _FileLock(self.episode_dir):
            state, self._seq, self._offset = _load(self.episode_dir, self.num_frames)
        self._state = state if state is not None else Answers.empty(self.num_frames)

    def _catch_up(self) -> None:
        """Apply log entries appended by another process since we last looked (file lock held)."""
        log_path = self.episode_dir / LOG_FILE
        size = _log_size(self.episode_dir)
        if size == self._offset:
            return
        if size < self._offset:  # truncated by a compaction elsewhere: reload everything
            state, self._seq, self._offset = _load(self.episode_dir, self.num_frames)
            self._state = state if state is not None else Answers.empty(self.num_frames)
            return
        entries, self._offset = _read_log(log_path, self._offset)
        for e in entries:
            if e["seq"] > self._seq:
                _apply_entry(self._state, e, f"{log_path}: seq {e['seq']}")
                self._seq = e["seq"]

    def snapshot(self) -> Answers:
        """A copy of the current answers (including other processes' writes)."""
        with self._lock:
            with _FileLock(self.episode_dir):
                self._catch_up()
            return self._state.copy()

    def set_many(self, changes: Iterable[tuple[int, object, object]]) -> Answers:
        """Apply changes [(frame, answers (5,) bools or None to clear, corrective (v, omega) or None)].

        Validates all of them first (InputError, nothing written), then logs and compacts once.
        """
        parsed = []
        for frame, ans, corr in changes:
            if not _is_int(frame) and not isinstance(frame, np.integer):
                raise InputError(f"frame: expected an integer, got {frame!r}")
            frame = int(frame)
            if not 0 <= frame < self.num_frames:
                raise InputError(f"frame: {frame} out of range [0, {self.num_frames})")
            if ans is not None:
                ans = [bool(a) for a in ans]
                if len(ans) != 5:
                    raise InputError("answers: expected 5 booleans")
            corr = _parse_corrective(None if corr is None else list(corr), "corrective")
            if corr is not None and not (ans is not None and ans[DANGER]):
                raise InputError("corrective: set but danger is not")
            parsed.append((frame, ans, corr))
        if not parsed:
            return self.snapshot()
        with self._lock:
            with _FileLock(self.episode_dir):
                self._catch_up()
                now = time.time()
                lines = []
                for frame, ans, corr in parsed:
                    self._seq += 1
                    e = {"seq": self._seq, "time": round(now, 3), "num_frames": self.num_frames,
                         "frame": frame, "answers": ans,
                         "corrective": None if corr is None else list(corr), "source": self.source}
                    lines.append(json.dumps(e, separators=(",", ":")) + "\n")
                    _apply_entry(self._state, e, "change")
                log_path = self.episode_dir / LOG_FILE
                with open(log_path, "ab") as f:
                    if f.tell() > self._offset:
                        # A final line cut short by a crash (no writer holds the lock): drop it.
                        f.truncate(self._offset)
                        f.seek(self._offset)
                    f.write("".join(lines).encode("utf-8"))
                    f.flush()
                    os.fsync(f.fileno())
                    self._offset = f.tell()
                self._dirty = True
                if time.monotonic() - self._last_compact >= self.compact_interval_s:
                    self._compact_locked()
            return self._state.copy()

    def _compact_locked(self) -> None:
        obj = answers_to_json(self._state, log_seq=self._seq, log_bytes=self._offset)
        _atomic_write_text(self.episode_dir / ANSWERS_FILE, json.dumps(obj, separators=(",", ":")) + "\n")
        self._last_compact = time.monotonic()
        self._dirty = False

    def flush(self) -> None:
        """Rewrite answers.json now if changes are only in the log."""
        with self._lock:
            if not self._dirty:
                return
            with _FileLock(self.episode_dir):
                self._catch_up()
                self._compact_locked()

    def set(self, frame: int, answers, corrective=None) -> Answers:
        """Set one frame's answers (5 bools, or None to clear it) and corrective action."""
        return self.set_many([(frame, answers, corrective)])
