"""Feature store: DINOv2's eval transform (hand geometry), write/read round trip, resume after a
kill, encoder-name checks, and the `halo-jax features` command's bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from halo_jax.cli import main
from halo_jax.data.episode import read_episode, write_episode
from halo_jax.data.features import (FEATURES_FILE, META_FILE, PROGRESS_FILE, EvalTransform,
                                    eval_transform, read_features, transformed_camera, write_features)
from halo_jax.errors import InputError
from halo_jax.nn.encoders import PatchProjEncoder

T = 5


def make_episode(path, t=T, hw=(120, 160), seed=0):
    rng = np.random.default_rng(seed)
    # Smooth images (JPEG-friendly) with some structure per frame.
    yy, xx = np.mgrid[0:hw[0], 0:hw[1]]
    images = []
    for i in range(t):
        base = np.stack([(xx * (i + 1)) % 256, (yy * 2 + 40 * i) % 256, (xx + yy) % 256], -1)
        images.append(np.clip(base + rng.integers(-5, 6, base.shape), 0, 255).astype(np.uint8))
    stamps = 0.2 * np.arange(t)
    return write_episode(path, stamps=stamps, pose=np.zeros((t, 3)), v=np.ones(t), omega=np.zeros(t),
                         images=images, meta={"source": "test"})


def files(ep) -> set[str]:
    return {p.name for p in ep.iterdir() if p.name.startswith(("features", ".features"))}


# ----------------------------------------------------------------------------------------------
# the evaluation transform
# ----------------------------------------------------------------------------------------------

def test_the_cli_encoder_choices_are_the_library_encoders():
    """`halo-jax features --encoder`'s list (kept by hand so the parser imports no model code)."""
    from halo_jax.commands.features import ENCODER_CHOICES
    from halo_jax.nn.encoders import ENCODER_NAMES

    assert ENCODER_CHOICES == ENCODER_NAMES


def test_eval_transform_geometry_by_hand():
    g = EvalTransform().geometry(720, 1280)  # SCAND frame
    # short 720 -> 256, long int(256 * 1280 / 720) = int(455.1) = 455; top = 32 / 2, left = round(115.5) = 116
    assert g == {"resized_hw": [256, 455], "crop_top": 16, "crop_left": 116, "crop": 224}
    g = EvalTransform().geometry(300, 256)  # portrait: width is the short side, already 256
    assert g == {"resized_hw": [300, 256], "crop_top": 38, "crop_left": 16, "crop": 224}


def test_eval_transform_crops_the_centre():
    img = np.random.default_rng(0).integers(0, 256, (256, 300, 3), dtype=np.uint8)
    out = eval_transform(img)  # no resize needed: the short side is 256
    np.testing.assert_array_equal(out, img[16:240, 38:262])
    big = eval_transform(np.zeros((720, 1280, 3), np.uint8) + 77)
    assert big.shape == (224, 224, 3) and big.dtype == np.uint8 and np.all(big == 77)


def test_transformed_camera_by_hand():
    from halo_jax.geometry import CameraConfig

    cam = transformed_camera(CameraConfig.scand_jackal())
    s = 256 / 720
    assert (cam.width, cam.height) == (224, 224)
    assert cam.fx == pytest.approx(640 * 455 / 1280) and cam.fy == pytest.approx(637 * s)
    assert cam.cx == pytest.approx(640 * 455 / 1280 - 116) and cam.cy == pytest.approx(360 * s - 16)


# ----------------------------------------------------------------------------------------------
# write / read / resume
# ----------------------------------------------------------------------------------------------

def test_write_read_round_trip(tmp_path):
    ep_path = make_episode(tmp_path / "ep")
    enc = PatchProjEncoder()
    meta = write_features(ep_path, enc, batch=2)
    arr, rmeta = read_features(ep_path, expect_encoder="patchproj")
    assert arr.shape == (T, 256, 384) and arr.dtype == np.float16 and isinstance(arr, np.memmap)
    assert rmeta == meta and meta["complete"] is True and meta["encoder"] == "patchproj"
    assert meta["pos_interp"] == "none" and meta["weights_sha256"] == enc.weights_sha256
    assert meta["transform"]["image_hw"] == [120, 160] and meta["transform"]["resized_hw"] == [256, 341]
    ep = read_episode(ep_path)
    direct = np.asarray(enc(np.stack([eval_transform(ep.image(i)) for i in range(T)]))).astype(np.float16)
    np.testing.assert_array_equal(np.asarray(arr), direct)
    assert files(ep_path) == {FEATURES_FILE, META_FILE}
    again = write_features(ep_path, enc, batch=2)  # complete and matching: skipped
    assert again["skipped"] is True


