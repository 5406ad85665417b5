"""Deployment-time inference: ``StreamingPolicy`` caches the past frames' work across control steps.

See ``streaming.py`` for the timeline and the guarantees (cached actions equal uncached ones).
"""

from .streaming import StreamingPolicy

__all__ = ["StreamingPolicy"]
