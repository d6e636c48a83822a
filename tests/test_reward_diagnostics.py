"""The reward model's diagnostics (ceilings and baselines), the tie-aware Plackett-Luce term and
the head's optional action input, against hand-computed values and brute force."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from halo_jax.losses import LossWeights, halo_loss, plackett_luce_loss, tie_group_starts
from halo_jax.nn.reward_model import RewardModel, RewardModelConfig
from halo_jax.reward import diagnostics as dg
from halo_jax.reward.dataset import RewardBatch, preference_targets

pytestmark = pytest.mark.usefixtures("fast_compile")  # see tests/conftest.py


def _breslow(x, order, groups):
    """Brute force: sum over ranked positions of log(sum over its group and below) - theta."""
    total, pos = 0.0, 0
    for g in groups:
        below = order[pos:]
        denom = np.log(np.sum(np.exp(x[below])))
        for k in range(len(g)):
            total += denom - x[order[pos + k]]
        pos += len(g)
    return total


def test_tie_groups_and_tie_aware_pl_against_brute_force():
    t = jnp.asarray([[0.5, 0.2, 0.2, 0.1, 0.2], [0.4, 0.3, 0.2, 0.1, 0.0]])
    rk = jnp.asarray([[0, 1, 2, 4, 3], [0, 1, 2, 3, 4]])
    np.testing.assert_array_equal(np.asarray(tie_group_starts(t, rk)), [[0, 1, 1, 1, 4], [0, 1, 2, 3, 4]])
    # Danger frames have lambda < 0: ties are of |target|.
    np.testing.assert_array_equal(np.asarray(tie_group_starts(-t[:1], rk[:1])), [[0, 1, 1, 1, 4]])
    x = np.array([[1.0, 0.3, -0.2, 0.5, 2.0], [0.1, -1.0, 0.7, 0.0, 0.4]], np.float32)
    got = np.asarray(plackett_luce_loss(jnp.asarray(x), rk, tie_group_starts(t, rk)))
    want0 = _breslow(x[0].astype(float), [0, 1, 2, 4, 3], [[0], [1, 2, 4], [3]])
    want1 = _breslow(x[1].astype(float), [0, 1, 2, 3, 4], [[0], [1], [2], [3], [4]])
    np.testing.assert_allclose(got, [want0, want1], rtol=1e-5)
    # Without ties it is the plain Plackett-Luce loss.
    np.testing.assert_allclose(got[1], np.asarray(plackett_luce_loss(jnp.asarray(x), rk))[1], rtol=1e-6)
    # The tie-aware loss does not depend on the order within a tied group; the plain one does.
    x2 = x.copy()
    x2[0, [1, 2]] = x[0, [2, 1]]
    a = np.asarray(plackett_luce_loss(jnp.asarray(x2), rk, tie_group_starts(t, rk)))[0]
    assert a == pytest.approx(got[0], rel=1e-6)
    assert float(plackett_luce_loss(jnp.asarray(x2), rk)[0]) != pytest.approx(float(plackett_luce_loss(
        jnp.asarray(x), rk)[0]), rel=1e-3)


def test_halo_loss_ties_by_default_and_index_order_when_asked():
    rng = np.random.default_rng(0)
    refs = np.array([[0.9, 0.0], [0.6, 0.24]])
    acts, ranks, targets = preference_targets(refs, np.ones((2, 5), bool) & (np.arange(5) < 4))  # all yes
    r = jnp.asarray(rng.normal(size=(2, 25)), jnp.float32)
    plain, info = halo_loss(r, acts, ranks, targets, LossWeights(pl_ties=False))
    tied, info_t = halo_loss(r, acts, ranks, targets, LossWeights())
    starts = tie_group_starts(targets, ranks)
    # All-yes frames: the four one-step neighbours tie (one group after the reference).
    np.testing.assert_array_equal(np.asarray(starts)[:, :5], [[0, 1, 1, 1, 1]] * 2)
    want = np.mean(np.asarray(plackett_luce_loss(r, ranks, starts)))
    assert float(info_t["loss/pl"]) == pytest.approx(want, rel=1e-6)
    assert float(tied) - float(plain) == pytest.approx(float(info_t["loss/pl"]) - float(info["loss/pl"]), abs=1e-4)
    assert float(info_t["loss/pl"]) != pytest.approx(float(info["loss/pl"]), rel=1e-3)


def _batch(refs, features):
    yes = np.ones((len(refs), 5), bool) & (np.arange(5) < 4)  # all four yes, no danger
    acts, ranks, targets = preference_targets(np.asarray(refs, np.float32), yes)
    return RewardBatch(features=np.asarray(features, np.float32), actions=np.asarray(acts),
                       rankings=np.asarray(ranks), targets=np.asarray(targets))


def test_scorer_baselines_by_hand():
    refs = [[0.9, 0.0], [0.9, 0.0], [0.3, 0.48], [1.2, -0.24]]
    feats = np.eye(4)[:, None, :].repeat(2, 1)  # (4, 2, 4): frame i's features point along axis i
    b = _batch(refs, feats)
    np.testing.assert_allclose(dg.reference_actions(b), refs, atol=1e-6)
    assert dg.target_ceiling(b) == pytest.approx(1.0)
    # Prior centred on the mean (0.825, 0.06): within half a step of frames 0 and 1 only.
    assert dg.prior_top1(b, b, 0.3, 0.24) == pytest.approx(0.5)
    # kNN with k = 1 on its own frames finds itself: every frame right.
    assert dg.knn_top1(b, b, 0.3, 0.24, k=1) == pytest.approx(1.0)
    # Scores peaked one speed step too low miss every frame.
    low = dg.distance_scores(b.actions, np.asarray(refs) - [0.3, 0.0], 0.3, 0.24)
    assert dg.top1(low, b.rankings) == 0.0


def test_mask_ceiling_counts_references_whose_mask_a_lower_candidate_shares():
    cfg = RewardModelConfig(num_patches=64, mask_hw=(16, 16), image_size=112, d_model=8, num_heads=2, mlp_dim=8)
    # v = 0: the reference's mask is empty and so are the clipped lower-speed candidates' (same
    # action after clipping), so no mask-based model can put it first; v = 1 is distinguishable.
    b = _batch([[0.0, 0.0], [1.0, 0.0]], np.zeros((2, 64, 4)))
    masks = np.asarray(RewardModel(cfg).masks(jnp.asarray(b.actions))) > 0.5
    assert not masks[0, 12].any() and np.array_equal(masks[0, 2], masks[0, 12])
    assert not any(np.array_equal(masks[1, j], masks[1, 12]) for j in range(12))
    assert dg.mask_ceiling(b, cfg) == pytest.approx(0.5)


def test_head_action_input_feeds_the_action_to_the_head():
    base = RewardModelConfig(num_patches=16, feature_dim=8, mask_hw=(8, 8), image_size=56, d_model=8, num_heads=2,
                             mlp_dim=8, head_hidden=(4,))
    cfg = dataclasses.replace(base, head_action_input=True)
    feats = jnp.zeros((1, 16, 8))
    acts = jnp.asarray([[[0.0, 1.4], [0.0, -1.4]]])  # v = 0: empty masks, identical f for both
    p0 = RewardModel(base).init(jax.random.key(0), feats, acts)["params"]
    p1 = RewardModel(cfg).init(jax.random.key(0), feats, acts)["params"]
    assert p0["head_0"]["kernel"].shape == (8, 4) and p1["head_0"]["kernel"].shape == (10, 4)
    r0 = np.asarray(RewardModel(base).apply({"params": p0}, feats, acts))
    r1 = np.asarray(RewardModel(cfg).apply({"params": p1}, feats, acts))
    assert r0[0, 0] == r0[0, 1]  # the paper's head cannot tell the two apart
    assert r1[0, 0] != r1[0, 1]
    # Zeroing the action rows of the first head layer makes the two equal again: the difference
    # came through (v, omega) and nothing else.
    p2 = jax.tree.map(lambda x: x, p1)
    p2["head_0"]["kernel"] = p1["head_0"]["kernel"].at[-2:].set(0.0)
    r2 = np.asarray(RewardModel(cfg).apply({"params": p2}, feats, acts))
    assert r2[0, 0] == r2[0, 1]
