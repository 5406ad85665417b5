"""Qwen2.5-VL (window-attention ViT + patch merger + Qwen2 decoder with 3-D mRoPE) as a ContextVLA backbone.

The adapter wraps ``transformers``' ``Qwen2_5_VLForConditionalGeneration`` and offers the interface
of ``backbones/paligemma.py``, so ``context.py`` and the heads run on it unchanged:

- ``embed_images(pixels)``: (N, 3, H, W) in [0, 1] -> (N, P, D). Qwen's image processor steps
  without resizing (H and W must be multiples of ``patch_size * spatial_merge_size``, 28 for the
  real model): CLIP mean/std normalization, the still image repeated ``temporal_patch_size`` times,
  flattened into patches in merge-window order (``(N*gh*gw, 3*tp*p*p)``, the processor's
  ``pixel_values``), then the ViT with its window attention and the 2x2 merger.
  ``P = (H / (p*m)) * (W / (p*m))`` tokens per image, row-major over the merged grid.
- ``embed_text(ids)``: the decoder's embeddings (Qwen applies no scaling).
- ``layers``, ``rotary(h, positions)``, ``final_norm``, ``lm_head``. ``rotary`` takes (3, B, L)
  mRoPE positions (temporal, height, width) or (B, L) text-style positions (the same id in all
  three sections, e.g. a suffix's ``next_position + i``) and returns Qwen's cos/sin already
  recomposed per ``mrope_section`` into (B, L, head_dim), so ``blocks.project`` applies them with
  the standard rotate-half formula; Qwen2's q/k/v biases live in the projections it calls. (This
  is the installed ``transformers`` 5.x split; 4.x did the recomposition inside attention.)
- position hooks (the sequence is the LAST dim; ``context.py`` concatenates them on ``dim=-1``).

Position rule (Qwen's ``get_rope_index`` for a run of still images followed by text, computed
from a token's *slot* alone, so every token keeps one position in every layer). ``context.py``
lays visual tokens out as ``slot = image * P + p`` with ``image = frame * V + view`` (frame-major).
With ``gh x gw`` the merged grid and ``span = max(gh, gw)``::

    image i starts at  s_i = i * span                    (= max(position of image i-1) + 1)
    token p of image i (row r = p // gw, col c = p % gw) -> (t, h, w) = (s_i, s_i + r, s_i + c)
    text after k images: s = k * span; valid text token j -> (s + j, s + j, s + j)
    first suffix token (``next_position``): s + number of valid text tokens (text style)

The library's rule is the same (``get_vision_position_ids``: temporal index constant for a still
image, h/w grid indices, all offset by the running start; text continues after max + 1 in all
three sections); the tests check it against ``get_rope_index``. Unlike Qwen's chat template we put
no ``<|vision_start|>``/``<|vision_end|>`` text tokens between images, so image ``i + 1`` starts
right after image ``i``. After compression the context token takes the slot just before the
current frame (``visual_positions(b, start - 1, 1)``: the last past token's position), exactly as
for PaliGemma.
"""

from __future__ import annotations

import torch
from torch import nn
from transformers import Qwen2_5_VLConfig as HFQwen2_5_VLConfig
from transformers import Qwen2_5_VLForConditionalGeneration

from ..config import BackboneConfig, ContextVLAConfig
from .base import VLMBackbone

# Qwen2VLImageProcessor's defaults (OpenAI CLIP statistics).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
# Special ids of the real Qwen2.5-VL vocabulary; a small (test) vocabulary uses its top ids instead.
QWEN_SPECIAL_IDS = dict(image_token_id=151655, video_token_id=151656, vision_start_token_id=151652,
                        vision_end_token_id=151653)
QWEN_BOS_ID, QWEN_EOS_ID = 151643, 151645


def image_size_hw(image_size: int | tuple[int, int] | list[int]) -> tuple[int, int]:
    if isinstance(image_size, int):
        return image_size, image_size
    h, w = image_size
    return int(h), int(w)


