"""PaliGemma (SigLIP + projector + Gemma) as a ContextVLA backbone.

The adapter wraps ``transformers``' ``PaliGemmaForConditionalGeneration`` and exposes what the
context module needs, as pure functions of their inputs:

- ``embed_images(pixels)``: (N, 3, H, W) in [0, 1] -> (N, P, D) projected image tokens
  (SigLIP expects [-1, 1]; like openpi we use the projector output without extra scaling).
- ``embed_text(ids)``: Gemma embeddings (Gemma's own sqrt(D) scaling).
- ``layers``, ``rotary(h, positions)``, ``final_norm``: the decoder run block by block with the
  masks and position ids the caller builds (see ``backbones/blocks.py``).
- ``visual_positions`` / ``text_positions``: position ids for the token layout (1-D here; a
  backbone with multimodal RoPE returns its own shape, with the sequence as the last dim).
- ``memory_features`` / ``memory_past`` / ``memory_current``: the SigLIP tower with MEM's
  space-time layers (``mode="mem"``, see ``backbones/siglip_memory.py``); the last one returns
  projected image tokens like ``embed_images``.
"""

from __future__ import annotations

import torch
from transformers import PaliGemmaConfig as HFPaliGemmaConfig
from transformers import PaliGemmaForConditionalGeneration

from ..config import BackboneConfig, ContextVLAConfig
from . import siglip_memory
from .base import VLMBackbone


def hf_config(cfg: BackboneConfig, image_size: int) -> HFPaliGemmaConfig:
    v, t = cfg.vision, cfg.text
    return HFPaliGemmaConfig(
        vision_config=dict(
            model_type="siglip_vision_model",
            hidden_size=v.hidden_size,
            intermediate_size=v.intermediate_size,
            num_hidden_layers=v.num_hidden_layers,
            num_attention_heads=v.num_attention_heads,
            patch_size=v.patch_size,
            image_size=image_size,
            projection_dim=t.hidden_size,
            vision_use_head=False,
        ),
        text_config=dict(
            model_type="gemma",
            hidden_size=t.hidden_size,
            intermediate_size=t.intermediate_size,
            num_hidden_layers=t.num_hidden_layers,
            num_attention_heads=t.num_attention_heads,
            num_key_value_heads=t.num_key_value_heads,
            head_dim=t.head_dim,
            rope_theta=t.rope_theta,
            rms_norm_eps=t.rms_norm_eps,
            vocab_size=cfg.vocab_size,
            hidden_activation="gelu_pytorch_tanh",
        ),
        image_token_index=cfg.vocab_size - 1 if cfg.vocab_size < 257152 else 257152,
        vocab_size=cfg.vocab_size,
        projection_dim=t.hidden_size,
        hidden_size=t.hidden_size,
    )