class Killed(BaseException):
    """Stands for the process being killed (not an Exception: nothing may catch it)."""


class Counting:
    """Wraps an encoder; counts calls and 'kills the process' at call number `kill_at`."""

    def __init__(self, inner, kill_at=None):
        self.inner, self.kill_at, self.calls = inner, kill_at, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __call__(self, images):
        self.calls += 1
        if self.calls == self.kill_at:
            raise Killed
        return self.inner(images)


def test_killed_run_resumes_where_it_stopped(tmp_path):
    ref_path = make_episode(tmp_path / "ref")
    write_features(ref_path, PatchProjEncoder(), batch=2)
    ep = make_episode(tmp_path / "ep")
    # Batches [0,2) [2,4) [4,5); killed while the 3rd is dispatched: the first is stored.
    with pytest.raises(Killed):
        write_features(ep, Counting(PatchProjEncoder(), kill_at=3), batch=2)
    assert not (ep / FEATURES_FILE).exists() and not (ep / META_FILE).exists()
    assert json.loads((ep / PROGRESS_FILE).read_text())["done"] >= 2
    with pytest.raises(InputError, match="incomplete"):
        read_features(ep)
    resumed = Counting(PatchProjEncoder())
    write_features(ep, resumed, batch=2)
    assert resumed.calls < 3  # continued, not restarted
    assert files(ep) == {FEATURES_FILE, META_FILE}
    np.testing.assert_array_equal(np.asarray(read_features(ep)[0]), np.asarray(read_features(ref_path)[0]))


def test_partial_of_another_encoder_is_not_reused(tmp_path):
    ep = make_episode(tmp_path / "ep")
    with pytest.raises(Killed):
        write_features(ep, Counting(PatchProjEncoder(), kill_at=3), batch=2)
    progress = json.loads((ep / PROGRESS_FILE).read_text())
    progress["weights_sha256"] = "0" * 64  # rows from other weights
    (ep / PROGRESS_FILE).write_text(json.dumps(progress))
    enc = Counting(PatchProjEncoder())
    write_features(ep, enc, batch=2)
    assert enc.calls == 3  # started over


def test_encoder_name_is_checked(tmp_path):
    ep = make_episode(tmp_path / "ep")
    write_features(ep, PatchProjEncoder(), batch=4)
    with pytest.raises(InputError, match=r"features.json: features were made with encoder 'patchproj', "
                                         r"expected 'dinov2_vits14'"):
        read_features(ep, expect_encoder="dinov2_vits14")
    # An encoder with another name may not silently overwrite complete features.
    tiny = _tiny_dinov2(tmp_path)
    with pytest.raises(InputError, match="holds complete patchproj features.*--force"):
        write_features(ep, tiny, batch=4)
    meta = write_features(ep, tiny, batch=4, force=True)
    assert meta["encoder"] == "dinov2_tiny" and meta["pos_interp"] == "official"
    assert read_features(ep, expect_encoder="dinov2_tiny")[0].shape == (T, 256, 32)


