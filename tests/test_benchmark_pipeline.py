"""The benchmark pipeline: the tiny preset end to end (two seeds, every rung of the diagnostic
ladder, VANP), the table's structure, resume, determinism.

The whole tiny pipeline runs once per session (module fixture, a few minutes on 2 CPU cores);
the resume test reruns its learned half (reward model to VANP) in a copy and must reproduce
every bundle byte for byte while skipping the finished stages.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.benchmark import evaluate as E
from halo_jax.benchmark.pipeline import MARKER_DIR, preset_stages, run_benchmark
from halo_jax.benchmark.presets import get_preset
from halo_jax.benchmark.table import LADDER, METHODS, PAPER_TABLE1, SCENARIOS
from halo_jax.sim.families import time_of_day

OURS = ("dwa", "vanp", "her_td3bc", "her_iql", "halo_td3bc", "halo_iql", "halo_dwa")
SEEDED = ("vanp", "her_td3bc", "her_iql", "halo_td3bc", "halo_iql", "halo_dwa", "bc", "oracle_iql", "oracle_td3bc",
          "privileged_iql")


# The tiny preset's stages (all but GeomNet's); the stage before the closed loops: the learned half ends here.
STAGES = preset_stages(get_preset("tiny"))
LAST_TRAINING_STAGE = STAGES[STAGES.index("evaluate") - 1]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The tiny preset's run, in two calls: the training stages, then evaluate and report (a
    resume), all with the suite's fast-compiling XLA settings: its closed loops are short enough
    that XLA's optimisations would cost more compiling than they save running (tests/README.md
    gives the figures)."""
    out = tmp_path_factory.mktemp("bench") / "run"
    lines: list[str] = []
    run_benchmark(get_preset("tiny"), out, progress=False, log=lines.append, stop_after=LAST_TRAINING_STAGE)
    manifest = run_benchmark(get_preset("tiny"), out, progress=False, log=lines.append)
    return out, manifest, lines


# ----------------------------------------------------------------------------- presets and evaluation pieces


@pytest.mark.parametrize("name", ["tiny", "demo", "standard", "paper"])
def test_preset_cameras_agree(name):
    from halo_jax.nn.reward_model import model_camera

    p = get_preset(name)
    rec = p.record_camera
    # The recorded frame's short side is resize_px and its aspect the preset camera's, so the
    # features' eval transform (resize_px, crop image_px) is a pure centre crop of it ...
    assert rec.height == p.resize_px and rec.width == int(p.resize_px * 1280 / 720)
    assert rec.center_cropped(p.image_px, resize=p.resize_px) == p.encoder_camera
    # ... and the reward model's masks and the closed loop's renders use that same view.
    assert model_camera(p.reward.model) == p.encoder_camera
    assert model_camera(p.networks.trunk) == p.encoder_camera
    # The model configs record the transform their features came from (bundles carry it).
    assert p.reward.model.resize_short == p.networks.trunk.resize_short == p.resize_px
    g = p.image_px // 14
    assert p.reward.model.num_patches == g * g and p.reward.model.mask_hw == (2 * g, 2 * g)
    assert p.eval.max_steps * p.eval.dt == pytest.approx(p.eval.time_limit_s)


def test_paper_preset_is_the_papers_sizes():
    p = get_preset("paper")
    m = p.reward.model
    assert (p.encoder, p.image_px, p.resize_px) == ("dinov2_vits14", 224, 256)
    assert (m.num_layers, m.num_heads, m.d_model, m.head_hidden) == (2, 6, 384, (256, 256))
    assert (p.reward.epochs, p.reward.batch_size, p.reward.learning_rate) == (200, 256, 2e-4)
    assert p.eval.trials == 10 and len(p.eval.scenarios) == 3


def test_polar_goal_hand_values():
    g = np.asarray(E.polar_goal(jnp.asarray([[3.0, 4.0], [0.0, -2.0]])))
    np.testing.assert_allclose(g, [[5.0, np.arctan2(4, 3)], [2.0, -np.pi / 2]], rtol=1e-6)


def test_trial_worlds_are_seeded_and_randomised():
    import dataclasses

    from halo_jax.sim.families import make_world

    ev = dataclasses.replace(get_preset("tiny").eval, trials=4, world_seeds=(0, 3))
    a = E.trial_worlds("eval_lowlight", ev)
    b = E.trial_worlds("eval_lowlight", ev)
    np.testing.assert_array_equal(np.asarray(a.start), np.asarray(b.start))
    np.testing.assert_array_equal(np.asarray(a.ped_pos), np.asarray(b.ped_pos))
    # Trials cycle over the layouts: 0 and 2 in layout 0, 1 and 3 in layout 3 ...
    for i, ws in enumerate((0, 3, 0, 3)):
        np.testing.assert_array_equal(np.asarray(a.box_center[i]),
                                      np.asarray(make_world("eval_lowlight", ws).box_center))
    assert not np.array_equal(np.asarray(a.box_center[0]), np.asarray(a.box_center[1]))
    # ... and within one layout each trial draws its own start and pedestrians.
    assert not np.allclose(np.asarray(a.start[0]), np.asarray(a.start[2]))
    assert not np.allclose(np.asarray(a.ped_pos[0]), np.asarray(a.ped_pos[2]))



def test_jittered_start_is_free_within_bounds_and_training_drives_use_it():
    """In the open, the start moves by the first uniform draw (by hand: start + u * jitter); next to
    a box, every returned start is free and within the jitter, shrunk where the full one collides;
    a training drive's start is jittered only when `DriveConfig` asks, from the drive's seed."""
    from halo_jax.benchmark.pipeline import _drive_world
    from halo_jax.benchmark.presets import DriveConfig
    from halo_jax.errors import InputError
    from halo_jax.robots import RobotConfig
    from halo_jax.sim import families as F
    from halo_jax.sim import world as W
    from halo_jax.sim.dynamics import in_collision

    robot = RobotConfig.jackal()

    def world(build):
        b = F.WorldBuilder(W.WorldShape(raster_hw=(40, 40), cell_m=0.5, max_boxes=1, max_cylinders=1,
                                        max_pedestrians=1), np.random.default_rng(0), background=W.SIDEWALK)
        build(b)
        return b.build(start=(5.0, 5.0, 0.3), goal=(15.0, 5.0), family="sidewalk")

    jit = np.array([0.4, 0.4, 0.25])
    open_ = world(lambda b: None)
    for seed in range(5):
        u = np.random.default_rng(seed).uniform(-1.0, 1.0, size=3)
        got = E.jittered_start(open_, np.random.default_rng(seed), 0.4, 0.25, robot)
        np.testing.assert_allclose(got, np.array([5.0, 5.0, 0.3]) + u * jit, rtol=0, atol=1e-6)
    # A box whose face is 0.2 m ahead of the robot's front: many full jitters touch it (0.1 m margin).
    face = 5.0 + 0.5 * robot.length_m + 0.2
    boxed = world(lambda b: b.box(face + 0.5, 5.0, 0.5, 2.0, 1.0, (1, 1, 1)))
    shrunk = 0
    for seed in range(40):
        got = E.jittered_start(boxed, np.random.default_rng(seed), 0.4, 0.25, robot)
        assert np.all(np.abs(got - np.array([5.0, 5.0, 0.3])) <= jit + 1e-9)
        assert not bool(in_collision(jnp.asarray(got, jnp.float32), boxed, robot, margin_m=0.1))
        u = np.random.default_rng(seed).uniform(-1.0, 1.0, size=3)
        shrunk += not np.allclose(got, np.array([5.0, 5.0, 0.3]) + u * jit, atol=1e-6)
    assert shrunk > 0
    d0 = DriveConfig()
    assert _drive_world(d0, robot, open_, 7) is open_
    d = DriveConfig(start_jitter_m=0.4, start_jitter_rad=0.25)
    a, b = _drive_world(d, robot, open_, 7), _drive_world(d, robot, open_, 8)
    np.testing.assert_array_equal(np.asarray(a.start), np.asarray(_drive_world(d, robot, open_, 7).start))
    assert not np.allclose(np.asarray(a.start), np.asarray(b.start))
    np.testing.assert_array_equal(np.asarray(a.box_center), np.asarray(open_.box_center))  # only the start moves
    with pytest.raises(InputError, match="drives.start_jitter_rad"):
        DriveConfig(start_jitter_rad=-0.1)

