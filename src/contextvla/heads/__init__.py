"""Action decoders behind one interface, ``heads.base.ActionHead`` (its docstring lists the
capabilities a head declares), found by name in the registry ``HEADS``:

- ``"flow"``: pi0's action expert, flow matching (``flow.py``);
- ``"fast"``: pi0-FAST, actions as FAST tokens decoded by the backbone (``fast.py``);
- ``"dit"``: a GR00T-N1.5-style DiT cross-attending to the VLM features (``dit.py``).

``HEADS`` validates ``ContextVLAConfig.action_head``, ``build_head`` constructs the head and
``checkpoint_overrides`` finds the head's assets in a checkpoint directory. Adding a head: a class
deriving from ``ActionHead`` with ``name = "<key>"``, and one entry here (docs/CONTRACTS.md).

This module stays torch-free (``contextvla.config`` imports ``HEADS``): the head modules are
imported when a head is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..registry import Registry

if TYPE_CHECKING:
    from ..config import ContextVLAConfig
    from .base import ActionHead


def _check(registry: Registry, name: str, cls: type) -> None:
    from .base import ActionHead

    if not (isinstance(cls, type) and issubclass(cls, ActionHead)):
        raise TypeError(f"action_head={name!r}: {cls!r} is not an ActionHead (contextvla.heads.base)")
    if cls.name != name:
        raise TypeError(f"action_head={name!r}: {cls.__name__}.name is {cls.name!r}")


HEADS = Registry("action_head", {
    "flow": "contextvla.heads.flow:FlowHead",
    "fast": "contextvla.heads.fast:FASTHead",
    "dit": "contextvla.heads.dit:DiTHead",
}, check=_check)


def head_class(name: str) -> type[ActionHead]:
    """The ``ActionHead`` subclass registered as ``name`` (a ``ValueError`` naming the known ones if none)."""
    return HEADS.get(name)


def build_head(cfg: ContextVLAConfig) -> ActionHead:
    return head_class(cfg.action_head)(cfg)


def checkpoint_overrides(cfg: ContextVLAConfig, directory: str | Path) -> dict[str, Any]:
    """Config fields that must point into a checkpoint directory to rebuild its head
    (FAST: the tokenizer copy written by ``save_assets``)."""
    return head_class(cfg.action_head).checkpoint_overrides(cfg, Path(directory))


def __getattr__(name: str) -> Any:  # ``from contextvla.heads import ActionHead`` (imports torch)
    if name == "ActionHead":
        from .base import ActionHead

        return ActionHead
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
