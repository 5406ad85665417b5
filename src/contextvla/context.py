"""ContextVLA: amortizing past frames into one context token inside the VLM.

This module is the one place that knows what "past frames", "compress layer" and "mode" mean.
It works on any backbone that offers the interface of ``backbones/paligemma.py`` and returns a
``Prefix``: for every backbone layer, the keys/values the decoder heads may attend to there.

Token layout (k+1 = T frames, V camera views, P tokens per view, L text tokens)::

    blocks 0..n-1 : [ frame 0 | frame 1 | ... | frame T-2 | frame T-1 (current) | text ]
    blocks n..N-1 : [ m | frame T-1 (current) | text ]          m = mean of past hidden states at block n

Attention rules (True = may attend):

- visual tokens attend to visual tokens of the same or earlier frames (all views of a frame see
  each other), never to text; text attends to every visual token and to all valid text;
- from block n on, the context token ``m`` attends only to itself (it stands for the past), the
  current frame attends to ``m`` and itself, text attends to everything;
- padded history frames (``<camera>_is_pad``) are never attended to and are left out of the mean;
  if a sample has no valid past frame its context token is masked out;
- every token may attend to itself (so no attention row is empty).

Because past frames never see the current frame or the text, the past is computed on its own
(``encode_past``) and the current frame + text attend to its cached keys/values
(``encode_current``): the same two functions serve training, uncached inference and the
streaming cache, so they cannot disagree. ``joint_prefix_mask`` builds the equivalent single
mask for blocks < n (tests check the split against one joint pass).

Position ids: every token keeps ONE position for all layers. Visual slot of (frame f, view v,
patch p) is ``(f * V + v) * P + p``; text follows the current frame; ``m`` takes the slot just
before the current frame (the last past slot). RoPE only sees position differences, so after
compression ``[m, current, text]`` is laid out exactly like a contiguous re-indexed sequence,
while a suffix (action expert, FAST tokens) has one position id valid in every layer. The
positions are identical in training, prefill and decoding because they are all computed here.

Modes:
- ``single``: only the current frame (at slot 0); past frames in the batch are ignored.
- ``full``: all frames through all blocks (frame-causal mask, no compression): the paper's
  uncompressed multi-frame baseline.
- ``contextvla``: the method above.
- ``drop``: like ``contextvla`` but past frames are discarded at block n with no context token.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import nn

from .backbones import blocks
from .config import ContextVLAConfig

CONTEXT, VISUAL, TEXT = 0, 1, 2


@dataclass
class PastCache:
    """The past frames after blocks 0..past_layers-1: reusable across control steps."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per layer < past_layers: (B, KV, S, d) keys (post-RoPE), values
    valid: torch.Tensor  # (B, S) bool: key is a real (non-padded) frame token
    frame_ids: torch.Tensor  # (S,) frame index of each past token
    hidden: torch.Tensor  # (B, S, D) past hidden states at the input of block ``past_layers``
    context: torch.Tensor | None  # (B, 1, D) context token m (contextvla mode), else None
    context_valid: torch.Tensor | None  # (B, 1) bool: the sample had at least one valid past frame


@dataclass
class Prefix:
    """What the decoder heads consume."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per backbone layer: keys/values a suffix may attend to
    valid: list[torch.Tensor]  # per layer: (B, S_i) bool key validity
    hidden: torch.Tensor  # (B, L, D) final-normed hidden states of the last layer's sequence
    hidden_valid: torch.Tensor  # (B, L) bool
    kinds: torch.Tensor  # (L,) CONTEXT / VISUAL / TEXT of the last layer's sequence
    next_position: torch.Tensor  # (B,) position id of the first suffix token
    layer_lengths: list[int]  # sequence length processed by each layer (past + current stream)


# ----------------------------------------------------------------------------------------------
# layout
# ----------------------------------------------------------------------------------------------
def frame_tokens(cfg: ContextVLAConfig) -> int:
    return len(cfg.cameras) * cfg.tokens_per_view


def current_slot(cfg: ContextVLAConfig) -> int:
    """Slot of the current frame's first token."""
    return 0 if cfg.past_layers == 0 else (cfg.num_frames - 1) * frame_tokens(cfg)


