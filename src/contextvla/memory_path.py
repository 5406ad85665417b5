"""``mode="mem"``: MEM-style video memory in the vision tower (camera views are independent videos).

The VLM side of ``mem`` is ``single``'s path (``context.py``); what differs is how the current
frame's image tokens are made: every ``mem_temporal_every``-th SigLIP layer attends across frames
per patch position, frame-causally (``backbones/siglip_memory.py``). These functions split the
tower into the stages ``context`` runs (``embed_window``, ``prepare_past``, ``current_tokens``).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ContextVLAConfig


def memory_features(backbone: nn.Module, cfg: ContextVLAConfig, images: torch.Tensor) -> torch.Tensor:
    """(B, T, V, 3, H, W) in [0, 1] -> (B, T, V*P, Dv): each frame through the vision layers before the
    first space-time layer (window-independent: computed once per frame)."""
    b, t, v = images.shape[:3]
    feats = backbone.memory_features(images.flatten(0, 2), cfg.mem_temporal_layers)
    return feats.reshape(b, t, v * feats.shape[1], feats.shape[2])


def _per_view(x: torch.Tensor, views: int) -> torch.Tensor:
    """(B, ..., V*P, D) -> (B*V, ..., P, D): one video per camera view."""
    b, mid, d = x.shape[0], x.shape[1:-2], x.shape[-1]
    x = x.reshape(b, *mid, views, -1, d).movedim(-3, 1)
    return x.reshape(b * views, *mid, x.shape[-2], d)


def memory_past(backbone: nn.Module, cfg: ContextVLAConfig, feats: torch.Tensor, past_pad: torch.Tensor,
                checkpoint: bool = False):
    """The past frames' keys/values at the space-time layers (``siglip_memory.TemporalCache``).

    feats: (B, T-1, V*P, Dv) ``memory_features`` of the past frames; past_pad: (B, T-1) bool."""
    views = len(cfg.cameras)
    pad = past_pad.repeat_interleave(views, dim=0)
    return backbone.memory_past(_per_view(feats, views), pad, cfg.mem_temporal_layers, checkpoint)


def memory_current(backbone: nn.Module, cfg: ContextVLAConfig, past, feat: torch.Tensor,
                   checkpoint: bool = False) -> torch.Tensor:
    """(B, V*P, Dv) current-frame features -> (B, V*P, D) image tokens, attending to ``past`` (None: no history)."""
    views = len(cfg.cameras)
    b = feat.shape[0]
    tokens = backbone.memory_current(_per_view(feat, views), past, cfg.mem_temporal_layers, checkpoint)
    return tokens.reshape(b, views * tokens.shape[1], tokens.shape[2])


def memory_tokens(backbone: nn.Module, cfg: ContextVLAConfig, images: torch.Tensor, frame_pad: torch.Tensor,
                  checkpoint: bool = False) -> torch.Tensor:
    """(B, T, V, 3, H, W), frame_pad (B, T) -> (B, V*P, D): the current frame's tokens with the history
    folded in by the vision tower (``memory_past`` then ``memory_current``)."""
    feats = memory_features(backbone, cfg, images)
    past = memory_past(backbone, cfg, feats[:, :-1], frame_pad[:, :-1], checkpoint) if feats.shape[1] > 1 else None
    return memory_current(backbone, cfg, past, feats[:, -1], checkpoint)
