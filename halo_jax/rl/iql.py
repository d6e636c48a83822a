"""Implicit Q-Learning (Kostrikov et al. 2021), CORL's `iql.py` as small pure losses.

One update, in CORL's order and with CORL's data dependencies:
  next_v = V(s', g')                                   (before the V step)
  V step:     L_V = E[ |tau - 1(u < 0)| u^2 ],  u = min_i Q_target_i(s, g, a) - V(s, g)
  Q step:     L_Q = mean_i E[ (Q_i(s, g, a) - (r + gamma (1 - done) next_v))^2 ]
  actor step: L_pi = E[ min(exp(beta u), 100) * -log pi(a | s, g) ]   (u from before the V step)
  target:     Q_target <- (1 - tau) Q_target + tau Q
Each loss reads only parameters from before the update, so the three gradients are taken from
the same old parameters and applied together: exactly CORL's sequential result.

With grid augmentation the Q loss is averaged over the G grid actions of every frame (their own
rewards, the recorded s'); V and the actor read the recorded action only, unless
`IQLConfig.grid_actor` (ours) lets the actor's regression run over every candidate, each weighted
by its own advantage min_i Q_target_i(s, a_g) - V(s).

Cost notes (the Q networks dominate; see docs/rl.md for the measured effect of each):
- the twin critics are stacked parameters applied in one graph (`twin_q`);
- the trajectory masks are computed once per frame and shared by the online and target twins;
- the critics' gradient is accumulated over chunks of a few frames on CPU (`IQLConfig.micro_batch`),
  which keeps XLA:CPU from re-faulting a 1.4 GB temporary buffer on every update;
- per frame the Transformer runs once and is shared by all A actions (the grid's 25).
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
from halo_jax.nn.policy import action_masks, gaussian_log_prob, init_twin, twin_q
from halo_jax.rl.common import ADAM, Batch, Networks, adam_step, batch_actions, critic_chunks, dummy_batch

__all__ = ["IQLConfig", "IQLAgent", "expectile_loss", "value_loss", "critic_loss", "actor_loss",
           "init_iql", "iql_update", "iql_update_k", "IQL_HPARAMS",
           "ACTOR_SCHEDULES", "warm_restarts"]


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    """IQL hyperparameters (CORL's defaults for every field unless noted).

    The fields named in `IQL_HPARAMS` are the defaults of the agent's traced hyperparameters
    (`hparams()`; a sweep passes other values to `init_iql` without recompiling); the others
    are static.

    Attributes:
      expectile: tau of the expectile regression of V (CORL/IQL: 0.7).
      beta: inverse temperature of the advantage weights (CORL: 3.0).
      discount: gamma (CORL: 0.99).
      tau: target-network Polyak rate (CORL: 0.005).
      exp_adv_max: clamp of exp(beta A) (CORL: 100).
      actor_lr, value_lr, critic_lr: Adam learning rates (CORL: 3e-4 each).
      max_steps: length of the actor's cosine schedule (updates; CORL: max_timesteps, 1e6;
        the trainer sets it to the run's number of updates).
      schedule: the actor's learning-rate schedule: 'cosine' (CORL: CosineAnnealingLR over
        max_steps), 'warm_restarts' (paper appendix: PyTorch's CosineAnnealingWarmRestarts,
        `warm_restarts`) or 'constant'. V and the critics keep a constant rate (CORL).
      restart_steps: T_0 of the warm restarts, updates of the first cycle (ours: None = a
        quarter of max_steps; the paper gives T_0 = 25 epochs for the reward model only).
      restart_mult: T_mult, growth of each cycle's length (PyTorch's default: 1).
      num_critics: twin critics (CORL: 2).
      micro_batch: frames per chunk of the critics' gradient (ours: None = on CPU as many as fit
        128 MiB of the critics' activations, 4 for the paper's networks; the whole batch on a
        GPU; 0 = the whole batch). The Q loss and V's target are per-frame, so the
        chunked update equals the whole-batch one up to float rounding (`halo_jax.training.microbatch`).
      grid_actor: with grid augmentation, the actor's advantage-weighted regression runs over every
        grid candidate of a frame, each weighted by exp(beta (min_i Q_target_i(s, a_g) - V(s))),
        so the reward's ranking of the candidates reaches the actor (ours; off: CORL's IQL, the
        recorded action only). V still regresses on the recorded action; without grid actions
        the flag changes nothing.
    """

    expectile: float = 0.7
    beta: float = 3.0
    discount: float = 0.99
    tau: float = 0.005
    exp_adv_max: float = 100.0
    actor_lr: float = 3e-4
    value_lr: float = 3e-4
    critic_lr: float = 3e-4
    max_steps: int = 1_000_000
    num_critics: int = 2
    micro_batch: int | None = None
    schedule: str = "cosine"
    restart_steps: int | None = None
    restart_mult: int = 1
    grid_actor: bool = False

    def __post_init__(self):
        if self.schedule not in ACTOR_SCHEDULES:
            raise ValueError(f"IQLConfig.schedule: expected one of {', '.join(ACTOR_SCHEDULES)}, got {self.schedule!r}")
        if self.restart_steps is not None and self.restart_steps < 1:
            raise ValueError(f"IQLConfig.restart_steps: must be >= 1, got {self.restart_steps}")
        if self.restart_mult < 1:
            raise ValueError(f"IQLConfig.restart_mult: must be >= 1, got {self.restart_mult}")

    def actor_lr_factor(self, step):
        """The actor's learning-rate multiplier at update `step` (traced int) under `schedule`."""
        if self.schedule == "constant":
            return jnp.float32(1.0)
        if self.schedule == "cosine":
            return optax.cosine_decay_schedule(1.0, self.max_steps)(step)
        t0 = self.restart_steps if self.restart_steps is not None else max(1, self.max_steps // 4)
        return warm_restarts(step, t0, self.restart_mult)

    def hparams(self) -> dict:
        """The hyperparameters a sweep may vary, as float32 scalars: the agent carries them as
        traced leaves (`IQLAgent.hparams`), so `make_policy_train`'s `train` vmaps over them."""
        return {k: jnp.float32(getattr(self, k)) for k in IQL_HPARAMS}


ACTOR_SCHEDULES = ("cosine", "warm_restarts", "constant")


def warm_restarts(step, t0: int, t_mult: int = 1, eta_min: float = 0.0):
    """PyTorch's CosineAnnealingWarmRestarts as a multiplier of the base rate at update `step`:
    eta_min + (1 - eta_min) (1 + cos(pi T_cur / T_i)) / 2, where cycle i lasts T_i = t0 t_mult^i
    updates and T_cur counts the updates since its start (traced step, static t0 and t_mult)."""
    step = jnp.asarray(step, jnp.float32)
    if t_mult == 1:
        t_cur, t_i = jnp.mod(step, t0), jnp.float32(t0)
    else:
        # the cycle n holding step: t0 (m^n - 1) / (m - 1) <= step < t0 (m^(n+1) - 1) / (m - 1)
        n = jnp.floor(jnp.log(step / t0 * (t_mult - 1) + 1.0) / jnp.log(float(t_mult)))
        start = t0 * (t_mult ** n - 1.0) / (t_mult - 1)
        # float rounding at a cycle's first update: move to the right cycle
        n = jnp.where(step < start, n - 1, n)
        n = jnp.where(step >= t0 * (t_mult ** (n + 1) - 1.0) / (t_mult - 1), n + 1, n)
        start = t0 * (t_mult ** n - 1.0) / (t_mult - 1)
        t_cur, t_i = step - start, t0 * t_mult ** n
    return eta_min + (1.0 - eta_min) * 0.5 * (1.0 + jnp.cos(jnp.pi * t_cur / t_i))


IQL_HPARAMS = ("expectile", "beta", "discount", "tau", "actor_lr", "value_lr", "critic_lr")


class IQLAgent(struct.PyTreeNode):
    """All IQL state as one pytree: parameters, target critics, Adam states, update count and the
    traced hyperparameters (`IQLConfig.hparams`; the config's other fields are static)."""

    actor: Any
    value: Any
    critic: Any  # (num_critics, ...) stacked
    target_critic: Any
    actor_opt: Any
    value_opt: Any
    critic_opt: Any
    step: jnp.ndarray
    hparams: dict
    config: IQLConfig = struct.field(pytree_node=False, default=IQLConfig())
    nets: Networks = struct.field(pytree_node=False, default=Networks())


def expectile_loss(diff, expectile: float):
    """Elementwise |expectile - 1(diff < 0)| diff^2 (CORL's asymmetric_l2_loss before the mean)."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return weight * diff * diff


def value_loss(value_params, nets: Networks, batch: Batch, target_q, expectile: float):
    """V's expectile regression on min_i Q_target_i(s, a): -> (loss, (info, V(s) (B,)))."""
    v = nets.value.apply(value_params, batch.features, batch.goal)
    adv = target_q - v
    loss = jnp.mean(expectile_loss(adv, expectile))
    info = {"value/loss": loss, "value/v_mean": jnp.mean(v), "value/v_min": jnp.min(v), "value/v_max": jnp.max(v)}
    return loss, (info, v)


def critic_loss(critic_params, nets: Networks, batch: Batch, next_v, discount: float, masks=None):
    """Twin Q regression on r + gamma (1 - done) V(s'), averaged over critics (and grid actions)."""
    actions, rewards, _ = batch_actions(batch)
    targets = rewards + discount * (1.0 - batch.done)[:, None] * next_v[:, None]  # (B, A)
    qs = twin_q(nets.q, critic_params, batch.features, batch.goal, actions, masks)  # (n, B, A)
    loss = jnp.mean((qs - jax.lax.stop_gradient(targets)[None]) ** 2)
    info = {"critic/loss": loss, "critic/q_mean": jnp.mean(qs), "critic/q_min": jnp.min(qs),
            "critic/q_max": jnp.max(qs), "critic/target_mean": jnp.mean(targets)}
    return loss, info


def actor_loss(actor_params, nets: Networks, batch: Batch, adv, beta: float, exp_adv_max: float, actions=None):
    """Advantage-weighted regression: E[min(exp(beta A), max) * -log pi(a | s)] -> (loss, info).

    adv: (B,) for the recorded actions; with `actions` (B, G, 2) (the grid's candidates,
    `IQLConfig.grid_actor`), (B, G): each candidate's own advantage, the mean over both axes."""
    exp_adv = jnp.minimum(jnp.exp(beta * jax.lax.stop_gradient(adv)), exp_adv_max)
    mean, log_std = nets.policy.apply(actor_params, batch.features, batch.goal)
    if actions is None:
        nll = -gaussian_log_prob(mean, log_std, batch.action)
    else:
        nll = -gaussian_log_prob(mean[:, None], log_std if log_std.ndim == 1 else log_std[:, None], actions)
    loss = jnp.mean(exp_adv * nll)
    info = {"actor/loss": loss, "actor/adv_mean": jnp.mean(adv), "actor/adv_std": jnp.std(adv),
            "actor/exp_adv_mean": jnp.mean(exp_adv), "actor/nll": jnp.mean(nll),
            "actor/log_std": jnp.mean(log_std), "actor/mse": jnp.mean((mean - batch.action) ** 2)}
    return loss, info


@partial(jax.jit, static_argnames=("config", "nets", "grid"))
def init_iql(key, config: IQLConfig = IQLConfig(), nets: Networks = Networks(), grid: int = 0,
             hparams: dict | None = None) -> IQLAgent:
    """Fresh agent: independent initialisations of the actor, V and each critic; targets = critics.
    hparams: `config.hparams()` (default) or the same dict with other (traced) values."""
    b = dummy_batch(nets.config, 1, grid)
    ka, kv, kq = jax.random.split(key, 3)
    actions, _, _ = batch_actions(b)
    actor = nets.policy.init(ka, b.features, b.goal)
    value = nets.value.init(kv, b.features, b.goal)
    critic = init_twin(kq, nets.q, b.features, b.goal, actions, config.num_critics)
    hp = config.hparams() if hparams is None else {k: jnp.asarray(hparams[k], jnp.float32) for k in IQL_HPARAMS}
    return IQLAgent(actor=actor, value=value, critic=critic, target_critic=critic,
                    actor_opt=ADAM.init(actor), value_opt=ADAM.init(value), critic_opt=ADAM.init(critic),
                    step=jnp.zeros((), jnp.int32), hparams=hp, config=config, nets=nets)


def iql_update(agent: IQLAgent, batch: Batch):
    """One IQL update: (agent, batch) -> (agent, info of scalars). Pure; jit it (or scan it)."""
    c, nets, hp = agent.config, agent.nets, agent.hparams
    next_v = jax.lax.stop_gradient(nets.value.apply(agent.value, batch.next_features, batch.next_goal))
    grid_actor = c.grid_actor and batch.grid_actions is not None
    ref = batch_actions(batch)[2]

    def critic_chunk(critic, chunk_v, j):
        # The twin critics (online with gradient, target without) on a chunk of the batch.
        chunk, next_v_chunk = chunk_v
        actions, _, _ = batch_actions(chunk)
        masks = action_masks(actions, nets.config, nets.camera)  # once per chunk, shared below
        t_actions, t_masks = actions, masks
        if not grid_actor:  # the target critics at the recorded action only
            t_actions, t_masks = actions[:, ref:ref + 1], None if masks is None else masks[:, ref:ref + 1]
        target_qs = twin_q(nets.q, agent.target_critic, chunk.features, chunk.goal, t_actions, t_masks)
        loss, info = critic_loss(critic, nets, chunk, next_v_chunk, hp["discount"], masks)
        return loss, (info, jax.lax.stop_gradient(jnp.min(target_qs, axis=0)))  # (chunk, G or 1)

    k = critic_chunks(c.micro_batch, c.num_critics, nets, batch)
    chunked = batch.replace(next_features=None, next_goal=None)  # the critics do not read s'
    (_, (q_info, target_qs)), q_grad = accumulate(critic_chunk, k)(agent.critic, (chunked, next_v))
    q_info, target_qs = combine_info(q_info), merge(target_qs)
    target_q = target_qs[:, ref] if grid_actor else target_qs[:, 0]

    (_, (v_info, v)), v_grad = jax.value_and_grad(value_loss, has_aux=True)(
        agent.value, nets, batch, target_q, hp["expectile"])
    if grid_actor:  # each candidate's advantage against the same V(s)
        adv, actor_actions = target_qs - v[:, None], batch.grid_actions
    else:
        adv, actor_actions = target_q - v, None
    (_, a_info), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(
        agent.actor, nets, batch, adv, hp["beta"], c.exp_adv_max, actor_actions)

    # The actor's learning rate: CORL's CosineAnnealingLR(T_max = max_steps) by default.
    actor_lr = hp["actor_lr"] * c.actor_lr_factor(agent.step)
    value, value_opt = adam_step(agent.value, v_grad, agent.value_opt, hp["value_lr"])
    critic, critic_opt = adam_step(agent.critic, q_grad, agent.critic_opt, hp["critic_lr"])
    actor, actor_opt = adam_step(agent.actor, a_grad, agent.actor_opt, actor_lr)
    target = optax.incremental_update(critic, agent.target_critic, hp["tau"])

    info = {**v_info, **q_info, **a_info, "critic/target_q_mean": jnp.mean(target_q), "actor/lr": actor_lr}
    agent = agent.replace(actor=actor, value=value, critic=critic, target_critic=target, actor_opt=actor_opt,
                          value_opt=value_opt, critic_opt=critic_opt, step=agent.step + 1)
    return agent, info


def iql_update_k(agent: IQLAgent, data: dict, bank, key, *, k: int, batch_size: int):
    """K updates in one `lax.scan`, sampling each batch in-graph: -> (agent, info stacked (K,))."""
    from halo_jax.rl.common import sample_batch

    def body(agent, kk):
        return iql_update(agent, sample_batch(data, bank, kk, batch_size))

    return jax.lax.scan(body, agent, jax.random.split(key, k))
