"""ContextVLA: amortizing past frames into one context token inside the VLM.

This module is the one place that knows what "past frames", "compress layer" and "mode" mean.
It works on any backbone that offers the interface of ``backbones/base.py`` and returns a
``Prefix``: for every backbone layer, the keys/values the decoder heads may attend to there.

Token layout (k+1 = T frames, V camera views, P tokens per view, L text tokens)::

    blocks 0..n-1 : [ frame 0 | frame 1 | ... | frame T-2 | frame T-1 (current) | text ]
    blocks n..N-1 : [ m | frame T-1 (current) | text ]          m = mean of past hidden states at block n

Attention rules
---------------
Which keys a token may see is decided per block by one of two rules (``BLOCK_RULES`` below says
which rule each mode uses in blocks < n and in blocks >= n; ``attention_mask`` implements them):

- ``native``: the backbone's own prefix attention, declared by the adapter as
  ``backbone.native_attention``: ``"bidirectional"`` for PaliGemma / pi0 (every valid prefix token
  sees every valid prefix token: images and text both ways, as pi0's ``make_att_2d_masks`` with
  all prefix ``ar`` = 0), ``"causal"`` for Qwen2.5-VL (token-causal in sequence order).
- ``causal``: the paper's rule for blocks < n, "a causal mask applied to the visual tokens,
  regardless of the original VLM attention mask" (section 3): the native rule, AND no visual token
  attends to a later frame or to the text. All views of one frame are one step of the causal order
  (they see each other where the native rule lets them). Text keeps the native rule (it sees
  every frame). Because the past never sees the present, it can be computed before the current
  frame exists and cached across control steps.

Everywhere: padded tokens (history frames flagged ``<camera>_is_pad``, padded text, a context
token with no valid past) are never attended to, and every token may attend to itself (so no
attention row is empty).

``BLOCK_RULES`` (mode: rule in blocks < n, rule in blocks >= n): the rule columns of the mode table
``modes.MODES``, which also says how far the past goes and whether ``m`` is kept (torch-free, so
that the config reads it too)::

    single       native  native   only [current frame, text]: exactly the backbone (pi0 for pi0 weights)
    full         native  native   all frames in every block: what a user feeding T frames to the VLM gets
    full_causal  causal  causal   all frames in every block under the paper's rule (cacheable)
    contextvla   causal  native   the method: the paper changes only blocks < n and the token set
    drop         causal  native   the ablation: as contextvla, the past is discarded at n with no m
    mem          native  native   the other way (MEM, LeRobot pi05's visual memory): the history stays in
                                  the vision tower; the VLM sees [current frame, text] exactly as single

So on PaliGemma, from block n on ``m``, the current frame and the text all see each other; on
Qwen2.5-VL they see what precedes them (``m`` is first). On a natively causal backbone the
``causal`` rule is the native one (token-causal), so ``full`` and ``full_causal`` coincide there.

With no valid past (a fully padded history) ``contextvla`` computes exactly what it computes with
``num_frames=1`` (the same rules, an unattendable ``m``; absolute positions shift by a constant,
so results agree to float rounding). On a natively causal backbone that is ``single``; on
PaliGemma it differs from ``single`` in blocks < n, where the current frame does not see the text.

``mem`` (MEM-style video memory): every ``mem_temporal_every``-th SigLIP layer attends across
frames per patch position, frame-causally (``backbones/siglip_memory.py``); only the current
frame's P tokens per view reach the VLM, at ``single``'s slots, and everything after the vision
tower is ``single``'s path (the tower's stages: ``memory_path.py``). Its past is cacheable too:
``memory_past`` keeps the past frames' keys/values at the space-time layers, ``memory_current`` runs
the current frame against them.

What the decoder sees: a suffix (pi0's action expert, FAST tokens) attends to every block's keys
under ``Prefix.valid``, by default the VLM's own key validity, so in blocks < n it reads the past
frames' keys directly, as pi0's shared attention does. ``decoder_sees_past=False`` hides every
past-frame key from it (``decoder_keys``): the past then reaches the actions only through what the
VLM's own tokens (``m``, the current frame, the text) took from it. The VLM's computation is
unchanged, so it is a diagnostic that can be applied to trained weights. The DiT head reads only
the last block's hidden states ``[m?, current frame, text]`` (``Prefix.hidden``), so for it the past
is always indirect.

Computation: the past can be cached when, in the blocks it goes through, it never attends to the
current frame or the text (``past_is_cacheable``: every such block uses ``causal``, or the
backbone is natively causal). Then it runs on its own (``encode_past``) and the current frame +
text attend to its keys/values (``encode_current``); otherwise (``full`` on PaliGemma) everything
is one sequence (``encode_joint``; tests check the split against it for every cacheable mode).
Which path a call takes is decided once, by ``plan`` (``modes.plan``: ``current``, ``split``,
``joint``, ``memory``), and run as four stages that training and uncached inference (``encode``),
the streaming cache and ``bench latency`` call in the same order, each with its own caching or
timing around them: ``embed_window`` (each frame's vision work), ``prepare_past`` (what can be
computed before the current frame), ``current_tokens`` and ``encode_call`` (the VLM blocks).

Position ids: every token keeps ONE position for all layers. Visual slot of (frame f, view v,
patch p) is ``(f * V + v) * P + p``; text follows the current frame; ``m`` takes the slot just
before the current frame (the last past slot). RoPE only sees position differences, so after
compression ``[m, current, text]`` is laid out exactly like a contiguous re-indexed sequence,
while a suffix (action expert, FAST tokens) has one position id valid in every layer. The
positions are identical in training, prefill and decoding because they are all computed here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from . import modes
from .backbones.base import NATIVE_ATTENTION, VLMBackbone
from .config import ContextVLAConfig
from .memory_path import memory_current, memory_features, memory_past
from .modes import CAUSAL, CURRENT, JOINT, MEMORY, NATIVE, SPLIT, Plan

CONTEXT, VISUAL, TEXT = 0, 1, 2


BLOCK_RULES = modes.BLOCK_RULES  # mode -> (rule in blocks < n, rule in blocks >= n), the table's rule columns


def block_rule(cfg: ContextVLAConfig, layer: int) -> str:
    """The attention rule of backbone block ``layer`` in ``cfg.mode``."""
    return cfg.mode_spec.rule(layer, cfg.compress_layer)


def native_attention(backbone: VLMBackbone) -> str:
    """The backbone's own prefix rule (declared by its class: ``VLMBackbone.native_attention``)."""
    return backbone.native_attention