def test_training_drives_get_oncoming_walkers_only_when_asked():
    """`DriveConfig.oncoming_walkers`: each expert world gets its walkers along the part of its first
    drive that ran (`trace.active`), drawn from its own world seed; the count is checked."""
    from types import SimpleNamespace

    from halo_jax.benchmark.pipeline import _with_oncoming_walkers
    from halo_jax.benchmark.presets import DriveConfig
    from halo_jax.errors import InputError
    from halo_jax.sim import families as F
    from halo_jax.sim import world as W

    worlds = W.stack_worlds([F.make_world("sidewalk", 3), F.make_world("corridor", 4)])
    t = np.arange(30)
    pose = np.zeros((2, 30, 3), np.float32)
    pose[0, :, 0], pose[0, :, 1] = 1.5 + 0.4 * t, np.asarray(worlds.start)[0, 1]
    pose[1, :, 0], pose[1, :, 1] = 1.2 + 0.3 * t, np.asarray(worlds.start)[1, 1]
    active = t[None] < np.array([[30], [20]])  # the second drive ended after 20 steps
    d = DriveConfig(oncoming_walkers=2)
    got = _with_oncoming_walkers(d, worlds, SimpleNamespace(pose=pose, active=active), [1003, 1004])
    for r, (seed, n) in enumerate(((1003, 30), (1004, 20))):
        want = F.add_oncoming_walkers(W.unstack_world(worlds, r), pose[r, :n, :2], 2,
                                      np.random.default_rng([seed, 2]), d.dt)
        for a, b in zip(jax.tree.leaves(W.unstack_world(got, r)), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(np.asarray(want.ped_valid).sum()) > int(np.asarray(worlds.ped_valid)[r].sum())
    assert DriveConfig().oncoming_walkers == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="drives.oncoming_walkers"):
            DriveConfig(oncoming_walkers=bad)


def test_trial_metrics_against_hand_values():
    t = np.linspace(0.0, 1.0, 11)
    expert = np.stack([10 * t, 0 * t], -1)[None]                     # 10 m straight
    same = expert.copy()
    detour = np.stack([10 * t, 2.0 * np.sin(np.pi * t)], -1)[None]   # bulges 2 m sideways
    stopped = np.concatenate([expert[:, :6], np.repeat(expert[:, 5:6], 5, 1)], 1)  # stops at 5 m
    run = {"path": np.concatenate([same, detour, stopped]).astype(np.float32),
           "reached": np.array([True, True, False]), "collided": np.array([False, True, False])}
    ex = {"path": np.repeat(expert, 3, 0).astype(np.float32)}
    m = E.trial_metrics(run, ex)
    np.testing.assert_array_equal(m["success"], [True, False, False])  # a collision is no success
    np.testing.assert_allclose(m["norm_length"][[0, 2]], [1.0, 0.5], rtol=1e-5)
    seg = np.hypot(np.diff(detour[0, :, 0]), np.diff(detour[0, :, 1])).sum()
    np.testing.assert_allclose(m["norm_length"][1], seg / 10.0, rtol=1e-5)
    np.testing.assert_allclose(m["frechet"], [0.0, 2.0, 5.0], atol=1e-5)


def test_trial_metrics_continuous_frechet_against_the_exact_one():
    from halo_jax.metrics import continuous_frechet

    t = np.linspace(0.0, 1.0, 41)
    expert = np.stack([10 * t, 0 * t], -1)                            # 10 m straight
    detour = np.stack([10 * t, 2.0 * np.sin(np.pi * t)], -1)          # the peak (5, 2) is 2 m from it
    stopped = np.concatenate([expert[:21], np.repeat(expert[20:21], 20, 0)])  # stops at 5 m
    zigzag = expert + np.stack([0 * t, 0.3 * (np.arange(41) % 2)], -1)
    paths = np.stack([expert, detour, stopped, zigzag]).astype(np.float32)
    run = {"path": paths, "reached": np.ones(4, bool), "collided": np.zeros(4, bool)}
    ex = {"path": np.repeat(expert[None], 4, 0).astype(np.float32)}
    m = E.trial_metrics(run, ex, frechet_tol=0.05)
    exact = [continuous_frechet(p, expert.astype(np.float32)) for p in paths]
    np.testing.assert_allclose(exact[:3], [0.0, 2.0, 5.0], atol=1e-5)   # hand values
    assert np.all(m["frechet_cont_err"] <= 0.1 + 1e-12)
    assert np.all(np.abs(m["frechet_cont"] - exact) <= m["frechet_cont_err"] + 1e-9)
    # The zigzag's vertex coupling pays its 0.3 m teeth; continuously they are 0.3 m too, but
    # the discrete distance is never below the continuous one.
    assert np.all(m["frechet"] >= np.asarray(exact) - 1e-5)
    # Without a tolerance the metrics are the discrete ones alone, as before.
    assert "frechet_cont" not in E.trial_metrics(run, ex)


def test_trial_worlds_free_for_every_robot_given():
    import dataclasses

    from halo_jax.robots import RobotConfig
    from halo_jax.sim.dynamics import in_collision

    ev = dataclasses.replace(get_preset("tiny").eval, trials=3)
    both = (RobotConfig.husky(), RobotConfig.jackal())
    w = E.trial_worlds("eval_glass_hallway", ev, robot=both)
    for i in range(3):
        wi = jax.tree.map(lambda x: x[i], w)
        for r in both:
            assert not bool(in_collision(wi.start, wi, r, margin_m=0.1)), (i, r.name)
    # The Jackal alone gets the same layouts and pedestrians (only a start may jitter less).
    j = E.trial_worlds("eval_glass_hallway", ev, robot=RobotConfig.jackal())
    np.testing.assert_array_equal(np.asarray(w.box_center), np.asarray(j.box_center))


def test_probe_views_walk_on_from_each_layouts_start():
    """The experiments' views: per scenario its first 2 trial worlds (the protocol's), each from
    its start and 2 m, then 4 m, on along the start heading (by hand), with one render key each."""
    import dataclasses

    p = get_preset("tiny")
    views = list(E.probe_views(p, 2, 3))
    assert [v[0] for v in views] == [s for s in p.eval.scenarios for _ in range(6)]
    keys = set()
    for s, scenario in enumerate(p.eval.scenarios):
        worlds = E.trial_worlds(scenario, dataclasses.replace(p.eval, trials=2), robot=p.robot_config)
        for i in range(2):
            x, y, yaw = np.asarray(worlds.start[i], np.float64)
            for k in range(3):
                _, w, pose, key = views[6 * s + 3 * i + k]
                np.testing.assert_array_equal(np.asarray(w.box_center), np.asarray(worlds.box_center[i]))
                np.testing.assert_allclose(pose, [x + 2.0 * k * np.cos(yaw), y + 2.0 * k * np.sin(yaw), yaw], atol=1e-5)
                keys.add(tuple(np.asarray(jax.random.key_data(key)).ravel()))
    assert len(keys) == len(views)


