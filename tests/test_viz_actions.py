"""The appendix's qualitative figure: policies' actions as arcs (`halo-jax show-actions`)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.geometry import CameraConfig, encoder_resize, ground_homography
from halo_jax.viz.actions import (PAPER_GROUPS, actions_figure, episode_goals, evenly_spaced_frames,
                                  policy_actions, show_actions)

CAM = CameraConfig.scand_jackal().encoder_view(56, 64)


def _lines(ax):
    return [(np.asarray(line.get_xydata()), line.get_color(), line.get_linestyle()) for line in ax.get_lines()]


def test_arcs_are_the_ground_projection_of_the_held_actions():
    import matplotlib.colors as mcolors

    images = [np.full((56, 56, 3), 128, np.uint8)] * 2
    acts = {"HALO-IQL": np.array([[1.0, 0.0], [1.0, 0.6]]), "HER-IQL": np.array([[0.5, -0.6], [0.8, 0.0]])}
    recorded = np.array([[1.2, 0.0], [0.6, 0.3]], np.float32)
    fig = actions_figure(images, CAM, acts, recorded, horizon_s=3.0, frames=[3, 9])
    axes = fig.axes
    assert len(axes) == 2
    h = np.asarray(ground_homography(CAM), np.float64)
    for col, ax in enumerate(axes):
        lines = _lines(ax)
        assert len(lines) == 4  # recorded (white under black dashes) + two methods
        for name, want_color in (("HALO-IQL", "#2ca02c"), ("HER-IQL", "#d62728")):
            xy, color, _ = next(line for line in lines if mcolors.to_hex(line[1]) == want_color)
            v, w = acts[name][col]
            # Independent reference: the exact arc, through the homography, by hand.
            t = np.arange(31) * 0.1
            x = v * t if w == 0 else v * np.sin(w * t) / w
            y = 0 * t if w == 0 else v * (1 - np.cos(w * t)) / w
            uvw = np.stack([x, y, np.ones_like(x)], -1) @ h.T
            ok = uvw[:, 2] > 1e-6
            np.testing.assert_allclose(xy, uvw[ok, :2] / uvw[ok, 2:], atol=0.05)
            if w == 0:  # straight ahead: the image's centre column
                np.testing.assert_allclose(xy[:, 0], CAM.cx, atol=1e-3)
            else:  # left turn: the arc bends to smaller u; right: larger
                assert np.sign(xy[-1, 0] - CAM.cx) == -np.sign(w)
        dashed = [line for line in lines if line[2] == "--"]
        assert len(dashed) == 1 and mcolors.to_hex(dashed[0][1]) == "#000000"
        assert ax.get_title().startswith(f"frame {[3, 9][col]}: recorded")
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["HALO-IQL", "HER-IQL", "recorded action"]
    w, h_in = fig.get_size_inches()
    assert w >= 6.0 and h_in >= 3.5  # readable: 3.2 in per frame
    with pytest.raises(ValueError, match="no actions for 'HALO-BC'"):
        actions_figure(images, CAM, acts, recorded, groups=PAPER_GROUPS)


def test_paper_layout_two_panels():
    images = [np.zeros((56, 56, 3), np.uint8)] * 5
    acts = {n: np.tile([[0.5, 0.1]], (5, 1)) for g in PAPER_GROUPS for n in g}
    fig = actions_figure(images, CAM, acts, np.zeros((5, 2), np.float32), groups=PAPER_GROUPS)
    assert len(fig.axes) == 10
    assert len(_lines(fig.axes[0])) == 2  # two BC methods; recorded 0 m/s draws no arc


def test_goals_and_frames_by_hand():
    assert evenly_spaced_frames(21, 5) == [0, 5, 10, 15, 20]
    assert evenly_spaced_frames(3, 1) == [0]
    # Straight along +y (heading pi/2) at 1 m per frame: the goal 10 m ahead is dead ahead.
    pose = np.stack([np.zeros(15), np.arange(15.0), np.full(15, math.pi / 2)], -1)
    g = episode_goals(pose, [0, 2, 10])
    np.testing.assert_allclose(g, [[10, 0], [10, 0], [4, 0]], atol=1e-5)  # frame 10: the last pose, 4 m
    # Facing +x at the origin, the path turns to (0, 5): bearing +90 deg, 5 m.
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    np.testing.assert_allclose(episode_goals(pose, [0]), [[5.0, math.pi / 2]], atol=1e-5)


# --- show-actions on an episode and bundles ---------------------------------------------------

def _trunk(size=56):
    from halo_jax.nn.reward_model import RewardModelConfig

    grid = size // 14
    return RewardModelConfig(num_patches=grid * grid, feature_dim=8, d_model=8, num_layers=1, num_heads=2,
                             mlp_dim=16, head_hidden=(8,), mask_hw=(2 * grid, 2 * grid), image_size=size,
                             resize_short=encoder_resize(size), encoder="patchproj",
                             transformer_dropout=0.0, head_dropout=0.0)


def _policy_bundle(path, seed, trunk):
    from halo_jax.export import export_policy
    from halo_jax.nn.policy import ActionScale, GaussianPolicy, NetworkConfig
    from halo_jax.robots import RobotConfig

    net = NetworkConfig(trunk=trunk, hidden=(8, 8), action_scale=ActionScale.from_robot(RobotConfig.jackal()))
    f = jnp.zeros((1, trunk.num_patches, trunk.feature_dim))
    shapes = jax.eval_shape(GaussianPolicy(net).init, jax.random.key(0), f, jnp.zeros((1, 2)))
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: (0.5 * rng.standard_normal(x.shape)).astype(x.dtype), shapes)
    return export_policy(path, params, net, meta={"algo": "test"})


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from halo_jax.data.episode import write_episode
    from halo_jax.data.features import EvalTransform
    from halo_jax.export import export_reward
    from halo_jax.nn.reward_model import RewardModel, model_camera

    root = tmp_path_factory.mktemp("show")
    t = 12
    ep = root / "ep"
    pose = np.stack([np.arange(t) * 0.5, np.zeros(t), np.zeros(t)], -1)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (72, 128, 3), np.uint8) for _ in range(t)]
    write_episode(ep, stamps=np.arange(t) * 0.2, pose=pose, v=np.full(t, 0.8), omega=np.linspace(-0.4, 0.4, t),
                  images=images, meta={"camera": "jackal"})
    trunk = _trunk()
    feats = rng.normal(size=(t, trunk.num_patches, trunk.feature_dim)).astype(np.float16)
    np.save(ep / "features.npy", feats)
    (ep / "features.json").write_text(json.dumps({
        "encoder": "patchproj", "shape": list(feats.shape), "dtype": "float16", "complete": True, "num_frames": t,
        "transform": EvalTransform(resize_short=64, crop=56).to_json(72, 128)}))
    bundles = {name: str(_policy_bundle(root / f"{name}.msgpack", k, trunk))
               for k, name in enumerate(n for g in PAPER_GROUPS for n in g)}
    other = str(_policy_bundle(root / "big.msgpack", 9, _trunk(112)))
    f = jnp.zeros((1, trunk.num_patches, trunk.feature_dim))
    shapes = jax.eval_shape(RewardModel(trunk).init, jax.random.key(3), f, jnp.zeros((1, 4, 2)))["params"]
    reward = str(export_reward(root / "reward.msgpack", jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
                               trunk, camera=model_camera(trunk)))
    return {"root": root, "ep": ep, "bundles": bundles, "other": other, "reward": reward, "feats": feats}


def test_show_actions_writes_the_papers_figure(setup, capsys):
    from halo_jax.cli import main
    from halo_jax.export import load_policy

    import cv2

    out = setup["root"] / "fig.png"
    argv = ["show-actions", "--episode", str(setup["ep"]), "--frames", "5", "--out", str(out)]
    for name, path in setup["bundles"].items():
        argv += ["--bundle", f"{name}={path}"]
    assert main(argv) == 0 and capsys.readouterr().out.strip() == str(out)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] >= 1400 and img.shape[0] >= 600  # 5 frames x 2 panels, 90 dpi
    # The actions drawn are the bundles' mean actions on the frames' features and goals.
    frames = evenly_spaced_frames(12, 5)
    assert frames == [0, 3, 6, 8, 11]
    pose = np.stack([np.arange(12) * 0.5, np.zeros(12), np.zeros(12)], -1)
    goals = episode_goals(pose, frames)
    actors = {n: load_policy(p) for n, p in setup["bundles"].items()}
    acts = policy_actions(actors, setup["feats"][frames].astype(np.float32), goals)
    for name, a in acts.items():
        want = np.asarray(actors[name].act(jnp.asarray(setup["feats"][frames[1]], jnp.float32), goals[1]))
        np.testing.assert_allclose(a[1], want, rtol=1e-4, atol=1e-5)
        assert a.shape == (5, 2) and np.all(a[:, 0] >= 0.0) and np.all(a[:, 0] <= 2.0)
    # Explicit frames through the library call.
    out2 = show_actions(setup["root"] / "fig2.png", setup["ep"], {"HALO-IQL": setup["bundles"]["HALO-IQL"]},
                        frames=[0, 11])
    assert cv2.imread(str(out2)).shape[1] >= 500


def test_benchmark_run_layout(setup, tmp_path):
    import shutil

    from halo_jax.viz.actions import BENCHMARK_BUNDLES, show_benchmark_actions

    run = tmp_path / "run"
    (run / "bundles").mkdir(parents=True)
    (run / "episodes").mkdir()
    shutil.copytree(setup["ep"], run / "episodes" / "first")
    shutil.copytree(setup["ep"], run / "episodes" / "second")
    for name, stem in BENCHMARK_BUNDLES.items():
        shutil.copy(setup["bundles"][name], run / "bundles" / f"{stem}.msgpack")
    index = {"episodes": [{"episode": "first"}, {"episode": "second"}]}
    (run / "episodes" / "index.json").write_text(json.dumps(index))
    out = show_benchmark_actions(run, tmp_path / "actions.png", frames=5)
    assert out.exists()
    from halo_jax.errors import InputError

    with pytest.raises(InputError, match="no episode has 40 frames"):
        show_benchmark_actions(run, tmp_path / "a2.png", frames=40)
    assert not (tmp_path / "a2.png").exists()


def _bad_cases(s):
    ep, b = str(s["ep"]), s["bundles"]["HALO-IQL"]
    return [
        ("missing-episode", ["--episode", str(s["root"] / "nope"), "--bundle", f"A={b}"], r"nope: not an episode"),
        ("reward-bundle", ["--episode", ep, "--bundle", f"A={s['reward']}"],
         r"reward\.msgpack: not a halo-jax/policy-bundle"),
        ("size-mismatch", ["--episode", ep, "--bundle", f"A={b}", "--bundle", f"B={s['other']}"],
         r"big\.msgpack: network\.trunk\.image_size: 112, .* \(camera size mismatch\)"),
        ("features-size", ["--episode", ep, "--bundle", f"B={s['other']}"],
         r"features\.json: features are \[16, 8\] per frame, the bundles read \[64, 8\]"),
        ("no-equals", ["--episode", ep, "--bundle", b], r"--bundle: expected NAME=PATH"),
        ("too-many-frames", ["--episode", ep, "--bundle", f"A={b}", "--frames", "40"], r"--frames: 40 frames asked"),
        ("bad-at", ["--episode", ep, "--bundle", f"A={b}", "--at", "0,99"],
         r"frames: frame 99 is out of range for an episode of 12"),
        ("at-not-int", ["--episode", ep, "--bundle", f"A={b}", "--at", "0,x"], r"--at: expected comma-separated"),
    ]


@pytest.mark.parametrize("case", range(8))
def test_bad_inputs(setup, bad_input, case):
    name, argv, match = _bad_cases(setup)[case]
    out = setup["root"] / f"bad_{name}.png"
    inputs = [setup["ep"], setup["bundles"]["HALO-IQL"], setup["other"], setup["reward"]]
    bad_input.check(["show-actions", *argv, "--out", str(out)], inputs=inputs, outputs=[out], match=match)


def test_aspect_mismatch_is_refused(setup, tmp_path, bad_input):
    import shutil

    ep = tmp_path / "ep43"
    shutil.copytree(setup["ep"], ep)
    meta = json.loads((ep / "meta.json").read_text())
    meta["camera"] = "d435i"
    (ep / "meta.json").write_text(json.dumps(meta))
    # The frames are 16:9 and so is the D435i preset: accepted. A 4:3 claim is refused.
    assert show_actions(tmp_path / "ok.png", ep, {"A": setup["bundles"]["HALO-IQL"]}, frames=2).exists()
    meta["image_hw"] = [96, 128]
    (ep / "meta.json").write_text(json.dumps(meta))
    out = tmp_path / "x.png"
    bad_input.check(["show-actions", "--episode", str(ep), "--bundle", f"A={setup['bundles']['HALO-IQL']}",
                     "--out", str(out)], inputs=[ep], outputs=[out],
                    match=r"meta\.json: image_hw: 128x96 frames are not the aspect of camera 'd435i' "
                          r"\(1280x720\) \(camera size mismatch\)")
