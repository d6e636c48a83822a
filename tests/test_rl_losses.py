"""IQL and TD3-BC losses (hand-computed), target updates, a known-answer learning problem, vmapped seeds."""

import jax
import jax.numpy as jnp
import numpy as np
import functools

import pytest

from halo_jax.nn.policy import NetworkConfig, gaussian_log_prob
from halo_jax.nn.reward_model import RewardModelConfig
from halo_jax.rl.common import Networks, adam_step, dummy_batch
from halo_jax.rl.iql import IQLConfig, actor_loss, expectile_loss, init_iql, iql_update, iql_update_k
from halo_jax.rl.td3bc import TD3BCConfig, init_td3bc, td3bc_update, td3bc_update_k

# No Transformer layer in the critics' trunk: these tests are about the losses and updates; the
# layers are covered by test_rl_train.py (1 layer).
TINY = RewardModelConfig(num_patches=16, feature_dim=8, d_model=8, num_layers=0, num_heads=2, mlp_dim=16,
                         head_hidden=(16, 16), mask_hw=(8, 8))
NETS = Networks(NetworkConfig(trunk=TINY, hidden=(32, 32)))


def test_expectile_loss_hand_values():
    diff = jnp.array([2.0, -2.0, 0.5, 0.0])
    # u >= 0: 0.7 u^2; u < 0: 0.3 u^2.
    np.testing.assert_allclose(expectile_loss(diff, 0.7), [2.8, 1.2, 0.175, 0.0], rtol=1e-6)
    # expectile 0.5 is half the squared error.
    np.testing.assert_allclose(expectile_loss(diff, 0.5), 0.5 * diff ** 2, rtol=1e-6)


def test_gaussian_log_prob_hand_value():
    lp = gaussian_log_prob(jnp.array([[0.0, 1.0]]), jnp.array([0.0, np.log(2.0)]), jnp.array([[1.0, 1.0]]))
    want = (-0.5 - 0.5 * np.log(2 * np.pi)) + (-np.log(2.0) - 0.5 * np.log(2 * np.pi))
    np.testing.assert_allclose(lp, [want], rtol=1e-6)