class PaliGemmaBackbone(VLMBackbone):
    name = "paligemma"
    native_attention = "bidirectional"  # PaliGemma's prefix-LM: images and text see each other (pi0: all prefix ar=0)
    supports_memory = True  # SigLIP with MEM's space-time layers (siglip_memory.py)

    @classmethod
    def build(cls, cfg: ContextVLAConfig, load_pretrained: bool = True) -> PaliGemmaBackbone:
        return cls(cfg.backbone, cfg.image_size[0], load_pretrained=load_pretrained)

    def __init__(self, cfg: BackboneConfig, image_size: int, load_pretrained: bool = True):
        super().__init__()
        self.cfg = cfg
        self.patch_grid = image_size // cfg.vision.patch_size  # SigLIP tokens per side (square images)
        if cfg.pretrained and load_pretrained:
            self.vlm = PaliGemmaForConditionalGeneration.from_pretrained(cfg.pretrained)
            self._check_dims(image_size)
        else:
            self.vlm = PaliGemmaForConditionalGeneration(hf_config(cfg, image_size))
        self.vlm.config.text_config.use_bidirectional_attention = False  # we always pass our own masks
        self._blocks()

    def _check_dims(self, image_size: int) -> None:
        got = self.vlm.config
        want = hf_config(self.cfg, image_size)
        for part in ("text_config", "vision_config"):
            for key in ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size"):
                a, b = getattr(getattr(got, part), key), getattr(getattr(want, part), key)
                if a != b:
                    raise ValueError(
                        f"checkpoint {self.cfg.pretrained!r}: {part}.{key}={a} but the config says {b}; "
                        "use the preset that matches the checkpoint"
                    )

    # --- parts ------------------------------------------------------------------------------
    # --- pure functions ---------------------------------------------------------------------
    def embed_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, P, D): SigLIP, then (``vision_pool`` > 1) the mean of each k x k
        block of its token grid, then the projector (with k = 1 exactly ``get_image_features``)."""
        model = self.vlm.model
        x = self._siglip_pixels(pixels)
        if self.cfg.vision_pool == 1:
            tokens = model.get_image_features(x).pooler_output
            return tokens.to(self.layers[0].self_attn.q_proj.weight.dtype)  # vision may stay fp32 under bf16
        return self._image_tokens(model.vision_tower(x).last_hidden_state)

    def _siglip_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        """[0, 1] -> SigLIP's [-1, 1], in the tower's dtype."""
        return (pixels * 2.0 - 1.0).to(self.vlm.model.vision_tower.embeddings.patch_embedding.weight.dtype)

    def _image_tokens(self, h: torch.Tensor) -> torch.Tensor:
        """SigLIP's output (N, gh * gw, C), row-major grid -> (``vision_pool`` > 1) the mean of each k x k
        block -> the projector, in the language model's dtype (vision may stay fp32 under bf16)."""
        k = self.cfg.vision_pool
        if k > 1:
            n, _, c = h.shape
            grid = h.transpose(1, 2).reshape(n, c, self.patch_grid, self.patch_grid)
            h = torch.nn.functional.avg_pool2d(grid, k).flatten(2).transpose(1, 2)
        return self.vlm.model.multi_modal_projector(h).to(self.layers[0].self_attn.q_proj.weight.dtype)

    def visual_positions(self, batch: int, start: int, count: int, device: torch.device) -> torch.Tensor:
        """Positions of ``count`` consecutive visual tokens starting at slot ``start``: (B, count)."""
        return torch.arange(start, start + count, device=device).expand(batch, count)

    def text_positions(self, start: int, valid: torch.Tensor) -> torch.Tensor:
        """Text tokens after slot ``start``; valid tokens get consecutive positions: (B, L)."""
        return start + torch.cumsum(valid.long(), dim=1) - 1 + (~valid).long()

    # --- MEM video memory (mode="mem"): pure functions over the SigLIP layers ----------------
    @property
    def vision_tower(self) -> torch.nn.Module:
        return self.vlm.model.vision_tower

    def memory_features(self, pixels: torch.Tensor, temporal: list[int]) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, P, Dv): the tower up to its first space-time layer (per frame)."""
        return siglip_memory.frame_features(self.vision_tower, self._siglip_pixels(pixels), temporal)

    def memory_past(self, feats: torch.Tensor, past_pad: torch.Tensor, temporal: list[int],
                    checkpoint: bool = False) -> siglip_memory.TemporalCache:
        """(N, S, P, Dv) past-frame features -> their keys/values at every space-time layer."""
        return siglip_memory.encode_past(self.vision_tower, feats, past_pad, temporal, checkpoint)

    def memory_current(self, feat: torch.Tensor, past: siglip_memory.TemporalCache | None, temporal: list[int],
                       checkpoint: bool = False) -> torch.Tensor:
        """(N, P, Dv) current-frame features -> (N, P', D) image tokens (pooled, projected), as ``embed_images``."""
        return self._image_tokens(siglip_memory.encode_current(self.vision_tower, feat, past, temporal, checkpoint))
