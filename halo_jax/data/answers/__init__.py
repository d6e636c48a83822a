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

    ``corrective`` is ``null`` or two finite numbers within the robot presets' limits (v in
    [0, 2] m/s, omega in [-2, 2] rad/s: the envelope of `halo_jax.robots.RobotConfig`'s
    presets; the annotation page itself only offers its grid's actions, v in [0, 2], omega in
    [-1.5, 1.5]), and may be non-null only where ``danger`` is true (a danger frame may still
    have ``null``: no corrective action picked).

    Every file read from outside is checked before use: JSON nested deeper than 64 levels, an
    integer of more than 20 digits and ``NaN`` / ``Infinity`` are refused with one line naming
    the file; a leading UTF-8 byte-order mark (Excel writes one in CSV) is skipped.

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
    An empty file locked with ``fcntl.flock`` around every write, so two writers (an import next
    to a server, or two tabs on one server, which also holds a thread lock) cannot interleave.
    Only writers create it: reading or exporting answers leaves the episode untouched.

``annotate.lock``
    Held (``fcntl.flock``, non-blocking) by a running annotation server for its whole life, with
    its process id and address inside: a second server on the same episode is refused with one
    line. The kernel drops the lock when the process dies, so a killed server leaves no stale lock.

In memory the answers are an `Answers`: ``answered (T,) bool``, ``answers (T,5) bool`` in the order
[left, right, decelerate, accelerate, danger] (all False where not answered) and
``corrective (T,2) float32`` (v, omega), NaN where none.

CSV import/export (``export_answers`` / ``import_answers`` by file extension): a header
``frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega`` and one row per
answered frame; booleans as 1/0 (true/false, yes/no also read), corrective columns empty where none.
JSON import/export uses the ``answers.json`` schema above.

This package is split at its seam: `halo_jax.data.answers.codec` is the format (the in-memory
`Answers`, JSON and CSV in and out, the checks every outside file goes through) and
`halo_jax.data.answers.store` the files of an episode (the write-ahead log, the lock, the live
`AnswerStore`). Every name below is importable from `halo_jax.data.answers` itself.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_CODEC = "halo_jax.data.answers.codec"
_STORE = "halo_jax.data.answers.store"
_EXPORTS = {
    **{name: _CODEC for name in (
        "QUESTIONS", "DANGER", "FORMAT_NAME", "FORMAT_VERSION", "CSV_HEADER", "CORRECTIVE_V_LIM",
        "CORRECTIVE_W_LIM", "MAX_JSON_DEPTH", "MAX_FRAMES", "check_corrective", "Answers", "validate_answers", "answers_to_json",
        "answers_from_json", "answers_to_csv", "answers_from_csv", "loads_json", "read_json_file",
        "export_answers", "import_answers")},
    **{name: _STORE for name in (
        "ANSWERS_FILE", "LOG_FILE", "LOCK_FILE", "SESSION_LOCK_FILE", "read_answers", "write_answers",
        "compact_answers", "AnswerStore", "SessionLock")},
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