def hf_config(cfg: BackboneConfig) -> HFQwen2_5_VLConfig:
    """The ``transformers`` config for our ``BackboneConfig`` (family ``qwen2_5_vl``)."""
    v, t = cfg.vision, cfg.text
    if cfg.vocab_size > max(QWEN_SPECIAL_IDS.values()):
        special = dict(QWEN_SPECIAL_IDS)
        bos, eos = QWEN_BOS_ID, QWEN_EOS_ID
    else:  # a small vocabulary: keep the library's placeholder ids inside it (only library-side tests use them)
        top = cfg.vocab_size - 1
        special = dict(image_token_id=top, video_token_id=top - 1, vision_start_token_id=top - 2,
                       vision_end_token_id=top - 3)
        bos = eos = None
    return HFQwen2_5_VLConfig(
        vision_config=dict(
            depth=v.num_hidden_layers,
            hidden_size=v.hidden_size,
            intermediate_size=v.intermediate_size,
            num_heads=v.num_attention_heads,
            patch_size=v.patch_size,
            spatial_merge_size=cfg.spatial_merge_size,
            temporal_patch_size=cfg.temporal_patch_size,
            window_size=cfg.window_size,
            fullatt_block_indexes=list(cfg.fullatt_block_indexes),
            out_hidden_size=t.hidden_size,
            hidden_act="silu",
        ),
        text_config=dict(
            vocab_size=cfg.vocab_size,
            hidden_size=t.hidden_size,
            intermediate_size=t.intermediate_size,
            num_hidden_layers=t.num_hidden_layers,
            num_attention_heads=t.num_attention_heads,
            num_key_value_heads=t.num_key_value_heads,
            rms_norm_eps=t.rms_norm_eps,
            hidden_act="silu",
            max_position_embeddings=128000,
            use_sliding_window=False,
            rope_parameters=dict(rope_type="default", rope_theta=t.rope_theta,
                                 mrope_section=list(cfg.mrope_section)),
            bos_token_id=bos,
            eos_token_id=eos,
        ),
        tie_word_embeddings=cfg.tie_word_embeddings,
        **special,
    )