def test_advantage_weighted_actor_loss_hand_value():
    b = dummy_batch(NETS.config, 3)
    b = b.replace(action=jnp.array([[0.1, -0.2], [0.5, 0.5], [-0.3, 0.0]]))
    params = NETS.policy.init(jax.random.key(0), b.features, b.goal)
    adv = jnp.array([-1.0, 0.5, 10.0])
    loss, info = actor_loss(params, NETS, b, adv, 3.0, 100.0)
    mean, log_std = NETS.policy.apply(params, b.features, b.goal)
    mean, log_std = np.asarray(mean), np.asarray(log_std)
    std = np.exp(log_std)
    nll = -np.sum(-0.5 * ((np.asarray(b.action) - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    w = np.array([np.exp(-3.0), np.exp(1.5), 100.0])  # exp(3 * 10) is clamped at 100
    np.testing.assert_allclose(loss, np.mean(w * nll), rtol=1e-5)
    np.testing.assert_allclose(info["actor/exp_adv_mean"], w.mean(), rtol=1e-6)


def test_adam_step_with_a_traced_lr_is_optax_adam():
    import optax

    from halo_jax.rl.common import ADAM

    params = {"w": jnp.array([1.0, -2.0, 0.5])}
    grads = [{"w": jnp.array([0.3, -0.1, 2.0])}, {"w": jnp.array([-0.2, 0.4, 0.0])}]
    ref_tx = optax.adam(3e-4)
    p_ref, s_ref, p, s = params, ref_tx.init(params), params, ADAM.init(params)
    step = jax.jit(adam_step)
    for g in grads:
        u, s_ref = ref_tx.update(g, s_ref, p_ref)
        p_ref = optax.apply_updates(p_ref, u)
        p, s = step(p, g, s, jnp.float32(3e-4))
        np.testing.assert_array_equal(np.asarray(p["w"]), np.asarray(p_ref["w"]))
    # The first Adam step moves every parameter with a non-zero gradient by lr against its sign.
    p1, _ = step(params, grads[0], ADAM.init(params), jnp.float32(0.01))
    np.testing.assert_allclose(p1["w"], [0.99, -1.99, 0.49], rtol=1e-5)



@functools.lru_cache(maxsize=None)
def _init(algo):
    """One compiled init per algorithm, shared by every test (compiling is the slow part here)."""
    return jax.jit(lambda key: (init_iql if algo == "iql" else init_td3bc)(key, IQLConfig() if algo == "iql" else TD3BCConfig(), NETS))


def _batch(key, n=8, grid=0):
    b = dummy_batch(NETS.config, n, grid)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    b = b.replace(features=jax.random.normal(k1, b.features.shape))
    b = b.replace(next_features=jax.random.normal(k2, b.features.shape))
    b = b.replace(action=jax.random.uniform(k3, (n, 2), minval=-1, maxval=1))
    b = b.replace(reward=jax.random.normal(k4, (n,)))
    if grid:
        b = b.replace(grid_actions=jax.random.uniform(k3, (n, grid, 2), minval=-1, maxval=1).at[:, grid // 2].set(b.action))
        b = b.replace(grid_rewards=jax.random.normal(k4, (n, grid)).at[:, grid // 2].set(b.reward))
    return b


def test_iql_update_targets_and_value_step():
    from halo_jax.nn.policy import twin_q

    agent = _init("iql")(jax.random.key(0))
    b = _batch(jax.random.key(1))
    new, info = jax.jit(iql_update)(agent, b)
    # Target critic moved exactly tau of the way to the new critic.
    want = jax.tree.map(lambda t, o: 0.995 * t + 0.005 * o, agent.target_critic, new.critic)
    jax.tree.map(lambda a, w: np.testing.assert_allclose(a, w, rtol=1e-6, atol=1e-7), new.target_critic, want)
    # Twin critics were initialised independently.
    assert any(not np.allclose(x[0], x[1]) for x in jax.tree.leaves(agent.critic))
    assert int(new.step) == 1
    # The value loss is the expectile loss of min target Q - V (recomputed here).
    tq, v = jax.jit(lambda a: (twin_q(NETS.q, a.target_critic, b.features, b.goal, b.action[:, None])[..., 0],
                               NETS.value.apply(a.value, b.features, b.goal)))(agent)
    u = np.min(np.asarray(tq), 0) - np.asarray(v)
    np.testing.assert_allclose(info["value/loss"], np.mean(np.where(u < 0, 0.3, 0.7) * u * u), rtol=1e-5)
    np.testing.assert_allclose(info["actor/adv_mean"], u.mean(), rtol=1e-5, atol=1e-6)


def test_td3bc_policy_delay_and_targets():
    agent = _init("td3bc")(jax.random.key(0))
    b = _batch(jax.random.key(2))
    upd = jax.jit(td3bc_update)
    a1, i1 = upd(agent, b)
    assert np.isnan(i1["actor/loss"])  # total_it = 1: no actor step
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(x, y), a1.actor, agent.actor)
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(x, y), a1.target_critic, agent.target_critic)
    a2, i2 = upd(a1, b)
    assert np.isfinite(i2["actor/loss"])
    want = jax.tree.map(lambda t, o: 0.995 * t + 0.005 * o, a1.target_critic, a2.critic)
    jax.tree.map(lambda x, w: np.testing.assert_allclose(x, w, rtol=1e-6, atol=1e-7), a2.target_critic, want)
    want = jax.tree.map(lambda t, o: 0.995 * t + 0.005 * o, a1.target_actor, a2.actor)
    jax.tree.map(lambda x, w: np.testing.assert_allclose(x, w, rtol=1e-6, atol=1e-7), a2.target_actor, want)


def test_grid_q_loss_vmaps_over_the_grid():
    """The Q loss with G grid actions equals the mean of G single-action Q losses."""
    from halo_jax.rl.iql import critic_loss

    agent = _init("iql")(jax.random.key(0))
    b = _batch(jax.random.key(3), n=4, grid=5)
    next_v = jax.random.normal(jax.random.key(4), (4,))
    loss = jax.jit(lambda bb: critic_loss(agent.critic, NETS, bb, next_v, 0.99)[0])
    full = loss(b)
    singles = []
    for g in range(5):
        bg = b.replace(grid_actions=None, grid_rewards=None, action=b.grid_actions[:, g], reward=b.grid_rewards[:, g])
        singles.append(loss(bg))
    np.testing.assert_allclose(full, np.mean(singles), rtol=1e-5)


def test_grid_actor_loss_hand_value():
    """Over the candidates: each one's nll weighted by its own clamped exp(beta A), the mean of all."""
    b = dummy_batch(NETS.config, 2, 3)
    cands = jnp.array([[[0.1, -0.2], [0.5, 0.5], [-0.3, 0.0]], [[0.0, 0.0], [0.9, -0.9], [0.2, 0.4]]])
    b = b.replace(grid_actions=cands)
    params = NETS.policy.init(jax.random.key(0), b.features, b.goal)
    adv = jnp.array([[-1.0, 0.5, 10.0], [0.0, 2.0, -0.2]])
    loss, info = actor_loss(params, NETS, b, adv, 3.0, 100.0, cands)
    mean, log_std = (np.asarray(x) for x in NETS.policy.apply(params, b.features, b.goal))
    z = (np.asarray(cands) - mean[:, None]) / np.exp(log_std)
    nll = -np.sum(-0.5 * z ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)  # (2, 3)
    w = np.array([[np.exp(-3.0), np.exp(1.5), 100.0], [1.0, 100.0, np.exp(-0.6)]])  # exp(30), exp(6) clamped
    np.testing.assert_allclose(loss, np.mean(w * nll), rtol=1e-5)
    np.testing.assert_allclose(info["actor/exp_adv_mean"], w.mean(), rtol=1e-6)


def test_grid_actor_update_weighs_each_candidate_against_the_recorded_actions_v():
    """`IQLConfig.grid_actor`: the critics and V take the same step as without it (up to float
    rounding: the target critics run on all five candidates); the actor's advantages are every
    candidate's min target Q minus V(s), recomputed here."""
    import dataclasses

    from halo_jax.nn.policy import twin_q

    cfg = IQLConfig(micro_batch=0)
    agent = jax.jit(lambda k: init_iql(k, cfg, NETS, 5))(jax.random.key(0))
    b = _batch(jax.random.key(6), n=8, grid=5)
    update = jax.jit(iql_update)
    plain, pi = update(agent, b)
    grid, gi = update(agent.replace(config=dataclasses.replace(cfg, grid_actor=True)), b)
    # The optimiser states hold the gradients (as in the chunked test below).
    for name in ("value_opt", "critic_opt"):
        for x, y in zip(jax.tree.leaves(getattr(plain, name)), jax.tree.leaves(getattr(grid, name))):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-5 * np.abs(x).max() + 1e-30, err_msg=name)
    for k in ("value/loss", "critic/loss", "critic/target_q_mean"):
        np.testing.assert_allclose(float(gi[k]), float(pi[k]), rtol=1e-6, err_msg=k)
    assert any(not np.allclose(x, y) for x, y in zip(jax.tree.leaves(plain.actor), jax.tree.leaves(grid.actor)))
    tq, v = jax.jit(lambda a: (twin_q(NETS.q, a.target_critic, b.features, b.goal, b.grid_actions),
                               NETS.value.apply(a.value, b.features, b.goal)))(agent)
    u = np.min(np.asarray(tq), 0) - np.asarray(v)[:, None]  # (8, 5)
    np.testing.assert_allclose(gi["actor/adv_mean"], u.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(gi["actor/exp_adv_mean"], np.minimum(np.exp(3.0 * u), 100.0).mean(), rtol=1e-5)
    # The recorded action's column is the plain run's advantage.
    np.testing.assert_allclose(pi["actor/adv_mean"], u[:, 2].mean(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algo, grid", [("iql", 5), ("td3bc", 0)])
def test_chunked_critic_update_equals_the_whole_batch(algo, grid):
    """micro_batch = 2 (4 chunks of the 8 frames) gives the whole-batch update and metrics."""
    import dataclasses

    cfg = IQLConfig() if algo == "iql" else TD3BCConfig()
    init = init_iql if algo == "iql" else init_td3bc
    update = jax.jit(iql_update if algo == "iql" else td3bc_update)
    # Without a grid, the module's shared init (the same function of the same config).
    agent = (_init(algo) if grid == 0 else jax.jit(lambda k: init(k, cfg, NETS, grid)))(jax.random.key(0))
    b = _batch(jax.random.key(5), n=8, grid=grid)
    outs = []
    for micro in (0, 2):
        a = agent.replace(config=dataclasses.replace(cfg, micro_batch=micro))
        a, info = update(a, b)
        if algo == "td3bc":
            a, info = update(a, b)  # the second update also takes the actor step
        outs.append((a, info))
    (whole, wi), (chunked, ci) = outs
    # The optimiser states hold the gradients (Adam's moments); compare them rather than the
    # parameters, where Adam's first step turns float noise on ~zero gradients into lr-sized moves.
    opts = ("actor_opt", "value_opt", "critic_opt") if algo == "iql" else ("actor_opt", "critic_opt")
    for name in opts:
        for x, y in zip(jax.tree.leaves(getattr(whole, name)), jax.tree.leaves(getattr(chunked, name))):
            x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-4 * np.abs(x).max() + 1e-30, err_msg=name)
    assert any(np.abs(np.asarray(x)).max() > 0 for x in jax.tree.leaves(whole.critic_opt))
    assert set(wi) == set(ci)
    for k in wi:
        np.testing.assert_allclose(float(ci[k]), float(wi[k]), rtol=1e-4, atol=1e-6, err_msg=k)
    assert float(wi["critic/q_min"]) < float(wi["critic/q_mean"]) < float(wi["critic/q_max"])


def _known_answer_data():
    """Two kinds of frame; in A turning left is good (+1) and right bad (-1), in B the reverse.
    The data log both actions equally often, so behaviour cloning alone would go straight."""
    bank = jnp.zeros((2, 16, 8)).at[0, :, :4].set(1.0).at[1, :, 4:].set(1.0)
    n = 64
    kind = np.arange(n) % 2
    left = (np.arange(n) // 2) % 2 == 0
    w = np.where(left, 0.8, -0.8)
    good = (left & (kind == 0)) | (~left & (kind == 1))
    data = {"frame": jnp.asarray(kind, jnp.int32), "next_frame": jnp.asarray(kind, jnp.int32),
            "goal": jnp.tile(jnp.array([[5.0, 0.0]]), (n, 1)), "next_goal": jnp.tile(jnp.array([[5.0, 0.0]]), (n, 1)),
            "action": jnp.asarray(np.stack([np.zeros(n), w], -1), jnp.float32),
            "reward": jnp.asarray(np.where(good, 1.0, -1.0), jnp.float32), "done": jnp.ones((n,), jnp.float32)}
    return data, bank


FAST = {"iql": IQLConfig(actor_lr=3e-3, value_lr=3e-3, critic_lr=3e-3, max_steps=10_000),
        "td3bc": TD3BCConfig(actor_lr=3e-3, critic_lr=3e-3)}


@functools.lru_cache(maxsize=None)
def _fast_update(algo):
    """100 updates of batch 32 on the known-answer data, with learning rates raised for a short test."""
    data, bank = _known_answer_data()
    upd = iql_update_k if algo == "iql" else td3bc_update_k

    def fn(agent, key):
        agent = agent.replace(config=FAST[algo], hparams=FAST[algo].hparams())
        return upd(agent, data, bank, key, k=100, batch_size=32)

    return jax.jit(fn), jax.jit(jax.vmap(fn))


def _fast_agent(agent, algo):
    """`agent` with the config and hyperparameters `_fast_update`'s function gives it. Passed in
    with them already, its agents have one structure (the config is static) in every call, so the
    function traces and compiles once, not once more for the agents it returns."""
    return agent.replace(config=FAST[algo], hparams=FAST[algo].hparams())


@pytest.mark.parametrize("algo", ["iql", "td3bc"])
def test_known_answer_both_algorithms_choose_the_good_action(algo):
    _, bank = _known_answer_data()
    agent = _fast_agent(_init(algo)(jax.random.key(0)), algo)
    fn, _ = _fast_update(algo)
    for i in range(6):
        agent, _ = fn(agent, jax.random.key(10 + i))
    mean, _ = jax.jit(NETS.policy.apply)(agent.actor, bank, jnp.array([[5.0, 0.0], [5.0, 0.0]]))
    w_a, w_b = np.asarray(mean[:, 1])
    # Left (+) in A, right (-) in B, and well past the data's average of 0.
    assert w_a > 0.3 and w_b < -0.3, (algo, w_a, w_b)


@pytest.mark.parametrize("algo", ["iql", "td3bc"])
def test_vmapped_seeds_equal_separate_runs(algo):
    from halo_jax.nn.policy import twin_q

    single, vmapped = _fast_update(algo)
    init = _init(algo)
    keys = [jax.random.key(s) for s in (3, 4)]
    agents = [_fast_agent(init(k), algo) for k in keys]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *agents)
    va, vinfo = vmapped(stacked, jnp.stack([jax.random.key(30), jax.random.key(40)]))
    b = _batch(jax.random.key(5))
    q = jax.jit(lambda c: twin_q(NETS.q, c, b.features, b.goal, b.action[:, None]))
    pi = jax.jit(lambda p: NETS.policy.apply(p, b.features, b.goal)[0])
    # 100 Adam steps amplify float reassociation (vmap batches the matmuls differently), so the
    # first updates match closely, the final outputs to 5e-2, while the two seeds themselves differ by far more.
    qs = [q(jax.tree.map(lambda x: x[i], va.critic)) for i in range(2)]
    assert np.max(np.abs(qs[0] - qs[1])) > 0.1
    for i, (a, k) in enumerate(zip(agents, (30, 40))):
        sa, sinfo = single(a, jax.random.key(k))
        np.testing.assert_allclose(vinfo["critic/loss"][i, :10], sinfo["critic/loss"][:10], rtol=1e-3)
        np.testing.assert_allclose(vinfo["critic/loss"][i], sinfo["critic/loss"], rtol=2e-2, atol=1e-3)
        np.testing.assert_allclose(qs[i], q(sa.critic), atol=5e-2)
        np.testing.assert_allclose(pi(jax.tree.map(lambda x: x[i], va.actor)), pi(sa.actor), atol=5e-2)