def test_summarise_makes_table_cells():
    metrics = {"dwa": {"success": np.array([1, 0, 1, 1], bool), "norm_length": np.array([1.0, 0.5, 2.0, 1.0]),
                       "frechet": np.array([0.0, 1.0, 2.0, 4.0])}}
    cells = E.summarise(metrics, ("eval_crosswalk", "eval_lowlight"), 2, SCENARIOS)
    assert cells["scenario1"]["dwa"].success == 50.0 and cells["scenario2"]["dwa"].success == 100.0
    assert cells["scenario1"]["dwa"].norm_length == 0.75 and cells["scenario2"]["dwa"].frechet == 3.0
    assert cells["scenario1"]["dwa"].trials == 2 and cells["scenario1"]["dwa"].seeds == 1
    # One seed: the success interval is Wilson's (1 of 2: [9.5, 90.5] %).
    lo, hi = cells["scenario1"]["dwa"].success_ci
    assert (round(lo, 1), round(hi, 1)) == (9.5, 90.5)


def test_summarise_over_seeds():
    # Two seeds x (2 scenarios x 2 trials): the cell pools both seeds and keeps each seed's figures.
    succ = np.array([[1, 1, 0, 0], [0, 1, 1, 1]], bool)
    nl = np.array([[1.0, 2.0, 0.5, 0.5], [3.0, 2.0, 1.0, 1.0]])
    metrics = {"halo_iql": {"success": succ, "norm_length": nl, "frechet": nl * 2}}
    c = E.summarise(metrics, ("eval_crosswalk", "eval_lowlight"), 2, SCENARIOS)["scenario1"]["halo_iql"]
    assert (c.seeds, c.trials) == (2, 2)
    assert c.success == 75.0 and c.norm_length == 2.0 and c.frechet == 4.0
    assert [tuple(p) for p in c.per_seed] == [(100.0, 1.5, 3.0), (50.0, 2.5, 5.0)]
    assert 0.0 <= c.success_ci[0] <= 75.0 <= c.success_ci[1] <= 100.0
    assert c.norm_length_ci[0] <= 2.0 <= c.norm_length_ci[1]



def test_records_say_what_each_trial_hit_unseeded_and_per_seed():
    """A robot driving straight at 1 m/s into an opaque box, a glass pane, a standing pedestrian,
    past nothing (the time limit) and onto its goal: each trial's record names how it ended, for
    one policy (`run_method`) and for every seed of a seeded one (`run_seeds`; seed 1 stands still,
    so all its trials reach the time limit)."""
    from halo_jax.robots import RobotConfig
    from halo_jax.sim import families as F
    from halo_jax.sim import world as W
    from halo_jax.sim.dynamics import PedestrianConfig
    from halo_jax.sim.loop import SimConfig

    robot = RobotConfig.jackal()

    def world(build, goal=(30.0, 5.0)):
        b = F.WorldBuilder(W.WorldShape(raster_hw=(40, 40), cell_m=0.5, max_boxes=2, max_cylinders=1,
                                        max_pedestrians=1), np.random.default_rng(0), background=W.SIDEWALK)
        build(b)
        return b.build(start=(2.0, 5.0, 0.0), goal=goal, family="sidewalk")

    worlds = W.stack_worlds([
        world(lambda b: b.box(4.0, 5.0, 0.5, 1.0, 1.0, (1, 1, 1))),
        world(lambda b: b.box(4.0, 5.0, 0.5, 1.0, 1.0, (1, 1, 1), glass=True)),
        world(lambda b: b.ped(5.0, 5.0, 0.0, 0.0)),  # 2.5 m from the start or more: kept
        world(lambda b: None),
        world(lambda b: None, goal=(3.5, 5.0)),
    ])
    # The pedestrian does not step aside (no repulsion), so the robot reaches it.
    cfg = SimConfig(robot=robot, camera=None, max_steps=60, pedestrians=PedestrianConfig(strength=0.0))
    key = jax.random.key(0)
    rec = E.run_method(lambda obs, c: (jnp.stack([1.0, 0.0]), c), worlds, jnp.zeros(5), key, cfg)
    expected = ["obstacle", "glass", "pedestrian", "time_limit", "reached"]
    assert [E.OUTCOMES[k] for k in E.trial_outcomes(rec)] == expected
    assert list(rec["hit"]) == [1, 2, 3, 0, 0] and list(rec["collided"]) == [True, True, True, False, False]

    factory = lambda speed: (lambda obs, c: (jnp.stack([speed, 0.0]), c))  # noqa: E731
    recs = E.seed_records(*E.run_seeds(factory, jnp.asarray([1.0, 0.0]), worlds, key, cfg), cfg)
    assert [E.OUTCOMES[k] for k in E.trial_outcomes(recs[0])] == expected
    assert [E.OUTCOMES[k] for k in E.trial_outcomes(recs[1])] == ["time_limit"] * 5
    # Pooled over both seeds, scenario-major (here: one "scenario" of 5 trials, then by hand).
    shares = E.outcome_shares(recs, ("all",), 5)["all"]
    assert shares == {"reached": 10.0, "obstacle": 10.0, "glass": 10.0, "pedestrian": 10.0, "time_limit": 60.0}
    two = E.outcome_shares([rec], ("first", "rest"), 2)
    assert two["first"] == {"reached": 0.0, "obstacle": 50.0, "glass": 50.0, "pedestrian": 0.0, "time_limit": 0.0}
    bad = dict(rec, hit=np.zeros(5, np.int8))
    with pytest.raises(ValueError, match="hit"):
        E.trial_outcomes(bad)

def test_reward_stage_runs_both_stages_when_the_preset_says_so(tmp_path, train_data):
    """A tiny two-stage reward stage on two synthetic answered episodes: stage 1, the restart
    from its best parameters at a tenth of the rate, the curves of both, and the bundle."""
    from halo_jax.benchmark.pipeline import BenchmarkContext, stage_reward
    from halo_jax.benchmark.presets import RewardRestart
    from halo_jax.export import read_reward_bundle
    from halo_jax.nn.reward_model import RewardModelConfig
    from halo_jax.reward.dataset import DatasetConfig
    from halo_jax.reward.train import RewardTrainConfig

    assert get_preset("paper").reward_restart is not None and get_preset("demo").reward_restart is None
    model = RewardModelConfig(d_model=8, num_heads=2, num_layers=1, mlp_dim=16)
    cfg = RewardTrainConfig(model=model, data=DatasetConfig(val_fraction=0.5), batch_size=2, epochs=2,
                            warmup_epochs=1, t0_epochs=1, checkpoint_every=100, eval_batch_size=4, plot_every=2,
                            learning_rate=3e-3)
    p = dataclasses.replace(get_preset("tiny"), reward=cfg, seeds=1, image_px=224, resize_px=256,
                            reward_restart=RewardRestart(lr_scale=0.1, epochs=2, patience_epochs=2))
    eps = [train_data.make_episode(tmp_path / "episodes", f"e{i}", t=5, seed=20 + i) for i in range(2)]
    (tmp_path / "episodes" / "index.json").write_text(json.dumps({"episodes": [{"episode": e.name} for e in eps]}))
    fast = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)  # tiny programs: compile, barely run
    try:
        info = stage_reward(BenchmarkContext(out=tmp_path, preset=p, progress=False))
    finally:
        jax.config.update("jax_disable_most_optimizations", fast)
    seed = info["seeds"][0]
    assert seed["stages"] == 2 and seed["stage1_epochs"] == 2 and seed["stage2_epochs"] == 2
    assert seed["epochs_run"] == 4 and seed["best_val_loss"] <= seed["stage1_best_val_loss"]
    run = tmp_path / "reward" / "seed0"
    s2 = json.loads((run / "stage2" / "config.json").read_text())["config"]
    assert s2["init_from"].endswith("seed0/stage1")  # stage 1 of the same seed (built in reward.partial)
    assert s2["learning_rate"] == pytest.approx(3e-4) and s2["warmup_epochs"] == 0
    assert (run / "curves.png").stat().st_size > 1000  # both stages in one figure
    b = read_reward_bundle(tmp_path / "bundles" / "reward_seed0.msgpack")
    assert b["meta"]["stages"] == 2


