"""The input checks of the scripts under experiments/ and data_tools/ (their full runs are documented in docs/)."""

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_grid_augmentation_without_a_finished_run_is_one_line_exit_2(tmp_path, bad_input):
    run = tmp_path / "not_a_run"
    run.mkdir()
    line = bad_input.check(["--run", run, "--out", tmp_path / "out"], script="experiments/grid_augmentation.py",
                           outputs=[tmp_path / "out"], match="reward.msgpack")
    assert "halo-jax benchmark" in line


def test_preset_variant_bad_input_is_one_line_exit_2(tmp_path, bad_input):
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for args, needle in ((["--expert-drives", "0", "--out", tmp_path / "o"], "--expert-drives"),
                         (["--danger-drives", "two", "--out", tmp_path / "o"], "--danger-drives"),
                         (["--preset", "nope", "--out", tmp_path / "o"], "nope"),
                         (["--encoder", "dinov2_vits14", "--out", tmp_path / "o"], "--encoder"),
                         (["--policy-steps", "7", "--out", tmp_path / "o"], "--steps"),
                         (["--lighting", "dusk", "--out", tmp_path / "o"], "--lighting"),
                         (["--td3bc-alpha", "-1", "--out", tmp_path / "o"], "--alpha"),
                         (["--start-jitter", "0.4", "-1", "--out", tmp_path / "o"], "drives.start_jitter_rad"),
                         (["--start-jitter", "nan", "0.2", "--out", tmp_path / "o"], "drives.start_jitter_m"),
                         (["--start-jitter", "0.4", "--out", tmp_path / "o"], "--start-jitter"),
                         (["--oncoming-walkers", "-1", "--out", tmp_path / "o"], "drives.oncoming_walkers"),
                         (["--oncoming-walkers", "two", "--out", tmp_path / "o"], "--oncoming-walkers"),
                         (["--steer-noise", "-0.5", "--out", tmp_path / "o"], "drives.steer_noise"),
                         (["--steer-noise", "inf", "--out", tmp_path / "o"], "drives.steer_noise"),
                         (["--danger-keep", "-0.5", "--out", tmp_path / "o"], "drives.danger_keep_s"),
                         (["--danger-keep", "nan", "--out", tmp_path / "o"], "drives.danger_keep_s"),
                         (["--pooling", "max", "--out", tmp_path / "o"], "--pooling"),
                         (["--grid-side", "0", "--out", tmp_path / "o"], "--grid-side"),
                         (["--goal-clip", "-1", "--out", tmp_path / "o"], "goal_clip_m"),
                         (["--final-goal-share", "1.5", "--out", tmp_path / "o"], "final_goal_share"),
                         (["--final-goal-share", "nan", "--out", tmp_path / "o"], "final_goal_share"),
                         (["--goal-clip", "nan", "--out", tmp_path / "o"], "goal_clip_m"),
                         (["--halo-weight", "-1", "--out", tmp_path / "o"], "halo_weight"),
                         (["--halo-weight", "nan", "--out", tmp_path / "o"], "halo_weight"),
                         (["--iql-beta", "0", "--out", tmp_path / "o"], "--beta"),
                         (["--iql-beta", "inf", "--out", tmp_path / "o"], "--beta"),
                         (["--iql-grid-actor", "--out", tmp_path / "o"], "--iql-grid-actor"),
                         (["--reward-schedule", "5", "1", "--out", tmp_path / "o"], "--reward-schedule"),
                         (["--reward-schedule", "5", "-1", "4", "--out", tmp_path / "o"], "--reward-schedule"),
                         (["--reward-schedule", "5", "5", "4", "--out", tmp_path / "o"], "--reward-schedule"),
                         (["--reward-schedule", "5", "1", "0", "--out", tmp_path / "o"], "--reward-schedule"),
                         (["--reward-schedule", "5", "1", "4", "--reward-epochs", "3", "--out", tmp_path / "o"],
                          "--reward-epochs"),
                         (["--out", afile], str(afile))):
        bad_input.check(args, script="experiments/preset_variant.py", inputs=[afile], outputs=[tmp_path / "o"],
                        match=re.escape(needle))


