"""MEM-style video memory inside a SigLIP vision tower, as pure functions over Hugging Face's layers.

After MEM (Torne et al., arXiv 2603.03596, the short-horizon video encoder) and LeRobot's pi05
``use_visual_memory`` (``policies/pi05/memory.py``, PR #4076). Every ``every``-th encoder layer
(0-based index ``i`` with ``(i + 1) % every == 0``: layers 3, 7, ..., 23 of SigLIP's 27 for the
reference's ``every=4``) becomes a space-time layer; the others stay what they are, one frame at a
time. A space-time layer, for frame t of a window of T frames:

- its input gets a fixed sinusoidal temporal embedding ``e(t - (T-1))`` before ``layer_norm1``
  (``sin`` on even channels, ``cos - 1`` on odd ones, frequencies ``10000^(-2j/D)``), so
  ``e(0) = 0``: the current frame enters exactly as in the single-image tower; the residual keeps
  the un-embedded input (the embedding does not accumulate over layers);
- the layer's own q/k/v projections give one set of queries/keys/values (no new parameters);
- **temporal attention**, per patch position and per camera view: the patch's query at frame t
  attends to the keys of the same patch at frames t' <= t (frame-causal; padded history frames are
  never attended to; every query sees itself), giving temporally mixed values ``v'``;
- **spatial attention** within frame t with the same queries and keys, over the values ``v'``
  (MEM's composition ``alpha_spatial[alpha_temporal[z]]``: ``out_proj`` once, then the layer's
  usual residual + MLP). With one frame ``v' = v`` and the layer is SigLIP's own.

Camera views are independent videos (the reference encodes each camera on its own): view v of
frame t only ever attends to view v of earlier frames. After the last space-time layer the past
frames are dropped, so the tower returns the current frame's tokens only (P per view, as for one
image) and everything after it is the single-frame path.

Computation. The past frames never attend to the current one, so a window is computed in three
pure steps that training, uncached inference and the streaming cache all use:

1. ``frame_features``: the layers before the first space-time layer, per frame (window-independent:
   a frame's features are computed once and reused by every window that contains it);
2. ``encode_past``: the past frames of the window through the layers up to the last space-time
   layer, keeping, per space-time layer, their keys/values (``TemporalCache``);
3. ``encode_current``: the current frame through all remaining layers, its space-time layers
   attending to the cached keys/values; then ``post_layernorm``.

So the deployed cost of a call is the vision tower on the current frame plus attention to the
cached keys of (T-1) frames per patch; the past's share is prepared before the frame arrives.

Space-time layers call ``scaled_dot_product_attention`` directly (as the reference does), whatever
attention implementation the tower is configured with; the other layers run the library's
``layer.forward``. Nothing is stored in the layers between calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


def temporal_embedding(num_frames: int, dim: int, device: torch.device | str, dtype: torch.dtype) -> torch.Tensor:
    """(num_frames, dim): e(t - (T-1)) for t = 0..T-1, oldest first; the last row (the current frame) is 0."""
    if dim % 2:
        raise ValueError(f"the temporal embedding needs an even vision width, got {dim}")
    offset = torch.arange(1 - num_frames, 1, device=device, dtype=torch.float32)[:, None]
    freq = torch.pow(10000.0, -torch.arange(0, dim, 2, device=device, dtype=torch.float32) / dim)[None, :]
    angle = offset * freq
    out = torch.empty(num_frames, dim, device=device, dtype=torch.float32)
    out[:, 0::2] = torch.sin(angle)
    out[:, 1::2] = torch.cos(angle) - 1.0
    return out.to(dtype)


@dataclass
class TemporalCache:
    """The past frames of one window, as the current frame's space-time layers need them."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per space-time layer: keys, values (N, P, H, S, d)
    valid: torch.Tensor  # (N, S) bool: the past frame is real (not episode-start padding)


