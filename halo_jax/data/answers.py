"""Answers to the five questions per frame: the format the annotation tool writes and the reward
dataset reads.

An episode directory holds (next to the episode's own files):

``answers.json``
    The compacted answers, written atomically (temp file, fsync, ``os.replace``). Schema, version 1::

        {
          "format": "halo-jax/answers",
          "version": 1,
          "num_frames": T,                      # frames in the episode
          "questions": ["left", "right", "decelerate", "accelerate", "danger"],
          "log_seq": N,                         # last log entry folded into this file (0: none)
          "log_bytes": B,                       # byte length of answers.log.jsonl at that entry
          "frames": [                           # answered frames only, ascending, unique
            {"frame": 0, "left": true, "right": false, "decelerate": true,
             "accelerate": true, "danger": false, "corrective": null},
            {"frame": 7, ..., "danger": true, "corrective": [0.3, -0.48]},  # (v m/s, omega rad/s)
            ...
          ]
        }

    ``corrective`` is ``null`` or two finite numbers, and may be non-null only where ``danger`` is
    true (a danger frame may still have ``null``: no corrective action picked).

``answers.log.jsonl`` (optional)
    The append-only log the annotation server writes before it rewrites ``answers.json``; one
    JSON object per line::

        {"seq": 12, "time": 1718000000.25, "num_frames": T, "frame": 5,
         "answers": [true, false, true, true, false] | null,   # null un-answers the frame
         "corrective": [v, omega] | null, "source": "annotate"}

    ``seq`` counts up by one per entry. Reading replays the entries after ``log_seq`` over
    ``answers.json``, so a process killed between the two writes loses nothing. A final line
    without its newline is a write cut short by a crash and is ignored; any other bad line is an
    error. ``compact_answers`` folds the log into ``answers.json`` (and can truncate it).

``answers.lock``
    An empty file locked with ``fcntl.flock`` around every write, so two servers (or two tabs on
    one server, which also holds a thread lock) cannot interleave writes.

In memory the answers are an `Answers`: ``answered (T,) bool``, ``answers (T,5) bool`` in the order
[left, right, decelerate, accelerate, danger] (all False where not answered) and
``corrective (T,2) float32`` (v, omega), NaN where none.

CSV import/export (``export_answers`` / ``import_answers`` by file extension): a header
``frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega`` and one row per
answered frame; booleans as 1/0 (true/false, yes/no also read), corrective columns empty where none.
JSON import/export uses the ``answers.json`` schema above.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from halo_jax.errors import InputError

__all__ = [
    "QUESTIONS",
    "ANSWERS_FILE",
    "LOG_FILE",
    "LOCK_FILE",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "Answers",
    "read_answers",
    "write_answers",
    "compact_answers",
    "answers_to_json",
    "answers_from_json",
    "answers_to_csv",
    "answers_from_csv",
    "export_answers",
    "import_answers",
    "AnswerStore",
]

QUESTIONS = ("left", "right", "decelerate", "accelerate", "danger")
DANGER = 4
ANSWERS_FILE = "answers.json"
LOG_FILE = "answers.log.jsonl"
LOCK_FILE = "answers.lock"
FORMAT_NAME = "halo-jax/answers"
FORMAT_VERSION = 1
CSV_HEADER = ("frame",) + QUESTIONS + ("corrective_v", "corrective_omega")


@dataclasses.dataclass(frozen=True)
class Answers:
    """Answers for one episode of T frames.

    Attributes:
      answered: (T,) bool, whether the frame has been answered.
      answers: (T,5) bool, [left, right, decelerate, accelerate, danger]; False where not answered.
      corrective: (T,2) float32 corrective reference action (v m/s, omega rad/s) the annotator
        picked for a danger frame; NaN where none.
    """

    answered: np.ndarray
    answers: np.ndarray
    corrective: np.ndarray

    @classmethod
    def empty(cls, num_frames: int) -> "Answers":
        """Nothing answered yet, for an episode of `num_frames` frames."""
        n = int(num_frames)
        return cls(np.zeros(n, bool), np.zeros((n, 5), bool), np.full((n, 2), np.nan, np.float32))

    def __len__(self) -> int:
        return int(self.answered.shape[0])

    @property
    def num_frames(self) -> int:
        return len(self)

    def first_unanswered(self) -> int | None:
        """Index of the first frame without an answer, or None when all are answered."""
        idx = np.flatnonzero(~self.answered)
        return int(idx[0]) if idx.size else None

    def copy(self) -> "Answers":
        return Answers(self.answered.copy(), self.answers.copy(), self.corrective.copy())


def validate_answers(answers: Answers, where: str = "answers") -> Answers:
    """Check shapes, dtypes and consistency; returns a normalised copy. Raises InputError."""
    if not isinstance(answers, Answers):
        raise InputError(f"{where}: expected an Answers, got {type(answers).__name__}")
    answered = np.asarray(answers.answered)
    ans = np.asarray(answers.answers)
    corr = np.asarray(answers.corrective)
    if answered.ndim != 1:
        raise InputError(f"{where}.answered: expected shape (T,), got {answered.shape}")
    t = answered.shape[0]
    if ans.shape != (t, 5):
        raise InputError(f"{where}.answers: expected shape ({t}, 5), got {ans.shape}")
    if corr.shape != (t, 2):
        raise InputError(f"{where}.corrective: expected shape ({t}, 2), got {corr.shape}")
    for name, arr in (("answered", answered), ("answers", ans)):
        if arr.dtype != bool:
            raise InputError(f"{where}.{name}: expected dtype bool, got {arr.dtype}")
    if not np.issubdtype(corr.dtype, np.floating):
        raise InputError(f"{where}.corrective: expected a float dtype, got {corr.dtype}")
    corr = corr.astype(np.float32)
    if np.isinf(corr).any():
        raise InputError(f"{where}.corrective: infinite value")
    if np.any(ans[~answered]):
        frame = int(np.flatnonzero(~answered & ans.any(axis=1))[0])
        raise InputError(f"{where}.answers: frame {frame} has answers but is not answered")
    nan = np.isnan(corr)
    half = nan[:, 0] != nan[:, 1]
    if half.any():
        raise InputError(f"{where}.corrective: frame {int(np.flatnonzero(half)[0])} has one NaN component")
    has = ~nan[:, 0]
    bad = has & ~(answered & ans[:, DANGER])
    if bad.any():
        raise InputError(f"{where}.corrective: frame {int(np.flatnonzero(bad)[0])} has a corrective "
                         "action but no danger answer")
    return Answers(answered.copy(), ans.copy(), corr.copy())


# ----------------------------------------------------------------------------- JSON (de)serialisation

def _frame_record(answers: Answers, i: int) -> dict:
    rec = {"frame": int(i)}
    for q, val in zip(QUESTIONS, answers.answers[i]):
        rec[q] = bool(val)
    c = answers.corrective[i]
    # float32 storage: 7 significant digits say it exactly enough, without float32 noise.
    rec["corrective"] = None if np.isnan(c[0]) else [float(f"{c[0]:.7g}"), float(f"{c[1]:.7g}")]
    return rec


def answers_to_json(answers: Answers, *, log_seq: int = 0, log_bytes: int = 0) -> dict:
    """The answers.json object (schema in the module docstring) for `answers`."""
    answers = validate_answers(answers)
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "num_frames": len(answers),
        "questions": list(QUESTIONS),
        "log_seq": int(log_seq),
        "log_bytes": int(log_bytes),
        "frames": [_frame_record(answers, int(i)) for i in np.flatnonzero(answers.answered)],
    }


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _parse_corrective(value, where: str):
    if value is None:
        return None
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise InputError(f"{where}: expected null or [v, omega] (two numbers), got {json.dumps(value)[:60]}")
    v, w = float(value[0]), float(value[1])
    if not (math.isfinite(v) and math.isfinite(w)):
        raise InputError(f"{where}: expected finite numbers, got {value}")
    return v, w


def answers_from_json(obj, source: str = "answers.json") -> tuple[Answers, dict]:
    """Parse an answers.json object. Returns (answers, header) with header = {log_seq, log_bytes}.

    Raises InputError naming `source` and the field on any problem.
    """
    if not isinstance(obj, dict):
        raise InputError(f"{source}: expected a JSON object at the top level")
    if obj.get("format") != FORMAT_NAME:
        raise InputError(f"{source}: format: expected {FORMAT_NAME!r}, got {obj.get('format')!r}")
    if obj.get("version") != FORMAT_VERSION:
        raise InputError(f"{source}: version: unsupported {obj.get('version')!r} (this reader knows {FORMAT_VERSION})")
    t = obj.get("num_frames")
    if not _is_int(t) or t < 0:
        raise InputError(f"{source}: num_frames: expected a non-negative integer, got {t!r}")
    qs = obj.get("questions", list(QUESTIONS))
    if list(qs) != list(QUESTIONS):
        raise InputError(f"{source}: questions: expected {list(QUESTIONS)}, got {qs!r}")
    header = {}
    for key in ("log_seq", "log_bytes"):
        val = obj.get(key, 0)
        if not _is_int(val) or val < 0:
            raise InputError(f"{source}: {key}: expected a non-negative integer, got {val!r}")
        header[key] = val
    frames = obj.get("frames")
    if not isinstance(frames, list):
        raise InputError(f"{source}: frames: expected a list")
    out = Answers.empty(t)
    for k, rec in enumerate(frames):
        where = f"{source}: frames[{k}]"
        if not isinstance(rec, dict):
            raise InputError(f"{where}: expected an object")
        i = rec.get("frame")
        if not _is_int(i) or not 0 <= i < t:
            raise InputError(f"{where}.frame: expected an integer in [0, {t}), got {i!r}")
        if out.answered[i]:
            raise InputError(f"{where}.frame: frame {i} listed twice")
        row = []
        for q in QUESTIONS:
            val = rec.get(q)
            if not isinstance(val, bool):
                raise InputError(f"{where}.{q}: expected true or false, got {val!r}")
            row.append(val)
        corr = _parse_corrective(rec.get("corrective"), f"{where}.corrective")
        if corr is not None and not row[DANGER]:
            raise InputError(f"{where}.corrective: set but danger is false")
        out.answered[i] = True
        out.answers[i] = row
        if corr is not None:
            out.corrective[i] = corr
    return out, header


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
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def _read_json_file(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not UTF-8 text ({err.reason})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from None


def _parse_log_entry(line: str, where: str) -> dict:
    try:
        e = json.loads(line)
    except json.JSONDecodeError as err:
        raise InputError(f"{where}: invalid JSON ({err.msg})") from None
    if not isinstance(e, dict):
        raise InputError(f"{where}: expected a JSON object")
    for key in ("seq", "num_frames", "frame"):
        if not _is_int(e.get(key)) or e[key] < 0:
            raise InputError(f"{where}.{key}: expected a non-negative integer, got {e.get(key)!r}")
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
        state, header = answers_from_json(_read_json_file(path), str(path))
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
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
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
    if path.exists():
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
            if isinstance(obj, dict) and _is_int(obj.get("log_seq")):
                seq = max(seq, obj["log_seq"])
        except (json.JSONDecodeError, UnicodeDecodeError):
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


# ----------------------------------------------------------------------------- CSV and import/export

def answers_to_csv(answers: Answers) -> str:
    """CSV text: header, then one row per answered frame (schema in the module docstring)."""
    answers = validate_answers(answers)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    for i in np.flatnonzero(answers.answered):
        c = answers.corrective[i]
        corr = ["", ""] if np.isnan(c[0]) else [f"{c[0]:.7g}", f"{c[1]:.7g}"]
        w.writerow([int(i)] + [int(b) for b in answers.answers[i]] + corr)
    return buf.getvalue()


_TRUE = {"1", "true", "yes", "y", "t"}
_FALSE = {"0", "false", "no", "n", "f"}


def answers_from_csv(text: str, num_frames: int, source: str = "answers.csv") -> Answers:
    """Parse CSV answers for an episode of `num_frames` frames. Raises InputError naming row and column."""
    rows = csv.reader(io.StringIO(text))
    try:
        header = next(rows)
    except StopIteration:
        raise InputError(f"{source}: empty file (expected the header {','.join(CSV_HEADER)})") from None
    header = [h.strip().lower() for h in header]
    missing = [h for h in CSV_HEADER if h not in header]
    if missing:
        raise InputError(f"{source}: header: missing column(s) {', '.join(missing)}")
    col = {h: header.index(h) for h in CSV_HEADER}
    out = Answers.empty(num_frames)
    for lineno, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < len(header):
            row = row + [""] * (len(header) - len(row))
        where = f"{source}: line {lineno}"
        try:
            i = int(row[col["frame"]].strip())
        except ValueError:
            raise InputError(f"{where}: frame: expected an integer, got {row[col['frame']]!r}") from None
        if not 0 <= i < num_frames:
            raise InputError(f"{where}: frame: {i} out of range [0, {num_frames})")
        if out.answered[i]:
            raise InputError(f"{where}: frame: {i} listed twice")
        vals = []
        for q in QUESTIONS:
            s = row[col[q]].strip().lower()
            if s in _TRUE:
                vals.append(True)
            elif s in _FALSE:
                vals.append(False)
            else:
                raise InputError(f"{where}: {q}: expected 1/0 (true/false), got {row[col[q]]!r}")
        cv, cw = row[col["corrective_v"]].strip(), row[col["corrective_omega"]].strip()
        corr = None
        if cv or cw:
            try:
                corr = (float(cv), float(cw))
            except ValueError:
                raise InputError(f"{where}: corrective_v/corrective_omega: expected two numbers, "
                                 f"got {cv!r}, {cw!r}") from None
            if not all(math.isfinite(x) for x in corr):
                raise InputError(f"{where}: corrective_v/corrective_omega: expected finite numbers")
            if not vals[DANGER]:
                raise InputError(f"{where}: corrective_v: set but danger is 0")
        out.answered[i] = True
        out.answers[i] = vals
        if corr is not None:
            out.corrective[i] = corr
    return out


def _format_of(path: Path) -> str:
    ext = path.suffix.lower()
    if ext == ".csv":
        return "csv"
    if ext == ".json":
        return "json"
    raise InputError(f"{path}: unknown answers file type {ext or '(none)'!r}; expected .csv or .json")


def export_answers(answers: Answers, path) -> None:
    """Write `answers` to `path` (.csv or .json by extension), atomically."""
    path = Path(path)
    fmt = _format_of(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: directory {path.parent} does not exist")
    if fmt == "csv":
        text = answers_to_csv(answers)
    else:
        text = json.dumps(answers_to_json(answers), indent=1) + "\n"
    _atomic_write_text(path, text)


def import_answers(path, num_frames: int) -> Answers:
    """Read answers made elsewhere from `path` (.csv or .json) for an episode of `num_frames` frames."""
    path = Path(path)
    fmt = _format_of(path)
    if not path.is_file():
        raise InputError(f"{path}: not found")
    if fmt == "csv":
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{path}: not UTF-8 text") from None
        return answers_from_csv(text, num_frames, str(path))
    answers, _ = answers_from_json(_read_json_file(path), str(path))
    if len(answers) != num_frames:
        raise InputError(f"{path}: num_frames: {len(answers)} does not match the episode's {num_frames} frames")
    return answers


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