# ----------------------------------------------------------------------------------------------
# the two halves
# ----------------------------------------------------------------------------------------------
def encode_past(backbone: nn.Module, cfg: ContextVLAConfig, past_embeds: torch.Tensor,
                past_pad: torch.Tensor, checkpoint: bool = False) -> PastCache:
    """Run past frames through blocks 0..past_layers-1.

    past_embeds: (B, T-1, V*P, D) image tokens of the past frames, oldest first.
    past_pad: (B, T-1) bool, True for padded history frames.
    """
    b, f, n_tok, _ = past_embeds.shape
    device = past_embeds.device
    h = past_embeds.reshape(b, f * n_tok, -1)
    frame_ids = torch.arange(f, device=device).repeat_interleave(n_tok)
    valid = (~past_pad).repeat_interleave(n_tok, dim=1)
    pos = backbone.visual_positions(b, 0, f * n_tok, device)
    mask = (frame_ids[None, :, None] >= frame_ids[None, None, :]) & valid[:, None, :]
    mask = mask | torch.eye(f * n_tok, dtype=torch.bool, device=device)
    cos, sin = backbone.rotary(h, pos)
    kv = []
    for layer in backbone.layers[: cfg.past_layers]:
        h, k, v = _block(layer, h, cos, sin, mask, None, checkpoint)
        kv.append((k, v))
    context = context_valid = None
    if cfg.mode == "contextvla":
        w = valid.to(h.dtype)[..., None]
        count = w.sum(dim=1, keepdim=True)
        context = (h * w).sum(dim=1, keepdim=True) / count.clamp(min=1.0)
        context_valid = count[..., 0] > 0
    return PastCache(kv=kv, valid=valid, frame_ids=frame_ids, hidden=h, context=context,
                     context_valid=context_valid)


def encode_current(backbone: nn.Module, cfg: ContextVLAConfig, past: PastCache | None,
                   current_embeds: torch.Tensor, text_embeds: torch.Tensor,
                   text_valid: torch.Tensor, checkpoint: bool = False) -> Prefix:
    """Run [current frame, text] through all blocks, attending to ``past`` below ``past_layers``
    and to the context token from block n on.

    current_embeds: (B, V*P, D); text_embeds: (B, L, D); text_valid: (B, L) bool.
    """
    b, n_vis, _ = current_embeds.shape
    device = current_embeds.device
    start = current_slot(cfg)
    h = torch.cat([current_embeds, text_embeds.to(current_embeds.dtype)], dim=1)
    pos = torch.cat([backbone.visual_positions(b, start, n_vis, device),
                     backbone.text_positions(start + n_vis, text_valid)], dim=-1)
    kinds = torch.cat([torch.full((n_vis,), VISUAL, device=device),
                       torch.full((text_valid.shape[1],), TEXT, device=device)])
    own_valid = torch.cat([torch.ones(b, n_vis, dtype=torch.bool, device=device), text_valid], dim=1)
    if hasattr(backbone, "next_position"):  # e.g. Qwen2.5-VL: text positions do not follow the slots 1:1
        next_position = backbone.next_position(start + n_vis, text_valid)
    else:
        next_position = start + n_vis + text_valid.long().sum(dim=1)

    past_layers = cfg.past_layers if past is not None else 0
    kv, valid, lengths = [], [], []
    cos = sin = mask = None
    for i, layer in enumerate(backbone.layers):
        if i == past_layers and past is not None and past.context is not None:
            h = torch.cat([past.context.to(h.dtype), h], dim=1)
            pos = torch.cat([backbone.visual_positions(b, start - 1, 1, device), pos], dim=-1)
            kinds = torch.cat([torch.full((1,), CONTEXT, device=device), kinds])
            own_valid = torch.cat([past.context_valid, own_valid], dim=1)
            cos = None  # layout changed
        if cos is None:
            cos, sin = backbone.rotary(h, pos)
            mask = _own_mask(kinds, own_valid)
            if i < past_layers:
                mask = torch.cat([past.valid[:, None, :].expand(-1, h.shape[1], -1), mask], dim=2)
        if i < past_layers:
            key_valid = torch.cat([past.valid, own_valid], dim=1)
            lengths.append(past.valid.shape[1] + h.shape[1])
        else:
            key_valid = own_valid
            lengths.append(h.shape[1])
        h, k, v = _block(layer, h, cos, sin, mask, past.kv[i] if i < past_layers else None, checkpoint)
        kv.append((k, v))
        valid.append(key_valid)
        if i + 1 == past_layers:
            cos = None  # the past keys end here: rebuild the mask next layer
    return Prefix(kv=kv, valid=valid, hidden=backbone.final_norm(h), hidden_valid=own_valid, kinds=kinds,
                  next_position=next_position, layer_lengths=lengths)


def _block(layer: nn.Module, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, mask: torch.Tensor,
           past_kv: tuple[torch.Tensor, torch.Tensor] | None, checkpoint: bool):
    """One backbone block; keys/values of ``past_kv`` (if any) are prepended. Returns (h, k, v) with
    k, v the keys/values this layer attended over (past + own)."""

    def run(h):
        q, k, v = blocks.project(layer, h, cos, sin)
        if past_kv is not None:
            k = torch.cat([past_kv[0], k], dim=2)
            v = torch.cat([past_kv[1], v], dim=2)
        return blocks.finish(layer, h, blocks.attend(q, k, v, mask, blocks.scale_of(layer))), k, v

    if checkpoint and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(run, h, use_reentrant=False)
    return run(h)


