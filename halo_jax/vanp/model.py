"""VANP's networks in Flax: the vision encoder over an image history, the action and goal
embedders of the pre-training, and the downstream navigation policy.

Pre-training (VANP's "pretext" model), B samples:

    frames  (B, H, h, w, 3) uint8 ──FrameEncoder (CNN + compressor), per frame──▶ (B, H, L)
            [ctx, H frame tokens, R registers] + sinusoidal positions ──TokenTransformer──▶ ctx (B, L)
            ──Projector──▶ z_vision (B, D)
    future  (B, P, 2) waypoints ──ActionEncoder (Transformer over waypoints + compressor)──▶ (B, L)
            ──Projector──▶ z_action (B, D)
    goal    (B, h, w, 3) uint8, the frame P steps ahead ──FrameEncoder──▶ (B, L) ──Projector──▶ z_goal (B, D)

One Projector serves all three branches, as in VANP. The loss (`halo_jax.vanp.losses`) aligns
z_vision with z_goal and with z_action by VICReg.

Downstream (VANP's end-to-end policy with its Transformer controller):

    frames (B, H, h, w, 3) ──the pre-trained FrameEncoder, frozen──▶ (B, H, L)
    goal (B, 2) (distance m, bearing rad) ──goal MLP──▶ (B, 1, L)
    [ctx, H frame tokens, goal token, R registers] + positions ──TokenTransformer──▶ LN(ctx)
      ──controller MLP──▶ P waypoint increments, summed ──▶ waypoints (B, P, 2) (m, robot frame)
      ──Dense──▶ temporal distance to the goal (B,) (in units of `temporal_scale_s`)

VANP's image backbone is a ResNet (18 or 50) that its training may start from ImageNet weights;
here the encoder is a small CNN trained from scratch (no ImageNet weights are at hand). Every
size default is ours, scaled for a CPU budget; the field docs give VANP's value beside it.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from halo_jax.nn.policy import ActionScale, goal_embedding

__all__ = ["VANPConfig", "FrameEncoder", "TokenTransformer", "ActionEncoder", "Projector", "VANPPretext",
           "VANPPolicyNet", "sinusoid_positions", "frames_to_float"]


@dataclasses.dataclass(frozen=True)
class VANPConfig:
    """Every shape of the VANP networks, and how the downstream policy is driven (static).

    Attributes:
      image_hw: (height, width) of the frames the encoder sees (px; VANP: 98 x 126; ours: 32 x 32).
      history: frames in the image history (VANP: obs_len 6; ours: 4).
      history_stride: frames between two history frames (frames of the recording; ours: 1).
      pred_len: future waypoints predicted / embedded, one per frame ahead (VANP: 20; ours: 8).
        The goal image of the pre-training is the frame `pred_len` ahead (VANP's future frame).
      cnn_channels: channels of the stride-2 3x3 convolutions of the frame encoder (VANP: a
        ResNet-50; ours: 16, 32, 64, trained from scratch).
      feature_size: width L of a frame's / an action sequence's embedding and of the
        Transformers' tokens (VANP: 512; ours: 64).
      num_layers, num_heads, mlp_dim: the Transformers over the history tokens (pre-training and
        downstream; VANP: 4 layers, 4 heads, 1024 hidden; ours: 2, 4, 128).
      n_registers: register tokens of those Transformers (VANP: 4).
      dropout: dropout rate in the Transformers (VANP: 0.4; ours: 0.0, the sets here are small
        and the runs short).
      action_d_model, action_layers: width and depth of the action encoder's Transformer over
        the future waypoints (VANP: 128 and 4; ours: 32 and 1).
      projector_dims: hidden and output widths of the shared projector (VANP: 1024, 1024; ours: 128, 128).
      goal_hidden: hidden widths of the downstream goal encoder (VANP: 64, 256; ours: 32).
      controller_hidden: hidden widths of the downstream controller MLP (VANP: 256, 64; ours: 64, 32).
      goal_scale_m: distance scale of the goal embedding (m; ours: 10, the policies' value).
      temporal_scale_s: unit of the predicted temporal distance (s; ours: 10).
      frame_dt_s: period of the frames the model was trained on (s; the benchmark's 5 Hz: 0.2).
        The closed loop keeps its history at this spacing.
      track_steps: the waypoint the controller steers to, in frames ahead (1 = the first; ours: 2).
      action_scale: the robot's (v, omega) limits the driven twist is clipped to.
    """

    image_hw: tuple[int, int] = (32, 32)
    history: int = 4
    history_stride: int = 1
    pred_len: int = 8
    cnn_channels: tuple[int, ...] = (16, 32, 64)
    feature_size: int = 64
    num_layers: int = 2
    num_heads: int = 4
    mlp_dim: int = 128
    n_registers: int = 4
    dropout: float = 0.0
    action_d_model: int = 32
    action_layers: int = 1
    projector_dims: tuple[int, ...] = (128, 128)
    goal_hidden: tuple[int, ...] = (32,)
    controller_hidden: tuple[int, ...] = (64, 32)
    goal_scale_m: float = 10.0
    temporal_scale_s: float = 10.0
    frame_dt_s: float = 0.2
    track_steps: int = 2
    action_scale: ActionScale = ActionScale()

    def __post_init__(self):
        for name in ("image_hw", "cnn_channels", "projector_dims", "goal_hidden", "controller_hidden"):
            object.__setattr__(self, name, tuple(int(x) for x in getattr(self, name)))
        if isinstance(self.action_scale, dict):
            object.__setattr__(self, "action_scale", ActionScale(**self.action_scale))
        if len(self.image_hw) != 2 or min(self.image_hw) < 4:
            raise ValueError(f"image_hw: expected (height, width) >= 4 px, got {self.image_hw}")
        for name in ("history", "history_stride", "pred_len", "feature_size", "num_heads", "num_layers",
                     "mlp_dim", "action_d_model", "action_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.n_registers < 0:
            raise ValueError(f"n_registers: must be >= 0, got {self.n_registers}")
        if self.feature_size % self.num_heads:
            raise ValueError(f"feature_size {self.feature_size} is not a multiple of num_heads {self.num_heads}")
        if not self.cnn_channels or not self.projector_dims:
            raise ValueError("cnn_channels and projector_dims: give at least one width")
        if not 1 <= self.track_steps <= self.pred_len:
            raise ValueError(f"track_steps: must be in 1..pred_len ({self.pred_len}), got {self.track_steps}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout: expected a rate in [0, 1), got {self.dropout}")
        if self.frame_dt_s <= 0 or self.goal_scale_m <= 0 or self.temporal_scale_s <= 0:
            raise ValueError("frame_dt_s, goal_scale_m, temporal_scale_s: must be > 0")

    @property
    def span(self) -> int:
        """Frames the history reaches back, the current one included: (history - 1) * stride + 1."""
        return (self.history - 1) * self.history_stride + 1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def frames_to_float(frames):
    """uint8 frames (..., h, w, 3) -> float32 in [-1, 1]."""
    return frames.astype(jnp.float32) * (2.0 / 255.0) - 1.0


def sinusoid_positions(n: int, d: int):
    """(n, d) sinusoidal position encoding (VANP's PositionalEncoding, the Transformer paper's)."""
    pos = jnp.arange(n, dtype=jnp.float32)[:, None]
    div = jnp.exp(jnp.arange(0, d, 2, dtype=jnp.float32) * (-math.log(10000.0) / d))
    pe = jnp.zeros((n, d), jnp.float32)
    pe = pe.at[:, 0::2].set(jnp.sin(pos * div))
    return pe.at[:, 1::2].set(jnp.cos(pos * div)[:, : d // 2])


class FrameEncoder(nn.Module):
    """One frame's embedding: (..., h, w, 3) uint8 -> (..., L).

    Stride-2 3x3 convolutions with GELU and GroupNorm (batch-size independent, so the encoder
    acts the same in training and in the loop), global average pooling, then VANP's
    "image compressor" Linear + LeakyReLU to the feature size.
    """

    config: VANPConfig

    @nn.compact
    def __call__(self, frames):
        c = self.config
        lead = frames.shape[:-3]
        x = frames_to_float(frames.reshape((-1,) + frames.shape[-3:]))
        for i, ch in enumerate(c.cnn_channels):
            x = nn.Conv(ch, (3, 3), strides=(2, 2), padding="SAME", name=f"conv_{i}")(x)
            x = nn.gelu(nn.GroupNorm(num_groups=min(8, ch), name=f"norm_{i}")(x))
        x = jnp.mean(x, axis=(1, 2))
        x = nn.leaky_relu(nn.Dense(c.feature_size, name="compressor")(x))
        return x.reshape(lead + (c.feature_size,))


class _Block(nn.Module):
    """Pre-norm Transformer encoder layer with GELU (VANP: norm_first=True, activation='gelu')."""

    d: int
    heads: int
    mlp: int
    dropout: float

    @nn.compact
    def __call__(self, x, train: bool):
        h = nn.LayerNorm(name="norm1")(x)
        h = nn.MultiHeadDotProductAttention(num_heads=self.heads, dropout_rate=self.dropout, deterministic=not train,
                                            name="attn")(h, h)
        x = x + nn.Dropout(self.dropout, deterministic=not train)(h)
        h = nn.LayerNorm(name="norm2")(x)
        h = nn.Dense(self.d, name="fc2")(nn.Dropout(self.dropout, deterministic=not train)(
            nn.gelu(nn.Dense(self.mlp, name="fc1")(h))))
        return x + nn.Dropout(self.dropout, deterministic=not train)(h)


class TokenTransformer(nn.Module):
    """VANP's context-token Transformer: tokens (B, N, d) -> the context token's output (B, d).

    A learned context token is put first and `n_registers` learned register tokens last;
    sinusoidal positions are added to the whole sequence.
    """

    d: int
    layers: int
    heads: int
    mlp: int
    n_registers: int
    dropout: float

    @nn.compact
    def __call__(self, tokens, train: bool = False):
        b, n, _ = tokens.shape
        ctx = self.param("ctx_token", nn.initializers.normal(1.0), (1, 1, self.d))
        parts = [jnp.broadcast_to(ctx, (b, 1, self.d)), tokens]
        if self.n_registers:
            reg = self.param("registers", nn.initializers.normal(1.0), (1, self.n_registers, self.d))
            parts.append(jnp.broadcast_to(reg, (b, self.n_registers, self.d)))
        x = jnp.concatenate(parts, axis=1)
        x = x + sinusoid_positions(x.shape[1], self.d)[None]
        for i in range(self.layers):
            x = _Block(self.d, self.heads, self.mlp, self.dropout, name=f"layer_{i}")(x, train)
        return x[:, 0]


class ActionEncoder(nn.Module):
    """VANP's attention action encoder: future waypoints (B, P, 2) m -> (B, L).

    Each waypoint is embedded linearly, a context-token Transformer reads the sequence, and the
    "action compressor" (Linear + LeakyReLU) maps the context token to the feature size.
    """

    config: VANPConfig

    @nn.compact
    def __call__(self, waypoints, train: bool = False):
        c = self.config
        x = nn.Dense(c.action_d_model, name="embed")(waypoints.astype(jnp.float32))
        h = TokenTransformer(c.action_d_model, c.action_layers, min(c.num_heads, c.action_d_model), 2 * c.action_d_model,
                             c.n_registers, c.dropout, name="transformer")(x, train)
        return nn.leaky_relu(nn.Dense(c.feature_size, name="compressor")(h))


class Projector(nn.Module):
    """VANP's projector: (Linear, BatchNorm, ReLU) per hidden width, then a Linear, no biases.

    The projector only exists in pre-training, where its BatchNorm always normalises with the
    batch's own statistics; so it keeps no running averages (no mutable state). `mask` (B,) bool:
    the statistics of the rows it marks only (a validation set padded to a fixed size).
    """

    dims: tuple[int, ...]

    @nn.compact
    def __call__(self, x, mask=None):
        for i, d in enumerate(self.dims[:-1]):
            x = nn.Dense(d, use_bias=False, name=f"dense_{i}")(x)
            if mask is None:
                mu = jnp.mean(x, axis=0)
                var = jnp.var(x, axis=0)
            else:
                w = mask.astype(x.dtype)[:, None]
                n = jnp.sum(w)
                mu = jnp.sum(w * x, axis=0) / n
                var = jnp.sum(w * (x - mu) ** 2, axis=0) / n
            x = (x - mu) * jax.lax.rsqrt(var + 1e-5)
            x = x * self.param(f"bn_scale_{i}", nn.initializers.ones, (d,)) + self.param(
                f"bn_bias_{i}", nn.initializers.zeros, (d,))
            x = nn.relu(x)
        return nn.Dense(self.dims[-1], use_bias=False, name=f"dense_{len(self.dims) - 1}")(x)


class VANPPretext(nn.Module):
    """The pre-training model: (frames (B, H, h, w, 3), goal_frame (B, h, w, 3), waypoints (B, P, 2))
    -> (z_vision, z_action, z_goal), each (B, projector_dims[-1]). `mask` (B,) bool: the rows whose
    statistics the projector's BatchNorm uses (None: all)."""

    config: VANPConfig

    def setup(self):
        c = self.config
        self.frame_encoder = FrameEncoder(c)
        self.history = TokenTransformer(c.feature_size, c.num_layers, c.num_heads, c.mlp_dim, c.n_registers,
                                        c.dropout)
        self.action_encoder = ActionEncoder(c)
        self.projector = Projector(c.projector_dims)

    def __call__(self, frames, goal_frame, waypoints, train: bool = False, mask=None):
        ctx = self.history(self.frame_encoder(frames), train)
        z_vision = self.projector(ctx, mask)
        z_action = self.projector(self.action_encoder(waypoints, train), mask)
        z_goal = self.projector(self.frame_encoder(goal_frame), mask)
        return z_vision, z_action, z_goal


class VANPPolicyNet(nn.Module):
    """The downstream policy head over frozen frame embeddings.

    Call: `apply(params, frame_features (B, H, L), goal (B, 2) (distance m, bearing rad))` ->
    (waypoints (B, P, 2) m in the robot frame, temporal distance (B,) in `temporal_scale_s`).
    The frame features are the pre-trained `FrameEncoder`'s (`encode_history`).
    """

    config: VANPConfig

    @nn.compact
    def __call__(self, frame_features, goal, train: bool = False):
        c = self.config
        g = goal_embedding(goal, c.goal_scale_m)
        for i, w in enumerate(c.goal_hidden):
            g = nn.leaky_relu(nn.Dense(w, name=f"goal_{i}")(g))
        g = nn.Dense(c.feature_size, name="goal_out")(g)
        tokens = jnp.concatenate([frame_features.astype(jnp.float32), g[:, None, :]], axis=1)
        h = TokenTransformer(c.feature_size, c.num_layers, c.num_heads, c.mlp_dim, c.n_registers, c.dropout,
                             name="transformer")(tokens, train)
        h = nn.LayerNorm(name="ln")(h)
        temporal = nn.Dense(1, name="temporal")(h)[:, 0]
        a = h
        for i, w in enumerate(c.controller_hidden):
            a = nn.leaky_relu(nn.Dense(w, name=f"controller_{i}")(a))
        deltas = nn.Dense(c.pred_len * 2, name="controller_out")(a).reshape(-1, c.pred_len, 2)
        # VANP predicts increments and sums them into positions.
        return jnp.cumsum(deltas, axis=1), temporal
