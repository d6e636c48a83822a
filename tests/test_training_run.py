"""The shared run directory (halo_jax.training.run): the resume rule, checkpoints, progress."""

import json

import numpy as np
import pytest

from halo_jax.errors import InputError
from halo_jax.training.run import RunDir, check_out_dir, first_difference, load_checkpoint, progress_bar

CONFIG = {"config": {"model": {"d_model": 8, "heads": 2}, "epochs": 3}, "seed": 0}


def test_first_difference_names_the_dotted_field():
    assert first_difference(CONFIG, json.loads(json.dumps(CONFIG))) is None
    other = {"config": {"model": {"d_model": 16, "heads": 2}, "epochs": 3}, "seed": 0}
    assert first_difference(CONFIG, other) == "config.model.d_model"
    assert first_difference(CONFIG, {**CONFIG, "extra": 1}) == "extra"
    assert first_difference({"a": [1, 2]}, {"a": [1, 3]}) == "a"
    assert first_difference(1, 2) == "(the whole configuration)"


def test_fresh_run_writes_nothing_until_started_then_resumes_exactly(tmp_path):
    out = tmp_path / "run"
    run = RunDir(out, CONFIG, keep=2)
    assert not run.resuming and not out.exists() and run.restore({"state": {"w": np.zeros(3)}}) is None
    run.start()
    state = {"w": np.arange(3, dtype=np.float32), "step": np.array(7, np.int32)}
    run.save(7, {"state": state}, {"history": [{"epoch": 0, "loss": 0.5}], "step": 7})
    run.write_metrics([{"epoch": 0, "loss": 0.5}])
    run.close()
    assert json.loads((out / "config.json").read_text()) == CONFIG
    assert (out / "metrics.jsonl").read_text() == '{"epoch": 0, "loss": 0.5}\n'

    again = RunDir(out, CONFIG, keep=2)
    assert again.resuming
    items, meta = again.restore({"state": {"w": np.zeros(3, np.float32), "step": np.array(0, np.int32)}})
    np.testing.assert_array_equal(items["state"]["w"], [0, 1, 2])
    assert int(items["state"]["step"]) == 7 and meta["history"] == [{"epoch": 0, "loss": 0.5}]
    again.close()
    st, meta = load_checkpoint(out)
    np.testing.assert_array_equal(st["w"], [0, 1, 2])
    assert meta["step"] == 7

    # Another configuration is refused before anything is touched; so is a damaged checkpoint.
    with pytest.raises(InputError, match=r"config\.json: config\.model\.d_model is 8 in this run, 16 now"):
        RunDir(out, {**CONFIG, "config": {"model": {"d_model": 16, "heads": 2}, "epochs": 3}}, keep=2)
    for p in (out / "checkpoints" / "7").rglob("*"):
        if p.is_file() and "state" in p.parts:
            p.write_bytes(b"\x00" * 5)
    with pytest.raises(InputError, match=r"checkpoints/7: unreadable checkpoint") as err:
        RunDir(out, CONFIG, keep=2).restore({"state": {"w": np.zeros(3, np.float32), "step": np.array(0, np.int32)}})
    assert "\n" not in str(err.value)
    with pytest.raises(InputError, match="unreadable checkpoint"):
        load_checkpoint(out)


def test_bad_run_directories(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="--out: .*file exists and is not a directory"):
        check_out_dir(f)
    with pytest.raises(InputError, match="not a training run"):
        load_checkpoint(tmp_path / "missing")
    (tmp_path / "run" / "checkpoints" / "3").mkdir(parents=True)
    with pytest.raises(InputError, match=r"config\.json: cannot read the configuration"):
        RunDir(tmp_path / "run", CONFIG, keep=1)
    with pytest.raises(InputError, match="no checkpoint of step 5"):
        load_checkpoint(tmp_path / "run", 5)


def test_progress_bar_reports_rate_and_eta(capsys):
    with progress_bar("demo", 10, 2, "steps", enabled=True) as update:
        for i in range(3, 11):
            update(i, f"at {i}")
    out = capsys.readouterr().out
    assert "demo" in out and "10/10" in out and "steps/s" in out and "eta" in out and "at 10" in out
    # Disabled: nothing printed, the updater still works.
    with progress_bar("quiet", 4, 0, "steps", enabled=False) as update:
        update(4)
    assert "quiet" not in capsys.readouterr().out
