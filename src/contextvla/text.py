"""Instruction tokenizers.

``bytes``: a built-in byte-level tokenizer (no download, any UTF-8 text): id = 3 + byte, with
pad=0, eos=1, bos=2. It is what the tiny/small presets use. ``words``: a built-in word-level
tokenizer for small from-scratch models (a sentence is ~5x fewer tokens than bytes): lower-cased
words and punctuation, each hashed (CRC-32) into 509 buckets, ids 3..511; distinct words may
share an id (harmless for the few fixed instructions of a simulated task suite; use a real
tokenizer for open-vocabulary language). Anything else names a Hugging Face tokenizer (local
directory or hub id), e.g. PaliGemma's ``google/paligemma-3b-pt-224``.

Both produce pi0's prompt layout: ``[bos] + tokens(task) + tokens("\\n")``, right-padded to
``max_len`` with a validity mask. A prompt longer than ``max_len`` is an error, never truncated.
"""

from __future__ import annotations

import re
import zlib
from typing import Sequence

import torch


class ByteTokenizer:
    pad_id, eos_id, bos_id = 0, 1, 2
    offset = 3
    vocab_size = 256 + 3

    def encode(self, text: str) -> list[int]:
        return [self.offset + b for b in text.encode("utf-8")]

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(i - self.offset for i in ids if i >= self.offset).decode("utf-8", errors="replace")


class WordTokenizer:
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
    newline = tokenizer.encode("\n")
    for b, task in enumerate(tasks):
        if not isinstance(task, str):
            raise ValueError(f"task[{b}] must be a str, got {type(task).__name__}")
        seq = [tokenizer.bos_id] + tokenizer.encode(task.strip()) + newline
        if len(seq) > max_len:
            raise ValueError(
                f"task[{b}] is {len(seq)} tokens long with bos and newline, more than max_text_len={max_len}: "
                f"{task[:60]!r}... (raise max_text_len in the config)"
            )
        ids[b, : len(seq)] = torch.tensor(seq)
        valid[b, : len(seq)] = True
    longest = int(valid.sum(dim=1).max()) if len(tasks) else 0
    return ids[:, :longest], valid[:, :longest]
