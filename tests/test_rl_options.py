"""The learned path's options: pooled critics, the state-dependent log-std, the actor's schedules
(warm restarts by hand), the goal's distance clip, and that IQL / TD3-BC learn with pooled critics."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from halo_jax.nn.policy import GaussianPolicy, NetworkConfig, PooledQNetwork, action_masks
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.rl.common import Networks, critic_chunks, dummy_batch
from halo_jax.rl.iql import IQLConfig, init_iql, iql_update, warm_restarts
from halo_jax.rl.td3bc import TD3BCConfig, init_td3bc, td3bc_update

TINY = RewardModelConfig(num_patches=16, feature_dim=8, d_model=8, num_layers=1, num_heads=2, mlp_dim=16,
                         head_hidden=(16, 16), mask_hw=(8, 8))
POOLED = NetworkConfig(trunk=TINY, hidden=(32, 32), critic="pooled")


def test_warm_restarts_hand_values():
    # T_0 = 4, T_mult = 1: cycles [0, 4), [4, 8) ...; at T_cur the factor is (1 + cos(pi T_cur / 4)) / 2.
    got = np.asarray(jax.vmap(lambda s: warm_restarts(s, 4, 1))(jnp.arange(9)))
    c = [1.0, (1 + math.cos(math.pi / 4)) / 2, 0.5, (1 + math.cos(3 * math.pi / 4)) / 2]
    np.testing.assert_allclose(got, c + c + [1.0], atol=1e-6)
    # T_0 = 2, T_mult = 2: cycles [0, 2), [2, 6), [6, 14).
    got = np.asarray(jax.vmap(lambda s: warm_restarts(s, 2, 2))(jnp.asarray([0, 1, 2, 3, 4, 5, 6, 10, 13, 14])))
    want = [1.0, 0.5, 1.0, (1 + math.cos(math.pi / 4)) / 2, 0.5, (1 + math.cos(3 * math.pi / 4)) / 2, 1.0, 0.5,
            (1 + math.cos(7 * math.pi / 8)) / 2, 1.0]
    np.testing.assert_allclose(got, want, atol=1e-5)
    # eta_min lifts the floor: halfway through a cycle (1 + 0.1) / 2.
    np.testing.assert_allclose(warm_restarts(2, 4, 1, eta_min=0.1), 0.55, atol=1e-6)


def test_actor_schedules():
    steps = jnp.asarray([0, 10, 50, 99])
    cos = IQLConfig(max_steps=100)
    np.testing.assert_allclose(jax.vmap(cos.actor_lr_factor)(steps),
                               jax.vmap(optax.cosine_decay_schedule(1.0, 100))(steps), atol=1e-7)
    np.testing.assert_allclose(jax.vmap(IQLConfig(schedule="constant").actor_lr_factor)(steps), 1.0)
    # restart_steps None: a quarter of the run, so update 25 starts the second cycle.
    wr = IQLConfig(max_steps=100, schedule="warm_restarts")
    np.testing.assert_allclose(jax.vmap(wr.actor_lr_factor)(jnp.asarray([0, 12, 25, 50])), [1.0, 0.5 * (1 + math.cos(math.pi * 12 / 25)), 1.0, 1.0],
                               atol=1e-6)
    with pytest.raises(ValueError, match="schedule"):
        IQLConfig(schedule="linear")
    with pytest.raises(ValueError, match="restart_steps"):
        IQLConfig(restart_steps=0)


def test_td3bc_alpha_reaches_the_agent_and_bad_values_are_refused():
    """`PolicyTrainConfig.alpha` is the TD3-BC agent's traced alpha, and the actor step weighs the
    Q term by alpha / mean|Q| (here checked against the loss by hand); IQL and BC ignore it."""
    from halo_jax.errors import InputError
    from halo_jax.rl.td3bc import td3bc_actor_loss
    from halo_jax.rl.train import PolicyTrainConfig, default_policy_hparams

    def alpha(**kw):
        return float(default_policy_hparams(PolicyTrainConfig(algo="td3bc", steps=100, **kw))["alpha"])

    assert alpha() == 2.5 and alpha(alpha=0.1) == pytest.approx(0.1)
    from halo_jax.cli import build_parser  # train-policy's default, a literal so its parser imports no jax

    assert build_parser().parse_args(["train-policy", "ep", "--out", "o"]).alpha == PolicyTrainConfig.alpha
    assert "alpha" not in default_policy_hparams(PolicyTrainConfig(algo="iql", steps=100, alpha=0.1))
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="--alpha: must be a positive number"):
            PolicyTrainConfig(algo="td3bc", alpha=bad)
    nets = Networks(POOLED)
    cfg = PolicyTrainConfig(algo="td3bc", steps=100, alpha=0.1)
    agent = init_td3bc(jax.random.key(0), TD3BCConfig(), nets, hparams=default_policy_hparams(cfg))
    assert float(agent.hparams["alpha"]) == pytest.approx(0.1)  # what td3bc_update weighs the actor step by
    b = dummy_batch(POOLED, 4)
    for a in (agent.hparams["alpha"], 2.5):
        a = float(a)
        loss, info = td3bc_actor_loss(agent.actor, agent.critic, nets, b, a)
        q = np.asarray(_q1(agent, nets, b))
        lam = float(info["actor/lambda"])
        assert lam * float(np.mean(np.abs(q))) == pytest.approx(a, rel=1e-5)
        assert float(loss) == pytest.approx(-lam * float(np.mean(q)) + float(info["actor/bc_mse"]), rel=1e-5)


def _q1(agent, nets, b):
    """The first critic's Q of the actor's own actions (what the TD3-BC actor step weighs)."""
    pi, _ = nets.policy.apply(agent.actor, b.features, b.goal)
    q1 = jax.tree.map(lambda x: x[0], agent.critic)
    return nets.q.apply(q1, b.features, b.goal, pi[:, None, :])[:, 0]


def test_iql_update_reports_the_scheduled_actor_lr():
    nets = Networks(POOLED)
    cfg = IQLConfig(max_steps=8, schedule="warm_restarts", restart_steps=4)
    agent = init_iql(jax.random.key(0), cfg, nets)
    b = dummy_batch(POOLED, 4)
    upd = jax.jit(iql_update)
    lrs = []
    for _ in range(6):
        agent, info = upd(agent, b)
        lrs.append(float(info["actor/lr"]))
    c = [1.0, (1 + math.cos(math.pi / 4)) / 2, 0.5, (1 + math.cos(3 * math.pi / 4)) / 2]
    np.testing.assert_allclose(lrs, [3e-4 * x for x in c + c[:2]], rtol=1e-5)


def test_pooled_critic_is_the_mlp_on_pooled_features():
    q = PooledQNetwork(POOLED)
    k = jax.random.split(jax.random.key(1), 3)
    feats = jax.random.normal(k[0], (3, 16, 8))
    goal = jnp.asarray([[2.0, 0.3], [5.0, -1.0], [12.0, 3.0]])
    acts = jax.random.uniform(k[1], (3, 4, 2), minval=-1, maxval=1)
    params = q.init(k[2], feats, goal, acts)
    out = np.asarray(q.apply(params, feats, goal, acts))
    assert out.shape == (3, 4)
    # NumPy reference: mean over patches ++ (min(d, 10) / 10, cos b, sin b) ++ action -> 32 -> 32 -> 1.
    p = jax.tree.map(np.asarray, params)["params"]
    g = np.asarray(goal)
    s = np.concatenate([np.asarray(feats).mean(1), np.minimum(g[:, :1], 10.0) / 10.0, np.cos(g[:, 1:]),
                        np.sin(g[:, 1:])], -1)
    h = np.concatenate([np.repeat(s[:, None], 4, 1), np.asarray(acts)], -1)
    for name in ("hidden_0", "hidden_1"):
        h = np.maximum(h @ p[name]["kernel"] + p[name]["bias"], 0.0)
    ref = (h @ p["out"]["kernel"] + p["out"]["bias"])[..., 0]
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    # It reads no masks, and Q depends on the action (TD3-BC's actor term needs dQ/da).
    assert action_masks(acts, POOLED) is None
    grad = jax.grad(lambda a: q.apply(params, feats, goal, a).sum())(acts)
    assert float(jnp.abs(grad).sum()) > 0
    assert Networks(POOLED).q == q
    assert critic_chunks(None, 2, Networks(POOLED), dummy_batch(POOLED, 64)) == 1
    with pytest.raises(ValueError, match="critic"):
        NetworkConfig(critic="cnn")


def test_state_dependent_log_std_and_bundle_round_trip(tmp_path):
    from halo_jax.export import export_policy, load_policy

    cfg = NetworkConfig(trunk=TINY, hidden=(16,), log_std="state")
    pol = GaussianPolicy(cfg)
    feats = jax.random.normal(jax.random.key(2), (5, 16, 8))
    goal = jnp.ones((5, 2))
    params = pol.init(jax.random.key(3), feats, goal)
    mean, log_std = pol.apply(params, feats, goal)
    assert log_std.shape == (5, 2)
    np.testing.assert_allclose(log_std, 0.0)  # zero-initialised: std 1 at the start, as 'param'
    # After a change of its weights the log-std differs per state.
    params = jax.tree.map(lambda x: x, params)
    params["params"]["log_std"]["kernel"] = 0.05 * jnp.ones_like(params["params"]["log_std"]["kernel"])
    _, log_std = pol.apply(params, feats, goal)
    assert float(jnp.std(log_std[:, 0])) > 0
    actor = load_policy(export_policy(tmp_path / "p.msgpack", params, cfg))
    assert actor.network == cfg
    np.testing.assert_allclose(actor.act(feats, goal), cfg.action_scale.denormalize(mean), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="log_std"):
        NetworkConfig(log_std="tanh")


def test_goal_distance_is_clipped_in_every_network_and_old_bundles_read_unclipped(tmp_path):
    """By hand: the embedding of a 25 m goal with a 10 m clip is (10 / 10, cos b, sin b); the
    policy then acts the same for every goal beyond the clip (and differently nearer); a bundle
    written before the field reads 0 (no clip), its networks' behaviour unchanged."""
    import msgpack

    from halo_jax.export import export_policy, load_policy, read_policy_bundle
    from halo_jax.nn.policy import goal_embedding

    g = jnp.asarray([[25.0, 0.3], [4.0, -1.0]])
    np.testing.assert_allclose(goal_embedding(g, 10.0, 10.0),
                               [[1.0, math.cos(0.3), math.sin(0.3)], [0.4, math.cos(-1.0), math.sin(-1.0)]], rtol=1e-6)
    np.testing.assert_allclose(goal_embedding(g, 10.0)[0, 0], 2.5, rtol=1e-6)
    cfg = NetworkConfig(trunk=TINY, hidden=(16,))
    assert cfg.goal_clip_m == 10.0
    pol = GaussianPolicy(cfg)
    feats = jnp.broadcast_to(jax.random.normal(jax.random.key(2), (1, 16, 8)), (4, 16, 8))
    goals = jnp.asarray([[12.0, 0.2], [30.0, 0.2], [5.0, 0.2], [10.0, 0.2]])
    params = pol.init(jax.random.key(3), feats, goals)
    mean = np.asarray(pol.apply(params, feats, goals)[0])
    np.testing.assert_array_equal(mean[0], mean[1])
    np.testing.assert_array_equal(mean[0], mean[3])
    assert np.abs(mean[2] - mean[0]).max() > 1e-4
    critic, acts = PooledQNetwork(POOLED), jnp.zeros((4, 3, 2))
    q = np.asarray(critic.apply(critic.init(jax.random.key(4), feats, goals, acts), feats, goals, acts))
    np.testing.assert_array_equal(q[0], q[1])
    # A bundle from before the field: its network reads the distance as it is.
    path = export_policy(tmp_path / "p.msgpack", params, cfg)
    raw = msgpack.unpackb(path.read_bytes(), raw=False)
    del raw["network"]["goal_clip_m"]
    path.write_bytes(msgpack.packb(raw, use_bin_type=True))
    assert read_policy_bundle(path)["network"].goal_clip_m == 0.0
    old = load_policy(path)
    unclipped = np.asarray(GaussianPolicy(dataclasses.replace(cfg, goal_clip_m=0.0)).apply(
        params, feats, goals)[0])
    np.testing.assert_allclose(old.act(feats, goals), cfg.action_scale.denormalize(unclipped), rtol=1e-6, atol=1e-6)
    assert not np.allclose(unclipped[0], unclipped[1])
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="goal_clip_m"):
            NetworkConfig(goal_clip_m=bad)