# ----------------------------------------------------------------------------- the whole tiny pipeline


def test_tiny_pipeline_writes_everything(tiny_run):
    out, manifest, lines = tiny_run
    for stage in STAGES:
        assert (out / MARKER_DIR / f"{stage}.json").exists(), stage
        assert manifest["stages"][stage]["wall_s"] >= 0
    assert manifest["preset"] == "tiny" and manifest["versions"]["jax"]
    assert manifest["config"]["eval"]["trials"] == 2
    sim = manifest["stages"]["simulate"]["info"]
    assert sim["expert_drives"] == 4 and sim["danger_drives"] == 2
    # Every drive went through a real ROS 1 bag and the extractor.
    assert len(list((out / "bags").glob("*_Jackal.bag"))) == sim["bags"]
    drives = json.loads((out / "bags" / "index.json").read_text())["drives"]
    varied = get_preset("tiny").drives.lighting == "varied"
    assert len(drives) == sim["bags"]
    assert all(dr["time_of_day"] == (time_of_day(dr["seed"]) if varied else 0.0) for dr in drives)
    assert manifest["stages"]["extract"]["info"]["frames"] == sim["frames"]
    ans = manifest["stages"]["answer"]["info"]
    assert ans["frames"] == sim["frames"] and ans["yes_counts"]["danger"] >= 1
    p = get_preset("tiny")
    assert p.seeds == 2 and set(p.ladder) == set(LADDER)  # the tiny preset runs every rung
    for name in ("reward", "halo_iql", "halo_td3bc", "her_iql", "her_td3bc", "bc", "oracle_iql", "oracle_td3bc"):
        for s in p.seed_list:  # one bundle per seed, the first seed's also under the plain name
            assert (out / "bundles" / f"{name}_seed{s}.msgpack").stat().st_size > 0
        assert (out / "bundles" / f"{name}.msgpack").read_bytes() == \
            (out / "bundles" / f"{name}_seed{p.seed_list[0]}.msgpack").read_bytes()
    # The seeds are different models: their reward bundles and their HALO relabellings differ.
    assert (out / "bundles" / "reward_seed0.msgpack").read_bytes() != (out / "bundles" / "reward_seed1.msgpack").read_bytes()
    with np.load(out / "offline" / "halo_seed0.npz") as a, np.load(out / "offline" / "halo_seed1.npz") as b:
        np.testing.assert_array_equal(a["train/frame"], b["train/frame"])  # the same transitions ...
        assert not np.allclose(a["train/reward"], b["train/reward"])        # ... relabelled by each seed's model
    rew = manifest["stages"]["reward"]["info"]
    assert [r["seed"] for r in rew["seeds"]] == [0, 1]
    for r in rew["seeds"]:
        for k in ("train_top1", "train_kendall_tau", "val_top1", "val_kendall_tau"):
            assert -1.0 <= r[k] <= 1.0
    ladder = (out / "ladder.md").read_text()
    for title in ("BC (diagnostic)", "Oracle + DWA (diagnostic)", "HALO + IQL"):
        assert title in ladder
    assert "PRIVILEGED" in ladder
    for scen in get_preset("tiny").eval.scenarios:
        assert (out / "plots" / f"trajectories_{scen}.png").stat().st_size > 0
        assert (out / "plots" / f"trials_{scen}.png").stat().st_size > 0
    # The paper appendix's qualitative figure: five frames, four policies; a real, readable PNG.
    from PIL import Image

    with Image.open(out / "plots" / "actions.png") as im:
        assert im.format == "PNG" and im.width >= 800 and im.height >= 300
    assert list((out / "heatmaps").glob("*.png"))
    for c in ("reward", "reward_seed0", "reward_seed1", "halo_iql", "bc", "oracle_iql", "oracle_td3bc", "vanp",
              "vanp_pretrain", "vanp_pretrain_seed0", "vanp_policy_seed0", "vanp_pretrain_seed1", "vanp_policy_seed1"):
        assert (out / "curves" / f"{c}.png").exists(), c
    assert "| VANP | camera history + goal" in ladder and "| curves/vanp.png |" in ladder
    assert any("results in" in line for line in lines)  # the summary says where to look


def test_tiny_pipeline_trains_vanp_per_seed_and_drive_loads_its_bundle(tiny_run):
    from halo_jax.robot.controller import build_controller
    from halo_jax.robot.presets import node_preset
    from halo_jax.vanp.bundle import load_vanp
    from halo_jax.vanp.presets import vanp_preset

    out, manifest, _ = tiny_run
    p = get_preset("tiny")
    info = manifest["stages"]["policy_vanp"]["info"]
    mc, tc = vanp_preset("tiny")
    assert p.vanp == "tiny" and info["vanp_preset"] == "tiny" and info["seeds"] == list(p.seed_list)
    assert (info["pretrain_steps"], info["policy_steps"]) == (tc.pretrain_steps, tc.policy_steps)
    assert info["samples"]["train"] > 0 and info["samples"]["val"] > 0
    for s in p.seed_list:
        b = load_vanp(out / "bundles" / f"vanp_seed{s}.msgpack")
        # The preset's sizes, the drives' frame period and robot limits, the encoder's view, the seed.
        assert b.config.image_hw == mc.image_hw and b.config.frame_dt_s == p.drives.dt
        assert b.config.action_scale == p.transitions.action_scale and b.camera == p.encoder_camera
        assert b.meta["seed"] == s and b.meta["policy_steps"] == tc.policy_steps
        assert np.isfinite(info["last"][str(s)]["val/ade"])
    assert (out / "bundles" / "vanp.msgpack").read_bytes() == (out / "bundles" / "vanp_seed0.msgpack").read_bytes()
    assert (out / "bundles" / "vanp_seed0.msgpack").read_bytes() != (out / "bundles" / "vanp_seed1.msgpack").read_bytes()
    # `halo-jax drive --bundle bundles/vanp.msgpack` builds its controller from it on the Jackal.
    c = build_controller(preset=node_preset("jackal"), bundle=str(out / "bundles" / "vanp.msgpack"))
    assert c.method == "vanp" and c.image_size == p.image_px


