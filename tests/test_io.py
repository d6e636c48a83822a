import json
import stat

import pytest

from halo_jax.io import atomic_write_bytes, atomic_write_text, write_jsonl


def test_atomic_writes_replace_whole_files_readably(tmp_path):
    p = tmp_path / "sub" / "a.json"
    atomic_write_text(p, "old")
    atomic_write_bytes(p, b"new", fsync=True)
    assert p.read_bytes() == b"new"
    assert stat.S_IMODE(p.stat().st_mode) == 0o644
    write_jsonl(tmp_path / "m.jsonl", [{"a": 1}, {"b": 2}])
    assert [json.loads(l) for l in (tmp_path / "m.jsonl").read_text().splitlines()] == [{"a": 1}, {"b": 2}]
    assert sorted(x.name for x in (tmp_path / "sub").iterdir()) == ["a.json"]  # no temporaries left


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "a.txt"
    atomic_write_text(p, "kept")
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")  # fails inside the write
    assert p.read_text() == "kept"
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def test_temp_dirs_stale_removal_and_lock(tmp_path):
    import os
    import subprocess
    import sys

    import numpy as np

    from halo_jax.io import atomic_save_npy, locked, remove_stale_temporaries, temp_dir_beside

    atomic_save_npy(tmp_path / "a.npy", np.arange(3))
    assert np.load(tmp_path / "a.npy").tolist() == [0, 1, 2]
    assert stat.S_IMODE((tmp_path / "a.npy").stat().st_mode) == 0o644
    mine = temp_dir_beside(tmp_path / "ep")
    assert mine.name.startswith(f".ep.tmp-{os.getpid()}-") and mine != temp_dir_beside(tmp_path / "ep")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".ep.old-{dead.pid}-deadbeef"
    stale.mkdir()
    (stale / "meta.json").write_text("{}")
    keep = tmp_path / f".notours-{dead.pid}"
    keep.mkdir()
    assert remove_stale_temporaries(tmp_path) == [stale]
    assert mine.exists() and keep.exists() and not stale.exists()
    with locked(tmp_path):
        r = subprocess.run([sys.executable, "-c", "import sys\nfrom halo_jax.io import locked, Busy\n"
                            "try:\n    with locked(sys.argv[1]): print('got')\nexcept Busy: print('busy')",
                            str(tmp_path)], capture_output=True, text=True)
        assert r.stdout.strip() == "busy", r.stderr
    with locked(tmp_path):  # released: taken again at once
        pass


def test_read_input_bytes_names_the_file(tmp_path):
    import pytest

    from halo_jax.errors import InputError
    from halo_jax.io import read_input_bytes

    (tmp_path / "f").write_bytes(b"abc")
    assert read_input_bytes(tmp_path / "f", "a file") == b"abc"
    with pytest.raises(InputError, match=r"is a directory, expected a bundle"):
        read_input_bytes(tmp_path, "a bundle")
    with pytest.raises(InputError, match=r"/nope: no such bundle$"):
        read_input_bytes(tmp_path / "nope", "a bundle", missing="no such bundle")