def _own_mask(kinds: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, L, L) rules among [m?, current visual, text] (see the module docstring)."""
    q, k = kinds[:, None], kinds[None, :]
    rule = (q == TEXT) | ((q == VISUAL) & (k != TEXT)) | ((q == CONTEXT) & (k == CONTEXT))
    eye = torch.eye(len(kinds), dtype=torch.bool, device=kinds.device)
    return (rule[None] & valid[:, None, :]) | eye[None]


# ----------------------------------------------------------------------------------------------
# the whole prefix from images
# ----------------------------------------------------------------------------------------------
def embed_frames(backbone: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """(B, T, V, 3, H, W) in [0, 1] -> (B, T, V*P, D): one vision-tower call for all images."""
    b, t, v = images.shape[:3]
    tokens = backbone.embed_images(images.flatten(0, 2))
    return tokens.reshape(b, t, v * tokens.shape[1], tokens.shape[2])


def encode(backbone: nn.Module, cfg: ContextVLAConfig, images: torch.Tensor, frame_pad: torch.Tensor,
           text_ids: torch.Tensor, text_valid: torch.Tensor, checkpoint: bool = False) -> Prefix:
    """The uncached prefix: images (B, T, V, 3, H, W), frame_pad (B, T), text (B, L).

    ``checkpoint``: recompute each block in the backward pass (gradient checkpointing)."""
    if cfg.past_layers == 0:
        images, frame_pad = images[:, -1:], frame_pad[:, -1:]
    embeds = embed_frames(backbone, images)
    past = encode_past(backbone, cfg, embeds[:, :-1], frame_pad[:, :-1], checkpoint) if cfg.past_layers else None
    return encode_current(backbone, cfg, past, embeds[:, -1], backbone.embed_text(text_ids), text_valid, checkpoint)


# ----------------------------------------------------------------------------------------------
# a suffix stream attending to the prefix (action expert, FAST tokens)
# ----------------------------------------------------------------------------------------------
def run_suffix(layers: Sequence[nn.Module], rotary: Callable, prefix: Prefix, h: torch.Tensor,
               positions: torch.Tensor, self_mask: torch.Tensor,
               past_suffix: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
               checkpoint: bool = False) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Run suffix tokens ``h`` (B, Ls, W) through ``layers``; at layer i they attend to the
    prefix as it exists at layer i plus earlier suffix tokens (``past_suffix``, e.g. decoded FAST
    tokens) plus themselves under ``self_mask`` (B, Ls, Lpast_suffix + Ls).

    The prefix is only read, never modified, so it can be reused for every denoising step.
    Returns the output hidden states and this call's per-layer suffix keys/values.
    """
    cos, sin = rotary(h, positions)
    new_kv = []
    for i, layer in enumerate(layers):
        pk, pv = prefix.kv[i]
        mask = torch.cat([prefix.valid[i][:, None, :].expand(-1, h.shape[1], -1), self_mask], dim=2)

        def step(h, layer=layer, pk=pk, pv=pv, mask=mask, i=i):
            q, k, v = blocks.project(layer, h, cos, sin)
            keys, vals = [pk], [pv]
            if past_suffix is not None:
                keys.append(past_suffix[i][0])
                vals.append(past_suffix[i][1])
            keys.append(k)
            vals.append(v)
            out = blocks.attend(q, torch.cat(keys, dim=2), torch.cat(vals, dim=2), mask, blocks.scale_of(layer))
            return blocks.finish(layer, h, out), k, v

        if checkpoint and torch.is_grad_enabled():
            h, k, v = torch.utils.checkpoint.checkpoint(step, h, use_reentrant=False)
        else:
            h, k, v = step(h)
        new_kv.append((k, v))
    return h, new_kv


# ----------------------------------------------------------------------------------------------
# reference: one joint pass for blocks < n (used by tests to check the split)
# ----------------------------------------------------------------------------------------------
def joint_prefix_mask(num_frames: int, frame_tokens: int, text_valid: torch.Tensor,
                      frame_pad: torch.Tensor) -> torch.Tensor:
    """The single (B, S, S) mask of blocks < n over [all frames, text] that the split implements."""
    b, n_text = text_valid.shape
    device = text_valid.device
    frame_ids = torch.arange(num_frames, device=device).repeat_interleave(frame_tokens)
    n_vis = len(frame_ids)
    vis_valid = (~frame_pad).repeat_interleave(frame_tokens, dim=1)
    vis_valid[:, -frame_tokens:] = True  # the current frame is never padding
    valid = torch.cat([vis_valid, text_valid], dim=1)
    is_text = torch.cat([torch.zeros(n_vis, dtype=torch.bool, device=device),
                         torch.ones(n_text, dtype=torch.bool, device=device)])
    fid = torch.cat([frame_ids, torch.full((n_text,), num_frames, device=device)])
    q_text, k_text = is_text[:, None], is_text[None, :]
    rule = q_text | (~k_text & (fid[:, None] >= fid[None, :]))
    eye = torch.eye(n_vis + n_text, dtype=torch.bool, device=device)
    return (rule[None] & valid[:, None, :]) | eye[None]
