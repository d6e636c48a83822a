"""Networks of the offline policies (paper appendix, "Policy Network"): policy, V and twin Q.

    policy  features (B, P, d_e) ──mean over P──▶ (B, d_e) ++ goal ──MLP──▶ tanh mean (B, 2), log_std (2,)
            (with `NetworkConfig.pooling = 'grid'`, ours: ──block means──▶ (B, c, d_e) ──shared
            Dense per cell──▶ (B, c, k) ──flattened in grid order──▶ (B, c k) in place of the mean;
            with 'mean_grid', ours, the mean (B, d_e) ++ those (B, c k))
    V       the same structure ──▶ scalar (B,)
    Q       the reward model's structure: features ──N_sa Transformer layers──▶ F (B, P, d);
            actions (B, A, 2) ──trajectory masks──▶ mask CNN ──▶ W (B, A, P);
            f = Σ W F / (Σ W + ε) (B, A, d) ++ goal (++ action) ──MLP──▶ Q (B, A)
            or, with `NetworkConfig.critic = 'pooled'` (ours), the policy's MLP on the pooled
            features ++ goal ++ action (`PooledQNetwork`)

Actions seen by the networks are normalised to [-1, 1] by the robot's limits
(`ActionScale`); the masks are drawn from the physical (v, omega) they stand for. The goal is
given in the robot frame as (distance m, bearing rad) and embedded as
(min(distance, goal_clip_m) / goal_scale_m, cos bearing, sin bearing), so the bearing's
wrap-around is no jump and a goal farther than the training drives' goals reads as one at the
clip, in the same direction.

Q also receives the normalised action next to the aggregated feature (`q_action_input`, ours):
the trajectory mask is a piecewise-constant function of the action, so dQ/da through it is
zero almost everywhere, and TD3-BC's actor term -Q(s, pi(s)) needs that gradient. The paper's
critics "follow the same structure as the reward model", which this keeps.

`QNetwork` is written with `setup` so its two halves can be applied on their own:
`encode` (the Transformer, once per frame) and `score` (masks -> CNN -> weighted sum -> head,
per action). Twin critics are two parameter sets stacked on a leading axis and applied one after
the other in the same graph (`twin_q`; a `jax.vmap` over the stack made XLA:CPU's matmuls batched
and the IQL update 15% slower); see `halo_jax.rl.iql` for what is shared between calls.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from halo_jax.geometry import CameraConfig, trajectory_masks
from halo_jax.nn.reward_model import EncoderLayer, MaskCNN, RewardModelConfig, aggregate, model_camera

__all__ = [
    "ActionScale",
    "NetworkConfig",
    "GaussianPolicy",
    "ValueNetwork",
    "QNetwork",
    "PooledQNetwork",
    "CRITICS",
    "LOG_STDS",
    "POOLINGS",
    "goal_embedding",
    "grid_cells",
    "init_twin",
    "twin_q",
    "gaussian_log_prob",
]


@dataclasses.dataclass(frozen=True)
class ActionScale:
    """Affine map between physical actions (v m/s, omega rad/s) and [-1, 1].

    Attributes:
      low: (v_min, -w_max) (m/s, rad/s; default: the Jackal preset of `halo_jax.robots`).
      high: (v_max, w_max) (m/s, rad/s; default: the Jackal preset).
    """

    low: tuple[float, float] = (0.0, -2.0)
    high: tuple[float, float] = (2.0, 2.0)

    def __post_init__(self):
        object.__setattr__(self, "low", tuple(float(x) for x in self.low))
        object.__setattr__(self, "high", tuple(float(x) for x in self.high))

    @classmethod
    def from_robot(cls, robot) -> "ActionScale":
        """The scale of a `halo_jax.robots.RobotConfig`: [v_min, v_max] x [-w_max, w_max]."""
        return cls((robot.v_min, -robot.w_max), (robot.v_max, robot.w_max))

    def normalize(self, actions):
        """(..., 2) physical -> (..., 2) in [-1, 1] (clipped)."""
        lo, hi = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return jnp.clip(2.0 * (jnp.asarray(actions, jnp.float32) - lo) / (hi - lo) - 1.0, -1.0, 1.0)

    def denormalize(self, actions):
        """(..., 2) in [-1, 1] -> (..., 2) physical."""
        lo, hi = jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)
        return lo + (jnp.asarray(actions, jnp.float32) + 1.0) * 0.5 * (hi - lo)


CRITICS = ("trunk", "pooled")
LOG_STDS = ("param", "state")
POOLINGS = ("mean", "grid", "mean_grid")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Shapes of the policy, V and Q networks (static: changing one recompiles).

    Attributes:
      trunk: the Q networks' reward-model structure (Transformer, mask CNN, head widths; see
        `RewardModelConfig`; default: the paper's reward model). Its dropout is not used: the
        RL networks always run deterministic (CORL's critics have no dropout).
      hidden: hidden widths of the policy and V MLPs (paper: "the same MLP structure as the
        reward model", 256 -> 256).
      action_dim: 2, (v, omega).
      log_std_min, log_std_max: clamp of the state-independent log-std (CORL's IQL: -20, 2).
      goal_scale_m: distance scale of the goal embedding (m; ours: 10, the mean hindsight goal
        distance).
      goal_clip_m: the embedding reads the goal's distance clipped to at most this (m; 0: not
        clipped). Ours: 10, the mean hindsight goal distance. The hindsight goals lie along
        the training drives' paths, so goals farther than the drives are long never occur in
        training, while a deployment may give one; unclipped, the networks extrapolate such a
        distance, e.g. into a turn with the goal dead ahead (docs/rl.md, "Far goals", has the
        measurements). A goal beyond the clip reads as one at the clip in the same direction.
        Bundles written before this field read 0 (their networks saw the distance unclipped).
      q_action_input: concatenate the normalised action to Q's head input (ours, see module doc).
      action_scale: physical <-> [-1, 1] action map (the robot's limits).
      critic: structure of the Q networks: 'trunk' (paper: the reward model's structure,
        `QNetwork`) or 'pooled' (ours, a departure from the paper: the policy's MLP on the
        mean-pooled features ++ goal ++ normalised action, `PooledQNetwork`; no Transformer and
        no trajectory masks, so an update costs about as much as the actor's; see docs/rl.md).
      log_std: the policy's log-std: 'param' (CORL's IQL: one learned vector, state-independent)
        or 'state' (paper appendix: the MLP "predicts the parameters of a Gaussian", a second
        linear output beside the mean).
      pooling: how the policy, V and pooled-Q networks read the patches: 'mean' (paper appendix:
        "patch embeddings F_t are averaged") or 'grid' (ours, a departure from the paper: the
        square patch grid averaged down to `grid_side` x `grid_side` cells, each cell reduced
        to `grid_dim` channels by one shared linear map, the cells kept in their order and
        flattened, so the MLP sees where in the image each thing is). The mean of the paper's
        DINOv2 tokens keeps some of the layout, since each token carries its context; the mean
        of a per-patch encoder's tokens (the built-in `patchproj`) keeps almost none: left and
        right look the same. Measured and not kept: on the demo's drives the grid's networks
        overfit (docs/benchmark.md, "The networks read where things are"). Or 'mean_grid'
        (ours, a departure from the paper): the mean ++ the grid's cells as with 'grid', so
        the networks keep every channel of the mean and see the layout beside it.
      grid_side: cells per side with `pooling = 'grid'` or 'mean_grid' (ours: 4); the patch
        grid's side must be a multiple of it (a grid already of that side is read as it is).
      grid_dim: channels per cell with `pooling = 'grid'` or 'mean_grid' (ours: 8).
    """

    trunk: RewardModelConfig = RewardModelConfig()
    hidden: tuple[int, ...] = (256, 256)
    action_dim: int = 2
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    goal_scale_m: float = 10.0
    goal_clip_m: float = 10.0
    q_action_input: bool = True
    action_scale: ActionScale = ActionScale()
    critic: str = "trunk"
    log_std: str = "param"
    pooling: str = "mean"
    grid_side: int = 4
    grid_dim: int = 8

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name, choices in (("critic", CRITICS), ("log_std", LOG_STDS), ("pooling", POOLINGS)):
            v = getattr(self, name)
            if v not in choices:
                raise ValueError(f"NetworkConfig.{name}: expected one of {', '.join(choices)}, got {v!r}")
        for name in ("grid_side", "grid_dim"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"NetworkConfig.{name}: expected an integer >= 1, got {v!r}")
        if not self.goal_clip_m >= 0:
            raise ValueError(f"NetworkConfig.goal_clip_m: expected a distance >= 0 (0: no clip), got {self.goal_clip_m}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        d = dict(d)
        trunk = RewardModelConfig.from_dict(d.pop("trunk", {}))
        scale = d.pop("action_scale", None)
        scale = ActionScale(**scale) if scale else ActionScale()
        names = {f.name for f in dataclasses.fields(cls)}
        rest = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names}
        return cls(trunk=trunk, action_scale=scale, **rest)