# ----------------------------------------------------------------------------------------------
# one space-time layer, split at its attention
# ----------------------------------------------------------------------------------------------
def _project(layer: nn.Module, x: torch.Tensor, queries: bool = True) -> tuple[torch.Tensor, ...]:
    """layer_norm1 + q/k/v of ``x`` (..., P, D) -> (q, k, v), or (k, v) without ``queries``, each (..., P, H, d)."""
    attn = layer.self_attn
    x = layer.layer_norm1(x)
    shape = (*x.shape[:-1], attn.num_heads, attn.head_dim)
    kv = (attn.k_proj(x).view(shape), attn.v_proj(x).view(shape))
    return (attn.q_proj(x).view(shape), *kv) if queries else kv


def _dropout(layer: nn.Module) -> float:
    return float(layer.self_attn.dropout) if layer.training else 0.0


def _spatial(layer: nn.Module, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Attention over the patches of one frame (SigLIP's own: no mask), values ``v`` temporally mixed.
    q, k, v: (M, P, H, d) -> (M, P, H*d)."""
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                         dropout_p=_dropout(layer), scale=layer.self_attn.scale)
    return out.transpose(1, 2).reshape(*q.shape[:2], -1)


def _finish(layer: nn.Module, h: torch.Tensor, attn_out: torch.Tensor) -> torch.Tensor:
    """out_proj + residual, then layer_norm2 + MLP + residual (SigLIP's layer after its attention)."""
    h = h + layer.self_attn.out_proj(attn_out)
    return h + layer.mlp(layer.layer_norm2(h))


def _by_patch(x: torch.Tensor) -> torch.Tensor:
    """(N, S, P, H, d) -> (N, P, H, S, d): one sequence over frames per patch (the cache's layout)."""
    return x.permute(0, 2, 3, 1, 4)


def _past_step(layer: nn.Module, h: torch.Tensor, emb: torch.Tensor, allow: torch.Tensor):
    """A space-time layer over the past frames h (N, S, P, D) alone. Returns (h, k, v), k/v (N, P, H, S, d)."""
    n, s, p, _ = h.shape
    q, k, v = _project(layer, h + emb[None, :, None, :])
    kt, vt = _by_patch(k), _by_patch(v)
    heads, d = kt.shape[2], kt.shape[4]
    mixed = F.scaled_dot_product_attention(
        _by_patch(q).reshape(n * p, heads, s, d), kt.reshape(n * p, heads, s, d), vt.reshape(n * p, heads, s, d),
        attn_mask=allow, dropout_p=_dropout(layer), scale=layer.self_attn.scale)
    mixed = mixed.view(n, p, heads, s, d).permute(0, 3, 1, 2, 4)  # back to (N, S, P, H, d)
    out = _spatial(layer, q.flatten(0, 1), k.flatten(0, 1), mixed.flatten(0, 1)).view(n, s, p, -1)
    return _finish(layer, h, out), kt, vt


def _current_step(layer: nn.Module, h: torch.Tensor, past_k: torch.Tensor, past_v: torch.Tensor,
                  allow: torch.Tensor) -> torch.Tensor:
    """A space-time layer for the current frame h (N, P, D) attending to the cached past keys/values
    (N, P, H, S, d) of its patch, then spatially. e(0) = 0: nothing is added to its input."""
    n, p, _ = h.shape
    q, k, v = _project(layer, h)  # (N, P, H, d)
    heads, s, d = past_k.shape[2], past_k.shape[3], past_k.shape[4]
    keys = torch.cat([past_k, k[:, :, :, None]], dim=3).reshape(n * p, heads, s + 1, d)
    vals = torch.cat([past_v, v[:, :, :, None]], dim=3).reshape(n * p, heads, s + 1, d)
    mixed = F.scaled_dot_product_attention(q.reshape(n * p, heads, 1, d), keys.to(q.dtype), vals.to(q.dtype),
                                           attn_mask=allow, dropout_p=_dropout(layer), scale=layer.self_attn.scale)
    return _finish(layer, h, _spatial(layer, q, k, mixed.view(n, p, heads, d)))


def _checkpointed(fn, *args, checkpoint: bool):
    if checkpoint and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


# ----------------------------------------------------------------------------------------------
# the three steps
# ----------------------------------------------------------------------------------------------
def frame_features(vision: nn.Module, pixels: torch.Tensor, temporal: list[int]) -> torch.Tensor:
    """(N, 3, H, W) in SigLIP's [-1, 1] -> (N, P, D): patch + position embeddings and the layers before
    the first space-time layer (all of them when ``temporal`` is empty; ``post_layernorm`` not applied)."""
    h = vision.embeddings(pixels)
    for layer in vision.encoder.layers[: temporal[0] if temporal else None]:
        h = layer(h, None)
    return h


def encode_past(vision: nn.Module, feats: torch.Tensor, past_pad: torch.Tensor, temporal: list[int],
                checkpoint: bool = False) -> TemporalCache:
    """The past frames of a window through the layers up to the last space-time layer.

    feats: (N, S, P, D) ``frame_features`` of the S = T-1 past frames, oldest first; past_pad: (N, S)
    bool, True for padded history frames. Returns their keys/values at every space-time layer.
    """
    if not temporal:
        raise ValueError("encode_past needs at least one space-time layer (mem_temporal_every <= vision layers)")
    n, s, p, dim = feats.shape
    if past_pad.shape != (n, s):
        raise ValueError(f"past_pad must be (N, S) = {(n, s)}, got {tuple(past_pad.shape)}")
    valid = ~past_pad.bool()
    emb = temporal_embedding(s + 1, dim, feats.device, feats.dtype)[:s]
    causal = torch.ones(s, s, dtype=torch.bool, device=feats.device).tril()
    allow = (causal[None] & valid[:, None, :]) | torch.eye(s, dtype=torch.bool, device=feats.device)[None]
    allow = allow.repeat_interleave(p, dim=0)[:, None]  # (N*P, 1, S, S): the same for every patch and head
    layers = vision.encoder.layers
    h, kv = feats, []
    for i in range(temporal[0], temporal[-1] + 1):
        layer = layers[i]
        if i == temporal[-1]:  # the past frames leave after this layer: only their keys/values are needed
            k, v = _project(layer, h + emb[None, :, None, :], queries=False)
            kv.append((_by_patch(k), _by_patch(v)))
        elif i in temporal:
            h, k, v = _checkpointed(lambda h, layer=layer: _past_step(layer, h, emb, allow), h, checkpoint=checkpoint)
            kv.append((k, v))
        else:
            h = layer(h.flatten(0, 1), None).view(n, s, p, dim)
    return TemporalCache(kv=kv, valid=valid)


def encode_current(vision: nn.Module, feat: torch.Tensor, past: TemporalCache | None, temporal: list[int],
                   checkpoint: bool = False) -> torch.Tensor:
    """The current frame (N, P, D) ``frame_features`` through the remaining layers -> (N, P, D) after
    ``post_layernorm``. ``past=None`` (no history): SigLIP's own single-image layers."""
    layers = vision.encoder.layers
    h = feat
    if past is not None:
        if len(past.kv) != len(temporal):
            raise ValueError(f"the cache holds {len(past.kv)} space-time layers, the tower has {len(temporal)}")
        n, p = feat.shape[:2]
        allow = torch.cat([past.valid, torch.ones_like(past.valid[:, :1])], dim=1)  # (N, S+1): self always
        allow = allow.repeat_interleave(p, dim=0)[:, None, None, :]  # (N*P, 1, 1, S+1)
    start = temporal[0] if temporal else len(layers)
    for i in range(start, len(layers)):
        layer = layers[i]
        if past is not None and i in temporal:
            k_past, v_past = past.kv[temporal.index(i)]
            h = _checkpointed(lambda h, layer=layer, k=k_past, v=v_past: _current_step(layer, h, k, v, allow), h,
                              checkpoint=checkpoint)
        else:
            h = layer(h, None)
    return vision.post_layernorm(h)


def cache_bytes(cache: TemporalCache) -> int:
    """Memory held by a cache (keys and values of every space-time layer)."""
    return sum(t.numel() * t.element_size() for kv in cache.kv for t in kv)

