"""Damaged episodes, feature files and extract arguments: one stderr line naming the file or
field, exit 2, no traceback, nothing written, inputs unchanged (the `bad_input` fixture).

Each row damages one copy of a small, valid episode and runs the command that reads it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from halo_jax.data.episode import write_episode

T = 4


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("template") / "ep"
    write_episode(path, stamps=np.arange(T) * 0.2, pose=np.zeros((T, 3)), v=np.full(T, 0.5),
                  omega=np.zeros(T), images=[rng.integers(0, 255, (48, 64, 3), np.uint8) for _ in range(T)],
                  scan=np.full((T, 8), 2.0, np.float32), scan_angles=np.linspace(-3, 3, 8),
                  meta={"camera": "jackal", "robot": "jackal"})
    return path


@pytest.fixture
def episode(template, tmp_path):
    path = tmp_path / "ep"
    shutil.copytree(template, path)
    return path


def _meta(ep, **change):
    meta = json.loads((ep / "meta.json").read_text())
    for k, v in change.items():
        if v is _DELETE:
            meta.pop(k)
        else:
            meta[k] = v
    (ep / "meta.json").write_text(json.dumps(meta))


_DELETE = object()


def _meta_text(ep, old, new):
    text = (ep / "meta.json").read_text()
    assert old in text
    (ep / "meta.json").write_text(text.replace(old, new))


def _truncate(name, keep=0.5):
    def damage(ep):
        data = (ep / name).read_bytes()
        (ep / name).write_bytes(data[: int(len(data) * keep)])
    return damage


def _odometry(**change):
    def damage(ep):
        with np.load(ep / "odometry.npz") as z:
            arrays = {k: z[k] for k in z.files}
        for k, v in change.items():
            arrays[k] = arrays[k].copy()
            arrays[k][1] = v
        np.savez(ep / "odometry.npz", **arrays)
    return damage


def _scan(**arrays):
    def damage(ep):
        with np.load(ep / "scan.npz") as z:
            old = {k: z[k] for k in z.files}
        np.savez(ep / "scan.npz", **{**old, **arrays})
    return damage


def _frame_bytes(ep):
    data = bytearray((ep / "frames.jpg").read_bytes())
    offsets = np.load(ep / "frames.idx.npy")
    lo, hi = int(offsets[1]), int(offsets[2])
    data[lo + 2:hi] = b"\x00" * (hi - lo - 2)  # frame 1 keeps its SOI marker, nothing else
    (ep / "frames.jpg").write_bytes(bytes(data))


def _garble_npy_header(f):
    """Unbalanced brackets in the .npy header (NumPy's parser raises tokenize.TokenError)."""
    data = bytearray(f.read_bytes())
    end = data.index(b"}")
    data[end] = ord(" ")
    data[data.index(b")")] = ord(" ")
    f.write_bytes(bytes(data))


def _zip_method(f, method):
    """Claim an unknown compression method for the first member (zipfile: NotImplementedError)."""
    data = bytearray(f.read_bytes())
    data[8:10] = method.to_bytes(2, "little")  # local file header: compression method
    central = data.index(b"PK\x01\x02")
    data[central + 10:central + 12] = method.to_bytes(2, "little")
    f.write_bytes(bytes(data))


# (id, damage(ep), regex the one stderr line must match)
EPISODE_CASES = [
    ("num_frames-string", lambda ep: _meta(ep, num_frames="ten"), r"meta\.json: num_frames: .*'ten'"),
    ("num_frames-null", lambda ep: _meta(ep, num_frames=None), r"meta\.json: num_frames: .*None"),
    ("num_frames-nan", lambda ep: _meta_text(ep, f'"num_frames": {T}', '"num_frames": NaN'), r"meta\.json: num_frames"),
    ("num_frames-float", lambda ep: _meta(ep, num_frames=4.0), r"meta\.json: num_frames"),
    ("num_frames-wrong", lambda ep: _meta(ep, num_frames=T + 1), r"odometry\.npz: stamps: expected \(5,\)"),
    ("num_frames-zero", lambda ep: _meta(ep, num_frames=0), r"meta\.json: num_frames"),
    ("version-string", lambda ep: _meta(ep, version="one"), r"meta\.json: version: .*'one'"),
    ("version-newer", lambda ep: _meta(ep, version=99), r"meta\.json: format version 99"),
    ("image_hw-missing", lambda ep: _meta(ep, image_hw=_DELETE), r"meta\.json: image_hw"),
    ("image_hw-string", lambda ep: _meta(ep, image_hw="48x64"), r"meta\.json: image_hw: .*'48x64'"),
    ("image_hw-zero", lambda ep: _meta(ep, image_hw=[0, 0]), r"meta\.json: image_hw: .*\[0, 0\]"),
    ("image_hw-bool", lambda ep: _meta(ep, image_hw=[True, 64]), r"meta\.json: image_hw"),
    ("scan_beams-string", lambda ep: _meta(ep, scan_beams="8"), r"meta\.json: scan_beams"),
    ("camera-unknown", lambda ep: _meta(ep, camera="husky-cam"), r"meta\.json: camera: unknown camera preset"),
    ("camera-number", lambda ep: _meta(ep, camera=3), r"meta\.json: camera: unknown camera preset 3"),
    ("meta-deep-nesting", lambda ep: (ep / "meta.json").write_text("[" * 100_000 + "]" * 100_000),
     r"meta\.json: unreadable"),
    ("meta-not-utf8", lambda ep: (ep / "meta.json").write_bytes(b"\xff\xfe{}"), r"meta\.json: unreadable"),
    ("odometry-truncated", _truncate("odometry.npz"), r"odometry\.npz: unreadable"),
    ("odometry-empty", _truncate("odometry.npz", 0.0), r"odometry\.npz: unreadable"),
    ("odometry-garbage", lambda ep: (ep / "odometry.npz").write_bytes(b"PK\x03\x04" + b"\x00" * 200),
     r"odometry\.npz: unreadable"),
    ("odometry-missing-key", lambda ep: np.savez(ep / "odometry.npz", stamps=np.arange(T) * 0.2),
     r"odometry\.npz: bad contents \(no array 'x'\)"),
    ("odometry-object", lambda ep: np.savez(ep / "odometry.npz", **{k: np.array([None] * T, object) for k in
                                                                      ("stamps", "x", "y", "yaw", "v", "omega")}),
     r"odometry\.npz: unreadable"),
    ("twist-nan", _odometry(v=np.nan), r"odometry\.npz: v: contains NaN or inf"),
    ("twist-inf", _odometry(omega=np.inf), r"odometry\.npz: omega: contains NaN or inf"),
    ("pose-nan", _odometry(yaw=np.nan), r"odometry\.npz: yaw: contains NaN or inf"),
    ("stamps-unsorted", _odometry(stamps=5.0), r"odometry\.npz: stamps: not strictly increasing"),
    ("scan-truncated", _truncate("scan.npz"), r"scan\.npz: unreadable"),
    ("scan-negative", _scan(ranges=np.full((T, 8), -1.0, np.float32)), r"scan\.npz: ranges: negative"),
    ("scan-wrong-shape", _scan(ranges=np.full((T, 7), 1.0, np.float32)), r"scan\.npz: ranges \(4, 7\)"),
    ("scan-strings", _scan(ranges=np.full((T, 8), "a")), r"scan\.npz: ranges: expected floats"),
    ("index-float", lambda ep: np.save(ep / "frames.idx.npy", np.load(ep / "frames.idx.npy").astype(float)),
     r"frames\.idx\.npy: expected 5 increasing integer offsets"),
    ("index-truncated", _truncate("frames.idx.npy"), r"frames\.idx\.npy: unreadable"),
    ("index-garbled-header", lambda ep: _garble_npy_header(ep / "frames.idx.npy"), r"frames\.idx\.npy: unreadable"),
    ("odometry-unknown-compression", lambda ep: _zip_method(ep / "odometry.npz", 99), r"odometry\.npz: unreadable"),
    ("frames-truncated", _truncate("frames.jpg", 0.9), r"frames\.jpg: \d+ bytes, index expects"),
    ("frame-undecodable", _frame_bytes, r"frames\.jpg frame 1: not a decodable image"),
]


@pytest.mark.parametrize("damage,match", [c[1:] for c in EPISODE_CASES], ids=[c[0] for c in EPISODE_CASES])
def test_features_refuses_damaged_episode(bad_input, episode, damage, match):
    damage(episode)
    bad_input.check(["features", episode, "--encoder", "patchproj", "--no-progress"], inputs=[episode],
                    match=match)


def _features(ep, dtype, *, json_dtype=None, shape=None):
    """A complete-looking feature file of `dtype` (what another tool might leave)."""
    shape = shape or (T, 256, 384)
    np.save(ep / "features.npy", np.zeros(shape, dtype))
    (ep / "features.json").write_text(json.dumps({
        "encoder": "patchproj", "pos_interp": "none", "shape": list(shape),
        "dtype": json_dtype or np.dtype(dtype).name, "complete": True, "num_frames": T}))


FEATURE_CASES = [
    ("int8", lambda ep: _features(ep, np.int8), r"features\.npy: int8 features; expected float16"),
    ("float32", lambda ep: _features(ep, np.float32), r"features\.npy: float32 features; expected float16"),
    ("dtype-mismatch", lambda ep: _features(ep, np.float16, json_dtype="float32"),
     r"features\.npy: float16 \[4, 256, 384\] does not match features\.json"),
    ("rows-mismatch", lambda ep: _features(ep, np.float16, shape=(T + 1, 256, 384)),
     r"features\.(npy|json)"),
    ("json-garbage", lambda ep: (_features(ep, np.float16), (ep / "features.json").write_text("{")),
     r"features\.json: unreadable"),
    ("npy-truncated", lambda ep: (_features(ep, np.float16), _truncate("features.npy")(ep)),
     r"features\.npy: unreadable"),
]


@pytest.mark.parametrize("damage,match", [c[1:] for c in FEATURE_CASES], ids=[c[0] for c in FEATURE_CASES])
def test_read_features_refuses_damaged_files(episode, damage, match):
    from halo_jax.data.features import read_features
    from halo_jax.errors import InputError

    damage(episode)
    with pytest.raises(InputError, match=match):
        read_features(episode)


def test_train_reward_refuses_int8_features(bad_input, episode, tmp_path):
    _features(episode, np.int8)
    (episode / "answers.json").write_text(json.dumps({
        "format": "halo-jax/answers", "version": 1, "num_frames": T,
        "questions": ["left", "right", "decelerate", "accelerate", "danger"], "log_seq": 0, "log_bytes": 0,
        "frames": [{"frame": i, "left": True, "right": False, "decelerate": True, "accelerate": True,
                    "danger": False, "corrective": None} for i in range(T)]}))
    out = tmp_path / "run"
    bad_input.check(["train-reward", episode, "--out", out, "--encoder", "patchproj", "--epochs", "1"],
                    inputs=[episode], outputs=[out], match=r"features\.npy: int8 features; expected float16")


def test_extract_out_is_a_file(bad_input, tmp_path):
    from halo_jax.data.bagwrite import write_scand_like_bag

    bag = write_scand_like_bag(tmp_path / "d_Jackal.bag", seconds=1.5)
    out = tmp_path / "out.txt"
    out.write_text("not a folder\n")
    bad_input.check(["extract", bag, "--out", out, "--no-progress"], inputs=[bag, out],
                    match=r"--out: .*out\.txt is not a directory")


def test_extract_bad_arguments_found_by_probing(bad_input, tmp_path):
    from halo_jax.data.bagwrite import write_scand_like_bag

    bag = write_scand_like_bag(tmp_path / "d_Jackal.bag", seconds=1.5)
    out = tmp_path / "eps"
    # A huge rate overflowed the resampler's slot arithmetic (OverflowError in a worker).
    bad_input.check(["extract", bag, "--out", out, "--rate", "1e308"], inputs=[bag], outputs=[out],
                    match=r"--rate: must be a number of Hz in \(0, 1000\]")
    # A source that is neither file nor folder (a device) crashed listing it.
    bad_input.check(["extract", "/dev/null", "--out", out], outputs=[out], match=r"/dev/null: not a bag file or a folder")
    # An --out under a file crashed in mkdir.
    (tmp_path / "f").write_text("x")
    bad_input.check(["extract", bag, "--out", tmp_path / "f" / "eps"], inputs=[bag, tmp_path / "f"],
                    match=r"--out: cannot create .*f/eps \(.*f is not a writable folder\)")