class Qwen25VLBackbone(VLMBackbone):
    """``vlm``: the wrapped ``Qwen2_5_VLForConditionalGeneration`` (parameter names ``backbone.vlm.*``)."""

    name = "qwen2_5_vl"
    native_attention = "causal"  # a decoder-only LM: every token sees the tokens before it (images included)

    @classmethod
    def build(cls, cfg: ContextVLAConfig, load_pretrained: bool = True) -> Qwen25VLBackbone:
        return cls(cfg.backbone, cfg.image_size, load_pretrained=load_pretrained)

    def __init__(self, cfg: BackboneConfig, image_size: int | tuple[int, int], load_pretrained: bool = True):
        super().__init__()
        if cfg.family != "qwen2_5_vl":
            raise ValueError(f"Qwen25VLBackbone needs backbone.family='qwen2_5_vl', got {cfg.family!r}")
        self.cfg = cfg
        self.image_hw = image_size_hw(image_size)
        self.token_patch = cfg.vision.patch_size * cfg.spatial_merge_size
        h, w = self.image_hw
        if h % self.token_patch or w % self.token_patch:
            raise ValueError(f"image size {self.image_hw} is not a multiple of patch_size * spatial_merge_size = "
                             f"{self.token_patch} (Qwen2.5-VL: 28); resize the images")
        self.grid = (h // self.token_patch, w // self.token_patch)  # merged grid (gh, gw): LLM tokens per image
        self.tokens_per_image = self.grid[0] * self.grid[1]
        self.span = max(self.grid)  # positions one image occupies in the running start
        self.vlm = Qwen2_5_VLForConditionalGeneration(hf_config(cfg))
        self._blocks()
        self.register_buffer("pixel_mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        if cfg.pretrained and load_pretrained:
            from ..weights.qwen import load_checkpoint

            load_checkpoint(self, cfg.pretrained)

    # --- parts ------------------------------------------------------------------------------
    @property
    def visual(self) -> nn.Module:
        return self.vlm.model.visual

    # --- images -----------------------------------------------------------------------------
    def patchify(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3, H, W) in [0, 1] -> Qwen's ``pixel_values`` (N*gh*gw, 3*tp*p*p) and ``image_grid_thw`` (N, 3).

        Same as ``Qwen2VLImageProcessor`` with ``do_resize=False`` on images already scaled to [0, 1]."""
        n, c, h, w = pixels.shape
        if (h, w) != self.image_hw or c != 3:
            raise ValueError(f"images must be (N, 3, {self.image_hw[0]}, {self.image_hw[1]}), "
                             f"got {tuple(pixels.shape)}")
        p, m, tp = self.cfg.vision.patch_size, self.cfg.spatial_merge_size, self.cfg.temporal_patch_size
        x = (pixels.float() - self.pixel_mean) / self.pixel_std
        gh, gw = h // p, w // p
        x = x[:, None].expand(n, tp, c, h, w)  # a still image is repeated along time
        x = x.reshape(n, tp, c, gh // m, m, p, gw // m, m, p)
        x = x.permute(0, 3, 6, 4, 7, 2, 1, 5, 8)  # (n, gh/m, gw/m, m, m, c, tp, p, p): merge windows contiguous
        flat = x.reshape(n * gh * gw, c * tp * p * p)
        grid = torch.tensor([[1, gh, gw]], dtype=torch.long, device=pixels.device).expand(n, 3)
        return flat, grid

    def embed_images(self, pixels: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, P, D) merged image tokens (one ViT call; images do not see each other)."""
        flat, grid = self.patchify(pixels)
        dtype = self.visual.patch_embed.proj.weight.dtype
        tokens = self.visual(flat.to(dtype), grid_thw=grid).pooler_output
        return tokens.reshape(pixels.shape[0], self.tokens_per_image, -1)

    # --- text and decoder -------------------------------------------------------------------
    def rotary(self, h: torch.Tensor, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """positions (3, B, L) or (B, L) -> cos, sin (B, L, head_dim), mRoPE sections recomposed."""
        if positions.ndim == 2:
            positions = positions[None].expand(3, -1, -1)
        if positions.ndim != 3 or positions.shape[0] != 3:
            raise ValueError(f"Qwen2.5-VL positions must be (3, B, L) or (B, L), got {tuple(positions.shape)}")
        return self.language_model.rotary_emb(h, positions)

    # --- positions (see the module docstring) -----------------------------------------------
    def visual_positions(self, batch: int, start: int, count: int, device: torch.device) -> torch.Tensor:
        """mRoPE positions (3, B, count) of ``count`` consecutive visual slots from slot ``start``."""
        slot = torch.arange(start, start + count, device=device)
        image, p = slot // self.tokens_per_image, slot % self.tokens_per_image
        base = image * self.span
        pos = torch.stack([base, base + p // self.grid[1], base + p % self.grid[1]])
        return pos[:, None, :].expand(3, batch, count)

    def _text_start(self, start: int) -> int:
        if start % self.tokens_per_image:
            raise ValueError(f"text must start after a whole image: slot {start} is not a multiple of "
                             f"{self.tokens_per_image} tokens per image")
        return (start // self.tokens_per_image) * self.span

    def text_positions(self, start: int, valid: torch.Tensor) -> torch.Tensor:
        """Text after the images ending at slot ``start``: (3, B, L), valid tokens consecutive, the same
        id in all three sections (padding gets the next id; it is never attended to)."""
        pos = self._text_start(start) + torch.cumsum(valid.long(), dim=1) - 1 + (~valid).long()
        return pos[None].expand(3, -1, -1)

    def next_position(self, start: int, valid: torch.Tensor) -> torch.Tensor:
        """(B,) text-style position of the first token after the text of ``text_positions(start, valid)``."""
        return self._text_start(start) + valid.long().sum(dim=1)
