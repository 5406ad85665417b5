"""VLM backbones behind one interface (see ``paligemma.py``): ``build_backbone`` picks one by
``config.backbone.family``.

- ``"paligemma"``: ``PaliGemmaBackbone`` (SigLIP + Gemma, 1-D RoPE), ``backbones/paligemma.py``;
- ``"qwen2_5_vl"``: ``Qwen25VLBackbone`` (Qwen2.5-VL ViT + Qwen2, 3-D mRoPE), ``backbones/qwen2_5_vl.py``;
  the official ContextVLA checkpoint loads with ``backbones/qwen_checkpoint.py``.

Modules are imported lazily so ``from .backbones import blocks`` stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torch import nn

if TYPE_CHECKING:
    from ..config import ContextVLAConfig


def build_backbone(cfg: ContextVLAConfig, load_pretrained: bool = True) -> nn.Module:
    """The backbone of a policy config; ``load_pretrained=False`` skips ``backbone.pretrained``
    (random init, e.g. before loading a whole policy checkpoint)."""
    family = cfg.backbone.family
    if family == "paligemma":
        from .paligemma import PaliGemmaBackbone

        return PaliGemmaBackbone(cfg.backbone, cfg.image_size[0], load_pretrained=load_pretrained)
    if family == "qwen2_5_vl":
        from .qwen2_5_vl import Qwen25VLBackbone

        return Qwen25VLBackbone(cfg.backbone, cfg.image_size, load_pretrained=load_pretrained)
    raise ValueError(f"backbone.family={family!r} is not available (known: 'paligemma', 'qwen2_5_vl')")