def past_is_cacheable(cfg: ContextVLAConfig, native: str) -> bool:
    """True when the past frames never attend to the current frame or the text in the blocks they
    go through, so they can be computed before the current frame arrives (and cached)."""
    return cfg.mode_spec.past_is_cacheable(native, cfg.past_layers, cfg.compress_layer)


def plan(backbone: VLMBackbone, cfg: ContextVLAConfig) -> Plan:
    """How a call of ``cfg`` on ``backbone`` computes its prefix (``modes.plan``)."""
    return modes.plan(cfg, native_attention(backbone))


# ----------------------------------------------------------------------------------------------
# the rules as masks
# ----------------------------------------------------------------------------------------------
@dataclass
class Tokens:
    """What the rules need to know of a run of tokens, in sequence order."""

    kind: torch.Tensor  # (L,) CONTEXT / VISUAL / TEXT
    frame: torch.Tensor  # (L,) frame index (0 = oldest, T-1 = current); text: T; the context token: T-2
    valid: torch.Tensor  # (B, L) bool: may be attended to

    def __len__(self) -> int:
        return self.kind.shape[0]

    def __add__(self, other: Tokens) -> Tokens:
        return Tokens(torch.cat([self.kind, other.kind]), torch.cat([self.frame, other.frame]),
                      torch.cat([self.valid, other.valid], dim=1))

    def __getitem__(self, s: slice) -> Tokens:
        return Tokens(self.kind[s], self.frame[s], self.valid[:, s])


