"""Instruction tokenizers.

``bytes``: a built-in byte-level tokenizer (no download, any UTF-8 text): id = 3 + byte, with
pad=0, eos=1, bos=2. It is what the tiny/small presets use. ``words``: a built-in word-level
tokenizer for small from-scratch models (a sentence is ~5x fewer tokens than bytes): lower-cased
words and punctuation, each hashed (CRC-32) into 509 buckets, ids 3..511; distinct words may
share an id (harmless for the few fixed instructions of a simulated task suite; use a real
tokenizer for open-vocabulary language). Anything else names a Hugging Face tokenizer (local
directory or hub id), e.g. PaliGemma's ``google/paligemma-3b-pt-224``.

Prompt ids (``prompt_ids``), right-padded to the longest prompt of the batch with a validity mask:

- Hugging Face tokenizers: exactly as LeRobot's pi0 processor (``Pi0NewLineProcessor`` +
  ``TokenizerProcessorStep``): ``task + "\\n"`` (no second newline if the task already ends with one,
  no stripping) through the tokenizer in ONE call with its special tokens, i.e. ``[bos] ...`` for
  PaliGemma's tokenizer. (openpi strips the task and encodes ``"\\n"`` separately; a tokenizer may
  merge the newline with the last word, so the two can differ.)
- ``bytes`` / ``words``: ``[bos] + encode(task.strip()) + encode("\\n")``.

A prompt longer than ``max_len`` is an error, never truncated (LeRobot truncates silently to
``tokenizer_max_length`` = 48).
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence

import torch


class _BuiltinPrompt:
    """pi0's prompt for the built-in tokenizers (subclasses define ``bos_id`` and ``encode``)."""

    def prompt_ids(self, task: str) -> list[int]:
        return [self.bos_id] + self.encode(task.strip()) + self.encode("\n")

    @property
    def special_ids(self) -> set[int]:
        """Ids that are no text (pad, eos, bos)."""
        return {self.pad_id, self.eos_id, self.bos_id}


class ByteTokenizer(_BuiltinPrompt):
    pad_id, eos_id, bos_id = 0, 1, 2
    offset = 3
    vocab_size = 256 + 3

    def encode(self, text: str) -> list[int]:
        return [self.offset + b for b in text.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(i - self.offset for i in ids if i >= self.offset).decode("utf-8", errors="replace")


class WordTokenizer(_BuiltinPrompt):
    pad_id, eos_id, bos_id = 0, 1, 2
    offset = 3
    buckets = 509
    vocab_size = offset + buckets
    _split = re.compile(r"[a-z0-9]+|[^a-z0-9\s]")

    def encode(self, text: str) -> list[int]:
        return [self.offset + zlib.crc32(w.encode("utf-8")) % self.buckets
                for w in self._split.findall(text.lower())]

    def decode(self, ids: Sequence[int]) -> str:
        raise ValueError("the 'words' tokenizer hashes words: ids cannot be turned back into text")


class HFTokenizer:
    def __init__(self, name_or_path: str):
        from transformers import AutoTokenizer

        self._tok = AutoTokenizer.from_pretrained(name_or_path)
        self.pad_id = self._tok.pad_token_id if self._tok.pad_token_id is not None else 0
        self.eos_id = self._tok.eos_token_id
        self.bos_id = self._tok.bos_token_id
        self.vocab_size = len(self._tok)

    def encode(self, text: str) -> list[int]:
        return list(self._tok.encode(text, add_special_tokens=False))

    def decode(self, ids: Sequence[int]) -> str:
        return self._tok.decode(list(ids))

    @property
    def special_ids(self) -> set[int]:
        """The tokenizer's special token ids (``all_special_ids``), bos / eos / pad included."""
        ids = set(self._tok.all_special_ids or [])
        return ids | {i for i in (self.pad_id, self.eos_id, self.bos_id) if i is not None}

    def prompt_ids(self, task: str) -> list[int]:
        """LeRobot's pi0 prompt: ``task + "\\n"`` in one call, with the tokenizer's special tokens."""
        return list(self._tok(task if task.endswith("\n") else task + "\n")["input_ids"])


def make_tokenizer(name: str) -> ByteTokenizer | WordTokenizer | HFTokenizer:
    if name == "bytes":
        return ByteTokenizer()
    if name == "words":
        return WordTokenizer()
    return HFTokenizer(name)


def tokenize_prompts(
    tokenizer: ByteTokenizer | WordTokenizer | HFTokenizer, tasks: Sequence[str], max_len: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """pi0 prompts -> (ids (B, L) long, valid (B, L) bool), L = the longest prompt in the batch.

    Only padding is trimmed (columns no prompt uses); a prompt longer than ``max_len`` raises.
    """
    ids = torch.full((len(tasks), max_len), tokenizer.pad_id, dtype=torch.long)
    valid = torch.zeros((len(tasks), max_len), dtype=torch.bool)
    for b, task in enumerate(tasks):
        if not isinstance(task, str):
            raise ValueError(f"task[{b}] must be a str, got {type(task).__name__}")
        seq = tokenizer.prompt_ids(task)
        if len(seq) > max_len:
            raise ValueError(
                f"task[{b}] is {len(seq)} tokens long with bos and newline, more than max_text_len={max_len}: "
                f"{task[:60]!r}... (raise max_text_len in the config)"
            )
        ids[b, : len(seq)] = torch.tensor(seq)
        valid[b, : len(seq)] = True
    longest = int(valid.sum(dim=1).max()) if len(tasks) else 0
    return ids[:, :longest], valid[:, :longest]
