"""Attention probabilities of the model's own block calls, and the share of them that lands on ``m``.

The model attends with SDPA (``backbones/blocks.attend``) and returns no weights. Nothing in the
model is changed to get them: every backbone and action-expert block is one ``DecoderBlock``
module call (docs/CONTRACTS.md, "Decoder blocks"), so :func:`record_blocks` registers a forward
hook on each block for the duration of a ``with`` statement (removed on exit, also on error) and
records exactly what the block was called with -- its input hidden states, RoPE ``cos``/``sin``,
the boolean mask that ``context.py`` built, the keys/values it attended over -- and what it
returned. :func:`probabilities` then recomputes the block's queries with the block's own
``blocks.project`` and applies the softmax SDPA applies:
``softmax(q k^T * scale, masked to -inf where the mask is False)`` with grouped kv heads repeated
as ``enable_gqa`` repeats them (query head h reads kv head h // (H / KV)). Consequences, tested in
``tests/test_inspect.py``: each row sums to 1 over its attendable keys, a masked key gets exactly
0, and ``probabilities @ values`` (:func:`weighted_values`) reproduces the block's attention output
(and, through ``blocks.finish``, the block's output) to float rounding.

:class:`ContextAttention` accumulates, per block >= n and per head, the mean probability that
queries of three kinds put on the ``m`` key: ``current`` (the current frame's visual tokens),
``text`` (the valid instruction tokens) and ``action`` (the action head's suffix queries at that
layer: the flow expert's state + action tokens at every denoising step, or FAST's decoded tokens;
none for the DiT head, whose action tokens cross-attend to the final features only). Next to each
it keeps the uniform share: the mean over the same queries of 1 / (number of keys that query may
attend), the value a query spreading its attention evenly would give ``m``. A window whose past
is entirely padding has no ``m`` to attend to; it is left out and counted. ``mode="drop"`` has no
``m`` in its layout at all: the mass is 0 there by definition (its windows are counted as usual).
"""

from __future__ import annotations

import inspect as _pyinspect
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..backbones import blocks
from ..context import CONTEXT, TEXT, VISUAL, Prefix

PREFIX_KINDS = ("current", "text")
SUFFIX_KINDS = ("action",)
KINDS = PREFIX_KINDS + SUFFIX_KINDS


@dataclass
class BlockCall:
    """One recorded ``DecoderBlock`` call: its inputs and outputs exactly as the model passed them."""

    layer: int  # index of the block in the recorded list (backbone layer i, or expert layer i)
    block: nn.Module
    h: torch.Tensor  # (B, L, D) input hidden states
    cos: torch.Tensor
    sin: torch.Tensor
    mask: torch.Tensor  # (B, L, S) bool, True = may attend
    keys: torch.Tensor  # (B, KV, S, d) the keys attended over (earlier streams + own), post-RoPE
    values: torch.Tensor  # (B, KV, S, d)
    out: torch.Tensor  # (B, L, D) the block's output hidden states


_FORWARD = _pyinspect.signature(blocks.DecoderBlock.forward)


@contextmanager
def record_blocks(layers: Sequence[nn.Module] | None) -> Iterator[list[BlockCall]]:
    """Record every call of ``layers`` (``DecoderBlock``s) inside the ``with`` block, in call order.

    ``layers=None`` records nothing (an action head without per-layer attention). The hooks only
    read; they are removed when the block exits."""
    calls: list[BlockCall] = []
    handles = []
    layers = list(layers or [])
    for i, layer in enumerate(layers):
        if not isinstance(layer, blocks.DecoderBlock):
            raise TypeError(f"layer {i} is a {type(layer).__name__}, not a blocks.DecoderBlock: its attention "
                            "cannot be recomputed")

        def hook(module, args, kwargs, output, i=i):
            bound = _FORWARD.bind(module, *args, **kwargs)
            bound.apply_defaults()
            a = bound.arguments
            _, (keys, values), _ = output
            calls.append(BlockCall(layer=i, block=module, h=a["h"], cos=a["cos"], sin=a["sin"], mask=a["mask"],
                                   keys=keys, values=values, out=output[0]))

        handles.append(layer.register_forward_hook(hook, with_kwargs=True))
    try:
        yield calls
    finally:
        for h in handles:
            h.remove()


