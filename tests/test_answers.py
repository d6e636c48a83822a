"""The answers format: round trips, the crash-safe log, compaction, CSV/JSON, validation."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from halo_jax.data.answers import (
    ANSWERS_FILE, LOG_FILE, QUESTIONS, Answers, AnswerStore, answers_from_csv, answers_to_csv,
    answers_from_json, answers_to_json, compact_answers, export_answers, import_answers, read_answers,
    validate_answers, write_answers)
from halo_jax.errors import InputError


def _sample(t=6) -> Answers:
    a = Answers.empty(t)
    a.answered[[0, 2, 5]] = True
    a.answers[0] = [True, False, True, True, False]
    a.answers[2] = [False, True, False, False, True]
    a.corrective[2] = [0.25, -0.5]
    a.answers[5] = [True, True, True, True, True]  # danger, no corrective picked
    return a


def _eq(a: Answers, b: Answers):
    np.testing.assert_array_equal(a.answered, b.answered)
    np.testing.assert_array_equal(a.answers, b.answers)
    np.testing.assert_array_equal(np.isnan(a.corrective), np.isnan(b.corrective))
    np.testing.assert_allclose(np.nan_to_num(a.corrective), np.nan_to_num(b.corrective), rtol=1e-6)


def test_write_read_round_trip_and_schema(tmp_path):
    a = _sample()
    write_answers(tmp_path, a)
    b = read_answers(tmp_path)
    _eq(a, b)
    assert b.answered.dtype == bool and b.answers.dtype == bool and b.corrective.dtype == np.float32
    assert b.answers.shape == (6, 5) and b.corrective.shape == (6, 2)
    obj = json.loads((tmp_path / ANSWERS_FILE).read_text())
    assert obj["format"] == "halo-jax/answers" and obj["version"] == 1 and obj["num_frames"] == 6
    assert obj["questions"] == ["left", "right", "decelerate", "accelerate", "danger"]
    assert [f["frame"] for f in obj["frames"]] == [0, 2, 5]
    assert obj["frames"][1] == {"frame": 2, "left": False, "right": True, "decelerate": False,
                                "accelerate": False, "danger": True, "corrective": [0.25, -0.5]}
    assert obj["frames"][2]["corrective"] is None
    assert b.first_unanswered() == 1


def test_missing_answers(tmp_path):
    with pytest.raises(InputError, match="answers.json: not found"):
        read_answers(tmp_path)
    e = read_answers(tmp_path, num_frames=4)
    assert len(e) == 4 and not e.answered.any() and np.isnan(e.corrective).all()
    with pytest.raises(InputError, match="not a directory"):
        read_answers(tmp_path / "nope")


def test_num_frames_mismatch(tmp_path):
    write_answers(tmp_path, _sample(6))
    with pytest.raises(InputError, match="num_frames 6 does not match the episode's 7"):
        read_answers(tmp_path, num_frames=7)


@pytest.mark.parametrize("mutate, match", [
    (lambda o: o.update(version=2), "version"),
    (lambda o: o.update(format="x"), "format"),
    (lambda o: o.update(num_frames=-1), "num_frames"),
    (lambda o: o["frames"][0].update(left=1), r"frames\[0\]\.left"),
    (lambda o: o["frames"][0].update(frame=6), r"frames\[0\]\.frame"),
    (lambda o: o["frames"][1].update(frame=0), "listed twice"),
    (lambda o: o["frames"][0].update(corrective=[0.1, 0.2]), r"frames\[0\]\.corrective: set but danger"),
    (lambda o: o["frames"][1].update(corrective=[0.1]), r"frames\[1\]\.corrective"),
    (lambda o: o["frames"][1].update(corrective=["a", 1]), r"frames\[1\]\.corrective"),
    (lambda o: o.update(frames={}), "frames: expected a list"),
])
def test_corrupt_answers_json_names_field(tmp_path, mutate, match):
    write_answers(tmp_path, _sample())
    path = tmp_path / ANSWERS_FILE
    obj = json.loads(path.read_text())
    mutate(obj)
    path.write_text(json.dumps(obj))
    with pytest.raises(InputError, match=match) as info:
        read_answers(tmp_path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_invalid_json_text(tmp_path):
    (tmp_path / ANSWERS_FILE).write_text("{not json")
    with pytest.raises(InputError, match="answers.json: invalid JSON at line 1"):
        read_answers(tmp_path)


def test_validate_answers_rejects_inconsistent():
    a = _sample()
    with pytest.raises(InputError, match="answers.answers: expected shape"):
        validate_answers(Answers(a.answered, a.answers[:, :4], a.corrective))
    with pytest.raises(InputError, match="answers.answered: expected dtype bool"):
        validate_answers(Answers(a.answered.astype(int), a.answers, a.corrective))
    b = a.copy()
    b.answers[1, 0] = True
    with pytest.raises(InputError, match="frame 1 has answers but is not answered"):
        validate_answers(b)
    b = a.copy()
    b.corrective[0] = [0.1, 0.1]
    with pytest.raises(InputError, match="frame 0 has a corrective action but no danger"):
        validate_answers(b)
    b = a.copy()
    b.corrective[5, 0] = 0.1
    with pytest.raises(InputError, match="frame 5 has one NaN component"):
        validate_answers(b)


def test_write_answers_bad_input_leaves_file(tmp_path):
    write_answers(tmp_path, _sample())
    before = (tmp_path / ANSWERS_FILE).read_bytes()
    bad = _sample()
    bad.corrective[0] = [1.0, 1.0]
    with pytest.raises(InputError):
        write_answers(tmp_path, bad)
    assert (tmp_path / ANSWERS_FILE).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["answers.json", "answers.lock"]


def test_store_log_replay_after_crash_between_writes(tmp_path):
    s = AnswerStore(tmp_path, 5)
    s.set(1, [True, False, False, True, False])
    s.set(2, [False, False, True, False, True], (0.1, 0.7))
    json_after_two = (tmp_path / ANSWERS_FILE).read_bytes()
    s.set(3, [True, True, True, True, False])
    s.set(1, None)  # un-answer
    # Simulate a kill after the log append but before answers.json was rewritten.
    (tmp_path / ANSWERS_FILE).write_bytes(json_after_two)
    a = read_answers(tmp_path)
    assert a.answered.tolist() == [False, False, True, True, False]
    assert a.answers[3].tolist() == [True] * 4 + [False] and not a.answers[1].any()
    np.testing.assert_allclose(a.corrective[2], [0.1, 0.7], rtol=1e-6)
    # The log alone (answers.json lost) gives the same.
    (tmp_path / ANSWERS_FILE).unlink()
    _eq(read_answers(tmp_path), a)
    # A new store resumes from it and keeps numbering.
    s2 = AnswerStore(tmp_path, 5)
    s2.set(0, [False] * 5)
    seqs = [json.loads(l)["seq"] for l in (tmp_path / LOG_FILE).read_text().splitlines()]
    assert seqs == [1, 2, 3, 4, 5]


def test_torn_final_log_line_is_ignored_and_repaired(tmp_path):
    s = AnswerStore(tmp_path, 3)
    s.set(0, [True] * 4 + [False])
    (tmp_path / ANSWERS_FILE).unlink()
    with open(tmp_path / LOG_FILE, "ab") as f:
        f.write(b'{"seq":2,"time":1,"num_frames":3,"fra')  # killed mid-write
    a = read_answers(tmp_path)
    assert a.answered.tolist() == [True, False, False]
    s2 = AnswerStore(tmp_path, 3)
    s2.set(2, [False] * 5)
    lines = (tmp_path / LOG_FILE).read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(l) for l in lines)
    assert read_answers(tmp_path).answered.tolist() == [True, False, True]


def test_corrupt_log_line_is_an_error(tmp_path):
    s = AnswerStore(tmp_path, 3)
    s.set(0, [True] * 5)
    (tmp_path / ANSWERS_FILE).unlink()
    with open(tmp_path / LOG_FILE, "ab") as f:
        f.write(b'{"seq":2,"num_frames":3,"frame":9,"answers":null}\n')
    with pytest.raises(InputError, match=r"answers.log.jsonl: seq 2: frame 9 out of range"):
        read_answers(tmp_path)
    with open(tmp_path / LOG_FILE, "ab") as f:
        f.write(b'garbage\n')
    with pytest.raises(InputError, match=r"answers.log.jsonl: entry at byte \d+: invalid JSON"):
        read_answers(tmp_path)


def test_write_answers_supersedes_log(tmp_path):
    s = AnswerStore(tmp_path, 6)
    s.set(4, [True] * 5)
    write_answers(tmp_path, _sample())
    _eq(read_answers(tmp_path), _sample())


def test_compaction(tmp_path):
    s = AnswerStore(tmp_path, 6)
    for i in range(6):
        s.set(i, [i % 2 == 0, True, False, False, False])
    (tmp_path / ANSWERS_FILE).unlink()
    a = compact_answers(tmp_path)
    assert a.answered.all()
    assert json.loads((tmp_path / ANSWERS_FILE).read_text())["log_seq"] == 6
    compact_answers(tmp_path, truncate_log=True)
    assert (tmp_path / LOG_FILE).read_text() == ""
    _eq(read_answers(tmp_path), a)
    # Numbering continues after truncation, and replay still works.
    s2 = AnswerStore(tmp_path, 6)
    s2.set(0, None)
    e = json.loads((tmp_path / LOG_FILE).read_text())
    assert e["seq"] == 7
    assert read_answers(tmp_path).answered.tolist() == [False] + [True] * 5
    # The first store catches up with the truncation before writing.
    s.set(1, None)
    assert read_answers(tmp_path).answered.tolist() == [False, False] + [True] * 4


def test_store_rejects_bad_changes_without_writing(tmp_path):
    s = AnswerStore(tmp_path, 4)
    for args, match in [((4, [True] * 5), "frame: 4 out of range"),
                        ((0, [True] * 4), "answers: expected 5"),
                        ((0, [True] * 4 + [False], (0.1, 0.2)), "corrective: set but danger"),
                        ((0, [True] * 5, (0.1, float("nan"))), "corrective: expected finite"),
                        (("0", [True] * 5), "frame: expected an integer")]:
        with pytest.raises(InputError, match=match):
            s.set(*args)
    assert not (tmp_path / LOG_FILE).exists()


def test_store_threads_and_two_processes(tmp_path):
    """Writers in threads and in another process: every change lands, the files stay valid."""
    t = 40
    s = AnswerStore(tmp_path, t)
    code = (
        "import sys; from halo_jax.data.answers import AnswerStore\n"
        f"s = AnswerStore(sys.argv[1], {t})\n"
        f"for i in range(20, {t}): s.set(i, [False, True, False, True, False])\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)])

    def worker(k):
        for i in range(k, 20, 4):
            s.set(i, [True, False, True, False, False])

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert proc.wait(timeout=60) == 0
    a = read_answers(tmp_path, num_frames=t)
    assert a.answered.all()
    assert a.answers[:20, 0].all() and a.answers[20:, 1].all() and not a.answers[20:, 0].any()
    seqs = [json.loads(l)["seq"] for l in (tmp_path / LOG_FILE).read_text().splitlines()]
    assert seqs == list(range(1, t + 1))
    # The first store sees the other process' writes.
    assert s.snapshot().answered.all()


def test_csv_round_trip_and_hand_written(tmp_path):
    a = _sample()
    text = answers_to_csv(a)
    assert text.splitlines()[0] == "frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega"
    assert text.splitlines()[2] == "2,0,1,0,0,1,0.25,-0.5"
    assert text.splitlines()[3] == "5,1,1,1,1,1,,"
    _eq(answers_from_csv(text, 6), a)
    hand = "Frame,Left,Right,Decelerate,Accelerate,Danger,corrective_v,corrective_omega\n" \
           "3,yes,no,true,FALSE,1,0.5,0.2\n\n"
    b = answers_from_csv(hand, 4)
    assert b.answered.tolist() == [False, False, False, True]
    assert b.answers[3].tolist() == [True, False, True, False, True]
    np.testing.assert_allclose(b.corrective[3], [0.5, 0.2])


@pytest.mark.parametrize("text, match", [
    ("", "empty file"),
    ("frame,left\n", "missing column"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\nx,1,1,1,1,1,,\n",
     "line 2: frame: expected an integer"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n9,1,1,1,1,1,,\n",
     "line 2: frame: 9 out of range"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n1,2,1,1,1,1,,\n",
     "line 2: left: expected 1/0"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n1,1,1,1,1,0,0.1,0.2\n",
     "line 2: corrective_v: set but danger is 0"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n1,1,1,1,1,1,a,\n",
     "line 2: corrective_v/corrective_omega"),
    ("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n1,1,1,1,1,1,,\n"
     "1,0,0,0,0,0,,\n", "line 3: frame: 1 listed twice"),
])
def test_csv_errors(text, match):
    with pytest.raises(InputError, match=match):
        answers_from_csv(text, 4, "in.csv")


def test_export_import_files(tmp_path):
    a = _sample()
    for name in ("out.csv", "out.json"):
        export_answers(a, tmp_path / name)
        _eq(import_answers(tmp_path / name, 6), a)
    with pytest.raises(InputError, match="num_frames: 6 does not match the episode's 5"):
        import_answers(tmp_path / "out.json", 5)
    with pytest.raises(InputError, match="expected .csv or .json"):
        export_answers(a, tmp_path / "out.txt")
    with pytest.raises(InputError, match="not found"):
        import_answers(tmp_path / "missing.csv", 6)
    with pytest.raises(InputError, match="does not exist"):
        export_answers(a, tmp_path / "no" / "out.csv")


def test_questions_order():
    assert QUESTIONS == ("left", "right", "decelerate", "accelerate", "danger")


def test_exported_from_data_package():
    import halo_jax.data as data
    assert data.read_answers is read_answers and data.Answers is Answers


def test_throttled_compaction_log_is_still_the_truth(tmp_path):
    s = AnswerStore(tmp_path, 5, compact_interval_s=3600.0)
    s.set(0, [True] * 5)  # first change compacts (nothing compacted yet)
    s.set(1, [False] * 5)
    s.set(2, [True] * 4 + [False])
    obj = json.loads((tmp_path / ANSWERS_FILE).read_text())
    assert obj["log_seq"] == 1 and [f["frame"] for f in obj["frames"]] == [0]  # lagging
    assert read_answers(tmp_path).answered.tolist() == [True, True, True, False, False]  # replayed
    s.flush()
    obj = json.loads((tmp_path / ANSWERS_FILE).read_text())
    assert obj["log_seq"] == 3 and [f["frame"] for f in obj["frames"]] == [0, 1, 2]
    mtime = (tmp_path / ANSWERS_FILE).stat().st_mtime_ns
    s.flush()  # nothing new: no rewrite
    assert (tmp_path / ANSWERS_FILE).stat().st_mtime_ns == mtime


# --- hostile files ---------------------------------------------------------------------------

def _corrupt_text(tmp_path, text: str):
    write_answers(tmp_path, _sample())
    (tmp_path / ANSWERS_FILE).write_text(text)


_HEAD = '{"format":"halo-jax/answers","version":1,"num_frames":6,"questions":' + json.dumps(list(
    ("left", "right", "decelerate", "accelerate", "danger")))
_DANGER_REC = '"frame":2,"left":true,"right":true,"decelerate":true,"accelerate":true,"danger":true'


@pytest.mark.parametrize("text, match", [
    (_HEAD + ',"frames":[{' + _DANGER_REC + ',"corrective":[1' + "0" * 400 + ',0]}]}',
     "invalid JSON: integer of 401 digits"),
    (_HEAD + ',"frames":[{' + _DANGER_REC + ',"corrective":[1e400,0]}]}',
     r"frames\[0\]\.corrective: expected finite numbers"),
    (_HEAD + ',"frames":[{' + _DANGER_REC + ',"corrective":[NaN,0]}]}', "NaN is not a number JSON allows"),
    (_HEAD + ',"frames":[{' + _DANGER_REC + ',"corrective":[50,9]}]}',
     r"frames\[0\]\.corrective: v 50 m/s outside the robots' limits \[0, 2\]"),
    (_HEAD + ',"frames":[{' + _DANGER_REC + ',"corrective":[0.5,-2.5]}]}', "omega -2.5 rad/s outside"),
    (_HEAD + ',"frames":' + "[" * 100000 + "]" * 100000 + "}", "JSON nested too deeply"),
    (_HEAD + ',"frames":[],"x":' + "[" * 70 + "]" * 70 + "}", r"nested too deeply \(at most 64 levels\)"),
    (_HEAD.replace('"num_frames":6', '"num_frames":99999999999') + ',"frames":[]}', "num_frames: expected an integer in"),
])
def test_hostile_answers_json(tmp_path, text, match):
    _corrupt_text(tmp_path, text)
    with pytest.raises(InputError, match=match) as info:
        read_answers(tmp_path)
    assert str(tmp_path / ANSWERS_FILE) in str(info.value) and "\n" not in str(info.value)


def test_answers_file_is_a_directory(tmp_path):
    (tmp_path / ANSWERS_FILE).mkdir()
    with pytest.raises(InputError, match="answers.json: is a directory"):
        read_answers(tmp_path, num_frames=6)
    with pytest.raises(InputError, match="answers.json: is a directory"):
        write_answers(tmp_path, _sample())
    with pytest.raises(InputError, match="is a directory"):
        import_answers(tmp_path / ANSWERS_FILE, 6)
    (tmp_path / "out.csv").mkdir()
    with pytest.raises(InputError, match="out.csv: is a directory"):
        export_answers(_sample(), tmp_path / "out.csv")


def test_hostile_log_entries(tmp_path):
    write_answers(tmp_path, Answers.empty(6))
    log = tmp_path / LOG_FILE
    for line, match in [("[" * 50000 + "]" * 50000, "nested too deeply"),
                        ('{"seq":1,"num_frames":' + "9" * 30 + ',"frame":0,"answers":null}', "integer of 30 digits"),
                        ('{"seq":1,"num_frames":99999999999,"frame":0,"answers":null}', "exceeds 10000000")]:
        log.write_text(line + "\n")
        with pytest.raises(InputError, match=match):
            read_answers(tmp_path)


def test_bom_is_skipped(tmp_path):
    """Excel saves CSV as UTF-8 with a byte-order mark; a JSON file may carry one too."""
    a = _sample()
    (tmp_path / "excel.csv").write_bytes(b"\xef\xbb\xbf" + answers_to_csv(a).replace("\n", "\r\n").encode())
    _eq(import_answers(tmp_path / "excel.csv", 6), a)
    export_answers(a, tmp_path / "a.json")
    (tmp_path / "bom.json").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "a.json").read_bytes())
    _eq(import_answers(tmp_path / "bom.json", 6), a)


def test_corrective_limits_are_the_robot_envelope():
    from halo_jax.data.answers import CORRECTIVE_V_LIM, CORRECTIVE_W_LIM
    from halo_jax.robots import RobotConfig
    assert CORRECTIVE_V_LIM == (0.0, 2.0) and CORRECTIVE_W_LIM == (-2.0, 2.0)
    for name in ("jackal", "spot", "husky"):
        r = RobotConfig.preset(name)
        assert CORRECTIVE_V_LIM[0] <= r.v_min and r.v_max <= CORRECTIVE_V_LIM[1] and r.w_max <= CORRECTIVE_W_LIM[1]
    a = _sample()
    a.corrective[2] = [2.0, -2.0]  # the limits themselves are fine
    validate_answers(a)
    a.corrective[2] = [2.1, 0.0]
    with pytest.raises(InputError, match=r"answers.corrective: frame 2: v 2.1 m/s outside"):
        validate_answers(a)


def test_files_are_written_0644(tmp_path):
    import os
    import stat
    old = os.umask(0o077)  # even under a strict umask the results are meant to be shared
    try:
        write_answers(tmp_path, _sample())
        export_answers(_sample(), tmp_path / "out.csv")
    finally:
        os.umask(old)
    for name in (ANSWERS_FILE, "out.csv"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def test_split_modules_and_package_names():
    import halo_jax.data.answers as pkg
    from halo_jax.data.answers import codec, store
    assert pkg.Answers is codec.Answers and pkg.AnswerStore is store.AnswerStore
    assert pkg.read_answers is store.read_answers and pkg.answers_from_csv is codec.answers_from_csv
    for name in pkg.__all__:
        assert getattr(pkg, name) is not None, name


# --- a little fuzzing: whatever the bytes, a reader raises InputError (one line) or succeeds ---

from hypothesis import given, strategies as st  # noqa: E402

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["frame", "left", "danger", "corrective", "frames", "num_frames", "questions",
                         "format", "version", "log_seq"]), inner, max_size=4),
    max_leaves=12)


def _only_input_errors(fn, *args):
    try:
        fn(*args)
    except InputError as err:
        assert "\n" not in str(err)


@given(key=st.sampled_from(["format", "version", "num_frames", "questions", "log_seq", "log_bytes", "frames",
                            "frame", "left", "danger", "corrective"]), value=_json_values)
def test_fuzz_answers_json_fields(key, value):
    obj = answers_to_json(_sample())
    (obj if key not in ("frame", "left", "danger", "corrective") else obj["frames"][1])[key] = value
    _only_input_errors(answers_from_json, obj)


@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(list(',\n\r"0159eE.-+ naif\x00\ufeff'))),
                      min_size=1, max_size=4))
def test_fuzz_answers_csv_text(edits):
    text = list(answers_to_csv(_sample()))
    for pos, ch in edits:
        text[pos % len(text)] = ch
    _only_input_errors(answers_from_csv, "".join(text), 6)


def test_questions_not_a_list_and_lone_cr_found_by_fuzzing(tmp_path):
    obj = answers_to_json(_sample())
    obj["questions"] = None
    with pytest.raises(InputError, match="questions: expected"):
        answers_from_json(obj)
    with pytest.raises(InputError, match=r"line 2: not CSV \(field larger than field limit"):
        answers_from_csv(answers_to_csv(_sample()).replace("\n", "\n" + "x" * 200_000, 1), 6)
    # Old Mac line ends alone are fine.
    _eq(answers_from_csv(answers_to_csv(_sample()).replace("\n", "\r"), 6), _sample())
