"""TD3+BC (Fujimoto & Gu 2021), CORL's `td3_bc.py` as small pure losses.

One update (CORL's order; the counter is CORL's total_it = step + 1):
  a' = clip(pi_target(s', g') + clip(N(0, sigma^2), -c, c), -1, 1)
  critic step: L_Q = sum_i E[(Q_i(s, g, a) - (r + gamma (1 - done) min_j Q_target_j(s', g', a')))^2]
  every `policy_freq` updates, with the critics just updated:
    actor step: L_pi = -alpha / mean|Q_1(s, pi(s))| * mean Q_1(s, pi(s)) + mean (pi(s) - a)^2
    targets:    critics and actor <- Polyak(tau)
The deterministic actor is the mean of `GaussianPolicy` (tanh-squashed; its log-std is unused).
Skipped actor steps report NaN actor metrics (the trainer averages with nanmean). The policy
delay is a `lax.cond`; under a vmap over seeds it becomes a select (both branches run).

With grid augmentation the critic loss averages over the G grid actions (their rewards; s' and
a' from the recording), the actor reads the recorded action.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax

from halo_jax.training.microbatch import accumulate, combine_info, merge
from halo_jax.nn.policy import action_masks, init_twin, twin_q
from halo_jax.rl.common import ADAM, Batch, Networks, adam_step, batch_actions, critic_chunks, dummy_batch

__all__ = ["TD3BCConfig", "TD3BCAgent", "td3bc_critic_loss", "td3bc_actor_loss", "init_td3bc",
           "td3bc_update", "td3bc_update_k", "ACTOR_KEYS", "TD3BC_HPARAMS"]

ACTOR_KEYS = ("actor/loss", "actor/bc_mse", "actor/q_mean", "actor/lambda")
TD3BC_HPARAMS = ("alpha", "policy_noise", "noise_clip", "discount", "tau", "actor_lr", "critic_lr")


@dataclasses.dataclass(frozen=True)
class TD3BCConfig:
    """TD3+BC hyperparameters.

    The fields named in `TD3BC_HPARAMS` are the defaults of the agent's traced hyperparameters
    (`hparams()`); the others are static.

    Attributes:
      alpha: weight of the Q term, lambda = alpha / mean|Q| (CORL: 2.5).
      policy_noise: std of the target-policy smoothing noise, in normalised action units (CORL: 0.2).
      noise_clip: clip of that noise (CORL: 0.5).
      policy_freq: actor and target updates every this many critic updates (CORL: 2).
      discount: gamma (CORL: 0.99).
      tau: Polyak rate of the critic and actor targets (CORL: 0.005).
      actor_lr, critic_lr: Adam learning rates, constant (paper appendix: 1e-4 "kept constant";
        CORL's default is 3e-4).
      num_critics: twin critics (CORL: 2).
      micro_batch: frames per chunk of the critics' gradient (ours: None = on CPU as many as fit
        128 MiB of the critics' activations, the whole batch on a GPU; 0 = the whole batch). The
        critic loss is per-frame, so the chunked update equals the whole-batch one up to float
        rounding (`halo_jax.training.microbatch`); the actor's lambda = alpha / mean|Q| couples the
        batch's frames, so the actor step is never chunked.
    """

    alpha: float = 2.5
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_freq: int = 2
    discount: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    num_critics: int = 2
    micro_batch: int | None = None

    def hparams(self) -> dict:
        """The hyperparameters a sweep may vary, as float32 scalars (`TD3BCAgent.hparams`)."""
        return {k: jnp.float32(getattr(self, k)) for k in TD3BC_HPARAMS}


class TD3BCAgent(struct.PyTreeNode):
    """All TD3+BC state as one pytree, the traced hyperparameters (`TD3BCConfig.hparams`) included."""

    actor: Any
    critic: Any  # (num_critics, ...) stacked
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    step: jnp.ndarray
    key: jnp.ndarray  # raw key data (uint32); the target-policy noise is drawn from it
    hparams: dict
    config: TD3BCConfig = struct.field(pytree_node=False, default=TD3BCConfig())
    nets: Networks = struct.field(pytree_node=False, default=Networks())


def td3bc_critic_loss(critic_params, nets: Networks, batch: Batch, target_q, discount: float, masks=None):
    """Sum over critics of the mean squared TD error against r + gamma (1 - done) target_q."""
    actions, rewards, _ = batch_actions(batch)
    targets = rewards + discount * (1.0 - batch.done)[:, None] * target_q[:, None]  # (B, A)
    qs = twin_q(nets.q, critic_params, batch.features, batch.goal, actions, masks)  # (n, B, A)
    per_critic = jnp.mean((qs - jax.lax.stop_gradient(targets)[None]) ** 2, axis=(1, 2))
    loss = jnp.sum(per_critic)
    info = {"critic/loss": loss, "critic/q_mean": jnp.mean(qs), "critic/q_min": jnp.min(qs),
            "critic/q_max": jnp.max(qs), "critic/target_mean": jnp.mean(targets)}
    return loss, info


def td3bc_actor_loss(actor_params, critic_params, nets: Networks, batch: Batch, alpha: float):
    """-alpha / mean|Q_1(s, pi)| * mean Q_1(s, pi) + mean (pi - a)^2 -> (loss, info)."""
    pi, _ = nets.policy.apply(actor_params, batch.features, batch.goal)
    q1_params = jax.tree.map(lambda x: x[0], critic_params)
    q = nets.q.apply(q1_params, batch.features, batch.goal, pi[:, None, :])[:, 0]
    lmbda = jax.lax.stop_gradient(alpha / jnp.mean(jnp.abs(q)))
    bc = jnp.mean((pi - batch.action) ** 2)
    loss = -lmbda * jnp.mean(q) + bc
    return loss, {"actor/loss": loss, "actor/bc_mse": bc, "actor/q_mean": jnp.mean(q), "actor/lambda": lmbda}


@partial(jax.jit, static_argnames=("config", "nets", "grid"))
def init_td3bc(key, config: TD3BCConfig = TD3BCConfig(), nets: Networks = Networks(), grid: int = 0,
               hparams: dict | None = None) -> TD3BCAgent:
    b = dummy_batch(nets.config, 1, grid)
    ka, kq, kn = jax.random.split(key, 3)
    actions, _, _ = batch_actions(b)
    actor = nets.policy.init(ka, b.features, b.goal)
    critic = init_twin(kq, nets.q, b.features, b.goal, actions, config.num_critics)
    hp = config.hparams() if hparams is None else {k: jnp.asarray(hparams[k], jnp.float32) for k in TD3BC_HPARAMS}
    return TD3BCAgent(actor=actor, critic=critic, target_actor=actor, target_critic=critic,
                      actor_opt=ADAM.init(actor), critic_opt=ADAM.init(critic),
                      step=jnp.zeros((), jnp.int32), key=jax.random.key_data(kn), hparams=hp,
                      config=config, nets=nets)


def td3bc_update(agent: TD3BCAgent, batch: Batch):
    """One TD3+BC update: (agent, batch) -> (agent, info). Pure."""
    c, nets, hp = agent.config, agent.nets, agent.hparams
    key, k_noise = jax.random.split(jax.random.wrap_key_data(agent.key))
    # Target policy smoothing.
    next_pi, _ = nets.policy.apply(agent.target_actor, batch.next_features, batch.next_goal)
    noise = jnp.clip(jax.random.normal(k_noise, next_pi.shape) * hp["policy_noise"], -hp["noise_clip"], hp["noise_clip"])
    next_action = jnp.clip(next_pi + noise, -1.0, 1.0)

    def critic_chunk(critic, chunk_a, j):
        # Target twins on (s', a') and the online twins' TD loss, for a chunk of the batch.
        chunk, next_action_chunk = chunk_a
        tq = twin_q(nets.q, agent.target_critic, chunk.next_features, chunk.next_goal,
                    next_action_chunk[:, None, :])
        target_q = jax.lax.stop_gradient(jnp.min(tq[..., 0], axis=0))
        actions, _, _ = batch_actions(chunk)
        masks = action_masks(actions, nets.config, nets.camera)
        loss, info = td3bc_critic_loss(critic, nets, chunk, target_q, hp["discount"], masks)
        return loss, (info, target_q)

    k = critic_chunks(c.micro_batch, c.num_critics, nets, batch)
    (_, (q_info, target_q)), q_grad = accumulate(critic_chunk, k)(agent.critic, (batch, next_action))
    q_info, target_q = combine_info(q_info), merge(target_q)
    critic, critic_opt = adam_step(agent.critic, q_grad, agent.critic_opt, hp["critic_lr"])

    def actor_step(_):
        (_, a_info), a_grad = jax.value_and_grad(td3bc_actor_loss, has_aux=True)(
            agent.actor, critic, nets, batch, hp["alpha"])
        actor, actor_opt = adam_step(agent.actor, a_grad, agent.actor_opt, hp["actor_lr"])
        return (actor, actor_opt, optax.incremental_update(actor, agent.target_actor, hp["tau"]),
                optax.incremental_update(critic, agent.target_critic, hp["tau"]), a_info)

    def skip(_):
        nan = {k: jnp.full((), jnp.nan, jnp.float32) for k in ACTOR_KEYS}
        return agent.actor, agent.actor_opt, agent.target_actor, agent.target_critic, nan

    actor, actor_opt, target_actor, target_critic, a_info = jax.lax.cond(
        (agent.step + 1) % c.policy_freq == 0, actor_step, skip, None)
    agent = agent.replace(actor=actor, critic=critic, target_actor=target_actor, target_critic=target_critic,
                          actor_opt=actor_opt, critic_opt=critic_opt, step=agent.step + 1,
                          key=jax.random.key_data(key))
    return agent, {**q_info, **a_info, "critic/target_q_mean": jnp.mean(target_q)}


def td3bc_update_k(agent: TD3BCAgent, data: dict, bank, key, *, k: int, batch_size: int):
    """K updates in one `lax.scan`, sampling each batch in-graph: -> (agent, info stacked (K,))."""
    from halo_jax.rl.common import sample_batch

    def body(agent, kk):
        return td3bc_update(agent, sample_batch(data, bank, kk, batch_size))

    return jax.lax.scan(body, agent, jax.random.split(key, k))
