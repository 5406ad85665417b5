"""A decoder block split at its attention: pure functions, and the module that runs them.

pi0's action expert shares self-attention with the VLM (queries/keys/values of both streams are
concatenated per layer) and ContextVLA changes which keys each layer sees. Both need a block
run in three steps -- project (q, k, v), attend with a mask we build, finish (o_proj + MLP) --
instead of the library's ``layer.forward``. The functions use the Hugging Face layer's own
submodules (norms, projections, MLP), so weights and numerics are the library's; nothing is
stored between calls.

:class:`DecoderBlock` holds those submodules under the library layer's names (so parameter
names, checkpoints and pretrained key maps do not change) and its ``forward`` is the three steps:
one module call per block, so whatever hooks a module -- an FSDP unit gathering its shards, a
profiler, peft -- sees every block run. The backbone adapters and the flow head turn their
decoder layers into DecoderBlocks (:func:`as_blocks`). ``tests/test_backbone.py`` checks the
block against the library's ``layer.forward`` with the same weights and mask.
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
    v = attn.v_proj(x).view(shape).transpose(1, 2).clone()  # its own storage: a block hands v on (FSDP2 warns of views)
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


class DecoderBlock(nn.Module):
    """A decoder layer whose forward is project / attend / finish (Gemma and Qwen2 layers alike:
    ``input_layernorm``, ``self_attn`` with q/k/v/o projections, ``post_attention_layernorm``, ``mlp``)."""

    PARTS = ("input_layernorm", "self_attn", "post_attention_layernorm", "mlp")

    def __init__(self, layer: nn.Module):
        super().__init__()
        extra = sorted(set(dict(layer.named_children())) - set(self.PARTS)) + [n for n, _ in layer.named_parameters(
            recurse=False)]
        if extra:
            raise ValueError(f"{type(layer).__name__} has parts a DecoderBlock does not run: {extra}")
        for name in self.PARTS:
            setattr(self, name, getattr(layer, name))

    def forward(self, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, mask: torch.Tensor,
                before: tuple[tuple[torch.Tensor, torch.Tensor], ...] = ()):
        """Run the block on ``h`` (B, L, D): its queries attend to the keys / values ``before``
        (earlier streams, e.g. cached past frames or the prefix of a suffix) and its own, under
        ``mask`` (B, L, S). Returns (h, (keys, values) attended over, (own keys, own values))."""
        q, k, v = project(self, h, cos, sin)
        keys = torch.cat([*(kv[0] for kv in before), k], dim=2) if before else k
        values = torch.cat([*(kv[1] for kv in before), v], dim=2) if before else v
        return finish(self, h, attend(q, keys, values, mask, scale_of(self))), (keys, values), (k, v)


def as_blocks(layers: nn.ModuleList) -> nn.ModuleList:
    """Replace each library decoder layer of ``layers`` by a :class:`DecoderBlock` holding its very
    submodules (in place; parameter names unchanged)."""
    for i, layer in enumerate(layers):
        if not isinstance(layer, DecoderBlock):
            layers[i] = DecoderBlock(layer)
    return layers
