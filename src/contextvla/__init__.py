"""contextvla: multi-frame VLA policies at single-frame cost (ContextVLA).

``ContextVLAPolicy`` is imported lazily so that torch-free parts (the FAST tokenizer, the CLI's
help) start quickly.
"""

from .config import ContextVLAConfig

__all__ = ["ContextVLAConfig", "ContextVLAPolicy"]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "ContextVLAPolicy":
        from .policy import ContextVLAPolicy

        return ContextVLAPolicy
    raise AttributeError(f"module 'contextvla' has no attribute {name!r}")
