"""Action tokenizers (pure numpy / scipy / HF ``tokenizers``; no torch)."""

from .fast import FASTDecodeError, FASTTokenizer

__all__ = ["FASTTokenizer", "FASTDecodeError"]
