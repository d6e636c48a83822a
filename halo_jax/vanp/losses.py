"""VANP's losses: VICReg between two embeddings, the pre-training objective and the downstream one.

VICReg (Bardes et al., 2022), as VANP computes it, for embeddings z1, z2 of shape (N, D):

    invariance  mean((z1 - z2)^2)                                   (over all N x D entries)
    variance    mean_d relu(1 - sqrt(Var_n z1 + 1e-4)) + the same for z2   (unbiased variance)
    covariance  sum_{i != j} C(z1)_ij^2 / D + the same for z2,  C(z) = z_c^T z_c / (N - 1)
    loss        sim * invariance + std * variance + cov * covariance

with VANP's coefficients sim = 25, std = 25, cov = 1. The pre-training loss is
lambda VICReg(z_vision, z_goal) + (1 - lambda) VICReg(z_vision, z_action), lambda = 0.7 (VANP's
loss_lambda). The downstream loss is (1 - mu) MSE(waypoints) + mu MSE(temporal distance), mu = 0.3
(VANP's temp_loss_lambda).
"""

from __future__ import annotations

import dataclasses

import chex
import jax.numpy as jnp

__all__ = ["VICRegCoefficients", "vicreg_terms", "vicreg_loss", "pretext_loss", "downstream_loss"]


@dataclasses.dataclass(frozen=True)
class VICRegCoefficients:
    """Weights of the objectives (all VANP's values).

    Attributes:
      sim: invariance weight (VANP: 25).
      std: variance weight (VANP: 25).
      cov: covariance weight (VANP: 1).
      vision_weight: lambda, the share of the vision-goal term in the pre-training loss (VANP: 0.7).
      temporal_weight: mu, the share of the temporal-distance term downstream (VANP: 0.3).
    """

    sim: float = 25.0
    std: float = 25.0
    cov: float = 1.0
    vision_weight: float = 0.7
    temporal_weight: float = 0.3


def _off_diagonal_sq_sum(c):
    d = c.shape[0]
    return jnp.sum(c * c) - jnp.sum(jnp.diag(c) ** 2) if d > 1 else jnp.float32(0.0)


def vicreg_terms(z1, z2, mask=None) -> dict:
    """The three VICReg terms of (N, D), (N, D) embeddings (N >= 2): invariance, variance, covariance.

    mask: (N,) bool, the rows that count (None: all); the terms are those of the marked rows alone
    (a validation set padded to a fixed size)."""
    chex.assert_rank([z1, z2], 2)
    chex.assert_equal_shape([z1, z2])
    z1 = z1.astype(jnp.float32)
    z2 = z2.astype(jnp.float32)
    if mask is not None:
        chex.assert_shape(mask, (z1.shape[0],))
        w = mask.astype(jnp.float32)[:, None]
        n = jnp.sum(w)
        d = z1.shape[1]
        invariance = jnp.sum(w * (z1 - z2) ** 2) / (n * d)
        c1 = w * (z1 - jnp.sum(w * z1, axis=0) / n)
        c2 = w * (z2 - jnp.sum(w * z2, axis=0) / n)
        return _spread_terms(c1, c2, n, d, invariance)
    n, d = z1.shape
    invariance = jnp.mean((z1 - z2) ** 2)
    c1 = z1 - jnp.mean(z1, axis=0)
    c2 = z2 - jnp.mean(z2, axis=0)
    return _spread_terms(c1, c2, n, d, invariance)


def _spread_terms(c1, c2, n, d, invariance) -> dict:
    """Variance and covariance terms of centred embeddings (zero rows do not count) over n rows."""
    std1 = jnp.sqrt(jnp.sum(c1 * c1, axis=0) / (n - 1) + 1e-4)
    std2 = jnp.sqrt(jnp.sum(c2 * c2, axis=0) / (n - 1) + 1e-4)
    variance = jnp.mean(jnp.maximum(1.0 - std1, 0.0)) + jnp.mean(jnp.maximum(1.0 - std2, 0.0))
    cov1 = c1.T @ c1 / (n - 1)
    cov2 = c2.T @ c2 / (n - 1)
    covariance = (_off_diagonal_sq_sum(cov1) + _off_diagonal_sq_sum(cov2)) / d
    return {"invariance": invariance, "variance": variance, "covariance": covariance}


def vicreg_loss(z1, z2, coef: VICRegCoefficients = VICRegCoefficients(), mask=None):
    """(loss, info): the weighted VICReg loss of two (N, D) embeddings, info its three terms
    (mask: as `vicreg_terms`)."""
    t = vicreg_terms(z1, z2, mask)
    loss = coef.sim * t["invariance"] + coef.std * t["variance"] + coef.cov * t["covariance"]
    return loss, t


def pretext_loss(z_vision, z_action, z_goal, coef: VICRegCoefficients = VICRegCoefficients(), mask=None):
    """(loss, info) of the pre-training: lambda VICReg(vision, goal) + (1 - lambda) VICReg(vision, action);
    mask: (N,) bool rows that count (None: all)."""
    l_goal, t_goal = vicreg_loss(z_vision, z_goal, coef, mask)
    l_act, t_act = vicreg_loss(z_vision, z_action, coef, mask)
    loss = coef.vision_weight * l_goal + (1.0 - coef.vision_weight) * l_act
    info = {"pretext/loss": loss, "pretext/goal_loss": l_goal, "pretext/action_loss": l_act}
    info.update({f"pretext/goal_{k}": v for k, v in t_goal.items()})
    info.update({f"pretext/action_{k}": v for k, v in t_act.items()})
    return loss, info


def downstream_loss(pred_waypoints, waypoints, pred_temporal, temporal, coef: VICRegCoefficients = VICRegCoefficients()):
    """(loss, info): (1 - mu) MSE of the (B, P, 2) waypoints + mu MSE of the (B,) temporal distances."""
    chex.assert_equal_shape([pred_waypoints, waypoints])
    chex.assert_equal_shape([pred_temporal, temporal])
    wp = jnp.mean((pred_waypoints - waypoints) ** 2)
    tl = jnp.mean((pred_temporal - temporal) ** 2)
    loss = (1.0 - coef.temporal_weight) * wp + coef.temporal_weight * tl
    return loss, {"policy/loss": loss, "policy/waypoint_mse": wp, "policy/temporal_mse": tl}
