"""One policy call on one observation window, with every block call recorded.

:func:`trace_window` runs exactly what ``ContextVLAPolicy.predict_action_chunk`` runs --
``prepare_observation``, ``encode`` (``context.encode``), ``decode`` (the action head's
``predict``) -- with :func:`contextvla.inspect.attention.record_blocks` around the encoding (the
backbone's blocks) and around the decoding (the blocks the head runs per layer: the flow expert's,
or the backbone's own for FAST; none for the DiT). The policy is only read.

:func:`window_features` takes the probe's features from the recorded backbone calls:

- ``m``: the context token as the block-n stream receives it (the mean of the valid past frames'
  hidden states at the input of block n, ``context._pool``);
- ``current_block_n``: the mean of the current frame's hidden states at the input of block n
  (the same depth as ``m``);
- ``current_last_block``: the mean of the current frame's hidden states at the output of the last
  backbone block (before the final norm).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ..context import VISUAL, Prefix
from .attention import BlockCall, context_column, record_blocks, stream_calls

FEATURES = ("m", "current_block_n", "current_last_block")


@dataclass
class WindowTrace:
    prefix: Prefix
    prefix_calls: list[BlockCall]  # backbone calls of ``encode`` (past frames' below n, then the stream's)
    suffix_calls: list[BlockCall]  # the head's per-layer calls (every denoising / decoding step)
    has_past: torch.Tensor  # (B,) bool: at least one history frame is not padding (m exists)
    actions: torch.Tensor  # (B, H, action_dim) what the policy would output for this window


def suffix_layers(policy: Any) -> nn.ModuleList | None:
    """The blocks an action head runs layer by layer against the prefix (None: the DiT's cross-attention)."""
    return policy.head.suffix_layers(policy.backbone)


@torch.no_grad()
def trace_window(policy: Any, batch: Mapping[str, Any], noise: torch.Tensor | None = None) -> WindowTrace:
    """``batch``: a multi-frame policy batch (what ``policy.push_observation`` returns)."""
    obs = policy.prepare_observation(batch)
    with record_blocks(policy.backbone.layers) as prefix_calls:
        prefix = policy.encode(obs)
    with record_blocks(suffix_layers(policy)) as suffix_calls:
        actions = policy.decode(prefix, obs["state"], noise, **obs["head_inputs"])
    pad = obs["frame_pad"]
    has_past = (~pad[:, :-1]).any(dim=1) if pad.shape[1] > 1 else torch.zeros(pad.shape[0], dtype=torch.bool)
    return WindowTrace(prefix=prefix, prefix_calls=prefix_calls, suffix_calls=suffix_calls,
                       has_past=has_past.cpu(), actions=actions)


def window_features(trace: WindowTrace, compress_layer: int, num_layers: int) -> dict[str, torch.Tensor]:
    """{feature name: (B, D) float64} (see the module docstring); ``m`` only where the layout has one."""
    calls = stream_calls(trace.prefix_calls, num_layers)
    prefix = trace.prefix
    current = ((prefix.kinds == VISUAL)[None] & prefix.hidden_valid).to(torch.float64)  # (B, L)
    count = current.sum(dim=1, keepdim=True)

    def mean_current(h: torch.Tensor) -> torch.Tensor:
        return (h.double() * current[..., None]).sum(dim=1) / count

    at_n, last = calls[compress_layer], calls[num_layers - 1]
    out = {"current_block_n": mean_current(at_n.h), "current_last_block": mean_current(last.out)}
    m_col = context_column(prefix)
    if m_col is not None:
        out["m"] = at_n.h[:, m_col].double()
    return {k: v.cpu() for k, v in out.items()}