def test_table_structure(tiny_run):
    out, _, _ = tiny_run
    md = (out / "table.md").read_text()
    assert md.count("\n| ") >= 20
    both = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    every = [r for r in both if r["robot"] == "husky"]  # the headline table; the Jackal's follows
    jackal = [r for r in both if r["robot"] == "jackal"]
    assert [r["robot"] for r in both] == ["husky"] * len(every) + ["jackal"] * len(jackal)
    # The same-robot table drives the first seed only (`other_robot_seeds = 1`): one seed row
    # and the pooled one per cell, 1 x 2 trials each.
    assert [(r["scenario"], r["method"]) for r in jackal if r["seed"] == "all"] == \
        [(r["scenario"], r["method"]) for r in every if r["seed"] == "all"]
    assert {r["seed"] for r in jackal} == {"0", "all"} and {int(r["trials"]) for r in jackal} == {2}
    paper_rows = [r for r in every if r["seed"] == "all" and r["block"] == "paper"]
    expected = [(s, m) for s in SCENARIOS for m in METHODS if m in OURS or m in PAPER_TABLE1[s]]
    assert [(r["scenario"], r["method"]) for r in paper_rows] == expected
    # The diagnostic block comes after every paper row, never mixed in.
    blocks = [r["block"] for r in every]
    assert blocks == sorted(blocks, key=lambda b: b != "paper") and "diagnostic" in blocks
    ladder_rows = [r for r in every if r["seed"] == "all" and r["block"] == "diagnostic"]
    assert [(r["scenario"], r["method"]) for r in ladder_rows] == [(s, m) for s in SCENARIOS for m in LADDER]
    # Two seeds: each seeded cell has both seeds' rows before its pooled one; DWA and the oracle
    # (no training seed) one row.
    for s in SCENARIOS:
        for m in OURS + LADDER:
            seeds = [r["seed"] for r in every if r["scenario"] == s and r["method"] == m]
            assert seeds == (["0", "1", "all"] if m in SEEDED else ["0", "all"]), (s, m, seeds)
    for r in paper_rows + ladder_rows:
        n = 2 * (2 if r["method"] in SEEDED else 1)  # seeds x trials pooled in the `all` row
        assert int(r["trials"]) == n
        assert float(r["success_pct"]) in [100.0 * k / n for k in range(n + 1)]
        if r["block"] == "diagnostic":
            assert r["paper_success_pct"] == ""
            continue
        assert float(r["norm_length"]) >= 0.0 and float(r["frechet_m"]) >= 0.0
        if r["method"] not in PAPER_TABLE1[r["scenario"]]:  # VANP in scenario 3: the paper has none
            assert (r["method"], r["scenario"], r["paper_success_pct"]) == ("vanp", "scenario3", "")
            continue
        paper = PAPER_TABLE1[r["scenario"]][r["method"]]
        assert float(r["paper_success_pct"]) == paper[0] and float(r["paper_frechet_m"]) == paper[2]
    # The markdown: the paper's rows with "seeds x trials", then the ladder's own block.
    assert md.index("Diagnostic ladder") > md.index("| HALO + DWA |")
    assert "| 2 x 2 |" in md and "| 1 x 2 |" in md
    res = json.loads((out / "eval" / "results.json").read_text())
    assert res["methods"][0] == "expert" and set(res["methods"][1:]) == set(OURS) | set(LADDER)
    with np.load(out / "eval" / "trials.npz") as z:
        # The expert is its own reference: normalised length 1, Frechet 0.
        np.testing.assert_allclose(z["expert/metric/norm_length"], 1.0, rtol=1e-5)
        np.testing.assert_allclose(z["expert/metric/frechet"], 0.0, atol=1e-5)
        for m in OURS + LADDER:  # every seed of every method drove every trial of every scenario
            s = 2 if m in SEEDED else 1
            assert z[f"{m}/path"].shape[:2] == (s, 3 * 2) and z[f"{m}/metric/success"].shape == (s, 3 * 2)
        # The seeds' policies differ, so they drive differently in the same trials.
        assert not np.array_equal(z["halo_iql/path"][0], z["halo_iql/path"][1])
        assert not np.array_equal(z["vanp/path"][0], z["vanp/path"][1])
    assert "| VANP | " in md and "not run" not in md


def test_headline_is_the_husky_with_the_jackal_table_beside_it(tiny_run):
    """Trained on Jackal drives, driven by the Husky (its camera, limits and footprint), and the
    same-robot table in the same trial worlds; both in results.json, table.md and table.csv."""
    from halo_jax.export import read_reward_bundle
    from halo_jax.robots import RobotConfig

    out, _, _ = tiny_run
    res = json.loads((out / "eval" / "results.json").read_text())
    assert res["robots"] == ["husky", "jackal"] and res["train_robot"] == "jackal"
    assert res["robot_seeds"] == {"husky": [0, 1], "jackal": [0]}  # the tiny preset's other_robot_seeds = 1
    assert res["table"] == res["tables"]["husky"] and set(res["tables"]) == {"husky", "jackal"}
    md = (out / "table.md").read_text()
    h = md.index("Headline: trained on Jackal drives, driven by the Clearpath Husky")
    assert h < md.index("Evaluated on the training robot: Clearpath Jackal") < md.index("Reference paths")
    assert md.count("| Scenario | Method |") == 2 and "teleoperator" in md
    # Cameras: the Jackal drives with the bundle's own camera; the Husky renders its D435i in the
    # bundle's encoder view (same crop size) and HALO + DWA's masks use that rendering camera.
    trained = read_reward_bundle(out / "bundles" / "reward.msgpack")["camera"]
    cams = res["cameras"]
    assert cams["jackal"]["render_camera"] == cams["jackal"]["mask_camera"] == dataclasses.asdict(trained)
    hus = cams["husky"]["render_camera"]
    assert hus == cams["husky"]["mask_camera"] and hus != dataclasses.asdict(trained)
    assert (hus["width"], hus["height"]) == (trained.width, trained.height)
    # Limits: no Husky step is faster than its 1.0 m/s; the Jackal's 2.0 m/s expert is.
    dt = get_preset("tiny").eval.dt
    with np.load(out / "eval" / "trials.npz") as zh, np.load(out / "eval" / "trials_jackal.npz") as zj:
        for m in ("expert", "dwa", "halo_dwa", "halo_iql"):
            step = np.hypot(*np.moveaxis(np.diff(zh[f"{m}/path"], axis=-2), -1, 0))
            assert step.max() <= RobotConfig.husky().v_max * dt + 1e-4, m
            seeds = 1 if m in ("expert", "dwa") else 2  # the Jackal drives the first seed only
            assert zh[f"{m}/path"].shape == (seeds,) + zj[f"{m}/path"].shape[1:] and zj[f"{m}/path"].shape[0] == 1
        # DWA's window is each robot's own (the Husky's 1.0 m/s, the Jackal's 2.0): they drive apart.
        assert not np.array_equal(zh["dwa/path"], zj["dwa/path"])
        # Same trial worlds: every robot starts every trial at the same pose.
        np.testing.assert_array_equal(zh["expert/path"][:, :, 0], zj["expert/path"][:, :, 0])
        # The continuous Frechet column: the expert's own is 0; each trial within its bound
        # below the discrete one at most.
        for z in (zh, zj):
            np.testing.assert_allclose(z["expert/metric/frechet_cont"], 0.0, atol=1e-5)
            for m in OURS:
                assert np.all(z[f"{m}/metric/frechet_cont"] <= z[f"{m}/metric/frechet"]
                              + z[f"{m}/metric/frechet_cont_err"] + 1e-4), m
    rows = [r for r in csv.DictReader(io.StringIO((out / "table.csv").read_text())) if r["seed"] == "all"
            and r["method"] in OURS]
    assert rows and all(r["frechet_cont_m"] != "" and float(r["frechet_cont_low"]) <= float(r["frechet_cont_m"])
                        <= float(r["frechet_cont_high"]) for r in rows)