def test_preset_variant_changes_only_what_it_names(load_script):
    """`_variant` on the demo preset, on the script's own parsed options: each option replaces
    its field, records it, and leaves every other field of the preset as it was."""
    import dataclasses

    from halo_jax.benchmark.presets import get_preset

    mod = load_script("experiments/preset_variant.py")
    base = get_preset("demo")
    same, changes = mod._variant(base, mod._parser().parse_args(["--out", "o"]))
    assert same == base and changes == {}
    args = mod._parser().parse_args(["--out", "o", "--goal-clip", "0", "--td3bc-alpha", "0.5"])
    p, changes = mod._variant(base, args)
    assert changes == {"networks.goal_clip_m": 0.0, "td3bc.alpha": 0.5}
    assert base.networks.goal_clip_m == 10.0 and p.networks.goal_clip_m == 0.0 and p.td3bc.alpha == 0.5
    assert dataclasses.replace(p, networks=base.networks, td3bc=base.td3bc) == base
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--oncoming-walkers", "2"]))
    assert changes == {"drives.oncoming_walkers": 2} and p.drives.oncoming_walkers == 2
    assert dataclasses.replace(p, drives=base.drives) == base and base.drives.oncoming_walkers == 0
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--steer-noise", "0.5"]))
    assert changes == {"drives.steer_noise": 0.5} and p.drives.steer_noise == 0.5
    assert dataclasses.replace(p, drives=base.drives) == base and base.drives.steer_noise == 0.0
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--danger-keep", "0.2"]))
    assert changes == {"drives.danger_keep_s": 0.2} and p.drives.danger_keep_s == 0.2
    assert dataclasses.replace(p, drives=base.drives) == base and base.drives.danger_keep_s == 1.0
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--pooling", "grid"]))
    assert changes == {"networks.pooling": "grid"} and p.networks.pooling == "grid"
    assert dataclasses.replace(p, networks=base.networks) == base and base.networks.pooling == "mean"
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--pooling", "grid", "--grid-side", "2"]))
    assert changes == {"networks.pooling": "grid", "networks.grid_side": 2} and p.networks.grid_side == 2
    assert dataclasses.replace(p, networks=base.networks) == base and base.networks.grid_side == 4
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--final-goal-share", "0.5"]))
    assert changes == {"transitions.final_goal_share": 0.5} and p.transitions.final_goal_share == 0.5
    assert dataclasses.replace(p, transitions=base.transitions) == base and base.transitions.final_goal_share == 0.0
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--pooling", "mean_grid"]))
    assert changes == {"networks.pooling": "mean_grid"} and p.networks.pooling == "mean_grid"
    # lambda_halo of the relabelling: in the run's config (the paper's 1/5 is left out of it).
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--halo-weight", "1", "--grid-augmentation"]))
    assert changes == {"halo_weight": 1.0, "transitions.grid_augmentation": True}
    assert p.reward_config("halo").halo_weight == 1.0 and base.reward_config("her").halo_weight == pytest.approx(0.2)
    assert p.to_dict()["halo_weight"] == 1.0 and "halo_weight" not in base.to_dict()
    assert p.transitions.grid_augmentation and not base.transitions.grid_augmentation
    assert dataclasses.replace(p, halo_weight=base.halo_weight, transitions=base.transitions) == base
    # IQL's beta: every IQL run's, into the traced hyperparameters; CORL's 3 is left out of the config.
    from halo_jax.rl.train import default_policy_hparams

    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--iql-beta", "10"]))
    assert changes == {"iql.beta": 10.0} and dataclasses.replace(p, iql=base.iql) == base
    assert float(default_policy_hparams(p.policy_config("iql"))["beta"]) == 10.0
    assert float(default_policy_hparams(base.policy_config("iql"))["beta"]) == 3.0
    assert p.to_dict()["iql"]["beta"] == 10.0 and "beta" not in base.to_dict()["iql"]
    # IQL's actor over the grid's candidates: a static flag of every IQL run's algorithm, left out
    # of the config when off.
    from halo_jax.rl.train import _algo_config

    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--grid-augmentation",
                                                              "--iql-grid-actor"]))
    assert changes == {"transitions.grid_augmentation": True, "iql.grid_actor": True}
    assert dataclasses.replace(p, iql=base.iql, transitions=base.transitions) == base
    assert _algo_config(p.policy_config("iql"), None).grid_actor
    assert not _algo_config(base.policy_config("iql"), None).grid_actor
    assert p.to_dict()["iql"]["grid_actor"] is True and "grid_actor" not in base.to_dict()["iql"]
    # The danger frames' recorded actions among the reward model's candidates: every reward
    # model's dataset (the privileged rung's view keeps it), left out of the config when off.
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--danger-recorded-last"]))
    assert changes == {"reward.data.danger_recorded_last": True}
    assert dataclasses.replace(p, reward=base.reward) == base
    assert p.reward.data.danger_recorded_last and p.privileged_view().reward.data.danger_recorded_last
    assert p.to_dict()["reward"]["data"]["danger_recorded_last"] is True
    assert "danger_recorded_last" not in base.to_dict()["reward"]["data"]
    # GeomNet: its 13 features per patch for the reward model and the critics' trunk alike.
    p, changes = mod._variant(base, mod._parser().parse_args(["--out", "o", "--encoder", "geomnet"]))
    assert changes == {"encoder": "geomnet"} and p.encoder == "geomnet"
    assert p.reward.model.feature_dim == p.networks.trunk.feature_dim == 13 != base.reward.model.feature_dim
    assert p.reward.model.encoder == p.networks.trunk.encoder == "geomnet" and p.geomnet_config.image_size == p.image_px
    # The standard's schedule on its previous 24 + 12 drives, back from the preset's 5 epochs.
    std = get_preset("standard")
    p, changes = mod._variant(std, mod._parser().parse_args(["--out", "o", "--reward-schedule", "12", "2", "10"]))
    assert changes == {"reward.epochs": 12, "reward.warmup_epochs": 2, "reward.t0_epochs": 10,
                       "reward.patience_epochs": 12, "reward.plot_every": 12}
    assert (std.reward.epochs, std.reward.warmup_epochs, std.reward.t0_epochs) == (5, 1, 4)
    assert p.reward == dataclasses.replace(std.reward, epochs=12, warmup_epochs=2, t0_epochs=10, patience_epochs=12,
                                           plot_every=12)
    assert dataclasses.replace(p, reward=std.reward) == std


