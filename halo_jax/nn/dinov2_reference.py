"""The independent reference for our DINOv2: a `transformers` Dinov2Model with random weights.

Used by the parity test (tests/parity) and the speed comparison (experiments/encoder_ab.py), so
both compare against the very same model. Needs the parity extra (torch, transformers); nothing
is imported until it is called.
"""

from __future__ import annotations

from halo_jax.nn.dinov2 import Dinov2Config

__all__ = ["random_transformers_dinov2"]


def random_transformers_dinov2(config: Dinov2Config = Dinov2Config(), seed: int = 1):
    """A `transformers.Dinov2Model` of `config`'s sizes (eager attention, eval mode) whose every
    parameter is non-trivial: LayerScale in [0.5, 1], LayerNorm scales near 1, biases, CLS token
    and positional embeddings random (the default init's zeros and ones would hide a wrong branch
    of a converter or a kernel)."""
    import torch
    from transformers import Dinov2Config as HFConfig, Dinov2Model

    hf = HFConfig(hidden_size=config.embed_dim, num_hidden_layers=config.depth,
                  num_attention_heads=config.num_heads, mlp_ratio=int(config.mlp_ratio),
                  image_size=518, patch_size=14, layer_norm_eps=1e-6, hidden_act="gelu",
                  layerscale_value=1.0, attn_implementation="eager")
    model = Dinov2Model(hf).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("lambda1"):
                p.copy_(0.5 + 0.5 * torch.rand(p.shape, generator=g))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            elif name.endswith("bias"):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
            elif name.endswith("position_embeddings") or name.endswith("cls_token"):
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
    return model