def probabilities(q: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, H, Lq, S) float32 attention probabilities of queries ``q`` (B, H, Lq, d) over ``keys``
    (B, KV, S, d) under ``mask`` (B, Lq, S), as ``blocks.attend`` computes them."""
    heads, kv_heads = q.shape[1], keys.shape[1]
    if heads % kv_heads:
        raise ValueError(f"{heads} query heads do not group over {kv_heads} kv heads")
    k = keys.to(q.dtype).repeat_interleave(heads // kv_heads, dim=1)
    scores = torch.matmul(q.float(), k.float().transpose(-1, -2)) * scale
    scores = scores.masked_fill(~mask[:, None], float("-inf"))
    return torch.softmax(scores, dim=-1)


@torch.no_grad()
def call_probabilities(call: BlockCall) -> torch.Tensor:
    """The probabilities of a recorded block call (queries recomputed with the block's ``project``)."""
    q, _, _ = blocks.project(call.block, call.h, call.cos, call.sin)
    return probabilities(q, call.keys, call.mask, blocks.scale_of(call.block))


def weighted_values(probs: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``probs @ values`` laid out as ``blocks.attend`` returns it: (B, Lq, H * d)."""
    heads, kv_heads = probs.shape[1], values.shape[1]
    v = values.float().repeat_interleave(heads // kv_heads, dim=1)
    out = torch.matmul(probs, v)
    return out.transpose(1, 2).reshape(probs.shape[0], probs.shape[2], -1)


def stream_calls(calls: Sequence[BlockCall], num_layers: int) -> list[BlockCall]:
    """Per backbone layer, the call of the current stream (``[m?, current frame, text]`` from block n).

    Below n the past frames' own calls (``encode_past``) come first; the stream's call is the last
    one recorded for each layer."""
    last: dict[int, BlockCall] = {}
    for c in calls:
        last[c.layer] = c
    missing = [i for i in range(num_layers) if i not in last]
    if missing:
        raise RuntimeError(f"no recorded call for backbone layers {missing}")
    return [last[i] for i in range(num_layers)]


def context_column(prefix: Prefix) -> int | None:
    """Index of ``m`` among the keys of a block >= n (None: the layout has no context token)."""
    idx = (prefix.kinds == CONTEXT).nonzero().flatten().tolist()
    if len(idx) > 1:
        raise RuntimeError(f"{len(idx)} context tokens in the prefix layout")
    return idx[0] if idx else None


def prefix_query_groups(prefix: Prefix) -> dict[str, torch.Tensor]:
    """(B, L) bool selections of the stream's queries: current-frame visual tokens, valid text tokens."""
    valid = prefix.hidden_valid
    return {"current": (prefix.kinds == VISUAL)[None] & valid, "text": (prefix.kinds == TEXT)[None] & valid}


class ContextAttention:
    """Sums of the probability on ``m`` per (block >= n, head, query kind), and of the uniform shares.

    ``add`` takes one window's recorded calls; :meth:`merge` adds another accumulator (per-episode
    workers); :meth:`summary` gives the means. Windows whose ``has_past`` is False are counted in
    ``windows_without_past`` and add nothing."""

    def __init__(self, num_layers: int, compress_layer: int, prefix_heads: int, suffix_heads: int | None):
        self.num_layers, self.compress_layer = num_layers, compress_layer
        self.prefix_heads, self.suffix_heads = prefix_heads, suffix_heads
        self.mass = {"current": np.zeros((num_layers, prefix_heads)), "text": np.zeros((num_layers, prefix_heads)),
                     "action": np.zeros((num_layers, suffix_heads or 0))}
        self.uniform = {k: np.zeros(num_layers) for k in KINDS}
        self.queries = {k: np.zeros(num_layers, dtype=np.int64) for k in KINDS}
        self.windows = 0
        self.windows_without_past = 0

    def _add(self, kind: str, layer: int, probs: torch.Tensor, mask: torch.Tensor, select: torch.Tensor,
             m_col: int | None) -> None:
        """probs (B, H, Lq, S), mask (B, Lq, S), select (B, Lq) bool: the queries of ``kind``."""
        n = int(select.sum())
        if n == 0:
            return
        if m_col is not None:
            on_m = probs[..., m_col].double()  # (B, H, Lq)
            self.mass[kind][layer] += (on_m * select[:, None]).sum(dim=(0, 2)).cpu().numpy()
        share = 1.0 / mask.sum(dim=-1).double()  # (B, Lq): every row allows at least itself
        self.uniform[kind][layer] += float((share * select).sum())
        self.queries[kind][layer] += n

    @torch.no_grad()
    def add(self, prefix: Prefix, prefix_calls: Sequence[BlockCall], suffix_calls: Sequence[BlockCall],
            has_past: torch.Tensor) -> None:
        """One batch of windows: ``prefix`` and the backbone calls that computed it, the action head's
        calls (one per layer per denoising / decoding step), ``has_past`` (B,) bool."""
        self.windows += int(has_past.numel())
        self.windows_without_past += int((~has_past).sum())
        if not bool(has_past.any()):
            return
        m_col = context_column(prefix)
        if m_col is not None and not torch.equal(prefix.valid[self.compress_layer][:, m_col].cpu(), has_past.cpu()):
            raise RuntimeError("the context token's validity differs from the windows' valid past frames")
        groups = {k: g & has_past[:, None] for k, g in prefix_query_groups(prefix).items()}
        for call in stream_calls(prefix_calls, self.num_layers)[self.compress_layer:]:
            if call.h.shape[1] != len(prefix.kinds):
                raise RuntimeError(f"block {call.layer}: stream of {call.h.shape[1]} tokens, the prefix layout "
                                   f"has {len(prefix.kinds)}")
            probs = call_probabilities(call)
            for kind in PREFIX_KINDS:
                self._add(kind, call.layer, probs, call.mask, groups[kind], m_col)
        for call in suffix_calls:
            if call.layer < self.compress_layer:
                continue
            probs = call_probabilities(call)
            select = has_past[:, None].expand(-1, call.h.shape[1])
            self._add("action", call.layer, probs, call.mask, select, m_col)

    def merge(self, other: ContextAttention) -> None:
        for k in KINDS:
            self.mass[k] += other.mass[k]
            self.uniform[k] += other.uniform[k]
            self.queries[k] += other.queries[k]
        self.windows += other.windows
        self.windows_without_past += other.windows_without_past

    def summary(self) -> dict[str, dict[str, dict[str, float | None]]]:
        """``{block: {head: {current, text, action, uniform_current, uniform_text, uniform_action}}}``
        (string keys, blocks >= n; None where no query of that kind was seen)."""
        out: dict[str, dict[str, dict[str, float | None]]] = {}
        heads = max(self.prefix_heads, self.suffix_heads or 0)
        for layer in range(self.compress_layer, self.num_layers):
            per_head = {}
            for head in range(heads):
                row: dict[str, float | None] = {}
                for kind in KINDS:
                    n = int(self.queries[kind][layer])
                    has_head = head < self.mass[kind].shape[1]
                    row[kind] = float(self.mass[kind][layer, head] / n) if (n and has_head) else None
                for kind in KINDS:
                    n = int(self.queries[kind][layer])
                    row[f"uniform_{kind}"] = float(self.uniform[kind][layer] / n) if n else None
                per_head[str(head)] = row
            out[str(layer)] = per_head
        return out

    def counts(self) -> dict[str, object]:
        return {"windows": self.windows, "windows_without_past": self.windows_without_past,
                "queries": {k: {str(i): int(self.queries[k][i]) for i in range(self.compress_layer, self.num_layers)}
                            for k in KINDS}}