def test_outcomes_of_every_row_on_every_robot(tiny_run):
    """results.json's outcomes are the trials.npz records' (recomputed here from reached, collided
    and hit), sum to 100 % per cell, agree with the table's success; ladder.md and one figure per
    robot show them."""
    from PIL import Image

    out, _, _ = tiny_run
    res = json.loads((out / "eval" / "results.json").read_text())
    trials, scenarios = res["trials"], res["scenarios"]
    for robot, name in (("husky", "trials.npz"), ("jackal", "trials_jackal.npz")):
        shares = res["outcomes"][robot]
        assert set(shares) == set(res["methods"])
        with np.load(out / "eval" / name) as z:
            for m in res["methods"]:
                reached, collided, hit = z[f"{m}/reached"], z[f"{m}/collided"], z[f"{m}/hit"]
                assert np.array_equal(hit != 0, collided) and set(np.unique(hit)) <= {0, 1, 2, 3}
                for i, scen in enumerate(scenarios):
                    sl = slice(i * trials, (i + 1) * trials)
                    r, c, h = reached[:, sl], collided[:, sl], hit[:, sl]
                    by_hand = {"reached": r.mean(), "obstacle": (h == 1).mean(), "glass": (h == 2).mean(),
                               "pedestrian": (h == 3).mean(), "time_limit": (~r & ~c).mean()}
                    assert shares[m][scen] == pytest.approx({k: 100 * v for k, v in by_hand.items()}), (m, scen)
                    assert sum(shares[m][scen].values()) == pytest.approx(100.0)
                    if m != "expert":
                        key = SCENARIOS[i]
                        assert shares[m][scen]["reached"] == pytest.approx(res["tables"][robot][key][m]["success"])
        with Image.open(out / "plots" / f"outcomes_{robot}.png") as im:
            assert im.format == "PNG" and im.width >= 800 and im.height >= 300
    ladder = (out / "ladder.md").read_text()
    assert ladder.count("### Driven by the ") == 2 and "| Scenario | Row | reached | obstacle | glass |" in ladder
    assert "Expert (privileged, the reference)" in ladder

def test_learned_methods_use_their_bundles(tiny_run):
    """The HALO rows come from the trained reward: its bundle scores actions differently per frame."""
    from halo_jax.data.features import read_features
    from halo_jax.export import load_reward

    out, _, _ = tiny_run
    scorer = load_reward(out / "bundles" / "reward.msgpack")
    ep = out / "episodes" / json.loads((out / "episodes" / "index.json").read_text())["episodes"][0]["episode"]
    feats, _ = read_features(ep)
    acts = np.asarray(scorer.grid.actions(jnp.asarray([0.6, 0.0])))
    r = np.asarray(scorer.score(jnp.asarray(feats[:2], jnp.float32), jnp.asarray(np.stack([acts, acts]))))
    assert np.all(np.isfinite(r)) and r.shape == (2, 25) and np.ptp(r[0]) > 0


def test_geomnet_encoder_stage_trains_on_the_training_episodes(tiny_run, tmp_path):
    """A copy of the tiny run with the `geomnet` encoder, resumed after its privileged features:
    the encoder stage trains GeomNet on the training episodes' frames and privileged features,
    scores it on the held-out episodes and exports its bundle; the features stage then encodes
    every frame with that bundle, (T, P, 13) like the privileged features."""
    from halo_jax.benchmark.pipeline import GEOMNET_BUNDLE, read_manifest
    from halo_jax.data.features import read_features
    from halo_jax.data.split import validation_mask
    from halo_jax.export import read_encoder_bundle
    from halo_jax.nn.geomnet import GeomNetConfig

    src, _, _ = tiny_run
    tiny = get_preset("tiny")
    cfg = GeomNetConfig(image_size=tiny.image_px, width=8, context_layers=1, steps=40, batch_size=16, chunk=20)
    model = dataclasses.replace(tiny.reward.model, encoder="geomnet", feature_dim=13)
    p = dataclasses.replace(tiny, encoder="geomnet", geomnet=cfg, reward=dataclasses.replace(tiny.reward, model=model),
                            networks=dataclasses.replace(tiny.networks, trunk=dataclasses.replace(
                                tiny.networks.trunk, encoder="geomnet", feature_dim=13)))
    out = tmp_path / "run"
    shutil.copytree(src, out)
    stages = preset_stages(p)
    assert stages.index("privileged_features") < stages.index("encoder") < stages.index("features")
    for stage in stages[stages.index("encoder"):]:
        (out / MARKER_DIR / f"{stage}.json").unlink(missing_ok=True)
    manifest = read_manifest(out)
    manifest["config"] = json.loads(json.dumps(p.to_dict(), default=str))
    (out / "manifest.json").write_text(json.dumps(manifest))
    lines: list[str] = []
    manifest = run_benchmark(p, out, progress=False, log=lines.append, stop_after="features")
    assert "[benchmark] privileged_features: done before, skipped" in lines
    info = manifest["stages"]["encoder"]["info"]
    dirs = [out / "episodes" / e["episode"] for e in json.loads((out / "episodes" / "index.json").read_text())["episodes"]]
    held = validation_mask(len(dirs), p.reward.data.val_fraction, p.reward.data.seed)
    frames = [len(read_features(d)[0]) for d in dirs]
    assert info["training_frames"] == sum(f for f, h in zip(frames, held) if not h) > 0
    assert info["validation_frames"] == sum(f for f, h in zip(frames, held) if h) > 0
    assert 0.0 <= info["validation"]["class_accuracy"] <= 1.0 and info["final"]["updates"] == 40
    b = read_encoder_bundle(out.joinpath(*GEOMNET_BUNDLE))
    assert b["config"] == cfg and b["meta"]["validation"] == info["validation"]
    assert (out / "encoder" / "curves.png").stat().st_size > 0
    assert len((out / "encoder" / "history.jsonl").read_text().splitlines()) == 2
    for d in dirs:
        feats, meta = read_features(d, expect_encoder="geomnet")
        assert feats.shape[1:] == (tiny.reward.model.num_patches, 13) and meta["weights_file"].endswith("geomnet.msgpack")
        np.testing.assert_allclose(np.asarray(feats[:, :, 4:], np.float32).sum(-1), 1.0, atol=5e-3)


