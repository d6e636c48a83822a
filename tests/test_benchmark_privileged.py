"""The diagnostic ladder's privileged-features rung (`privileged_iql`), piece by piece.

The stages run on a small run directory of their own (two short recorded drives through real
bags and the extractor), with the tiny preset and random reward and policy bundles, so every
check is about the rung's wiring: the privileged features beside the episode's own, the
reward model's view of the preset, the relabelling by the privileged reward, the closed loop on
geometry, the table and ladder.md rows. The whole tiny pipeline (tests/test_benchmark_pipeline.py)
runs the rung end to end.
"""

import csv
import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.benchmark import pipeline as P
from halo_jax.benchmark.presets import LADDER, get_preset

pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py

RUNG = "privileged_iql"


def _tiny(**eval_kw):
    """The tiny preset with the privileged rung alone on its ladder (no oracle relabelling)."""
    p = get_preset("tiny")
    return dataclasses.replace(p, ladder=(RUNG,), eval=dataclasses.replace(p.eval, **eval_kw))


def _random_params(init, *inputs, seed: int, scale: float):
    """N(0, scale^2) leaves of the parameter tree `init` makes for `inputs` (traced, never compiled)."""
    shapes = jax.eval_shape(init, jax.random.key(0), *inputs)
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: (scale * rng.standard_normal(x.shape)).astype(x.dtype), shapes)


def _features(model):
    return jnp.zeros((1, model.num_patches, model.feature_dim), jnp.float32)


def _reward_bundle(path, model, seed):
    from halo_jax.export import export_reward
    from halo_jax.nn.reward_model import RewardModel, model_camera

    params = _random_params(RewardModel(model).init, _features(model), jnp.zeros((1, 25, 2)), seed=seed, scale=0.1)
    return export_reward(path, params["params"], model, camera=model_camera(model))


