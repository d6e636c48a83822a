"""Episode format: round trip, random access, atomicity, bad input."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from halo_jax.data import Episode, read_episode, write_episode
from halo_jax.data.episode import FRAMES_FILE, INDEX_FILE, decode_jpeg, encode_jpeg, is_episode
from halo_jax.errors import InputError


def _frames(t, h=48, w=64):
    """Distinct flat-coloured frames: JPEG keeps flat colours within a few levels."""
    out = []
    for i in range(t):
        im = np.zeros((h, w, 3), np.uint8)
        im[..., 0] = 20 * i
        im[..., 1] = 200 - 15 * i
        im[: h // 2, :, 2] = 255
        out.append(im)
    return out


def _arrays(t):
    stamps = 100.0 + 0.2 * np.arange(t)
    pose = np.stack([np.linspace(0, 1, t), np.linspace(0, -1, t), np.linspace(-3, 3, t)], -1)
    return stamps, pose, np.full(t, 0.5), np.linspace(-0.3, 0.3, t)


def test_round_trip_images_and_scan(tmp_path):
    t, b = 6, 16
    stamps, pose, v, omega = _arrays(t)
    frames = _frames(t)
    scan = np.full((t, b), 4.0, np.float32)
    scan[2] = np.nan          # a frame without a matched scan
    scan[3, 5] = np.inf       # a beam without a return
    angles = np.linspace(-np.pi, np.pi, b, endpoint=False).astype(np.float32)
    out = write_episode(tmp_path / "ep", stamps=stamps, pose=pose, v=v, omega=omega, images=frames,
                        scan=scan, scan_angles=angles, meta={"robot": "jackal", "rate_hz": 5.0})
    ep = read_episode(out)
    assert isinstance(ep, Episode) and len(ep) == t
    np.testing.assert_array_equal(ep.stamps, stamps)
    assert ep.stamps.dtype == np.float64
    np.testing.assert_array_equal(ep.pose, pose)
    np.testing.assert_array_equal(ep.v, v)
    np.testing.assert_array_equal(ep.omega, omega)
    np.testing.assert_array_equal(ep.scan, scan)   # NaN and inf compare equal positionally
    assert ep.scan.dtype == np.float32 and ep.scan_angles.shape == (b,)
    assert ep.meta["robot"] == "jackal" and ep.meta["num_frames"] == t
    assert ep.meta["image_hw"] == [48, 64] and ep.meta["scan_beams"] == b
    # Random access, out of order, and negative indices.
    for i in [4, 0, 5, 2, -1]:
        im = ep.image(i)
        assert im.shape == (48, 64, 3) and im.dtype == np.uint8
        # Away from the colour edge (chroma subsampling blurs it), JPEG keeps flat colours.
        err = np.abs(im.astype(int) - frames[i].astype(int))
        assert err[:16].max() <= 6 and err[32:].max() <= 6
    with pytest.raises(IndexError):
        ep.image(t)
    # Picklable without dragging the frames along (for worker processes).
    assert len(pickle.dumps(ep)) < 20_000
    assert pickle.loads(pickle.dumps(ep)).image(1).shape == (48, 64, 3)


def test_jpeg_bytes_stored_verbatim_and_offsets(tmp_path):
    t = 4
    stamps, pose, v, omega = _arrays(t)
    blobs = [encode_jpeg(im, quality=50 + 10 * i) for i, im in enumerate(_frames(t, 24, 32))]
    write_episode(tmp_path / "ep", stamps=stamps, pose=pose, v=v, omega=omega, jpeg_bytes=blobs,
                  meta={})
    ep = read_episode(tmp_path / "ep")
    assert ep.scan is None and ep.scan_angles is None
    assert [ep.jpeg(i) for i in range(t)] == blobs
    assert (tmp_path / "ep" / FRAMES_FILE).read_bytes() == b"".join(blobs)
    idx = np.load(tmp_path / "ep" / INDEX_FILE)
    np.testing.assert_array_equal(idx, np.cumsum([0] + [len(b) for b in blobs]))


def test_no_temp_left_and_overwrite(tmp_path):
    stamps, pose, v, omega = _arrays(3)
    kw = dict(stamps=stamps, pose=pose, v=v, omega=omega, images=_frames(3), meta={"n": 1})
    write_episode(tmp_path / "ep", **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep"]
    with pytest.raises(InputError, match="already exists"):
        write_episode(tmp_path / "ep", **kw)
    kw["meta"] = {"n": 2}
    write_episode(tmp_path / "ep", overwrite=True, **kw)
    assert read_episode(tmp_path / "ep").meta["n"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep"]


@pytest.mark.parametrize("change, match", [
    (dict(pose=np.zeros((3, 2))), "pose"),
    (dict(v=np.zeros(4)), "v:"),
    (dict(omega=np.array([0.0, np.nan, 0.0])), "omega"),
    (dict(stamps=np.array([1.0, 1.0, 2.0])), "increasing"),
    (dict(images=None, jpeg_bytes=[b"junk"] * 3), "decodable"),
    (dict(images=[np.zeros((4, 4), np.uint8)] * 3), "uint8 RGB"),
    (dict(scan=np.zeros((3, 5))), "together"),
    (dict(meta={"x": object()}), "meta"),
])
def test_write_rejects_bad_input_and_leaves_nothing(tmp_path, change, match):
    stamps, pose, v, omega = _arrays(3)
    kw = dict(stamps=stamps, pose=pose, v=v, omega=omega, images=_frames(3), meta={})
    kw.update(change)
    with pytest.raises(InputError, match=match):
        write_episode(tmp_path / "ep", **kw)
    assert list(tmp_path.iterdir()) == []


def test_read_rejects_damaged_episodes(tmp_path):
    stamps, pose, v, omega = _arrays(3)
    ep = write_episode(tmp_path / "ep", stamps=stamps, pose=pose, v=v, omega=omega,
                       images=_frames(3), meta={})
    assert is_episode(ep)
    with pytest.raises(InputError, match="not an episode"):
        read_episode(tmp_path / "nothing")
    # Truncated frame file.
    data = (ep / FRAMES_FILE).read_bytes()
    (ep / FRAMES_FILE).write_bytes(data[:-10])
    with pytest.raises(InputError, match=FRAMES_FILE):
        read_episode(ep)
    (ep / FRAMES_FILE).write_bytes(data)
    # Foreign meta.json.
    (ep / "meta.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="meta.json"):
        read_episode(ep)
    assert not is_episode(ep)


def test_decode_jpeg_rejects_garbage():
    with pytest.raises(InputError, match="here"):
        decode_jpeg(b"not a jpeg", where="here")
    with pytest.raises(InputError):
        decode_jpeg(b"", where="empty")


def test_extras_round_trip_and_validation(tmp_path):
    stamps, pose, v, omega = _arrays(3)
    axes = np.array([[0.1, 0.2], [np.nan, np.nan], [0.3, 0.4]], np.float32)
    buttons = np.array([[1], [-1], [0]], np.int32)
    write_episode(tmp_path / "ep", stamps=stamps, pose=pose, v=v, omega=omega, images=_frames(3),
                  meta={}, extras={"joy": {"axes": axes, "buttons": buttons}})
    ep = read_episode(tmp_path / "ep")
    joy = ep.extra("joy")
    np.testing.assert_array_equal(joy["axes"], axes)
    np.testing.assert_array_equal(joy["buttons"], buttons)
    assert ep.extra("nothing") is None
    for bad in ({"odometry": {"a": np.zeros(3)}}, {"joy": {"axes": np.zeros(2)}}):
        with pytest.raises(InputError, match="extras"):
            write_episode(tmp_path / "ep2", stamps=stamps, pose=pose, v=v, omega=omega,
                          images=_frames(3), meta={}, extras=bad)
    assert not (tmp_path / "ep2").exists()