def test_halo_dwa_influence_bad_input_is_one_line_exit_2(tmp_path, bad_input):
    """No finished run, or a robot the run did not drive: one line naming it, exit 2 (the
    drive itself: test_benchmark_pipeline's test on the tiny run)."""
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "manifest.json").write_text("{not json")
    (tmp_path / "half" / "eval").mkdir()
    for name in ("results.json", "worlds.npz"):
        (tmp_path / "half" / "eval" / name).write_text("{}")
    for args, needle in ((["--run", tmp_path / "none"], "manifest.json: missing"),
                         (["--run", tmp_path / "half"], "manifest.json: not a benchmark run"),
                         (["--run", tmp_path / "half", "--nope"], "--nope"),
                         (["--run", tmp_path / "half", "--lambda-halo", "-1"], "--lambda-halo"),
                         (["--run", tmp_path / "half", "--lambda-halo", "nan"], "--lambda-halo")):
        bad_input.check(args, script="experiments/halo_dwa_influence.py", inputs=[tmp_path / "half"],
                        match=re.escape(needle))


def test_reward_terms_bad_input_is_one_line_exit_2(tmp_path, bad_input):
    """No finished run, a run without HALO relabelling, a frame count below 1: one line naming
    it, exit 2 (the split itself: test_benchmark_pipeline's test on the tiny run)."""
    run = tmp_path / "run"
    (run / "eval").mkdir(parents=True)
    (run / "manifest.json").write_text(json.dumps({"preset": "tiny", "config": {"eval": {}}}))
    (run / "eval" / "results.json").write_text(json.dumps(
        {"scenarios": [], "trials": 1, "robots": [], "robot_seeds": {}}))
    (run / "eval" / "worlds.npz").write_bytes(b"")
    for args, needle in ((["--run", tmp_path / "none"], "manifest.json: missing"),
                         (["--run", run], "no halo_seed<s>.npz"),
                         (["--run", run, "--frames", "0"], "--frames"),
                         (["--run", run, "--frames", "x"], "--frames")):
        bad_input.check(args, script="experiments/reward_terms.py", inputs=[run], match=re.escape(needle))


def test_encoder_noise_bad_input_is_one_line_exit_2(capsys, load_script):
    """(In process: its main(argv); usage errors exit through SystemExit, the rest return 2.)"""
    main = load_script("experiments/encoder_noise.py").main
    for args, needle in ((["--preset", "nope"], "nope"), (["--encoders", "dinov2_vits14"], "--encoders"),
                         (["--encoders", ","], "--encoders"), (["--layouts", "0"], "--layouts"),
                         (["--poses", "x"], "--poses")):
        try:
            code = main(args)
        except SystemExit as e:
            code = e.code
        lines = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and needle in lines[0], (args, lines)
        assert "Traceback" not in lines[0]


def test_encoder_noise_on_the_tiny_preset(load_script):
    """A lit scenario without noise renders the same pixels twice (cosine 1); in low light the
    smooth filters keep the tokens closer to their clean selves than the white ones do."""
    import contextlib
    import io
    import json

    mod = load_script("experiments/encoder_noise.py")

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert mod.main(["--preset", "tiny", "--layouts", "2", "--poses", "2"]) == 0
    r = json.loads(buf.getvalue())
    assert r["mean_pixel"]["eval_crosswalk"]["degraded"] == r["mean_pixel"]["eval_crosswalk"]["clean"]
    for name in ("patchproj_std", "patchproj_smooth"):
        assert abs(r[name]["eval_crosswalk"]["degraded_vs_clean"] - 1.0) < 1e-6
        assert -1.0 <= r[name]["eval_lowlight"]["between_frames"] <= 1.0
    assert r["mean_pixel"]["eval_lowlight"]["degraded"] < 0.5 * r["mean_pixel"]["eval_lowlight"]["clean"]
    assert (r["patchproj_std"]["eval_lowlight"]["degraded_vs_clean"]
            < r["patchproj_smooth"]["eval_lowlight"]["degraded_vs_clean"] < 1.0)


