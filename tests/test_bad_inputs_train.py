"""Bad inputs of the training commands: exit 2, one stderr line naming the file or field, no
traceback, nothing written, inputs unchanged (the `bad_input` fixture checks all of that)."""

import shutil

import pytest

TINY = ["--d-model", "8", "--heads", "2", "--layers", "1", "--mlp-dim", "16"]


@pytest.fixture(scope="module")
def reward_run(tmp_path_factory, train_data):
    """Two answered episodes and a finished one-epoch reward run on them (a real orbax checkpoint)."""
    from halo_jax.cli import main

    root = tmp_path_factory.mktemp("bad_train")
    eps = [str(train_data.make_episode(root, f"e{i}", t=4, seed=i)) for i in range(2)]
    run = root / "run"
    assert main(["train-reward", *eps, "--out", str(run), "--epochs", "1", "--batch-size", "2", "--val-fraction",
                 "0.5", "--no-progress", *TINY]) == 0
    return root, eps, run


def _common(eps, out):
    return ["train-reward", *eps, "--out", str(out), "--epochs", "1", "--batch-size", "2", "--val-fraction", "0.5",
            "--no-progress"]


def test_reward_run_dir_cases(reward_run, tmp_path, bad_input):
    root, eps, run = reward_run
    # Resuming (the old --resume flag, now a no-op alias) with another model size: the field is named.
    bad_input.check([*_common(eps, run), "--resume", "--d-model", "16", "--heads", "2", "--layers", "1",
                     "--mlp-dim", "16"], inputs=[run, *eps], match=r"config\.json: config\.model\.d_model is 8 in this "
                                                                    r"run, 16 now")
    # A corrupt orbax checkpoint, resumed with the same configuration.
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    files = [p for p in (broken / "checkpoints").rglob("*") if p.is_file() and "state" in p.parts]
    assert files
    for p in files:
        p.write_bytes(b"\x00garbage" * 7)
    bad_input.check([*_common(eps, broken), *TINY], inputs=[broken, *eps], match=r"broken/checkpoints/\d+: unreadable "
                                                                                  r"checkpoint")
    bad_input.check(["export-reward", broken, tmp_path / "x.msgpack"], inputs=[broken],
                    outputs=[tmp_path / "x.msgpack"], match=r"unreadable checkpoint")
    # --out is an existing file.
    f = tmp_path / "file.txt"
    f.write_text("keep me\n")
    bad_input.check([*_common(eps, f), *TINY], inputs=[f, *eps], match=r"--out: .*file\.txt exists and is not a "
                                                                        r"directory")


@pytest.mark.parametrize("flag, value, low", [("--d-model", 0, 1), ("--heads", 0, 1), ("--mlp-dim", 0, 1),
                                              ("--layers", -1, 0)])
def test_reward_model_size_zero(tmp_path, bad_input, flag, value, low):
    out = tmp_path / "out"
    bad_input.check(["train-reward", tmp_path / "e0", tmp_path / "e1", "--out", out, flag, str(value)], outputs=[out],
                    match=f"{flag}: must be >= {low}, got {value}")


@pytest.mark.parametrize("argv, match", [
    (["--updates-per-call", "0"], r"--updates-per-call: must be >= 1, got 0"),
    (["--updates-per-call", "-3"], r"--updates-per-call: must be >= 1, got -3"),
    (["--batch-size", "0"], r"--batch-size: must be >= 1, got 0"),
    (["--eval-every", "150"], r"--eval-every: must be a positive multiple of --updates-per-call \(100\)"),
    (["--algo", "td3bc", "--alpha", "0"], r"--alpha: must be a positive number, got 0"),
    (["--algo", "td3bc", "--alpha", "nan"], r"--alpha: must be a positive number, got nan"),
])
def test_policy_loop_flags(tmp_path, bad_input, argv, match):
    out = tmp_path / "out"
    bad_input.check(["train-policy", tmp_path, "--out", out, *argv], outputs=[out], match=match)


def test_policy_out_is_a_file(tmp_path, bad_input):
    f = tmp_path / "file.txt"
    f.write_text("keep me\n")
    bad_input.check(["train-policy", tmp_path, "--out", f], inputs=[f], match=r"--out: .*file\.txt exists and is not a "
                                                                             r"directory")
