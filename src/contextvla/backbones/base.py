"""The interface every VLM backbone implements (``VLMBackbone``), with its capabilities declared.

What ``context.py`` and the heads use of a Hugging Face ``*ForConditionalGeneration`` VLM
(``self.vlm``): the decoder blocks run one by one (``layers``, ``rotary``, ``final_norm``, see
``blocks.py``), the embeddings and the position layout. Declared as class attributes, never probed:

=======================  ======================================================================
``name``                 the registry key, ``BackboneConfig.family``
``native_attention``     the family's own attention over its prefix (images + text):
                         ``"bidirectional"`` (PaliGemma / pi0) or ``"causal"`` (Qwen2.5-VL);
                         ``context.py`` applies it wherever a mode keeps the backbone's own rule
``supports_memory``      the vision tower has MEM's space-time layers (``mode="mem"``:
                         ``memory_features`` / ``memory_past`` / ``memory_current``); the
                         registry lists the same as the trait ``"vision_memory"``
=======================  ======================================================================

Abstract: ``build`` (from a policy config), ``embed_images``, ``visual_positions`` and
``text_positions``. With a default: ``embed_text``, ``rotary`` (1-D RoPE; Qwen2.5-VL overrides it
for mRoPE), ``next_position`` (the first suffix position after the text), ``truncate`` (keep the
first blocks, the DiT head's backbone) and the three memory functions (which refuse unless
``supports_memory``).
"""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import nn

from .blocks import as_blocks

if TYPE_CHECKING:
    from ..config import ContextVLAConfig

NATIVE_ATTENTION = ("bidirectional", "causal")  # what a backbone may declare as its own prefix rule


class VLMBackbone(nn.Module, metaclass=ABCMeta):
    name: ClassVar[str]
    native_attention: ClassVar[str]
    supports_memory: ClassVar[bool] = False
    vlm: nn.Module

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        rule = cls.__dict__.get("native_attention")
        if rule is not None and rule not in NATIVE_ATTENTION:
            raise TypeError(f"{cls.__name__}.native_attention={rule!r}: a backbone must declare its own "
                            f"prefix attention, one of {NATIVE_ATTENTION}")

    @classmethod
    @abstractmethod
    def build(cls, cfg: ContextVLAConfig, load_pretrained: bool = True) -> VLMBackbone:
        """The backbone of a policy config (``load_pretrained=False``: skip ``backbone.pretrained``)."""

    def _blocks(self) -> None:
        """Adapters call this once their ``vlm`` exists: the decoder layers become DecoderBlocks."""
        as_blocks(self.language_model.layers)

    # ------------------------------------------------------------------------------------------
    # parts
    # ------------------------------------------------------------------------------------------
    @property
    def language_model(self) -> nn.Module:
        return self.vlm.model.language_model

    @property
    def layers(self) -> nn.ModuleList:
        return self.language_model.layers

    @property
    def num_layers(self) -> int:
        return len(self.layers)

    @property
    def hidden_size(self) -> int:
        return self.vlm.config.text_config.hidden_size

    @property
    def lm_head(self) -> nn.Module:
        return self.vlm.lm_head

    def truncate(self, keep: int) -> None:
        """Keep the first ``keep`` decoder blocks (the DiT head's truncated backbone)."""
        self.language_model.layers = self.language_model.layers[:keep]

    # ------------------------------------------------------------------------------------------
    # pure functions
    # ------------------------------------------------------------------------------------------
    @abstractmethod
    def embed_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, P, D) image tokens in the language model's dtype."""

    def embed_text(self, ids: torch.Tensor) -> torch.Tensor:
        return self.language_model.embed_tokens(ids)

    @abstractmethod
    def visual_positions(self, batch: int, start: int, count: int, device: torch.device) -> torch.Tensor:
        """Position ids of ``count`` consecutive visual tokens from slot ``start`` (sequence last)."""

    @abstractmethod
    def text_positions(self, start: int, valid: torch.Tensor) -> torch.Tensor:
        """Position ids of the text (B, L) following the visual slots that end at ``start``."""

    def next_position(self, start: int, valid: torch.Tensor) -> torch.Tensor:
        """(B,) position of the first suffix token after the text that starts at slot ``start``."""
        return start + valid.long().sum(dim=1)

    def rotary(self, h: torch.Tensor, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.language_model.rotary_emb(h, positions)

    def final_norm(self, h: torch.Tensor) -> torch.Tensor:
        return self.language_model.norm(h)

    # ------------------------------------------------------------------------------------------
    # MEM video memory (mode="mem"), for backbones with ``supports_memory``
    # ------------------------------------------------------------------------------------------
    def _no_memory(self) -> ValueError:
        return ValueError(f"mode='mem' needs a backbone with a SigLIP vision tower (PaliGemma); "
                          f"{type(self).__name__} has no space-time vision layers")

    def memory_features(self, pixels: torch.Tensor, temporal: list[int]) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, P, Dv): the tower up to its first space-time layer (per frame)."""
        raise self._no_memory()

    def memory_past(self, feats: torch.Tensor, past_pad: torch.Tensor, temporal: list[int],
                    checkpoint: bool = False) -> Any:
        """(N, S, P, Dv) past-frame features -> their keys/values at every space-time layer."""
        raise self._no_memory()

    def memory_current(self, feat: torch.Tensor, past: Any, temporal: list[int],
                       checkpoint: bool = False) -> torch.Tensor:
        """(N, P, Dv) current-frame features -> (N, P', D) image tokens attending to ``past``."""
        raise self._no_memory()