def test_lowlight_ablation_without_a_finished_run_is_one_line_exit_2(tmp_path, bad_input):
    """(Its drive: test_benchmark_pipeline's test on the tiny run.)"""
    for args, needle in ((["--run", tmp_path / "none"], "manifest.json: missing"),
                         (["--run", tmp_path, "--methods", ","], "--methods"),
                         (["--run", tmp_path, "--nope"], "--nope")):
        bad_input.check(args, script="experiments/lowlight_ablation.py", inputs=[tmp_path], match=re.escape(needle))


def test_geomnet_transfer_on_the_tiny_preset(tmp_path, capsys, bad_input, load_script):
    """A GeomNet bundle scored on the tiny preset's evaluation views: the metrics of every
    scenario in range and the class recalls computed by hand on the same arrays; a missing,
    damaged or wrong-size bundle is one line and exit 2."""
    import contextlib
    import io
    import json

    import jax
    import jax.numpy as jnp
    import numpy as np

    from halo_jax.benchmark.presets import get_preset
    from halo_jax.export import export_encoder
    from halo_jax.nn.geomnet import GeomNet, GeomNetConfig

    mod = load_script("experiments/geomnet_transfer.py")
    tiny = get_preset("tiny")
    cfg = GeomNetConfig(image_size=tiny.image_px, width=4, context_layers=1, steps=20, chunk=20)
    params = GeomNet(cfg).init(jax.random.key(0), jnp.zeros((1, tiny.image_px, tiny.image_px, 3), jnp.uint8))["params"]
    bundle = export_encoder(tmp_path / "g.msgpack", params, cfg)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert mod.main(["--bundle", str(bundle), "--preset", "tiny", "--layouts", "1", "--poses", "2"]) == 0
    r = json.loads(buf.getvalue())
    for scenario in tiny.eval.scenarios:
        m = r[scenario]
        assert 0.0 <= m["class_accuracy"] <= 1.0 and m["depth_mae_m"] >= 0.0
        assert all(0.0 <= v <= 1.0 for v in m["class_recall"].values()) and m["class_recall"]
    t = np.zeros((1, 3, 13))
    t[0, [0, 1], 4 + 4], t[0, 2, 4 + 8] = 1.0, 1.0  # two floor patches, one sky
    p = t.copy()
    p[0, 1, 4 + 4], p[0, 1, 4 + 8] = 0.0, 1.0  # the second floor patch read as sky
    assert mod.class_recalls(p, t) == {"floor": 0.5, "sky": 1.0}
    other = export_encoder(tmp_path / "o.msgpack", GeomNet(dataclasses.replace(cfg, image_size=28)).init(
        jax.random.key(0), jnp.zeros((1, 28, 28, 3), jnp.uint8))["params"], dataclasses.replace(cfg, image_size=28))
    (tmp_path / "cut.msgpack").write_bytes(bundle.read_bytes()[:100])
    for args, needle in ((["--bundle", str(tmp_path / "none.msgpack")], "no such bundle"),
                         (["--bundle", str(tmp_path / "cut.msgpack")], "not a msgpack encoder bundle"),
                         (["--bundle", str(other), "--preset", "tiny"], "GeomNet reads 28 px images"),
                         (["--bundle", str(bundle), "--preset", "nope"], "nope"),
                         (["--bundle", str(bundle), "--layouts", "0"], "--layouts")):
        bad_input.check(args, script="experiments/geomnet_transfer.py", inputs=[tmp_path], match=re.escape(needle))


SCRIPTS = sorted(p for d in ("experiments", "data_tools") for p in (ROOT / d).glob("*.py")
                 if "def main(argv" in p.read_text())


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_script_runs_from_the_command_line(script):
    """`python SCRIPT --help` from another directory: exit 0 and its usage (the scripts' input
    checks run in process, through their `main(argv)`: the tests above)."""
    p = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120,
                       cwd=script.parents[2])
    assert p.returncode == 0 and p.stdout.startswith("usage: "), p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_scripts_usage_error_is_one_line_exit_2(script, capsys, load_script):
    """An unknown flag: one stderr line pointing at --help, exit 2, no usage block (in process:
    the scripts' `main(argv)`)."""
    mod = load_script(str(script.relative_to(ROOT)))
    with pytest.raises(SystemExit) as exc:
        mod.main(["--no-such-flag"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(lines) == 1 and lines[0].endswith("--help)"), lines