def attention_mask(rule: str, native: str, keys: Tokens, queries: int) -> torch.Tensor:
    """(B, queries, len(keys)) bool, True = may attend, for queries that are the LAST ``queries``
    tokens of ``keys`` (a stream attending to cached earlier keys and to itself)."""
    n_keys = len(keys)
    order = torch.arange(n_keys, device=keys.kind.device)
    q_order = order[n_keys - queries:]
    if native == "bidirectional":
        allow = torch.ones(queries, n_keys, dtype=torch.bool, device=order.device)
    elif native == "causal":
        allow = order[None, :] <= q_order[:, None]
    else:
        raise ValueError(f"native attention {native!r} is not one of {NATIVE_ATTENTION}")
    if rule == CAUSAL:  # no visual token sees a later frame or the text
        q_visual = keys.kind[n_keys - queries:] == VISUAL
        later = keys.frame[None, :] > keys.frame[n_keys - queries:, None]
        allow = allow & ~(q_visual[:, None] & later)
    elif rule != NATIVE:
        raise ValueError(f"attention rule {rule!r} is not one of {(NATIVE, CAUSAL)}")
    itself = order[None, :] == q_order[:, None]
    return (allow[None] & keys.valid[:, None, :]) | itself[None]


def decoder_keys(cfg: ContextVLAConfig, keys: Tokens) -> torch.Tensor:
    """(B, len(keys)) bool: which of a block's keys the decoder heads may attend to; with
    ``decoder_sees_past=False``, no past frame's visual token."""
    if cfg.decoder_sees_past:
        return keys.valid
    past = (keys.kind == VISUAL) & (keys.frame < cfg.num_frames - 1)
    return keys.valid & ~past[None]


# ----------------------------------------------------------------------------------------------
# layout
# ----------------------------------------------------------------------------------------------
def frame_tokens(cfg: ContextVLAConfig) -> int:
    return len(cfg.cameras) * cfg.tokens_per_view


def current_slot(cfg: ContextVLAConfig) -> int:
    """Slot of the current frame's first token."""
    return 0 if cfg.past_layers == 0 else (cfg.num_frames - 1) * frame_tokens(cfg)


def _past_tokens(cfg: ContextVLAConfig, past_pad: torch.Tensor) -> Tokens:
    """The past frames' tokens; past_pad (B, T-1) True for padded history frames."""
    n_tok, device = frame_tokens(cfg), past_pad.device
    frames = torch.arange(past_pad.shape[1], device=device).repeat_interleave(n_tok)
    return Tokens(torch.full_like(frames, VISUAL), frames, (~past_pad).repeat_interleave(n_tok, dim=1))


def _current_tokens(cfg: ContextVLAConfig, n_vis: int, text_valid: torch.Tensor) -> Tokens:
    b, n_text = text_valid.shape
    device = text_valid.device
    kind = torch.cat([torch.full((n_vis,), VISUAL, device=device), torch.full((n_text,), TEXT, device=device)])
    frame = torch.cat([torch.full((n_vis,), cfg.num_frames - 1, device=device),
                       torch.full((n_text,), cfg.num_frames, device=device)])
    valid = torch.cat([torch.ones(b, n_vis, dtype=torch.bool, device=device), text_valid], dim=1)
    return Tokens(kind, frame, valid)


def _context_token(cfg: ContextVLAConfig, valid: torch.Tensor) -> Tokens:
    one = torch.full((1,), CONTEXT, device=valid.device)
    return Tokens(one, torch.full((1,), cfg.num_frames - 2, device=valid.device), valid)


