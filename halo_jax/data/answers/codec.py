"""The answers format: the in-memory `Answers`, its checks, JSON and CSV in and out.

Schema and file layout: the `halo_jax.data.answers` package docstring. Everything here is pure
(text or objects in, `Answers` out) except `read_json_file` / `export_answers` /
`import_answers`, which read or write one file the user named. Every outside value passes a
check that names the file and field: bounded JSON (depth, integer length, no NaN), corrective
actions inside the grid's limits.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np

from halo_jax.errors import InputError
from halo_jax.io import read_input_bytes

__all__ = [
    "QUESTIONS", "DANGER", "FORMAT_NAME", "FORMAT_VERSION", "CSV_HEADER", "CORRECTIVE_V_LIM",
    "CORRECTIVE_W_LIM", "MAX_JSON_DEPTH", "MAX_FRAMES", "check_corrective", "Answers", "validate_answers", "answers_to_json",
    "answers_from_json", "answers_to_csv", "answers_from_csv", "loads_json", "read_json_file",
    "export_answers", "import_answers",
]

QUESTIONS = ("left", "right", "decelerate", "accelerate", "danger")
DANGER = 4
FORMAT_NAME = "halo-jax/answers"
FORMAT_VERSION = 1
CSV_HEADER = ("frame",) + QUESTIONS + ("corrective_v", "corrective_omega")


def _robot_envelope():
    from halo_jax.robots import RobotConfig  # imports nothing else

    robots = [RobotConfig.preset(n) for n in ("jackal", "spot", "husky")]
    return ((min(r.v_min for r in robots), max(r.v_max for r in robots)),
            (-max(r.w_max for r in robots), max(r.w_max for r in robots)))


#: Range of a stored corrective action's speed (m/s) and yaw rate (rad/s): the envelope of the
#: robot presets' limits (`halo_jax.robots.RobotConfig`: v in [0, 2], omega in [-2, 2]). The
#: annotation page is stricter (its grid's limits); the simulator's oracle picks up to w_max.
CORRECTIVE_V_LIM, CORRECTIVE_W_LIM = _robot_envelope()
#: Deepest JSON nesting accepted from a file or a request (ours: the schema needs 4 levels).
MAX_JSON_DEPTH = 64
#: Longest integer literal accepted in JSON (digits; ours: frame counts and log offsets need < 20).
MAX_INT_DIGITS = 20
#: Most frames an answers file may declare (ours: 10 Hz for 11 days); a bigger count is damage,
#: refused before anything of that size is allocated.
MAX_FRAMES = 10_000_000
#: Slack on the corrective range for values that went through float32 (ours).
_LIM_EPS = 1e-5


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
    for i in np.flatnonzero(~np.isnan(corr).any(axis=1)):
        check_corrective(float(corr[i, 0]), float(corr[i, 1]), f"{where}.corrective: frame {int(i)}")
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


# ----------------------------------------------------------------------------- bounded JSON

def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"integer of {len(text.lstrip('-'))} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def _depth_exceeds(obj, limit: int) -> bool:
    """Whether `obj` nests deeper than `limit` (iterative: a deep object cannot blow the stack)."""
    stack = [(obj, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (dict, list)):
            if d > limit:
                return True
            stack.extend((v, d + 1) for v in (node.values() if isinstance(node, dict) else node))
    return False


def loads_json(text, where: str):
    """Parse JSON from outside: bounded depth and integer length, no NaN/Infinity, BOM skipped.

    `text` is str or UTF-8 bytes. Raises InputError naming `where` (a file or a request body).
    """
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as err:
            raise InputError(f"{where}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    text = text.removeprefix("\ufeff")
    try:
        obj = json.loads(text, parse_int=_parse_int, parse_constant=_reject_constant)
    except json.JSONDecodeError as err:
        raise InputError(f"{where}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except RecursionError:
        # The C scanner counts its recursion and raises cleanly: the input is nested too deeply.
        raise InputError(f"{where}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels)") from None
    except ValueError as err:  # from the hooks above, or Python's own digit limit
        raise InputError(f"{where}: invalid JSON: {err}") from None
    if _depth_exceeds(obj, MAX_JSON_DEPTH):
        raise InputError(f"{where}: JSON nested too deeply (at most {MAX_JSON_DEPTH} levels)")
    return obj


def read_json_file(path) -> object:
    """`loads_json` of a file, with one line naming it if it is missing, a directory or unreadable."""
    return loads_json(read_input_bytes(path, "a JSON file"), str(path))


def check_corrective(v: float, w: float, where: str, *, v_lim=None, w_lim=None,
                     limits: str = "the robots' limits") -> tuple[float, float]:
    """(v, omega) if finite and within v_lim / w_lim (default CORRECTIVE_V_LIM / _W_LIM), else
    InputError naming `where` and `limits` (what the range is)."""
    if not (math.isfinite(v) and math.isfinite(w)):
        raise InputError(f"{where}: expected finite numbers, got [{v}, {w}]")
    (v0, v1) = CORRECTIVE_V_LIM if v_lim is None else v_lim
    (w0, w1) = CORRECTIVE_W_LIM if w_lim is None else w_lim
    if not (v0 - _LIM_EPS <= v <= v1 + _LIM_EPS):
        raise InputError(f"{where}: v {v:g} m/s outside {limits} [{v0:g}, {v1:g}]")
    if not (w0 - _LIM_EPS <= w <= w1 + _LIM_EPS):
        raise InputError(f"{where}: omega {w:g} rad/s outside {limits} [{w0:g}, {w1:g}]")
    return v, w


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
    try:
        v, w = float(value[0]), float(value[1])
    except OverflowError:  # an integer too large for a float
        raise InputError(f"{where}: number out of range") from None
    return check_corrective(v, w, where)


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
    if not _is_int(t) or not 0 <= t <= MAX_FRAMES:
        raise InputError(f"{source}: num_frames: expected an integer in [0, {MAX_FRAMES}], got {t!r}")
    qs = obj.get("questions", list(QUESTIONS))
    if not isinstance(qs, list) or qs != list(QUESTIONS):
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
    # Excel writes a UTF-8 byte-order mark at the start of a CSV; it is not part of the header.
    # newline="": the csv module reads \r, \r\n and \n line ends itself (and quoted newlines).
    reader = csv.reader(io.StringIO(text.removeprefix("\ufeff"), newline=""))

    def checked(reader):
        try:
            yield from reader
        except csv.Error as err:
            raise InputError(f"{source}: line {reader.line_num}: not CSV ({err})") from None

    rows = checked(reader)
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
            i = _parse_int(row[col["frame"]].strip())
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
            check_corrective(*corr, f"{where}: corrective_v/corrective_omega")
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
    from halo_jax.io import atomic_write_text

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory; expected the answers file to write (.csv or .json)")
    fmt = _format_of(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: directory {path.parent} does not exist")
    if fmt == "csv":
        text = answers_to_csv(answers)
    else:
        text = json.dumps(answers_to_json(answers), indent=1) + "\n"
    atomic_write_text(path, text, fsync=True)


def import_answers(path, num_frames: int) -> Answers:
    """Read answers made elsewhere from `path` (.csv or .json) for an episode of `num_frames` frames."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected an answers file (.csv or .json)")
    fmt = _format_of(path)
    if not path.is_file():
        raise InputError(f"{path}: not found")
    if fmt == "csv":
        data = read_input_bytes(path, "an answers file (.csv or .json)")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{path}: not UTF-8 text") from None
        return answers_from_csv(text, num_frames, str(path))
    answers, _ = answers_from_json(read_json_file(path), str(path))
    if len(answers) != num_frames:
        raise InputError(f"{path}: num_frames: {len(answers)} does not match the episode's {num_frames} frames")
    return answers

