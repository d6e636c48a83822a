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
