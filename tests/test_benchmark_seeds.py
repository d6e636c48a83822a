"""Seeds as an axis (training and evaluation), the oracle's reward and behaviour cloning.

- policy training: S = 2 seeds in one vmap, each on its own rewards, equals two S = 1 runs;
- evaluation: every seed x every trial in one program equals each seed's own closed loop;
- the oracle reward: the frame's preference target of the nearest grid cell (hand values); in
  the loop, centred on the expert's command in the current state, whatever the robot's twist;
- behaviour cloning: its loss against a NumPy Gaussian log-likelihood, and it fits the data.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.nn.policy import NetworkConfig
from halo_jax.nn.reward_model import ActionGridConfig, RewardModelConfig
from halo_jax.rl.common import Networks
from halo_jax.rl.rewards import RewardConfig
from halo_jax.rl.train import PolicyTrainConfig, fit_policy
from halo_jax.rl.transitions import TransitionConfig, build_offline_data

TINY = RewardModelConfig(num_patches=16, feature_dim=8, d_model=8, num_layers=1, num_heads=2, mlp_dim=16,
                         head_hidden=(16, 16), mask_hw=(8, 8))
NETS = Networks(NetworkConfig(trunk=TINY, hidden=(16, 16)))
pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py


@pytest.fixture(scope="module")
def rl_data(tmp_path_factory, train_data):
    from halo_jax.data.episode import read_episode

    root = tmp_path_factory.mktemp("seed_episodes")
    eps, feats = [], []
    for i in range(3):
        ep = train_data.straight_episode(root, f"e{i}", n=24)
        eps.append(read_episode(ep.path))
        feats.append(np.random.default_rng(i).normal(size=(24, 16, 8)).astype(np.float16))
    return build_offline_data(eps, feats, TransitionConfig(), RewardConfig(kind="her"))


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.parametrize("algo", ["iql", "bc"])
def test_two_seeds_vmapped_on_their_own_rewards_equal_two_single_runs(rl_data, tmp_path, algo):
    import dataclasses

    n = len(rl_data.train)
    r0 = np.asarray(rl_data.train.reward, np.float32)
    r1 = (-2.0 * r0 + 0.3).astype(np.float32)  # seed 1's "reward model" disagrees with seed 0's
    cfg = PolicyTrainConfig(algo=algo, steps=4, batch_size=8, updates_per_call=2, seeds=(0, 1), eval_every=2,
                            checkpoint_every=4)
    both = fit_policy(rl_data, tmp_path / "both", cfg, NETS, progress=False, rewards=np.stack([r0, r1]))
    singles = []
    for s, r in ((0, r0), (1, r1)):
        one = dataclasses.replace(cfg, seeds=(s,))
        singles.append(fit_policy(rl_data, tmp_path / f"seed{s}", one, NETS, progress=False, rewards=r[None]))
    for i, single in enumerate(singles):
        # vmap batches the matmuls differently; on a parameter whose gradient is zero up to
        # rounding, Adam's first steps are +-lr whatever the rounding's sign, so parameters agree
        # to 2 lr per update (lr 3e-4, 4 updates); the losses and validation metrics to 1e-5.
        for a, b in zip(_leaves(jax.tree.map(lambda x: x[i], both["agents"])), _leaves(single["agents"])):
            np.testing.assert_allclose(a, b[0], rtol=1e-5, atol=2 * 3e-4 * 4)
        hist = [h for h in both["history"] if h["seed"] == i]
        assert [h["step"] for h in hist] == [h["step"] for h in single["history"]]
        for h, g in zip(hist, single["history"]):
            for k, v in g.items():
                if isinstance(v, float):
                    np.testing.assert_allclose(h[k], v, rtol=1e-5, atol=1e-6)
    assert [Path(b).name for b in both["bundles"]] == ["policy_seed0.msgpack", "policy_seed1.msgpack"]
    if algo == "iql":
        # The rewards reach the critics: seed 1 trained on r1 differs from seed 1 trained on r0.
        same_r = fit_policy(rl_data, tmp_path / "r0", dataclasses.replace(cfg, seeds=(1,)), NETS, progress=False,
                            rewards=r0[None])
        assert not np.allclose(_leaves(same_r["agents"].critic)[0], _leaves(singles[1]["agents"].critic)[0])
    with pytest.raises(Exception, match="per-seed training rewards"):
        fit_policy(rl_data, tmp_path / "bad", cfg, NETS, progress=False, rewards=np.zeros((3, n), np.float32))


def test_run_seeds_equals_each_seeds_own_closed_loop():
    """One program for seeds x trials gives every seed exactly its own run (same worlds, same noise)."""
    from halo_jax.benchmark import evaluate as E
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.families import make_world
    from halo_jax.sim.loop import SimConfig
    from halo_jax.sim.world import stack_worlds

    def factory(params):  # a "policy" whose parameters are its speed and turn rate
        def policy(obs, carry):
            return params["twist"] + params["gain"] * obs.goal[1] * jnp.array([0.0, 1.0]), carry

        return policy

    worlds = stack_worlds([make_world("eval_crosswalk", 0), make_world("eval_lowlight", 1)])
    cfg = SimConfig(robot=RobotConfig.jackal(), camera=None, dt=0.2, max_steps=12)
    params = {"twist": jnp.asarray([[0.5, 0.0], [1.0, 0.2], [0.2, -0.3]], jnp.float32),
              "gain": jnp.asarray([0.0, 0.5, 1.0], jnp.float32)}
    key = jax.random.key(3)
    recs = E.seed_records(*E.run_seeds(factory, params, worlds, key, cfg), cfg)
    assert len(recs) == 3
    for s in range(3):
        own = E.run_method(factory(jax.tree.map(lambda x: x[s], params)), worlds, np.zeros(2, np.float32), key, cfg)
        for k in ("path", "reached", "collided", "steps"):
            np.testing.assert_allclose(recs[s][k], own[k], rtol=1e-6, atol=1e-6)
    assert not np.allclose(recs[0]["path"], recs[1]["path"])  # the seeds' parameters drive differently


def test_oracle_scores_are_the_nearest_cells_targets():
    from halo_jax.benchmark.oracle import nearest_cell, oracle_scores
    from halo_jax.preferences import preference_scores
    from halo_jax.reward.dataset import preference_targets

    grid = ActionGridConfig()
    refs = np.array([[1.0, 0.0], [0.6, 0.3]], np.float32)
    answers = np.array([[1, 0, 1, 0, 0], [0, 1, 0, 0, 0]], bool)
    acts, _, targets = preference_targets(refs, answers, grid)
    # Hand values of the grid: reference at the centre (index 12), v steps 0.3 (rows of 5), w steps 0.24.
    np.testing.assert_allclose(acts[0, 12], refs[0])
    np.testing.assert_allclose(acts[0, 12 + 5], refs[0] + [0.3, 0.0], atol=1e-6)
    np.testing.assert_allclose(acts[0, 13], refs[0] + [0.0, 0.24], atol=1e-6)
    # An action a third of a step off a cell scores that cell's target.
    probe = np.stack([acts[0, 12] + [0.1, 0.0], acts[0, 13] + [0.0, -0.07], acts[0, 17] + [-0.09, 0.07]])[None]
    frames = np.array([0])
    got = oracle_scores(acts, targets, frames, probe, grid)
    np.testing.assert_allclose(got[0], targets[0, [12, 13, 17]])
    assert list(nearest_cell(acts[1], acts[1], grid)) == list(range(25))  # every cell is its own nearest
    # The targets are the preference scores themselves (lambda(U) P(v, omega | U)).
    ref = preference_scores(jnp.asarray(acts[1]), jnp.asarray(refs[1]), jnp.asarray(answers[1, :4]),
                            jnp.asarray(answers[1, 4]), v_res=grid.v_res, w_res=grid.w_res)
    np.testing.assert_allclose(oracle_scores(acts, targets, np.array([1]), acts[1][None], grid)[0], np.asarray(ref),
                               rtol=1e-6)


def test_live_oracle_reward_is_centred_on_the_experts_command_not_the_robots_twist():
    """HALO + DWA's oracle (`oracle_dwa`) scores candidates with the targets of the expert's own
    command, as the training targets are centred on the expert's twist: the robot's current
    twist (standing, or turning hard at full speed) does not move them."""
    from halo_jax.benchmark.oracle import oracle_reward_fn
    from halo_jax.preferences import preference_scores
    from halo_jax.robots import RobotConfig
    from halo_jax.sim.expert import expert_init, make_expert_policy
    from halo_jax.sim.families import make_world
    from halo_jax.sim.loop import Observation, goal_in_robot_frame
    from halo_jax.sim.oracle import frame_answers

    robot, grid = RobotConfig.jackal(), ActionGridConfig()
    world = make_world("sidewalk", 0)
    carry = jax.jit(expert_init, static_argnums=1)(world, robot)
    expert, reward = make_expert_policy(robot, dt=0.2), oracle_reward_fn(robot, grid, dt=0.2)

    @jax.jit  # one program for every check (the expert, the oracle and the targets by hand)
    def probe(v, w):
        obs = Observation(image=None, scan=jnp.zeros((1,), jnp.float32), pose=world.start,
                          velocity=jnp.stack([v, w]), goal=goal_in_robot_frame(world.start, world.goal),
                          privileged=world)
        command, _ = expert(obs, carry)
        cells = grid.actions(command)  # the 25 cells around the expert's command
        answers, _, _ = frame_answers(world, world.start, command, world.ped_pos, world.ped_vel, robot)
        by_hand = preference_scores(cells, command, answers[:4], answers[4], v_res=grid.v_res, w_res=grid.w_res)
        return reward((obs, carry), cells), by_hand, answers[4]

    standing, by_hand, danger = (np.asarray(x) for x in probe(jnp.float32(0.0), jnp.float32(0.0)))
    turning = np.asarray(probe(jnp.float32(robot.v_max), jnp.float32(robot.w_max))[0])
    np.testing.assert_array_equal(standing, turning)
    assert not bool(danger)  # the start is no danger: the reference is the command itself
    np.testing.assert_allclose(standing, by_hand, rtol=1e-6)


def test_bc_loss_is_the_gaussian_nll_and_bc_fits_a_constant_action():
    from halo_jax.rl.bc import BCConfig, bc_loss, bc_update, init_bc
    from halo_jax.rl.common import dummy_batch

    agent = init_bc(jax.random.key(0), BCConfig(actor_lr=3e-3, max_steps=300), NETS)
    rng = np.random.default_rng(0)
    b = dummy_batch(NETS.config, 16)
    b = b.replace(features=jnp.asarray(rng.normal(size=b.features.shape), jnp.float32),
                  goal=jnp.asarray(rng.normal(size=(16, 2)), jnp.float32),
                  action=jnp.asarray(np.tile([[0.4, -0.2]], (16, 1)), jnp.float32))
    loss, info = bc_loss(agent.actor, NETS, b)
    mean, log_std = (np.asarray(x, np.float64) for x in NETS.policy.apply(agent.actor, b.features, b.goal))
    a = np.asarray(b.action, np.float64)
    nll = np.sum(0.5 * ((a - mean) / np.exp(log_std)) ** 2 + log_std + 0.5 * np.log(2 * np.pi), -1)
    np.testing.assert_allclose(float(loss), nll.mean(), rtol=1e-5)
    step = jax.jit(bc_update)
    for _ in range(300):
        agent, info = step(agent, b)
    mean, _ = NETS.policy.apply(agent.actor, b.features, b.goal)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(b.action), atol=0.05)
    assert int(agent.step) == 300


def test_preset_seeds_and_ladder_fields():
    import dataclasses

    from halo_jax.benchmark.pipeline import STAGES, preset_stages
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.errors import InputError

    tiny = get_preset("tiny")
    assert tiny.seed_list == (0, 1) and tiny.policy_config("bc").algo == "bc"
    # Every stage but the GeomNet encoder's, which only a geomnet preset runs.
    assert tiny.policy_config("iql").seeds == (0, 1) and preset_stages(tiny) == tuple(s for s in STAGES if s != "encoder")
    assert "encoder" in preset_stages(dataclasses.replace(tiny, encoder="geomnet"))
    assert "privileged_features" in preset_stages(dataclasses.replace(tiny, encoder="geomnet", ladder=()))
    assert get_preset("demo").seeds >= 3 and get_preset("standard").seeds == 5
    bare = dataclasses.replace(tiny, ladder=("oracle_dwa",))
    assert "policy_bc" not in preset_stages(bare) and "policy_halo_iql" in preset_stages(bare)
    with pytest.raises(InputError, match="ladder"):
        dataclasses.replace(tiny, ladder=("priv_iql_typo",))
    with pytest.raises(InputError, match="ladder: a rung given twice"):
        dataclasses.replace(tiny, ladder=("bc", "oracle_dwa", "bc"))
    with pytest.raises(InputError, match="seeds"):
        dataclasses.replace(tiny, seeds=0)
    assert {get_preset(n).drives.lighting for n in ("tiny", "demo", "standard")} == {"varied"}
    with pytest.raises(InputError, match="drives.lighting"):
        dataclasses.replace(tiny.drives, lighting="dusk")
