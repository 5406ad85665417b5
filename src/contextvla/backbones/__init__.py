"""VLM backbones behind one interface, ``backbones.base.VLMBackbone`` (its docstring lists the
capabilities a backbone declares), found by ``config.backbone.family`` in the registry ``BACKBONES``:

- ``"paligemma"``: ``PaliGemmaBackbone`` (SigLIP + Gemma, 1-D RoPE), ``backbones/paligemma.py``;
  the SigLIP tower has MEM's space-time layers (trait ``"vision_memory"``, ``mode="mem"``);
- ``"qwen2_5_vl"``: ``Qwen25VLBackbone`` (Qwen2.5-VL ViT + Qwen2, 3-D mRoPE), ``backbones/qwen2_5_vl.py``;
  the official ContextVLA checkpoint loads with ``weights/qwen.py``.

``BACKBONES`` validates ``backbone.family`` (and, through its traits, which modes a family
supports) in ``contextvla.config``; ``build_backbone`` constructs one (also when a checkpoint
is loaded). This module stays torch-free; the adapters are imported when a backbone is built,
so ``from .backbones import blocks`` stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..registry import Registry

if TYPE_CHECKING:
    from ..config import ContextVLAConfig
    from .base import VLMBackbone

VISION_MEMORY = "vision_memory"  # trait: the vision tower has space-time layers (VLMBackbone.supports_memory)


def _check(registry: Registry, name: str, cls: type) -> None:
    from .base import VLMBackbone

    if not (isinstance(cls, type) and issubclass(cls, VLMBackbone)):
        raise TypeError(f"backbone.family={name!r}: {cls!r} is not a VLMBackbone (contextvla.backbones.base)")
    if cls.name != name:
        raise TypeError(f"backbone.family={name!r}: {cls.__name__}.name is {cls.name!r}")
    if cls.supports_memory != registry.has_trait(name, VISION_MEMORY):
        raise TypeError(f"backbone.family={name!r}: {cls.__name__}.supports_memory={cls.supports_memory} but the "
                        f"registry {'lists' if registry.has_trait(name, VISION_MEMORY) else 'does not list'} "
                        f"the trait {VISION_MEMORY!r}")


BACKBONES = Registry("backbone.family", {
    "paligemma": "contextvla.backbones.paligemma:PaliGemmaBackbone",
    "qwen2_5_vl": "contextvla.backbones.qwen2_5_vl:Qwen25VLBackbone",
}, traits={"paligemma": (VISION_MEMORY,)}, known_traits=(VISION_MEMORY,), check=_check)


def backbone_class(family: str) -> type[VLMBackbone]:
    return BACKBONES.get(family)


def build_backbone(cfg: ContextVLAConfig, load_pretrained: bool = True) -> VLMBackbone:
    """The backbone of a policy config; ``load_pretrained=False`` skips ``backbone.pretrained``
    (random init, e.g. before loading a whole policy checkpoint)."""
    return backbone_class(cfg.backbone.family).build(cfg, load_pretrained=load_pretrained)
