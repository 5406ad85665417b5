"""The interface every action head implements (``ActionHead``), with its capabilities declared.

A head consumes the ``context.Prefix`` (per-layer keys/values and final hidden states of
``[m?, current frame, text]``) and decodes an action chunk; it keeps no episode state, so several
robots can share one policy. What the policy, the deployment wrappers, the server and the loaders
need to know about a head is declared here as class attributes (defaults on this class, overridden
by the heads that have the capability), never probed at run time:

========================  =====================================================================
``name``                  the registry key, ``ContextVLAConfig.action_head``
``supports_rtc``          ``predict`` takes ``guide=`` (real-time chunking, ``heads/rtc.py``)
``rtc_unsupported``       why not, when ``supports_rtc`` is False (shown in every refusal)
``uses_hold``             ``predict`` takes ``hold=`` (the last executed action, a decode fallback)
``batch_keys``            batch entries passed on to ``loss`` / ``predict`` as keyword arguments
``reads_lm_head``         decodes with the backbone's ``lm_head`` (checkpoint loaders keep it)
========================  =====================================================================

and as methods with a default: ``attach(backbone)`` (once, after construction), ``save_assets``
/ ``checkpoint_overrides`` (files travelling with a checkpoint, e.g. the FAST tokenizer),
``suffix_layers`` (the blocks it runs layer by layer against the prefix) and ``lora_module`` (the
action expert LoRA's ``expert`` part adapts). ``prompts``, ``loss`` and ``predict`` are abstract.
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

if TYPE_CHECKING:
    from ..config import ContextVLAConfig
    from ..context import Prefix

NO_FLOW = "the head has no flow to guide"  # the default reason a head offers no real-time chunking


def per_sample(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)`` for one vector per sample, ``x`` (B, D). In eval mode every row is computed as a batch
    of one, so a sample's answer does not depend on how many samples share its call: a GEMM takes its
    kernel by shape (MKL: another one for 1-3 rows than for >= 4; cuBLAS likewise), so a (B, D) product
    rounds row i differently at B = 1 and B = 8. The server's batching relies on it: a robot's batched
    chunk is bitwise its one-by-one chunk (``tests/test_serve_batching.py``). Projections of token
    sequences (B, L, D) already take one kernel for every B. Training computes the batch at once."""
    if layer.training or x.ndim != 2 or x.shape[0] == 1:
        return layer(x)
    return torch.cat([layer(row) for row in x.split(1)])


class ActionHead(nn.Module, metaclass=ABCMeta):
    """Base class of the action decoders (``heads/flow.py``, ``fast.py``, ``dit.py``)."""

    name: ClassVar[str]
    supports_rtc: ClassVar[bool] = False
    rtc_unsupported: ClassVar[str] = NO_FLOW
    uses_hold: ClassVar[bool] = False
    batch_keys: ClassVar[tuple[str, ...]] = ()
    reads_lm_head: ClassVar[bool] = False

    def __init__(self, cfg: ContextVLAConfig):
        super().__init__()
        self.cfg = cfg

    # ------------------------------------------------------------------------------------------
    # what every head implements
    # ------------------------------------------------------------------------------------------
    @abstractmethod
    def prompts(self, tasks: list[str], state: torch.Tensor) -> list[str]:
        """The text the backbone reads per sample (pi0: the instruction; pi0-FAST adds the state)."""

    @abstractmethod
    def loss(self, backbone: nn.Module, prefix: Prefix, state: torch.Tensor, actions: torch.Tensor,
             mask: torch.Tensor, noise: torch.Tensor | None = None, t: torch.Tensor | None = None,
             checkpoint: bool = False, **head_inputs: Any) -> torch.Tensor:
        """Scalar training loss. ``actions`` / ``mask`` (B, H, max_action_dim), normalized; ``mask`` is 1
        on real (step, dim) entries. ``head_inputs``: the ``batch_keys`` entries present in the batch."""

    @abstractmethod
    def predict(self, backbone: nn.Module, prefix: Prefix, state: torch.Tensor, noise: torch.Tensor | None = None,
                **head_inputs: Any) -> torch.Tensor:
        """Normalized actions (B, H, max_action_dim). The same ``noise`` gives the same actions.
        ``head_inputs``: ``batch_keys`` entries, ``guide`` (``supports_rtc``), ``hold`` (``uses_hold``)."""

    # ------------------------------------------------------------------------------------------
    # optional hooks (defaults: nothing to do)
    # ------------------------------------------------------------------------------------------
    def attach(self, backbone: nn.Module) -> None:
        """Called once by the policy with its backbone (DiT: truncate and freeze; FAST: check the logits)."""

    def save_assets(self, directory: str | Path) -> None:
        """Files saved next to the weights (FAST: its tokenizer); found again by ``checkpoint_overrides``."""

    @classmethod
    def checkpoint_overrides(cls, cfg: ContextVLAConfig, directory: str | Path) -> dict[str, Any]:
        """Config fields that must point into a checkpoint directory to rebuild this head from it."""
        return {}

    def suffix_layers(self, backbone: nn.Module) -> nn.ModuleList | None:
        """The decoder blocks this head runs layer by layer against the prefix (``context.run_suffix``),
        or None when it reads the prefix otherwise (DiT: cross-attention to the final hidden states)."""
        return None

    def lora_module(self) -> nn.Module | None:
        """The action expert a LoRA ``expert`` part adapts (None: this head has none)."""
        return None

    # ------------------------------------------------------------------------------------------
    @classmethod
    def require_rtc(cls, what: str = "real-time chunking (rtc=...)") -> None:
        """Raise the one refusal message when this head offers no real-time chunking."""
        if not cls.supports_rtc:
            raise ValueError(f"{what} is not available for action_head={cls.name!r}: {cls.rtc_unsupported}")