def goal_embedding(goal, goal_scale_m: float, goal_clip_m: float = 0.0):
    """(..., 2) (distance m, bearing rad) -> (..., 3) (distance / scale, cos bearing, sin bearing),
    the distance first clipped to at most `goal_clip_m` (0: not clipped)."""
    goal = jnp.asarray(goal, jnp.float32)
    d, b = goal[..., 0], goal[..., 1]
    if goal_clip_m > 0:
        d = jnp.minimum(d, goal_clip_m)
    return jnp.stack([d / goal_scale_m, jnp.cos(b), jnp.sin(b)], axis=-1)


def _goal_input(goal, c: NetworkConfig):
    return goal_embedding(goal, c.goal_scale_m, c.goal_clip_m)


def grid_cells(features, grid_side: int):
    """(..., P, d) patch features of a square grid -> (..., grid_side**2, d): the mean of each
    block of patches, the cells in row-major order (`NetworkConfig.pooling = 'grid'`); the blocks
    are of one size, so the mean of the cells is the mean of the patches."""
    p, d = features.shape[-2], features.shape[-1]
    g = math.isqrt(p)
    if g * g != p or g % grid_side:
        raise ValueError(f"grid pooling: {p} patches are not a square grid whose side is a multiple of {grid_side}")
    k = g // grid_side
    x = features.reshape(features.shape[:-2] + (grid_side, k, grid_side, k, d))
    return x.mean(axis=(-4, -2)).reshape(features.shape[:-2] + (grid_side * grid_side, d))