def _policy_bundle(path, network, seed):
    from halo_jax.export import export_policy
    from halo_jax.nn.policy import GaussianPolicy

    params = _random_params(GaussianPolicy(network).init, _features(network.trunk), jnp.zeros((1, 2)), seed=seed,
                            scale=0.5)
    return export_policy(path, params, network, meta={"algo": "test"})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run directory after `extract` and `features`: two 4 s drives of constant actions in a
    training world, recorded as bags (with their sidecars) and extracted by the extract stage."""
    from halo_jax.sim.families import make_world
    from halo_jax.sim.loop import SimConfig, make_episode
    from halo_jax.sim.record import record_drive

    p = _tiny()
    out = tmp_path_factory.mktemp("priv_run")
    (out / "bags").mkdir()
    cfg = SimConfig(camera=None, max_steps=20, dt=p.drives.dt)
    drives = []
    for i, action in enumerate(((0.6, 0.15), (0.5, -0.2))):
        world = make_world("sidewalk", 1000 + i)
        episode = make_episode(lambda obs, c, a=jnp.asarray(action): (a, c), cfg)
        _, trace, _ = jax.jit(episode)(world, jnp.float32(0), jax.random.key(i))
        steps = int(np.asarray(trace.active).sum())
        assert steps >= 12
        name = f"drive{i:03d}_expert_sidewalk_Jackal.bag"
        record_drive(out / "bags" / name, world, trace, steps, p.record_camera, p.robot_config, dt=cfg.dt)
        drives.append({"index": i, "kind": "expert", "family": "sidewalk", "bag": name, "steps": steps})
    (out / "bags" / "index.json").write_text(json.dumps({"drives": drives}))
    ctx = P.BenchmarkContext(out=out, preset=p, progress=False, log=lambda s: None)
    P.stage_extract(ctx)
    P.stage_features(ctx)
    return ctx


def test_presets_run_the_rung_but_the_demo(run):
    from halo_jax.sim.privileged import FEATURE_DIM, PrivilegedEncoder

    for name in ("tiny", "standard", "paper"):
        p = get_preset(name)
        assert RUNG in p.ladder and {"privileged_features", "reward_privileged",
                                     "policy_privileged_iql"} <= set(P.preset_stages(p)), name
    demo = get_preset("demo")
    assert demo.ladder == ("bc",)  # its 15-minute budget is full
    assert not any("privileged" in s for s in P.preset_stages(demo))
    assert LADDER[-1] == RUNG
    # The view: only the features the reward model and the trunk read change.
    p = get_preset("tiny")
    v = p.privileged_view()
    assert v.encoder == v.reward.model.encoder == v.networks.trunk.encoder == "privileged"
    assert v.reward.model.feature_dim == v.networks.trunk.feature_dim == FEATURE_DIM == 13
    assert dataclasses.replace(v.reward, model=p.reward.model) == p.reward  # same split, epochs, loss
    assert dataclasses.replace(v.networks, trunk=p.networks.trunk) == p.networks
    assert dataclasses.replace(v.reward.model, feature_dim=p.reward.model.feature_dim,
                               encoder=p.reward.model.encoder) == p.reward.model
    assert (v.transitions, v.iql, v.seed_list, v.encoder_camera) == (p.transitions, p.iql, p.seed_list,
                                                                     p.encoder_camera)
    enc = P.make_encoder(v)
    assert isinstance(enc, PrivilegedEncoder) and enc.out_shape == (v.reward.model.num_patches, FEATURE_DIM)
    paper = get_preset("paper").privileged_view()
    assert P.make_encoder(paper).out_shape == (paper.reward.model.num_patches, FEATURE_DIM) == (256, 13)


def test_privileged_features_are_the_renderers_beside_the_features(run):
    from halo_jax.data.features import read_features, write_feature_array
    from halo_jax.errors import InputError
    from halo_jax.sim.privileged import episode_privileged_features

    dirs = P._episode_dirs(run)
    episodes = json.loads(run.path("episodes", "index.json").read_text())["episodes"]
    assert len(dirs) == 2
    before = {d: ((d / "features.npy").read_bytes(), (d / "features.json").read_bytes()) for d in dirs}
    info = P.stage_privileged_features(run)
    assert info["frames"] == sum(read_features(d)[0].shape[0] for d in dirs)
    cam = run.preset.encoder_camera
    for d, e in zip(dirs, episodes):
        # The episode's own features are untouched; the privileged ones lie beside them.
        assert ((d / "features.npy").read_bytes(), (d / "features.json").read_bytes()) == before[d]
        feats, meta = read_features(d, name="privileged_features")
        want = episode_privileged_features(d, run.path("bags", e["bag"]), cam)
        assert feats.shape == want.shape == (read_features(d)[0].shape[0], 16, 13)
        np.testing.assert_array_equal(feats, want.astype(np.float16))
        assert meta["encoder"] == "privileged" and meta["complete"] and meta["transform"]["name"] == "render_geometry"
        np.testing.assert_allclose(np.asarray(feats[..., 4:], np.float32).sum(-1), 1.0, atol=2e-3)  # class fractions
        assert not np.allclose(feats[0], feats[-1])  # the drive moved
        assert not list(d.glob(".privileged_features*.tmp"))
    with pytest.raises(ValueError, match="features"):
        write_feature_array(dirs[0], want, P.make_encoder(run.preset.privileged_view()), name="features",
                            transform={})
    with pytest.raises(InputError, match="expected"):
        write_feature_array(dirs[0], want[..., :5], P.make_encoder(run.preset.privileged_view()), name="x",
                            transform={})


def test_relabel_scores_the_same_transitions_with_the_privileged_reward(run):
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import read_features
    from halo_jax.export import load_reward
    from halo_jax.rl.rewards import RewardConfig
    from halo_jax.rl.transitions import build_offline_data

    if not all((d / "privileged_features.json").exists() for d in P._episode_dirs(run)):
        P.stage_privileged_features(run)  # when run alone
    p = run.preset
    view = p.privileged_view()
    bundles = run.path("bundles")
    bundles.mkdir(exist_ok=True)
    for s in p.seed_list:
        _reward_bundle(bundles / f"reward_seed{s}.msgpack", p.reward.model, seed=s)
        _reward_bundle(bundles / f"reward_privileged_seed{s}.msgpack", view.reward.model, seed=10 + s)
    info = P.stage_relabel(run)
    assert set(info) == {"her"} | {f"{k}_seed{s}" for k in ("halo", "privileged") for s in p.seed_list}
    dirs = P._episode_dirs(run)
    with np.load(run.path("offline", "halo_seed0.npz")) as a, np.load(run.path("offline", "privileged_seed0.npz")) as b:
        for k in ("train/frame", "train/next_frame", "train/action", "train/goal"):
            np.testing.assert_array_equal(a[k], b[k])   # the same transitions ...
        assert not np.allclose(a["train/reward"], b["train/reward"])  # ... another reward
        priv = b["train/reward"]
    # That reward is the privileged bundle's score of the privileged features.
    want = build_offline_data([read_episode(d) for d in dirs],
                              [read_features(d, name="privileged_features")[0] for d in dirs], p.transitions,
                              RewardConfig(kind="halo"),
                              score=load_reward(bundles / "reward_privileged_seed0.msgpack").score)
    np.testing.assert_allclose(priv, want.train.reward, rtol=1e-6, atol=1e-6)
    # The policy stage reads it over the privileged bank (13 values per patch).
    data = P._load_offline(run, "privileged_seed1", P._bank(run, "privileged_features"))
    assert data.bank.shape[1:] == (16, 13) and len(data.train) == info["privileged_seed1"]["train"]


def test_evaluation_drives_on_geometry(run):
    from halo_jax.benchmark import evaluate as E
    from halo_jax.export import read_policy_bundle
    from halo_jax.sim.families import make_world
    from halo_jax.sim.world import stack_worlds

    p = _tiny(time_limit_s=0.8)  # 4 steps
    ctx = dataclasses.replace(run, preset=p)
    view = p.privileged_view()
    bundles = run.path("bundles")
    bundles.mkdir(exist_ok=True)
    _reward_bundle(bundles / "reward.msgpack", p.reward.model, seed=0)  # the cameras come from it
    for s in p.seed_list:
        _policy_bundle(bundles / f"{RUNG}_seed{s}.msgpack", view.networks, seed=s)
    worlds = stack_worlds([make_world("eval_crosswalk", 0), make_world("eval_glass_hallway", 0)])
    key = jax.random.key(0)
    out = P._evaluate_on(ctx, "jackal", worlds, P.make_encoder(p), key, (RUNG,), p.seed_list)
    recs = out["runs"][RUNG]
    assert len(recs) == 2 and recs[0]["path"].shape == (2, 5, 2)
    moved = np.linalg.norm(recs[0]["path"][:, -1] - recs[0]["path"][:, 0], axis=-1)
    assert np.all(moved > 0.01)
    assert not np.allclose(recs[0]["path"], recs[1]["path"])  # each seed's policy drove
    # The same parameters on the RGB image: the privileged encoder refuses it, so a loop that
    # did not render geometry could not have run this policy.
    params = P._stacked_params([bundles / f"{RUNG}_seed{s}.msgpack" for s in p.seed_list], read_policy_bundle)
    rgb = E.sim_config(p.eval, p.robot_config, p.encoder_camera)
    factory = E.learned_policy_factory(view.networks, P.make_encoder(view))
    with pytest.raises(ValueError, match="geometry"):
        E.run_seeds(factory, params, worlds, key, rgb)


def test_table_and_ladder_rows(tmp_path):
    from halo_jax.benchmark.report import ladder_text
    from halo_jax.benchmark.table import LADDER_READS, LADDER_TITLES, cell_from_trials, to_csv, to_markdown

    cell = cell_from_trials(np.array([[1, 0], [1, 1]], bool), np.ones((2, 2)), np.full((2, 2), 0.5))
    results = {"scenario1": {"halo_iql": cell, RUNG: cell}}
    md = to_markdown(results)
    row = next(line for line in md.splitlines() if LADDER_TITLES[RUNG] in line)
    assert md.index(row) > md.index("Diagnostic ladder") and LADDER_READS[RUNG] in row
    assert "PRIVILEGED" in row and "depth and surface class" in row and "| 75 [" in row and "| 2 x 2 |" in row
    rows = [r for r in csv.DictReader(io.StringIO(to_csv(results))) if r["method"] == RUNG]
    assert [r["seed"] for r in rows] == ["0", "1", "all"] and {r["block"] for r in rows} == {"diagnostic"}
    assert float(rows[-1]["success_pct"]) == 75.0
    # ladder.md: the rung's row holds its own reward models' metrics, the learned rows theirs.
    for stem, base in (("reward", 0.1), ("reward_privileged", 0.6)):
        for i, s in enumerate((0, 1)):
            d = tmp_path / stem / f"seed{s}"
            d.mkdir(parents=True)
            vals = {k: base + 0.01 * j + 0.1 * i for j, k in
                    enumerate(("train_top1", "train_kendall_tau", "val_top1", "val_kendall_tau"))}
            (d / "summary.json").write_text(json.dumps(vals))
    (tmp_path / "curves").mkdir()
    (tmp_path / "curves" / f"{RUNG}.png").write_bytes(b"png")
    text = ladder_text(tmp_path, {"seeds": [0, 1], "methods": ["expert", "halo_iql", RUNG]})
    priv = next(line for line in text.splitlines() if line.startswith(f"| {LADDER_TITLES[RUNG]} |"))
    halo = next(line for line in text.splitlines() if line.startswith("| HALO + IQL |"))
    assert "| 0.650 (0.600, 0.700) | 0.660 (0.610, 0.710) | 0.670 (0.620, 0.720) | 0.680 (0.630, 0.730) |" in priv
    assert "| 0.150 (0.100, 0.200) |" in halo and "0.6" not in halo
    assert "curves/privileged_iql.png, curves/reward_privileged_seed*.png" in priv
    assert "privileged features" in priv and LADDER_READS[RUNG] in priv
