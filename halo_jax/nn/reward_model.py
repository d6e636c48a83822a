"""The HALO reward model (paper Sec. 4.5, appendix "Implementation Details"): patch features + actions -> rewards.

    features (B, 256, 384)  ──N_sa pre-norm Transformer layers (once per frame)──▶ F_sa (B, 256, d)
    actions (B, A, 2) ──trajectory_masks (in-graph)──▶ (B, A, 32, 32) ──mask CNN──▶ W (B, A, 256)
    f = Σ_p W_p F_sa_p / (Σ_p W_p + ε)  (B, A, d) ──MLP d→256→256→1──▶ rewards (B, A)

The Transformer runs once per frame and is shared by all A candidate actions; only the cheap
mask CNN, the weighted sum and the head run per action. The masks come from the actions inside
the graph with `halo_jax.geometry.trajectory_masks`, using the camera the features were computed
for: the preset's camera after the encoder's eval transform (short side resized to 256, centre
crop 224 x 224: DINOv2's eval transform), so a mask cell and a patch see the same pixels.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from halo_jax.geometry import CameraConfig, trajectory_masks
from halo_jax.nn.cpu_kernels import Conv3x3, Dense, Dropout, attention, max_pool_2x2

__all__ = ["RewardModelConfig", "ActionGridConfig", "RewardModel", "MaskCNN", "aggregate", "model_camera",
           "train_bytes_per_frame"]


@dataclasses.dataclass(frozen=True)
class ActionGridConfig:
    """The candidate action grid around a reference (ours; `halo_jax.preferences.action_grid`).

    Attributes:
      n_v, n_w: grid points per axis (paper: 5 x 5).
      v_res: speed step (m/s; ours: 0.3).
      w_res: yaw-rate step (rad/s; ours: 0.24).
      v_lim: speed limits the grid is clipped to (m/s; ours: (0, 2)).
      w_lim: yaw-rate limits (rad/s; ours: (-1.5, 1.5)).
    """

    n_v: int = 5
    n_w: int = 5
    v_res: float = 0.3
    w_res: float = 0.24
    v_lim: tuple[float, float] = (0.0, 2.0)
    w_lim: tuple[float, float] = (-1.5, 1.5)

    def __post_init__(self):
        object.__setattr__(self, "v_lim", tuple(float(x) for x in self.v_lim))
        object.__setattr__(self, "w_lim", tuple(float(x) for x in self.w_lim))

    @property
    def size(self) -> int:
        return self.n_v * self.n_w

    def actions(self, reference):
        """(2,) reference -> (n_v * n_w, 2) grid, reference at index size // 2."""
        from halo_jax.preferences import action_grid

        return action_grid(reference, n_v=self.n_v, n_w=self.n_w, v_res=self.v_res, w_res=self.w_res,
                           v_lim=self.v_lim, w_lim=self.w_lim)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ActionGridConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


AGGREGATIONS = ("weighted_mean", "modulated_mean")