def test_grid_pooling_keeps_the_layout_and_old_bundles_read_the_mean(tmp_path):
    """`pooling = 'grid'` on a 4 x 4 patch grid with 4 cells a side: by hand (NumPy), each patch
    through one shared linear map to grid_dim channels, flattened in patch order, ++ goal -> MLP;
    swapping two patches moves the action, which the mean cannot see; a bundle round-trips, and
    one written before the field reads 'mean'."""
    import msgpack

    from halo_jax.export import export_policy, load_policy, read_policy_bundle

    cfg = NetworkConfig(trunk=TINY, hidden=(16,), pooling="grid", grid_dim=3)
    pol = GaussianPolicy(cfg)
    feats = jax.random.normal(jax.random.key(5), (4, 16, 8))
    goal = jnp.asarray([[2.0, 0.3], [5.0, -1.0], [12.0, 3.0], [1.0, 0.0]])
    params = pol.init(jax.random.key(6), feats, goal)
    mean, _ = pol.apply(params, feats, goal)
    p = jax.tree.map(np.asarray, params)["params"]
    g = np.asarray(goal)
    z = np.asarray(feats) @ p["patch_proj"]["kernel"] + p["patch_proj"]["bias"]  # (4, 16, 3)
    h = np.concatenate([z.reshape(4, 48), np.minimum(g[:, :1], 10.0) / 10.0, np.cos(g[:, 1:]), np.sin(g[:, 1:])], -1)
    h = np.maximum(h @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"], 0.0)
    np.testing.assert_allclose(mean, np.tanh(h @ p["mean"]["kernel"] + p["mean"]["bias"]), rtol=1e-5, atol=1e-6)
    swapped = feats.at[:, [0, 15]].set(feats[:, [15, 0]])  # the top-left and bottom-right patches
    assert np.abs(np.asarray(pol.apply(params, swapped, goal)[0]) - np.asarray(mean)).max() > 1e-4
    flat = dataclasses.replace(cfg, pooling="mean")
    fp = GaussianPolicy(flat).init(jax.random.key(6), feats, goal)
    assert "patch_proj" not in fp["params"]
    mean_pol = GaussianPolicy(flat)
    np.testing.assert_allclose(mean_pol.apply(fp, swapped, goal)[0], mean_pol.apply(fp, feats, goal)[0],
                               rtol=1e-5, atol=1e-6)
    # V and the pooled critic read the same grid.
    crit = dataclasses.replace(POOLED, pooling="grid", grid_dim=3)
    acts = jnp.zeros((4, 2, 2))
    qp = PooledQNetwork(crit).init(jax.random.key(7), feats, goal, acts)
    assert qp["params"]["patch_proj"]["kernel"].shape == (8, 3)
    assert qp["params"]["hidden_0"]["kernel"].shape == (48 + 3 + 2, 32)
    actor = load_policy(export_policy(tmp_path / "p.msgpack", params, cfg))
    assert actor.network == cfg
    np.testing.assert_allclose(actor.act(feats, goal), cfg.action_scale.denormalize(mean), rtol=1e-6, atol=1e-6)
    old = export_policy(tmp_path / "old.msgpack", fp, flat)
    raw = msgpack.unpackb(old.read_bytes(), raw=False)
    del raw["network"]["pooling"], raw["network"]["grid_side"], raw["network"]["grid_dim"]
    old.write_bytes(msgpack.packb(raw, use_bin_type=True))
    assert read_policy_bundle(old)["network"].pooling == "mean"
    for bad in (dict(pooling="max"), dict(grid_dim=0), dict(grid_side=0), dict(grid_side=True)):
        with pytest.raises(ValueError, match="pooling|grid_dim|grid_side"):
            NetworkConfig(**bad)
    with pytest.raises(ValueError, match="square grid"):  # a 4 x 4 patch grid has no 3 x 3 cells
        GaussianPolicy(dataclasses.replace(cfg, grid_side=3)).init(jax.random.key(6), feats, goal)


def test_mean_grid_pooling_reads_the_mean_beside_the_cells():
    """`pooling = 'mean_grid'` with 2 x 2 cells of a 4 x 4 patch grid: by hand (NumPy), the mean
    over all 16 patches ++ each 2 x 2 block's mean through one shared linear map, flattened in
    row-major cell order, ++ goal -> MLP; the pooled bank (the cells) gives the same actions as
    the full one, so training on it is training on the patches."""
    from halo_jax.rl.common import network_bank

    cfg = NetworkConfig(trunk=TINY, hidden=(16,), pooling="mean_grid", grid_side=2, grid_dim=3)
    pol = GaussianPolicy(cfg)
    feats = jax.random.normal(jax.random.key(15), (4, 16, 8))
    goal = jnp.asarray([[2.0, 0.3], [5.0, -1.0], [12.0, 3.0], [1.0, 0.0]])
    params = pol.init(jax.random.key(16), feats, goal)
    mean, _ = pol.apply(params, feats, goal)
    p = jax.tree.map(np.asarray, params)["params"]
    f, g = np.asarray(feats).reshape(4, 4, 4, 8), np.asarray(goal)
    cells = np.stack([f[:, r:r + 2, c:c + 2].mean((1, 2)) for r in (0, 2) for c in (0, 2)], 1)  # (4, 4, 8)
    z = cells @ p["patch_proj"]["kernel"] + p["patch_proj"]["bias"]  # (4, 4, 3)
    h = np.concatenate([f.mean((1, 2)), z.reshape(4, 12), np.minimum(g[:, :1], 10.0) / 10.0,
                        np.cos(g[:, 1:]), np.sin(g[:, 1:])], -1)
    assert p["hidden_0"]["kernel"].shape == (8 + 12 + 3, 16)
    h = np.maximum(h @ p["hidden_0"]["kernel"] + p["hidden_0"]["bias"], 0.0)
    np.testing.assert_allclose(mean, np.tanh(h @ p["mean"]["kernel"] + p["mean"]["bias"]), rtol=1e-5, atol=1e-6)
    pooled = network_bank(feats, dataclasses.replace(cfg, critic="pooled"))
    np.testing.assert_allclose(pooled, cells, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(pol.apply(params, pooled, goal)[0], mean, rtol=1e-5, atol=1e-6)


def _regression_batch(n=64):
    """A contextual bandit: the reward is -(a - a*(s))^2 with a*(s) read from the features."""
    k = jax.random.split(jax.random.key(4), 2)
    feats = jax.random.normal(k[0], (n, 16, 8))
    best = jnp.tanh(feats.mean(1)[:, :2] * 3.0)
    acts = jax.random.uniform(k[1], (n, 2), minval=-1, maxval=1)
    rew = -jnp.sum((acts - best) ** 2, -1)
    b = dummy_batch(POOLED, n)
    return b.replace(features=feats, next_features=feats, action=acts, reward=rew, done=jnp.ones((n,))), best


@pytest.mark.parametrize("algo", ["iql", "td3bc"])
def test_pooled_critics_learn_the_reward(algo):
    # done = 1 everywhere, so Q must regress onto the immediate reward: its error must fall.
    b, _ = _regression_batch()
    nets = Networks(POOLED)
    if algo == "iql":
        agent, upd = init_iql(jax.random.key(5), IQLConfig(critic_lr=3e-3, max_steps=300), nets), iql_update
    else:
        agent, upd = init_td3bc(jax.random.key(5), TD3BCConfig(critic_lr=3e-3), nets), td3bc_update

    @jax.jit
    def run(agent):
        return jax.lax.scan(lambda a, _: upd(a, b), agent, None, length=300)

    agent, info = run(agent)
    loss = np.asarray(info["critic/loss"])
    assert np.all(np.isfinite(loss))
    assert loss[-20:].mean() < 0.2 * loss[:5].mean()


def test_network_bank_pools_once_for_pooled_critics():
    from halo_jax.rl.common import network_bank, sample_batch

    bank = jax.random.normal(jax.random.key(6), (10, 16, 8)).astype(jnp.float16)
    pooled = network_bank(bank, POOLED)
    assert pooled.shape == (10, 1, 8) and pooled.dtype == jnp.float32
    trunk_cfg = NetworkConfig(trunk=TINY, hidden=(32, 32))
    assert network_bank(bank, trunk_cfg) is bank
    # Grid pooling: the bank pooled once to the cells (by hand: the means of the 2 x 2 blocks of
    # the 4 x 4 patch grid), and the networks read the pooled bank as the full one.
    grid_cfg = dataclasses.replace(POOLED, pooling="grid", grid_side=2)
    cells = network_bank(bank, grid_cfg)
    b32 = np.asarray(bank, np.float32).reshape(10, 4, 4, 8)
    want = np.stack([b32[:, r:r + 2, c:c + 2].mean((1, 2)) for r in (0, 2) for c in (0, 2)], 1)
    np.testing.assert_allclose(cells, want, rtol=1e-6, atol=1e-6)
    gpol = GaussianPolicy(grid_cfg)
    gp = jax.jit(gpol.init)(jax.random.key(9), bank[:6], jnp.ones((6, 2)))
    np.testing.assert_allclose(gpol.apply(gp, cells[:6], jnp.ones((6, 2)))[0],
                               gpol.apply(gp, bank[:6], jnp.ones((6, 2)))[0], rtol=1e-5, atol=1e-6)
    data = {"frame": jnp.arange(10), "next_frame": jnp.arange(10), "goal": jnp.ones((10, 2)),
            "next_goal": jnp.ones((10, 2)), "action": jnp.zeros((10, 2)), "reward": jnp.zeros(10), "done": jnp.zeros(10)}
    nets = Networks(POOLED)
    full, small = (sample_batch(data, b, jax.random.key(7), 6) for b in (bank, pooled))
    acts = jax.random.uniform(jax.random.key(8), (6, 3, 2), minval=-1, maxval=1)
    # Jitted: one program per input shape instead of one per operation (eager Flax).
    pp = jax.jit(nets.policy.init)(jax.random.key(9), full.features, full.goal)
    qp = jax.jit(nets.q.init)(jax.random.key(9), full.features, full.goal, acts)
    policy, q = jax.jit(nets.policy.apply), jax.jit(nets.q.apply)
    np.testing.assert_allclose(policy(pp, small.features, small.goal)[0],
                               policy(pp, full.features, full.goal)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(q(qp, small.features, small.goal, acts),
                               q(qp, full.features, full.goal, acts), rtol=1e-5, atol=1e-6)