def _pooled_input(features, goal, c: NetworkConfig):
    """(B, P, d_e), (B, 2) -> the MLP's input. Called inside a module's compact method: with
    `pooling = 'grid'` or 'mean_grid' it adds that module's `patch_proj` layer."""
    x = features.astype(jnp.float32)
    if c.pooling in ("grid", "mean_grid"):  # (B, cells, grid_dim) in cell order, flattened: the layout is kept
        cells = grid_cells(x, c.grid_side)
        z = nn.Dense(c.grid_dim, name="patch_proj")(cells)
        pooled = z.reshape(z.shape[:-2] + (z.shape[-2] * z.shape[-1],))
        if c.pooling == "mean_grid":  # the mean of the cells is that of the patches
            pooled = jnp.concatenate([jnp.mean(cells, axis=-2), pooled], axis=-1)
    else:
        pooled = jnp.mean(x, axis=-2)  # (B, d_e): uniform aggregation
    return jnp.concatenate([pooled, _goal_input(goal, c)], axis=-1)


class GaussianPolicy(nn.Module):
    """pi(a | s, g): features (B, P, d_e), goal (B, 2) -> mean (B, 2) in (-1, 1), log_std (2,)
    (`NetworkConfig.log_std = 'param'`) or (B, 2) ('state').

    The mean is tanh-squashed; the Gaussian itself is not (CORL's IQL GaussianPolicy), so
    log-probabilities of dataset actions are those of N(mean, exp(log_std)^2).
    """

    config: NetworkConfig = NetworkConfig()

    @nn.compact
    def __call__(self, features, goal):
        c = self.config
        h = _pooled_input(features, goal, c)
        for i, width in enumerate(c.hidden):
            h = nn.relu(nn.Dense(width, name=f"hidden_{i}")(h))
        mean = jnp.tanh(nn.Dense(c.action_dim, name="mean")(h))
        if c.log_std == "state":  # zero-initialised, so it starts as the 'param' policy does (std 1)
            log_std = nn.Dense(c.action_dim, name="log_std", kernel_init=nn.initializers.zeros)(h)
        else:
            log_std = self.param("log_std", nn.initializers.zeros, (c.action_dim,))
        return mean, jnp.clip(log_std, c.log_std_min, c.log_std_max)


class ValueNetwork(nn.Module):
    """V(s, g): features (B, P, d_e), goal (B, 2) -> (B,), the policy's structure with a scalar out."""

    config: NetworkConfig = NetworkConfig()

    @nn.compact
    def __call__(self, features, goal):
        c = self.config
        h = _pooled_input(features, goal, c)
        for i, width in enumerate(c.hidden):
            h = nn.relu(nn.Dense(width, name=f"hidden_{i}")(h))
        return nn.Dense(1, name="out")(h)[..., 0]