def _pool(h: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The context token: mean of the valid past hidden states (B, 1, D), and whether any was valid (B, 1)."""
    w = valid.to(h.dtype)[..., None]
    count = w.sum(dim=1, keepdim=True)
    return (h * w).sum(dim=1, keepdim=True) / count.clamp(min=1.0), count[..., 0] > 0


@dataclass
class PastCache:
    """The past frames after blocks 0..past_layers-1: reusable across control steps."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per layer < past_layers: (B, KV, S, d) keys (post-RoPE), values
    valid: torch.Tensor  # (B, S) bool: key is a real (non-padded) frame token
    frame_ids: torch.Tensor  # (S,) frame index of each past token
    hidden: torch.Tensor  # (B, S, D) past hidden states at the input of block ``past_layers``
    context: torch.Tensor | None  # (B, 1, D) context token m (contextvla mode), else None
    context_valid: torch.Tensor | None  # (B, 1) bool: the sample had at least one valid past frame

    def tokens(self) -> Tokens:
        return Tokens(torch.full_like(self.frame_ids, VISUAL), self.frame_ids, self.valid)


@dataclass
class Prefix:
    """What the decoder heads consume."""

    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per backbone layer: keys/values a suffix may attend to
    valid: list[torch.Tensor]  # per layer: (B, S_i) bool key validity
    hidden: torch.Tensor  # (B, L, D) final-normed hidden states of the last layer's [m?, current frame, text]
    hidden_valid: torch.Tensor  # (B, L) bool
    kinds: torch.Tensor  # (L,) CONTEXT / VISUAL / TEXT of ``hidden``
    next_position: torch.Tensor  # (B,) position id of the first suffix token
    layer_lengths: list[int]  # sequence length processed by each layer (past + current stream)


# ----------------------------------------------------------------------------------------------
# the two halves (cacheable modes) and the joint pass
# ----------------------------------------------------------------------------------------------
def encode_past(backbone: nn.Module, cfg: ContextVLAConfig, past_embeds: torch.Tensor,
                past_pad: torch.Tensor, checkpoint: bool = False) -> PastCache:
    """Run past frames through blocks 0..past_layers-1 on their own.

    past_embeds: (B, T-1, V*P, D) image tokens of the past frames, oldest first.
    past_pad: (B, T-1) bool, True for padded history frames.
    Only for modes whose past never sees the present (``past_is_cacheable``).
    """
    native = native_attention(backbone)
    if not past_is_cacheable(cfg, native):
        raise ValueError(f"mode={cfg.mode!r} on a backbone with {native} attention: the past frames attend to the "
                         "current frame and the text, so they cannot be computed apart (use context.encode)")
    b, f, n_tok, _ = past_embeds.shape
    h = past_embeds.reshape(b, f * n_tok, -1)
    toks = _past_tokens(cfg, past_pad)
    cos, sin = backbone.rotary(h, backbone.visual_positions(b, 0, f * n_tok, h.device))
    masks: dict[str, torch.Tensor] = {}
    kv = []
    for i, layer in enumerate(backbone.layers[: cfg.past_layers]):
        rule = block_rule(cfg, i)
        if rule not in masks:
            masks[rule] = attention_mask(rule, native, toks, len(toks))
        h, k, v = _block(layer, h, cos, sin, masks[rule], None, checkpoint)
        kv.append((k, v))
    context = context_valid = None
    if cfg.mode_spec.context_token:
        context, context_valid = _pool(h, toks.valid)
    return PastCache(kv=kv, valid=toks.valid, frame_ids=toks.frame, hidden=h, context=context,
                     context_valid=context_valid)


def encode_current(backbone: nn.Module, cfg: ContextVLAConfig, past: PastCache | None,
                   current_embeds: torch.Tensor, text_embeds: torch.Tensor,
                   text_valid: torch.Tensor, checkpoint: bool = False) -> Prefix:
    """Run [current frame, text] through all blocks, attending to ``past`` below ``past_layers``
    and to the context token from block n on.

    current_embeds: (B, V*P, D); text_embeds: (B, L, D); text_valid: (B, L) bool.
    """
    b, n_vis, _ = current_embeds.shape
    start = current_slot(cfg)
    h = torch.cat([current_embeds, text_embeds.to(current_embeds.dtype)], dim=1)
    pos = torch.cat([backbone.visual_positions(b, start, n_vis, h.device),
                     backbone.text_positions(start + n_vis, text_valid)], dim=-1)
    toks = _current_tokens(cfg, n_vis, text_valid)
    return _run(backbone, cfg, h, pos, toks, past, 0, backbone.next_position(start + n_vis, text_valid), checkpoint)


def encode_joint(backbone: nn.Module, cfg: ContextVLAConfig, embeds: torch.Tensor, frame_pad: torch.Tensor,
                 text_embeds: torch.Tensor, text_valid: torch.Tensor, checkpoint: bool = False) -> Prefix:
    """All frames, the current one and the text as ONE sequence through the blocks (what a mode
    whose past sees the present needs; for every other mode it equals the split).

    embeds: (B, T, V*P, D) image tokens, oldest first; frame_pad: (B, T) bool.
    """
    b, t, n_tok, _ = embeds.shape
    if t != cfg.num_frames or cfg.past_layers == 0:
        raise ValueError(f"encode_joint needs the {cfg.num_frames}-frame window of a mode with past frames "
                         f"(mode={cfg.mode!r}), got {t} frames")
    n_past = (t - 1) * n_tok
    start = current_slot(cfg)
    h = torch.cat([embeds.reshape(b, t * n_tok, -1), text_embeds.to(embeds.dtype)], dim=1)
    pos = torch.cat([backbone.visual_positions(b, 0, t * n_tok, h.device),
                     backbone.text_positions(start + n_tok, text_valid)], dim=-1)
    toks = _past_tokens(cfg, frame_pad[:, :-1]) + _current_tokens(cfg, n_tok, text_valid)
    return _run(backbone, cfg, h, pos, toks, None, n_past, backbone.next_position(start + n_tok, text_valid),
                checkpoint)


def _run(backbone: nn.Module, cfg: ContextVLAConfig, h: torch.Tensor, pos: torch.Tensor, toks: Tokens,
         past: PastCache | None, own_past: int, next_position: torch.Tensor, checkpoint: bool) -> Prefix:
    """The block loop. The stream ``h`` (tokens ``toks``, positions ``pos``) starts with ``own_past``
    past tokens (joint pass), or attends to ``past``'s cached keys (split), below ``past_layers``;
    at block ``past_layers`` < N the past leaves (``contextvla`` keeps its mean as ``m``)."""
    native = native_attention(backbone)
    b = h.shape[0]
    n_past_keys = 0 if past is None else past.valid.shape[1]
    kv, valid, lengths = [], [], []
    mask = cos = sin = key_tokens = rule_of_mask = None
    for i, layer in enumerate(backbone.layers):
        if i == cfg.past_layers and (past is not None or own_past):
            if own_past:
                context, context_valid = _pool(h[:, :own_past], toks.valid[:, :own_past])
                h, pos, toks, own_past = h[:, own_past:], pos[..., own_past:], toks[own_past:], 0
            else:
                context, context_valid = past.context, past.context_valid
            past, n_past_keys = None, 0
            if cfg.mode_spec.context_token:
                h = torch.cat([context.to(h.dtype), h], dim=1)
                pos = torch.cat([backbone.visual_positions(b, current_slot(cfg) - 1, 1, h.device), pos], dim=-1)
                toks = _context_token(cfg, context_valid) + toks
            mask = cos = None  # the layout changed
        rule = block_rule(cfg, i)
        if cos is None:
            cos, sin = backbone.rotary(h, pos)
        if mask is None or rule != rule_of_mask:
            key_tokens = toks if past is None else past.tokens() + toks
            mask, rule_of_mask = attention_mask(rule, native, key_tokens, len(toks)), rule
        h, k, v = _block(layer, h, cos, sin, mask, past.kv[i] if past is not None else None, checkpoint)
        kv.append((k, v))
        valid.append(decoder_keys(cfg, key_tokens))
        lengths.append(n_past_keys + h.shape[1])
    h, toks = h[:, own_past:], toks[own_past:]  # a joint pass with no compression keeps the past to the end
    return Prefix(kv=kv, valid=valid, hidden=backbone.final_norm(h), hidden_valid=toks.valid, kinds=toks.kind,
                  next_position=next_position, layer_lengths=lengths)


def _block(layer: nn.Module, h: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, mask: torch.Tensor,
           past_kv: tuple[torch.Tensor, torch.Tensor] | None, checkpoint: bool):
    """One backbone block (a ``blocks.DecoderBlock`` call); keys/values of ``past_kv`` (if any) are
    prepended. Returns (h, k, v) with k, v the keys/values this layer attended over (past + own)."""

    def run(h):
        h, (k, v), _ = layer(h, cos, sin, mask, (past_kv,) if past_kv is not None else ())
        return h, k, v

    if checkpoint and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(run, h, use_reentrant=False)
    return run(h)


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
    """The uncached prefix: images (B, T, V, 3, H, W), frame_pad (B, T), text (B, L): the four
    stages of ``plan(backbone, cfg)`` in order.

    ``checkpoint``: recompute each block in the backward pass (gradient checkpointing)."""
    how = plan(backbone, cfg)
    if how.path == CURRENT:
        images, frame_pad = images[:, -1:], frame_pad[:, -1:]
    feats = embed_window(backbone, cfg, how, images)
    past = None
    if how.path in (SPLIT, MEMORY):
        past = prepare_past(backbone, cfg, how, feats[:, :-1], frame_pad[:, :-1], checkpoint)
    current = current_tokens(backbone, cfg, how, feats[:, -1], past, checkpoint)
    return encode_call(backbone, cfg, how, current, past, backbone.embed_text(text_ids), text_valid,
                       window=feats, frame_pad=frame_pad, checkpoint=checkpoint)


def embed_window(backbone: nn.Module, cfg: ContextVLAConfig, how: Plan, images: torch.Tensor) -> torch.Tensor:
    """Stage 1, each frame on its own (computed once per frame): (B, T, V, 3, H, W) -> (B, T, V*P, D)
    image tokens, or for the ``memory`` path the vision features before the first space-time layer."""
    if how.path == MEMORY:
        return memory_features(backbone, cfg, images)
    return embed_frames(backbone, images)


def prepare_past(backbone: nn.Module, cfg: ContextVLAConfig, how: Plan, past: torch.Tensor, past_pad: torch.Tensor,
                 checkpoint: bool = False):
    """Stage 2, before the current frame exists (``split`` and ``memory`` paths): the past frames'
    stage-1 output (B, T-1, V*P, D) and pad flags (B, T-1) -> a ``PastCache`` (``split``) or the
    vision tower's ``TemporalCache`` (``memory``), reusable across control steps."""
    if how.path == MEMORY:
        return memory_past(backbone, cfg, past, past_pad, checkpoint=checkpoint)
    if how.path == SPLIT:
        return encode_past(backbone, cfg, past, past_pad, checkpoint)
    raise ValueError(f"mode={cfg.mode!r}: the {how.path} path has no past to prepare apart from the call")


def current_tokens(backbone: nn.Module, cfg: ContextVLAConfig, how: Plan, current: torch.Tensor, past,
                   checkpoint: bool = False) -> torch.Tensor:
    """Stage 3: the current frame's image tokens (B, V*P, D) for the VLM; the ``memory`` path runs the
    rest of the vision tower on its stage-1 features, attending to ``past``."""
    if how.path == MEMORY:
        return memory_current(backbone, cfg, past, current, checkpoint=checkpoint)
    return current


def encode_call(backbone: nn.Module, cfg: ContextVLAConfig, how: Plan, current: torch.Tensor, past,
                text_embeds: torch.Tensor, text_valid: torch.Tensor, *, window: torch.Tensor | None = None,
                frame_pad: torch.Tensor | None = None, checkpoint: bool = False) -> Prefix:
    """Stage 4, the VLM blocks: the current frame's tokens (B, V*P, D) and the text, attending to the
    ``split`` path's ``PastCache``; the ``joint`` path runs the whole ``window`` (B, T, V*P, D) with
    ``frame_pad`` (B, T) as one sequence instead."""
    if how.path == JOINT:
        return encode_joint(backbone, cfg, window, frame_pad, text_embeds, text_valid, checkpoint)
    return encode_current(backbone, cfg, past if how.path == SPLIT else None, current, text_embeds, text_valid,
                          checkpoint)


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
            before = ((pk, pv),) if past_suffix is None else ((pk, pv), past_suffix[i])
            h, _, (k, v) = layer(h, cos, sin, mask, before)  # a blocks.DecoderBlock
            return h, k, v

        if checkpoint and torch.is_grad_enabled():
            h, k, v = torch.utils.checkpoint.checkpoint(step, h, use_reentrant=False)
        else:
            h, k, v = step(h)
        new_kv.append((k, v))
    return h, new_kv
