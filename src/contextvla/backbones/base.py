"""What every backbone adapter shares: the parts of a Hugging Face ``*ForConditionalGeneration``
VLM (``self.vlm``) that the context module and the heads use. Adapters add ``embed_images`` and
the position hooks (``visual_positions``, ``text_positions``), declare ``native_attention``, and
override ``rotary`` when the family's RoPE needs it."""

from __future__ import annotations

import torch
from torch import nn

from .blocks import as_blocks


class VLMBackbone(nn.Module):
    vlm: nn.Module
    # The family's own attention over its prefix (images + text): "bidirectional" or "causal".
    # ``context.py`` applies it wherever a mode keeps the backbone's own rule (see context.BLOCK_RULES).
    native_attention: str

    def _blocks(self) -> None:
        """Adapters call this once their ``vlm`` exists: the decoder layers become DecoderBlocks."""
        as_blocks(self.language_model.layers)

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

    def embed_text(self, ids: torch.Tensor) -> torch.Tensor:
        return self.language_model.embed_tokens(ids)

    def rotary(self, h: torch.Tensor, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.language_model.rotary_emb(h, positions)

    def final_norm(self, h: torch.Tensor) -> torch.Tensor:
        return self.language_model.norm(h)