def test_resume_skips_finished_stages_and_reproduces_the_learned_half(tiny_run, tmp_path):
    """Interrupted after its features, a copy of the run resumes: the finished stages are skipped,
    a half-written stage directory is cleared, and the learned half (every reward model, every
    relabelling, every policy and VANP bundle) comes out byte for byte as in the first run. The
    copy stops before the closed loops: their determinism given the bundles is
    test_benchmark_seeds' (each seed's program against the vmapped one) and the fixture's own
    two-call run is itself a resume of evaluate and report."""
    src, _, _ = tiny_run
    out = tmp_path / "run"
    shutil.copytree(src, out)
    bag = sorted((out / "bags").glob("*.bag"))[0]
    bag_mtime = bag.stat().st_mtime_ns
    # Interrupt the copy after its features: markers of the later stages gone, their outputs
    # gone, and a half-written stage directory left behind.
    redo = STAGES[STAGES.index("reward"):]
    for stage in redo:
        (out / MARKER_DIR / f"{stage}.json").unlink()
    for d in ("reward", "offline", "policies", "bundles", "eval", "plots", "heatmaps", "curves"):
        shutil.rmtree(out / d, ignore_errors=True)
    (out / "table.md").unlink()
    (out / "reward.partial").mkdir()
    (out / "reward.partial" / "junk").write_text("half-written")
    lines: list[str] = []
    manifest = run_benchmark(get_preset("tiny"), out, progress=False, log=lines.append,
                             stop_after=LAST_TRAINING_STAGE)
    for stage in STAGES[: STAGES.index("reward")]:
        assert f"[benchmark] {stage}: done before, skipped" in lines
        assert manifest["stages"][stage]["skipped_last_run"]
    trained = STAGES[STAGES.index("reward"): STAGES.index(LAST_TRAINING_STAGE) + 1]
    for stage in trained:
        assert not manifest["stages"][stage]["skipped_last_run"]
        assert (out / MARKER_DIR / f"{stage}.json").exists()
    assert not (out / MARKER_DIR / "evaluate.json").exists() and not (out / "eval").exists()
    assert bag.stat().st_mtime_ns == bag_mtime
    assert not (out / "reward.partial").exists()
    # Determinism: the same seeds give the same models and relabellings, byte for byte.
    names = sorted(p.name for p in (src / "bundles").iterdir())
    assert names == sorted(p.name for p in (out / "bundles").iterdir()) and len(names) > 20
    for name in names:
        assert (out / "bundles" / name).read_bytes() == (src / "bundles" / name).read_bytes(), name
    for f in sorted((src / "offline").glob("*.npz")):
        with np.load(f) as a, np.load(out / "offline" / f.name) as b:
            assert sorted(a.files) == sorted(b.files)
            for k in a.files:  # the metadata names the episodes by path: the copy's own
                want = np.char.replace(a[k], str(src), str(out)) if a[k].dtype.kind == "U" else a[k]
                np.testing.assert_array_equal(b[k], want, err_msg=f"{f.name}/{k}")


def test_run_refuses_another_configuration(tiny_run):
    from halo_jax.errors import InputError

    out, _, _ = tiny_run
    with pytest.raises(InputError, match="another configuration"):
        run_benchmark(get_preset("demo"), out, progress=False, log=lambda s: None)


def test_cli_ladder_picks_the_rows_and_the_run_is_its_own(tiny_run, bad_input, tmp_path):
    from halo_jax.cli import build_parser
    from halo_jax.commands.benchmark import benchmark_preset
    from halo_jax.errors import InputError

    def preset(*argv):
        return benchmark_preset(build_parser().parse_args(["benchmark", *argv]))

    assert preset("--preset", "demo").ladder == get_preset("demo").ladder == ("bc",)
    p = preset("--preset", "demo", "--ladder", "bc, privileged_iql")
    assert p.ladder == ("bc", "privileged_iql") and p.name == "demo"
    assert dataclasses.replace(p, ladder=get_preset("demo").ladder) == get_preset("demo")  # nothing else changes
    assert preset("--preset", "tiny", "--ladder", "").ladder == ()
    # The tiny run's directory holds every rung: a run with another ladder is refused before any work.
    out, _, _ = tiny_run
    with pytest.raises(InputError, match="another configuration"):
        run_benchmark(preset("--preset", "tiny", "--ladder", "bc"), out, progress=False, log=lambda s: None)
    for value, match in (("bc,nope", r"--ladder: unknown rung 'nope'"), ("bc,bc", r"--ladder: a rung given twice")):
        bad_input.check(["benchmark", "--preset", "tiny", "--ladder", value, "--out", tmp_path / "r"],
                        outputs=[tmp_path / "r"], match=match)


# ----------------------------------------------------------------------------- CLI bad input


def test_cli_paper_preset_without_weights_is_one_line_exit_2(tmp_path, bad_input):
    out = tmp_path / "paper_run"
    bad_input.check(["benchmark", "--preset", "paper", "--out", out, "--no-progress"], outputs=[out],
                    match="--weights")
    bad_input.check(["benchmark", "--preset", "paper", "--out", out, "--weights", tmp_path / "missing.pth"],
                    outputs=[out], match="no such file")


def test_cli_out_is_a_file_or_foreign_directory(tmp_path, bad_input):
    f = tmp_path / "file"
    f.write_text("keep me")
    bad_input.check(["benchmark", "--preset", "tiny", "--out", f, "--no-progress"], inputs=[f],
                    match="not a directory")
    d = tmp_path / "dir"
    d.mkdir()
    (d / "mine.txt").write_text("x")
    bad_input.check(["benchmark", "--preset", "tiny", "--out", d, "--no-progress"], inputs=[d], match="not empty")


