"""A Gemma decoder block split at its attention, as pure functions.

pi0's action expert shares self-attention with the VLM (queries/keys/values of both streams are
concatenated per layer) and ContextVLA changes which keys each layer sees. Both need a block
run in three steps -- project (q, k, v), attend with a mask we build, finish (o_proj + MLP) --
instead of ``layer.forward``. These functions use the Hugging Face layer's own submodules
(norms, projections, MLP), so weights and numerics are the library's; nothing is stored between
calls. ``tests/test_backbone.py`` checks that ``finish(attend(project(...)))`` equals the
library's ``layer.forward`` with the same mask.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb


def project(layer: nn.Module, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor):
    """Pre-norm + q/k/v projections + RoPE. Returns q (B, H, L, d), k and v (B, KV, L, d)."""
    attn = layer.self_attn
    x = layer.input_layernorm(h)
    shape = (*x.shape[:-1], -1, attn.head_dim)
    q = attn.q_proj(x).view(shape).transpose(1, 2)
    k = attn.k_proj(x).view(shape).transpose(1, 2)
    v = attn.v_proj(x).view(shape).transpose(1, 2)
    q, k = apply_rotary_pos_emb(q, k, cos, sin)
    return q, k, v


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor, scale: float) -> torch.Tensor:
    """Masked attention with grouped kv heads. ``mask``: bool (B, Lq, Lk), True = may attend.

    Every query row must allow at least one key (callers let each token see itself).
    Returns (B, Lq, H * d).
    """
    out = F.scaled_dot_product_attention(
        q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask[:, None], scale=scale, enable_gqa=k.shape[1] != q.shape[1]
    )
    return out.transpose(1, 2).reshape(q.shape[0], q.shape[2], -1)


def finish(layer: nn.Module, h: torch.Tensor, attn_out: torch.Tensor) -> torch.Tensor:
    """o_proj + residual, then post-norm MLP + residual."""
    h = h + layer.self_attn.o_proj(attn_out)
    return h + layer.mlp(layer.post_attention_layernorm(h))


def scale_of(layer: nn.Module) -> float:
    return float(layer.self_attn.scaling)