class QNetwork(nn.Module):
    """Q(s, g, a) with the reward model's trajectory-mask weighting of the patches.

    Call: `apply(params, features (B, P, d_e), goal (B, 2), actions (B, A, 2) normalised,
    masks=None or (B, A, h, w))` -> (B, A). `method=QNetwork.encode` gives the Transformer
    tokens (B, P, d) alone; `method=QNetwork.score` the rest from those tokens.
    """

    config: NetworkConfig = NetworkConfig()
    camera: CameraConfig | None = None

    def setup(self):
        t = self.config.trunk
        self.input_proj = nn.Dense(t.d_model) if t.d_model != t.feature_dim else None
        self.layers = [EncoderLayer(t.d_model, t.num_heads, t.mlp_dim, 0.0) for _ in range(t.num_layers)]
        self.norm = nn.LayerNorm()
        self.mask_cnn = MaskCNN(t.cnn_channels)
        self.head = [nn.Dense(w) for w in t.head_hidden]
        self.head_out = nn.Dense(1)

    def masks(self, actions):
        """(..., 2) normalised actions -> (..., h, w) trajectory masks of the physical actions."""
        return action_masks(actions, self.config, self.camera)

    def encode(self, features):
        """(B, P, d_e) -> (B, P, d): the patch Transformer, once per frame."""
        x = features.astype(jnp.float32)
        if self.input_proj is not None:
            x = self.input_proj(x)
        for layer in self.layers:
            x = layer(x, train=False)
        return self.norm(x)

    def score(self, tokens, goal, actions, masks=None):
        """tokens (B, P, d), goal (B, 2), actions (B, A, 2) normalised -> Q (B, A)."""
        c = self.config
        b, p, _ = tokens.shape
        a = actions.shape[1]
        if masks is None:
            masks = self.masks(actions)
        w = self.mask_cnn(masks.reshape((b * a,) + masks.shape[2:])).reshape(b, a, p)
        h = aggregate(w, tokens, c.trunk.agg_eps, c.trunk.aggregation)  # (B, A, d)
        g = jnp.broadcast_to(_goal_input(goal, c)[:, None, :], (b, a, 3))
        parts = [h, g] + ([actions.astype(jnp.float32)] if c.q_action_input else [])
        h = jnp.concatenate(parts, axis=-1)
        for dense in self.head:
            h = nn.relu(dense(h))
        return self.head_out(h)[..., 0]

    def __call__(self, features, goal, actions, masks=None):
        return self.score(self.encode(features), goal, actions, masks)


class PooledQNetwork(nn.Module):
    """Q(s, g, a) without the trunk (`NetworkConfig.critic = 'pooled'`, ours): the policy's MLP on
    the pooled features (`NetworkConfig.pooling`) ++ goal embedding ++ normalised action.

    Same call as `QNetwork`: `apply(params, features (B, P, d_e), goal (B, 2), actions (B, A, 2),
    masks=None)` -> (B, A); masks are not read (the critic sees no trajectory). The pooled
    feature is computed once per frame and shared by the A actions.
    """

    config: NetworkConfig = NetworkConfig()
    camera: CameraConfig | None = None

    @nn.compact
    def __call__(self, features, goal, actions, masks=None):
        c = self.config
        b, a = actions.shape[0], actions.shape[1]
        s = _pooled_input(features, goal, c)  # (B, d_e + 3)
        h = jnp.concatenate([jnp.broadcast_to(s[:, None, :], (b, a, s.shape[-1])), actions.astype(jnp.float32)], -1)
        for i, width in enumerate(c.hidden):
            h = nn.relu(nn.Dense(width, name=f"hidden_{i}")(h))
        return nn.Dense(1, name="out")(h)[..., 0]


def action_masks(actions, config: NetworkConfig, camera: CameraConfig | None = None):
    """(..., 2) normalised actions -> (..., h, w) float32 masks on the feature camera (None for
    the pooled critics, which read no masks)."""
    if config.critic == "pooled":
        return None
    t = config.trunk
    camera = camera if camera is not None else model_camera(t)
    phys = config.action_scale.denormalize(actions)
    return trajectory_masks(phys, camera, mask_hw=t.mask_hw, horizon_s=t.horizon_s, robot_width_m=t.robot_width_m)


def init_twin(key, module: QNetwork, features, goal, actions, n: int = 2):
    """n independent Q parameter sets stacked on a leading axis (n, ...)."""
    return jax.vmap(lambda k: module.init(k, features, goal, actions))(jax.random.split(key, n))


def twin_q(module: QNetwork, params, features, goal, actions, masks=None):
    """All critics over stacked params, one after another in the graph: -> (n, B, A)."""
    n = jax.tree.leaves(params)[0].shape[0]
    return jnp.stack([module.apply(jax.tree.map(lambda x, i=i: x[i], params), features, goal, actions, masks)
                      for i in range(n)])


def gaussian_log_prob(mean, log_std, actions):
    """Sum over action dims of log N(actions; mean, exp(log_std)^2): (B, 2), (2,) or (B, 2), (B, 2) -> (B,)."""
    z = (actions - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)