def test_reward_experiments_ceilings_read_the_source_asked_for(tiny_run, capsys, load_script):
    """experiments/reward_experiments.py on the tiny run: `--privileged` reads the privileged
    rung's features (the kNN probe of the features changes) on the same split and answers (the
    ceilings that read only the targets and masks do not); an unknown preset is one line, exit 2."""
    mod = load_script("experiments/reward_experiments.py")
    out, _, _ = tiny_run
    results = []
    for extra in ([], ["--privileged"]):
        assert mod.main(["ceilings", "--run", str(out), "--preset", "tiny", "--k", "3", *extra]) == 0
        results.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1]))
    learned, privileged = results
    for name in ("target_ceiling", "mask_ceiling", "prior"):
        assert learned[name] == privileged[name], name
    # Each source's kNN probe is the one computed here from that source's own feature files.
    from halo_jax.benchmark.pipeline import LEARNED_SOURCE, PRIVILEGED_SOURCE
    from halo_jax.reward.dataset import load_preference_dataset
    from halo_jax.reward.diagnostics import ceilings

    dirs = sorted(d for d in (out / "episodes").iterdir() if d.is_dir() and not d.name.startswith("."))
    for got, source in ((learned, LEARNED_SOURCE), (privileged, PRIVILEGED_SOURCE)):
        cfg = source.view(get_preset("tiny")).reward
        ds = load_preference_dataset(dirs, cfg.model, cfg.data, features=source.features)
        assert got["knn3"] == pytest.approx(ceilings(ds, cfg, k=3)["knn3"]), source.features
    assert mod.main(["ceilings", "--run", str(out), "--preset", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--preset: 'nope'" in err[0]


# Its three drives of the run's trials run longer than they compile: 11.7 process CPU s with
# XLA's optimisations on, 21.0 off (the tiny run's bundles, fresh process each; ours).
@pytest.mark.usefixtures("xla_optimized_test")
def test_halo_dwa_influence_drives_the_runs_trials_and_counts_its_steps(tiny_run, load_script):
    """experiments/halo_dwa_influence.py on the tiny run: its drive is the run's HALO + DWA (the
    same steps and successes as trials.npz), it counts exactly the running steps, and the share of
    choices the reward changed is 0 with a constant reward and above 0 with one scaled up."""
    mod = load_script("experiments/halo_dwa_influence.py")
    out, _, _ = tiny_run
    ctx = mod.load_run(out)
    got = mod.influence(ctx)
    assert got["robot"] == "husky" and got["same_steps_as_the_run"] == 1.0
    with np.load(out / "eval" / "trials.npz") as z:
        steps = z["halo_dwa/steps"]
    trials = get_preset("tiny").eval.trials
    for i, s in enumerate(get_preset("tiny").eval.scenarios):
        row = got["scenarios"][s]
        assert row["success_pct"] == row["success_pct_in_the_run"]
        assert row["steps"] == int(steps[:, i * trials:(i + 1) * trials].sum())
        assert 0.0 <= row["steps_where_the_reward_changed_the_choice_pct"] <= 100.0
    # A reward that is the same for every candidate changes nothing; one scaled up 1e4 x does.
    flat = jax.tree.map(np.zeros_like, ctx["params"])
    big = jax.tree_util.tree_map_with_path(
        lambda k, x: x * 1e4 if "head_out" in jax.tree_util.keystr(k) else x, ctx["params"])
    for params, changed in ((flat, False), (big, True)):
        rows = mod.influence(ctx, params)["scenarios"].values()
        assert all((r["mean_lambda_reward_spread"] == 0.0) != changed for r in rows)
        assert any(r["steps_where_the_reward_changed_the_choice_pct"] > 0 for r in rows) == changed
    assert mod.main(["--run", str(out), "--robot", "spot"]) == 2
    # --lambda-halo reweights the reward in the planner it drives (compiled only when driven).
    assert ctx["preset"].dwa.lambda_halo == get_preset("tiny").dwa.lambda_halo
    assert mod.load_run(out, lambda_halo=0.5)["preset"].dwa.lambda_halo == 0.5


def test_lowlight_ablation_drives_the_runs_lowlight_trials_and_varies_only_its_world(tiny_run, load_script):
    """experiments/lowlight_ablation.py on the tiny run: its first variant is the run's own closed
    loop (the same successes as trials.npz), each variant replaces only what it names, and bad
    input is one line, exit 2."""
    mod = load_script("experiments/lowlight_ablation.py")
    out, _, _ = tiny_run
    ctx = mod.load_run(out, methods=("bc",))
    tiny = get_preset("tiny").eval
    i = list(tiny.scenarios).index("eval_lowlight")
    assert ctx["slice"] == slice(i * tiny.trials, (i + 1) * tiny.trials)
    assert float(np.asarray(ctx["worlds"].light)[0]) == pytest.approx(0.3)  # the low-light trials
    got = mod.ablate(ctx, variants=("as_run", "day_sky"))
    assert got["variants"]["as_run"]["bc"]["success_pct"] == got["success_pct_in_the_run"]["bc"]
    for row in got["variants"].values():
        assert 0.0 <= row["bc"]["success_pct"] <= min(row["bc"]["reached_pct"], 100.0 - row["bc"]["collided_pct"])
    w = ctx["worlds"]
    day = mod.variant_worlds(w, sky=mod.DAY_SKY)
    np.testing.assert_allclose(np.asarray(day.sky_rgb)[0], np.asarray(mod.DAY_SKY) / 255.0, rtol=1e-6)
    assert np.array_equal(np.asarray(day.light), np.asarray(w.light))
    assert np.array_equal(np.asarray(day.noise), np.asarray(w.noise))
    lit = mod.variant_worlds(w, light=1.0, noise=0.0)
    assert np.all(np.asarray(lit.light) == 1.0) and np.all(np.asarray(lit.noise) == 0.0)
    assert np.array_equal(np.asarray(lit.sky_rgb), np.asarray(w.sky_rgb))
    assert mod.main(["--run", str(out), "--methods", "privileged_iql"]) == 2
    assert mod.main(["--run", str(out), "--robot", "spot"]) == 2


def test_reward_terms_split_the_runs_halo_reward(tiny_run, load_script, tmp_path, capsys):
    """experiments/reward_terms.py on the tiny run: its goal terms are the hand value on a hand-made
    transition, they and the learned term give every relabelled reward back, its statistics are the
    arrays' own, and a damaged offline set is one line naming it, exit 2 (the other refusals:
    test_experiments.py)."""
    from halo_jax.export import load_reward

    mod = load_script("experiments/reward_terms.py")
    cfg = get_preset("tiny").reward_config("halo")
    # Standing still, the goal 3 m ahead and 4 m to the left: d_goal 5 m, heading error atan2(4, 3).
    still = np.asarray(mod.goal_terms_fn(cfg)(None, np.zeros((1, 1, 2), np.float32), np.array([[3.0, 4.0]], np.float32),
                                              None, None, np.zeros((1, 2), np.float32)))
    assert still[0, 0] == pytest.approx(-(cfg.weights.goal * 5.0 + cfg.weights.head * np.arctan2(4.0, 3.0)), abs=1e-5)

    out, _, _ = tiny_run
    ctx = mod.load_run(out)
    assert ctx["reward_config"] == cfg and cfg.halo_weight == pytest.approx(0.2)  # the paper's, as the run's
    assert sorted(ctx["sets"]) == list(get_preset("tiny").seed_list) and set(ctx["others"]) == {"her", "oracle"}
    got = mod.reward_terms(ctx, frames=8)
    assert got["frames_in_the_grid_check"] == 8
    for s, t in ctx["sets"].items():
        row = got["seeds"][str(s)]
        assert row["max_abs_error"] < 1e-4 and row["transitions"] == len(t)
        learned = cfg.halo_weight * np.asarray(load_reward(ctx["bundles"][s]).score(
            ctx["bank"][t.frame], t.action[:, None, :]))[:, 0]
        assert row["std_learned_term"] == pytest.approx(float(learned.std()), rel=1e-4)
        assert row["goal_terms_share_of_variance"] == pytest.approx(
            float(np.var(t.reward - learned) / np.var(t.reward)), rel=1e-3)
        assert row["corr_with_her"] == pytest.approx(float(np.corrcoef(t.reward, ctx["others"]["her"].reward)[0, 1]))
        assert 0.0 <= row["grid_same_best_candidate"] <= 1.0 and row["grid_std_goal_terms"] > 0.0
    assert got["mean"]["std_goal_terms"] == pytest.approx(np.mean([r["std_goal_terms"] for r in got["seeds"].values()]))
    # The danger frames, from the answers files themselves: the corrective action against the
    # recorded one, each scored by the seed's bundle.
    flags, corrective = [], []
    for e in json.loads((out / "episodes" / "index.json").read_text())["episodes"]:
        for f in json.loads((out / "episodes" / e["episode"] / "answers.json").read_text())["frames"]:
            flags.append(bool(f["danger"]) and f["corrective"] is not None)
            corrective.append(f["corrective"] if f["corrective"] is not None else [np.nan, np.nan])
    flags, corrective = np.asarray(flags), np.asarray(corrective, np.float32)
    assert len(flags) == len(ctx["bank"]) and flags.any()
    for s, t in ctx["sets"].items():
        row, on = got["seeds"][str(s)], np.flatnonzero(flags[t.frame])
        assert row["danger_transitions"] == len(on) > 0
        score = load_reward(ctx["bundles"][s]).score
        f = ctx["bank"][t.frame[on]]
        gap = (np.asarray(score(f, corrective[t.frame[on]][:, None]))[:, 0]
               - np.asarray(score(f, t.action[on][:, None]))[:, 0])
        sd = np.asarray(score(ctx["bank"][t.frame], t.action[:, None]))[:, 0].std()
        assert row["danger_corrective_minus_recorded_sd"] == pytest.approx(float(gap.mean() / sd), rel=1e-3, abs=1e-5)
        assert row["danger_corrective_above_recorded"] == pytest.approx(float(np.mean(gap > 0)))
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "offline" / "halo_seed0.npz").write_bytes(b"not a zip")
    capsys.readouterr()
    assert mod.main(["--run", str(copy)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "halo_seed0.npz" in err[0] and "Traceback" not in err[0]