@dataclasses.dataclass(frozen=True)
class RewardModelConfig:
    """Shapes and constants of the reward model (static: changing one recompiles).

    Attributes:
      num_patches: N_p, patch tokens per frame (paper: 256 = 16 x 16 DINOv2 patches of a 224 image).
      feature_dim: d_e, width of the input patch features (paper: 384, DINOv2 ViT-S/14).
      d_model: width inside the Transformer and of the aggregated feature f (paper: 384 = d_e;
        when it differs from `feature_dim` a linear projection is added — tests use that to shrink
        the model; the real model has none).
      num_layers: N_sa, self-attention layers on the patch tokens (ours: 2; the paper names N_sa only).
      num_heads: h, attention heads (ours: 6, head width 64; the paper names h only).
      mlp_dim: hidden width of each Transformer layer's MLP (ours: 4 x 384 = 1536, the ViT-S ratio).
      transformer_dropout: dropout after attention and in the Transformer MLP (ours: 0.1, the
        default of PyTorch's TransformerEncoderLayer).
      head_hidden: hidden widths of the reward head (ours: 384 -> 256 -> 256 -> 1; the paper says
        "a simple MLP head").
      head_dropout: dropout in the head MLP (paper: "dropout rate for MLPs 0.1").
      mask_hw: trajectory-mask resolution (paper: 32 x 32); the CNN halves it once, so it must be
        twice the patch grid (32 -> 16 x 16 = 256 weights).
      cnn_channels: channels of the appendix's mask CNN, (4, 8, 4) then 1 (paper).
      agg_eps: epsilon of the weighted average f = Σ W F / (Σ W + ε) (ours: 1e-6).
      camera: camera preset the features were recorded with ('jackal', 'spot' or 'd435i'; ours: 'jackal').
      image_size: side of the encoder's centre crop in pixels (paper: 224).
      resize_short: short side the frame is resized to before that crop, pixels (follows
        DINOv2's eval transform, which resizes to 256, as `halo_jax.data.features.EvalTransform` does).
      horizon_s: how long each candidate action is held for its mask (s; ours: 3, the appendix
        figure's three-second trajectories; Sec. 4.5's "fixed time horizon" has no value).
      robot_width_m: corridor width of the mask (m; ours: 0.6, as in geometry.trajectory_mask).
      encoder: name of the encoder whose features the model reads (ours: 'dinov2_vits14'); the
        dataset refuses features made by another encoder.
      head_action_input: also feed the action (v, omega) itself to the reward head, beside the
        aggregated feature f (ours: False = the paper's head on f alone). The head then sees the
        action's geometry directly instead of only through the mask-weighted mean of the patch
        features, in which a one-step change of speed moves f very little.
      aggregation: how the mask CNN's weights W pool the patch features into f (`aggregate`).
        'weighted_mean' (ours, the default, and every bundle written before the field existed):
        f = Σ W F / (Σ W + ε). 'modulated_mean' (ours; the benchmark presets use it): the patches
        multiplied element-wise by W, then averaged, f = Σ W F / N_p, the paper's "modulate ...
        via element-wise multiplication" followed by the policy's uniform average. The paper
        does not say which; the second keeps how much of the view the path covers in f.
    """

    num_patches: int = 256
    feature_dim: int = 384
    d_model: int = 384
    num_layers: int = 2
    num_heads: int = 6
    mlp_dim: int = 1536
    transformer_dropout: float = 0.1
    head_hidden: tuple[int, ...] = (256, 256)
    head_dropout: float = 0.1
    mask_hw: tuple[int, int] = (32, 32)
    cnn_channels: tuple[int, int, int] = (4, 8, 4)
    agg_eps: float = 1e-6
    camera: str = "jackal"
    image_size: int = 224
    resize_short: int = 256
    horizon_s: float = 3.0
    robot_width_m: float = 0.6
    encoder: str = "dinov2_vits14"
    head_action_input: bool = False
    aggregation: str = "weighted_mean"

    def __post_init__(self):
        object.__setattr__(self, "head_hidden", tuple(int(h) for h in self.head_hidden))
        object.__setattr__(self, "mask_hw", tuple(int(h) for h in self.mask_hw))
        object.__setattr__(self, "cnn_channels", tuple(int(c) for c in self.cnn_channels))
        grid = (self.mask_hw[0] // 2) * (self.mask_hw[1] // 2)
        if grid != self.num_patches:
            raise ValueError(f"mask_hw {self.mask_hw} pools to {grid} weights, not num_patches={self.num_patches}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model={self.d_model} is not divisible by num_heads={self.num_heads}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation {self.aggregation!r} is not one of {', '.join(AGGREGATIONS)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RewardModelConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


def model_camera(config: RewardModelConfig) -> CameraConfig:
    """The camera of the feature grid: the preset after DINOv2's eval transform (`encoder_view`:
    short side -> 256, centre crop 224; for a smaller image_size the same ratio, e.g. 128 / 112)."""
    size = int(config.image_size)
    return CameraConfig.preset(config.camera).encoder_view(size)


def train_bytes_per_frame(config: RewardModelConfig, n_actions: int) -> int:
    """Estimated activation memory of one training forward + backward pass per frame (bytes).

    Per Transformer layer N (10 d + 2 m) + 2 H N^2 floats (the saved inputs of LayerNorms,
    qkv, attention logits and probabilities, projections and the MLP), the f32 copy of the
    input features, and 17 floats per mask pixel per action (the mask CNN's activations and
    their block-Toeplitz operands), times 1.3 for XLA's transients. Within 10% of XLA:CPU's
    `memory_analysis()` temp size per frame for the paper's and the demo's reward-model steps
    and within a factor of 2 for the IQL critics (tests check a factor of 2). The gradient
    chunking of `halo_jax.training.microbatch` sizes its chunks from it.
    """
    n, d, m, h = config.num_patches, config.d_model, config.mlp_dim, config.num_heads
    layer = n * (10 * d + 2 * m) + 2 * h * n * n
    inputs = 2 * n * config.feature_dim
    masks = 17 * config.mask_hw[0] * config.mask_hw[1] * int(n_actions)
    return int(1.3 * 4 * (config.num_layers * layer + inputs + masks))


class EncoderLayer(nn.Module):
    """Pre-norm Transformer encoder layer: x + Drop(MHSA(LN x)); x + Drop(MLP(LN x)). (B, N, d) -> (B, N, d)."""

    d_model: int
    num_heads: int
    mlp_dim: int
    dropout: float

    @nn.compact
    def __call__(self, x, *, train: bool):
        b, n, d = x.shape
        hd = d // self.num_heads
        h = nn.LayerNorm(name="norm1")(x)
        # One fused (d, 3d) projection: a single large matmul is what the CPU runs fastest.
        qkv = Dense(3 * d, name="qkv")(h).reshape(b, n, 3, self.num_heads, hd).transpose(2, 0, 3, 1, 4)
        out = attention(qkv[0] * (hd ** -0.5), qkv[1], qkv[2])  # (B, H, N, hd)
        out = Dense(d, name="proj")(out.transpose(0, 2, 1, 3).reshape(b, n, d))
        x = x + Dropout(self.dropout, deterministic=not train)(out)
        h = nn.LayerNorm(name="norm2")(x)
        h = nn.gelu(Dense(self.mlp_dim, name="fc1")(h), approximate=True)
        h = Dense(d, name="fc2")(h)
        return x + Dropout(self.dropout, deterministic=not train)(h)


class MaskCNN(nn.Module):
    """The appendix's mask CNN: (M, 32, 32) binary masks -> (M, 16, 16) weights in (0, 1).

    Conv(1->4, 3x3, pad 1) + ReLU, MaxPool 2x2, Conv(4->8) + ReLU, Conv(8->4), Conv(4->1) + Sigmoid.
    """

    channels: tuple[int, int, int] = (4, 8, 4)

    @nn.compact
    def __call__(self, masks):
        c1, c2, c3 = self.channels
        x = masks[..., None]  # NHWC
        x = nn.relu(Conv3x3(c1, name="conv1")(x))
        x = max_pool_2x2(x)
        x = nn.relu(Conv3x3(c2, name="conv2")(x))
        x = Conv3x3(c3, name="conv3")(x)
        x = Conv3x3(1, name="conv4")(x)
        return jax.nn.sigmoid(x[..., 0])


def aggregate(weights, features, eps: float = 1e-6, mode: str = "weighted_mean"):
    """The action's feature f_a from its patch weights: weights (B, A, P), features (B, P, d) -> (B, A, d).

    'weighted_mean': f_a = Σ_p W_ap F_p / (Σ_p W_ap + eps), a convex combination of patch features
    (the mask's area cancels out). 'modulated_mean': f_a = (1/P) Σ_p W_ap F_p, the patches modulated
    element-wise by W then averaged uniformly, as the policy averages unmodulated patches; f_a then
    also carries how much of the view the trajectory covers.
    """
    if mode not in AGGREGATIONS:
        raise ValueError(f"aggregation: {mode!r} is not one of {AGGREGATIONS}")
    num = jnp.einsum("bap,bpd->bad", weights, features)
    if mode == "modulated_mean":
        return num / weights.shape[-1]
    return num / (jnp.sum(weights, axis=-1, keepdims=True) + eps)


class RewardModel(nn.Module):
    """R(s, a) for a batch of frames and candidate actions.

    Attributes:
      config: the `RewardModelConfig`.
      camera: the camera of the feature grid; None: `model_camera(config)`. The exported bundle
        passes its stored camera here so a loaded model does not depend on the preset table.

    Call: `model.apply(params, features (B, N_p, d_e), actions (B, A, 2), train=bool,
    rngs={'dropout': key})` -> rewards (B, A) float32. Features may be float16.
    """

    config: RewardModelConfig = RewardModelConfig()
    camera: CameraConfig | None = None

    def masks(self, actions):
        """(B, A, 2) actions -> (B, A, h, w) trajectory masks on the feature camera."""
        c = self.config
        camera = self.camera if self.camera is not None else model_camera(c)
        return trajectory_masks(actions, camera, mask_hw=c.mask_hw, horizon_s=c.horizon_s,
                                robot_width_m=c.robot_width_m)

    @nn.compact
    def __call__(self, features, actions, *, train: bool = False):
        c = self.config
        b, p, _ = features.shape
        a = actions.shape[1]
        x = features.astype(jnp.float32)
        if c.d_model != c.feature_dim:
            x = nn.Dense(c.d_model, name="input_proj")(x)
        for i in range(c.num_layers):
            x = EncoderLayer(c.d_model, c.num_heads, c.mlp_dim, c.transformer_dropout, name=f"layer_{i}")(x, train=train)
        x = nn.LayerNorm(name="norm")(x)  # (B, P, d): once per frame, shared by all A actions

        masks = self.masks(actions)  # (B, A, h, w)
        w = MaskCNN(c.cnn_channels, name="mask_cnn")(masks.reshape((b * a,) + masks.shape[2:]))
        w = w.reshape(b, a, p)
        f = aggregate(w, x, c.agg_eps, c.aggregation)  # (B, A, d)

        h = f
        if c.head_action_input:
            h = jnp.concatenate([f, actions.astype(jnp.float32)], axis=-1)  # (B, A, d + 2)
        for i, width in enumerate(c.head_hidden):
            h = nn.relu(nn.Dense(width, name=f"head_{i}")(h))
            h = Dropout(c.head_dropout, deterministic=not train)(h)
        return nn.Dense(1, name="head_out")(h)[..., 0]
