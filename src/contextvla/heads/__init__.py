"""Action decoders. Each consumes the ``context.Prefix`` and exposes the same four methods:

- ``prompts(tasks, state) -> list[str]``: the text the backbone reads (pi0: the instruction;
  pi0-FAST also writes the discretized state into it);
- ``loss(backbone, prefix, state, actions, mask, noise=None, t=None, checkpoint=False)``;
- ``predict(backbone, prefix, state, noise=None) -> (B, H, max_action_dim)`` normalized actions.
"""

from __future__ import annotations

from torch import nn

from ..config import ContextVLAConfig


def build_head(cfg: ContextVLAConfig) -> nn.Module:
    if cfg.action_head == "flow":
        from .flow import FlowHead

        return FlowHead(cfg)
    raise ValueError(f"action_head={cfg.action_head!r} is not available (known: 'flow')")