def test_corrupt_and_missing_files_raise(tmp_path):
    ep = make_episode(tmp_path / "ep")
    with pytest.raises(InputError, match="features.json: missing"):
        read_features(ep)
    write_features(ep, PatchProjEncoder(), batch=8)
    raw = (ep / FEATURES_FILE).read_bytes()
    (ep / FEATURES_FILE).write_bytes(raw[: len(raw) // 3])
    with pytest.raises(InputError, match="features.npy"):
        read_features(ep)


def _tiny_dinov2(tmp_path, **overrides):
    from dinov2_support import TINY, random_official, write_pth

    from halo_jax.nn.dinov2_weights import load_encoder

    sd = random_official(TINY)
    sd.update(overrides)
    path = tmp_path / "tiny.pth"
    write_pth(path, sd)
    return load_encoder(path, arch=TINY)


def test_non_finite_features_leave_nothing_behind(tmp_path):
    ep = make_episode(tmp_path / "ep")
    huge = _tiny_dinov2(tmp_path, **{"norm.bias": np.full(32, 1e6, np.float32)})  # > float16 max
    with pytest.raises(InputError, match="tiny.pth: encoder produced non-finite features"):
        write_features(ep, huge, batch=4)
    assert files(ep) == set()


# ----------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------

def run_cli(capsys, *argv):
    rc = main(["features", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_writes_features_for_a_folder_of_episodes(tmp_path, capsys):
    make_episode(tmp_path / "eps" / "a", t=3)
    make_episode(tmp_path / "eps" / "b", t=2, seed=1)
    rc, out, err = run_cli(capsys, tmp_path / "eps", "--encoder", "patchproj", "--batch", "2", "--no-progress")
    assert rc == 0, err
    assert "2 episode(s), 5 frames, 5 encoded with patchproj" in out
    for name, t in (("a", 3), ("b", 2)):
        arr, meta = read_features(tmp_path / "eps" / name, expect_encoder="patchproj")
        assert arr.shape == (t, 256, 384)
    rc, out, _ = run_cli(capsys, tmp_path / "eps" / "a", "--encoder", "patchproj", "--no-progress")
    assert rc == 0 and "already complete" in out


@pytest.mark.parametrize("case", ["missing_weights", "wrong_shapes", "no_weights", "not_episode",
                                  "unknown_encoder", "weights_for_patchproj", "bad_batch"])
def test_cli_bad_input(tmp_path, capsys, case):
    from dinov2_support import TINY, random_official, write_pth

    ep = make_episode(tmp_path / "ep", t=2)
    write_pth(tmp_path / "tiny.pth", random_official(TINY))
    args = {
        "missing_weights": ([ep, "--weights", tmp_path / "nope.pth"], "nope.pth: no such weights file"),
        "wrong_shapes": ([ep, "--weights", tmp_path / "tiny.pth"], "tiny.pth: pos_embed has shape"),
        "no_weights": ([ep], "--weights: encoder dinov2_vits14 needs a weights file"),
        "not_episode": ([tmp_path / "nothing", "--encoder", "patchproj"], "nothing: no such episode"),
        "unknown_encoder": ([ep, "--encoder", "resnet50"], "--encoder: unknown encoder 'resnet50'"),
        "weights_for_patchproj": ([ep, "--encoder", "patchproj", "--weights", tmp_path / "tiny.pth"],
                                  "--weights: encoder patchproj has no weights"),
        "bad_batch": ([ep, "--encoder", "patchproj", "--batch", "0"], "--batch: must be >= 1"),
    }[case]
    rc, out, err = run_cli(capsys, *args[0], "--no-progress")
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and args[1] in lines[0] and "Traceback" not in err
    assert files(ep) == set()


def test_sigkilled_process_resumes(tmp_path):
    """A real `kill -9` of `halo-jax features` mid-run: the rerun finishes with the same numbers."""
    import os
    import signal
    import subprocess
    import sys
    import time

    ep = make_episode(tmp_path / "ep", t=40, hw=(240, 320))
    proc = subprocess.Popen([sys.executable, "-m", "halo_jax.cli", "features", str(ep), "--encoder", "patchproj",
                             "--batch", "1", "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    done = 0
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            done = json.loads((ep / PROGRESS_FILE).read_text())["done"]
        except (OSError, ValueError, KeyError):
            done = 0
        if done >= 3:
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    if proc.returncode != -signal.SIGKILL:
        pytest.skip(f"the run ended before it could be killed (rc {proc.returncode})")
    assert not (ep / FEATURES_FILE).exists() and not (ep / META_FILE).exists()
    with pytest.raises(InputError, match="incomplete"):
        read_features(ep)
    resumed = Counting(PatchProjEncoder())
    write_features(ep, resumed, batch=1)
    assert resumed.calls <= 40 - 3
    ref = make_episode(tmp_path / "ref", t=40, hw=(240, 320))
    write_features(ref, PatchProjEncoder(), batch=1)
    np.testing.assert_array_equal(np.asarray(read_features(ep)[0]), np.asarray(read_features(ref)[0]))
