"""FAST action tokenizer: DCT + quantisation + BPE over normalized action chunks.

Pipeline for one normalized chunk ``x`` of shape ``(H, D)`` (time, action dimension):

1. ``c = dct(x, type=2, norm="ortho", axis=0)``: an orthonormal DCT-II along time, one
   transform per action dimension. Row ``k`` of ``c`` holds frequency ``k`` of every dimension.
2. ``q = round(c * scale)``: integer coefficients. Smooth chunks put almost all energy in
   the first few rows, so most of ``q`` is 0.
3. Flatten row-major (frequency-major: all dimensions of frequency 0, then of frequency 1, ...),
   subtract ``min_token`` (the smallest coefficient seen in :meth:`FASTTokenizer.fit`) and map
   each integer ``v`` to the character ``chr(v)``.
4. BPE (HF ``tokenizers``: ``models.BPE`` trained by ``trainers.BpeTrainer`` with the whole
   coefficient range as initial alphabet, ``min_frequency=2``) merges frequent runs of
   characters (typically the long tails of zeros) into single tokens.

Token ids are the BPE vocabulary ids, all in ``[0, vocab_size)``. The first ``max_token -
min_token + 1`` ids are the single characters, in coefficient order.

Error bound: rounding moves each coefficient by at most ``0.5 / scale``; the inverse DCT is
orthonormal, so it preserves the L2 norm of that error: a decoded chunk differs from the
original by at most ``0.5 / scale * sqrt(H * D)`` in L2 (hence also per element), provided
no coefficient was clipped (see below).

Coefficients outside the fitted range ``[min_token, max_token]`` (chunks unlike anything
seen in ``fit``) are clipped to it by :meth:`FASTTokenizer.encode` (pass ``clip=False`` to
raise instead): the BPE alphabet has no character for them, and HF ``tokenizers`` would
otherwise drop such characters silently.

Decoding an invalid sequence (unknown id, wrong number of coefficients, not a 1-D integer
sequence) never returns silent zeros, unlike the reference implementation (whose zeros become
the midpoint of the q01..q99 range after un-normalization). The caller picks the behaviour:

- ``on_error="raise"`` (default): :class:`FASTDecodeError`, whose message names the problem.
- ``on_error="hold"``: ``fallback`` (a normalized action ``(D,)``, or a chunk ``(T, D)`` whose
  last row is used: typically the last executed action) repeated ``H`` times, ``ok=False``.
- ``on_error="zeros"``: an all-zero normalized chunk, ``ok=False``. Zero is the *normalized*
  midpoint, not a "do nothing" action; use it only if that is what you want.

Everything here is numpy / scipy / tokenizers only (no torch).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import fft as _fft

__all__ = [
    "FASTTokenizer",
    "FASTDecodeError",
    "ON_ERROR",
    "CONFIG_FILE",
    "TOKENIZER_FILE",
    "chunk_to_coefficients",
    "coefficients_to_chunk",
]

ON_ERROR = ("raise", "hold", "zeros")
TOKENIZER_FILE = "tokenizer.json"  # HF tokenizers serialization of the BPE model
CONFIG_FILE = "fast_config.json"  # scale, offsets, shapes
FORMAT = "contextvla-fast"
FORMAT_VERSION = 1
# chr() of a surrogate code point cannot be encoded by HF tokenizers; the alphabet must stay below it.
MAX_ALPHABET = 0xD800


class FASTDecodeError(ValueError):
    """A token sequence that does not decode to a valid ``(H, D)`` chunk.

    ``reason`` is a short machine-readable kind (``"not_a_sequence"``, ``"not_integer"``,
    ``"unknown_id"``, ``"wrong_length"``); the message says what exactly was wrong.
    """

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def chunk_to_coefficients(chunks: np.ndarray, scale: float) -> np.ndarray:
    """Integer DCT coefficients ``round(dct(x) * scale)`` of ``(..., H, D)`` chunks (int64, same shape)."""
    x = np.asarray(chunks, dtype=np.float64)
    c = _fft.dct(x, type=2, norm="ortho", axis=-2)
    return np.around(c * scale).astype(np.int64)


def coefficients_to_chunk(coefficients: np.ndarray, scale: float) -> np.ndarray:
    """Inverse of :func:`chunk_to_coefficients` (up to rounding): ``idct(q / scale)``, float64."""
    q = np.asarray(coefficients, dtype=np.float64)
    return _fft.idct(q / scale, type=2, norm="ortho", axis=-2)


def _codes_to_string(codes: np.ndarray) -> str:
    """Non-negative ints -> one character each (vectorized via UTF-32)."""
    return np.ascontiguousarray(codes, dtype="<u4").tobytes().decode("utf-32-le")


def _string_to_codes(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("utf-32-le"), dtype="<u4").astype(np.int64)


class FASTTokenizer:
    """A fitted FAST tokenizer for normalized action chunks of a fixed shape ``(H, D)``.

    Build one with :meth:`fit` or :meth:`load`. Attributes: ``scale``, ``min_token`` /
    ``max_token`` (the fitted coefficient range), ``action_horizon`` (H), ``action_dim`` (D),
    ``vocab_size`` (the id space: every id is ``< vocab_size``), ``num_tokens`` (ids
    actually learned, ``<= vocab_size``; BPE stops early when no pair occurs twice) and
    ``normalization`` (``{"mode": ..., "style": ...}``: how the actions it was fitted on were
    normalized, as ``contextvla fit-fast`` records it; None when not recorded).
    """

    def __init__(
        self,
        bpe: Any,
        *,
        scale: float,
        min_token: int,
        max_token: int,
        action_horizon: int,
        action_dim: int,
        vocab_size: int,
        normalization: dict[str, str] | None = None,
    ):
        self.scale = float(scale)
        self.normalization = dict(normalization) if normalization is not None else None
        if self.normalization is not None and set(self.normalization) != {"mode", "style"}:
            raise ValueError(f"normalization must be {{'mode': ..., 'style': ...}}, got {normalization!r}")
        self.min_token = int(min_token)
        self.max_token = int(max_token)
        self.action_horizon = int(action_horizon)
        self.action_dim = int(action_dim)
        self.vocab_size = int(vocab_size)
        if not self.scale > 0 or not np.isfinite(self.scale):
            raise ValueError(f"scale must be a positive finite number, got {scale}")
        if self.action_horizon < 1 or self.action_dim < 1:
            raise ValueError(f"action_horizon and action_dim must be >= 1, got {action_horizon}, {action_dim}")
        if self.max_token < self.min_token:
            raise ValueError(f"max_token {max_token} < min_token {min_token}")
        self._bpe = bpe
        self.num_tokens = int(bpe.get_vocab_size())
        if self.num_tokens > self.vocab_size:
            raise ValueError(f"the BPE model has {self.num_tokens} tokens, more than vocab_size {self.vocab_size}")
        # id -> coefficient codes (offset already applied, i.e. values in [0, alphabet_size)).
        self._id_codes: list[np.ndarray] = []
        for i in range(self.num_tokens):
            piece = bpe.id_to_token(i)
            if piece is None:
                raise ValueError(f"the BPE vocabulary has a hole at id {i}")
            codes = _string_to_codes(piece)
            if codes.size == 0 or codes.max() >= self.alphabet_size:
                raise ValueError(f"BPE token {i} ({piece!r}) is outside the coefficient alphabet")
            self._id_codes.append(codes)
        missing = [v for v in range(self.alphabet_size) if bpe.token_to_id(chr(v)) is None]
        if missing:
            raise ValueError(
                f"the BPE vocabulary lacks {len(missing)} alphabet characters (first: code {missing[0]}); "
                "those coefficients would be dropped silently"
            )

    # ------------------------------------------------------------------ properties
    @property
    def alphabet_size(self) -> int:
        """Number of distinct coefficient values (``max_token - min_token + 1``)."""
        return self.max_token - self.min_token + 1

    @property
    def num_coefficients(self) -> int:
        """Coefficients per chunk, ``H * D``; a valid token sequence decodes to exactly this many."""
        return self.action_horizon * self.action_dim

    @property
    def error_bound(self) -> float:
        """Upper bound on the L2 (and max-abs) round-trip error of one unclipped chunk."""
        return 0.5 / self.scale * float(np.sqrt(self.num_coefficients))

    def token_lengths(self) -> list[int]:
        """Coefficients each token id stands for (its BPE merge of coefficient codes), by id."""
        return [len(c) for c in self._id_codes]

    def __repr__(self) -> str:
        return (
            f"FASTTokenizer(H={self.action_horizon}, D={self.action_dim}, scale={self.scale:g}, "
            f"coefficients=[{self.min_token}, {self.max_token}], tokens={self.num_tokens}/{self.vocab_size})"
        )

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        action_chunks: np.ndarray,
        vocab_size: int = 1024,
        scale: float = 10.0,
        *,
        show_progress: bool = False,
        normalization: dict[str, str] | None = None,
    ) -> FASTTokenizer:
        """Fit on normalized action chunks ``(N, H, D)`` (``normalization``: how they were normalized,
        ``{"mode": "quantile" | "mean_std" | "identity", "style": "openpi" | "lerobot"}``, recorded).

        Raises ``ValueError`` if the rounded coefficients take more distinct values than
        ``vocab_size`` (lower ``scale``, raise ``vocab_size``, or check that the actions are
        normalized), or if the inputs are malformed.
        """
        from tokenizers import Tokenizer, models, trainers

        chunks = np.asarray(action_chunks, dtype=np.float64)
        if chunks.ndim != 3 or chunks.shape[0] < 1 or chunks.shape[1] < 1 or chunks.shape[2] < 1:
            raise ValueError(f"fit expects action chunks of shape (N, H, D) with N, H, D >= 1, got {chunks.shape}")
        if not np.all(np.isfinite(chunks)):
            raise ValueError("fit: action chunks contain NaN or inf")
        vocab_size = int(vocab_size)
        if vocab_size < 1:
            raise ValueError(f"vocab_size must be >= 1, got {vocab_size}")
        scale = float(scale)
        if not scale > 0 or not np.isfinite(scale):
            raise ValueError(f"scale must be a positive finite number, got {scale}")

        n, horizon, dim = chunks.shape
        coeffs = chunk_to_coefficients(chunks, scale).reshape(n, horizon * dim)
        min_token, max_token = int(coeffs.min()), int(coeffs.max())
        alphabet_size = max_token - min_token + 1
        if alphabet_size > vocab_size:
            raise ValueError(
                f"FAST fit: at scale {scale:g} the rounded DCT coefficients span [{min_token}, {max_token}], "
                f"{alphabet_size} distinct values, more than vocab_size={vocab_size}. Lower the scale, raise "
                f"vocab_size to at least {alphabet_size}, or check the actions are normalized (about [-1, 1])."
            )
        if alphabet_size > MAX_ALPHABET:
            raise ValueError(f"FAST fit: {alphabet_size} coefficient values exceed the supported {MAX_ALPHABET}")

        codes = coeffs - min_token
        texts = [_codes_to_string(row) for row in codes]
        bpe = Tokenizer(models.BPE())
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            min_frequency=2,
            initial_alphabet=[chr(v) for v in range(alphabet_size)],
            special_tokens=[],
            show_progress=show_progress,
        )
        bpe.train_from_iterator(texts, trainer=trainer, length=len(texts))
        return cls(
            bpe,
            scale=scale,
            min_token=min_token,
            max_token=max_token,
            action_horizon=horizon,
            action_dim=dim,
            vocab_size=vocab_size,
            normalization=normalization,
        )

    # ------------------------------------------------------------------ encode
    def _check_chunks(self, chunk: Any) -> tuple[np.ndarray, bool]:
        x = np.asarray(chunk, dtype=np.float64)
        shape = (self.action_horizon, self.action_dim)
        if x.shape == shape:
            return x[None], False
        if x.ndim == 3 and x.shape[1:] == shape:
            return x, True
        raise ValueError(f"encode expects a chunk of shape {shape} or a batch (B, *{shape}), got {x.shape}")

    def coefficient_codes(self, chunk: Any, *, clip: bool = True) -> np.ndarray:
        """Offset integer coefficients ``(B, H*D)`` in ``[0, alphabet_size)``, frequency-major."""
        x, _ = self._check_chunks(chunk)
        if not np.all(np.isfinite(x)):
            raise ValueError("encode: action chunk contains NaN or inf")
        q = chunk_to_coefficients(x, self.scale).reshape(x.shape[0], -1)
        if not clip:
            lo, hi = int(q.min()), int(q.max())
            if lo < self.min_token or hi > self.max_token:
                raise ValueError(
                    f"encode: coefficients span [{lo}, {hi}], outside the fitted range "
                    f"[{self.min_token}, {self.max_token}] (pass clip=True to clip them)"
                )
        return np.clip(q, self.min_token, self.max_token) - self.min_token

    def out_of_range(self, chunk: Any) -> np.ndarray:
        """``(B,)`` bool: which chunks have a coefficient outside the fitted range (encode would clip it)."""
        x, _ = self._check_chunks(chunk)
        q = chunk_to_coefficients(x, self.scale).reshape(x.shape[0], -1)
        return np.any((q < self.min_token) | (q > self.max_token), axis=1)

    def encode(self, chunk: Any, *, clip: bool = True) -> list[int] | list[list[int]]:
        """Token ids of a normalized chunk ``(H, D)`` (a list) or of a batch ``(B, H, D)`` (a list of lists).

        Coefficients outside the fitted range are clipped to it (``clip=False``: ``ValueError``).
        """
        _, batched = self._check_chunks(chunk)
        codes = self.coefficient_codes(chunk, clip=clip)
        texts = [_codes_to_string(row) for row in codes]
        if len(texts) > 1:
            ids = [list(e.ids) for e in self._bpe.encode_batch(texts)]
        else:
            ids = [list(self._bpe.encode(texts[0]).ids)]
        return ids if batched else ids[0]

    # ------------------------------------------------------------------ decode
    def validate(self, tokens: Any) -> str | None:
        """``None`` if ``tokens`` decodes to a valid chunk, else a message naming the problem."""
        try:
            self._decode_codes(tokens)
        except FASTDecodeError as e:
            return str(e)
        return None

    def _decode_codes(self, tokens: Any) -> np.ndarray:
        if hasattr(tokens, "tolist"):  # numpy arrays, torch tensors
            tokens = tokens.tolist()
        if isinstance(tokens, (str, bytes)) or not isinstance(tokens, Iterable):
            raise FASTDecodeError(f"expected a 1-D sequence of token ids, got {type(tokens).__name__}",
                                  "not_a_sequence")
        ids = list(tokens)
        pieces: list[np.ndarray] = []
        for pos, t in enumerate(ids):
            if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)):
                kind = "a nested sequence" if isinstance(t, (list, tuple)) else f"{type(t).__name__} {t!r}"
                raise FASTDecodeError(
                    f"token at position {pos} is {kind}, not an integer id (decode takes one 1-D sequence; "
                    "use decode_batch for several)",
                    "not_a_sequence" if isinstance(t, (list, tuple)) else "not_integer",
                )
            t = int(t)
            if not 0 <= t < self.num_tokens:
                where = "negative" if t < 0 else (
                    f">= vocab_size {self.vocab_size}" if t >= self.vocab_size
                    else f"not learned (only {self.num_tokens} tokens)"
                )
                raise FASTDecodeError(f"unknown token id {t} at position {pos}: {where}", "unknown_id")
            pieces.append(self._id_codes[t])
        codes = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
        if codes.size != self.num_coefficients:
            raise FASTDecodeError(
                f"wrong number of coefficients: {len(ids)} tokens decode to {codes.size} coefficients, "
                f"expected H*D = {self.action_horizon}*{self.action_dim} = {self.num_coefficients}",
                "wrong_length",
            )
        return codes

    def _fallback_chunk(self, fallback: Any) -> np.ndarray:
        if fallback is None:
            raise ValueError("on_error='hold' needs fallback=: the normalized action to hold, shape (D,) or (T, D)")
        f = np.asarray(fallback, dtype=np.float64)
        if f.ndim == 2 and f.shape[0] >= 1:
            f = f[-1]
        if f.shape != (self.action_dim,):
            raise ValueError(f"fallback must have shape ({self.action_dim},) or (T, {self.action_dim}), "
                             f"got {np.shape(fallback)}")
        return np.repeat(f[None], self.action_horizon, axis=0)

    def decode(self, tokens: Any, *, on_error: str = "raise", fallback: Any = None) -> tuple[np.ndarray, bool]:
        """Normalized chunk ``(H, D)`` (float64) and ``ok`` from one 1-D sequence of token ids.

        ``ok`` is False only when the sequence was invalid and the ``on_error`` fallback was
        returned (see the module docstring: ``"raise"``, ``"hold"`` with ``fallback``, ``"zeros"``).
        """
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")
        # Resolve the fallback before decoding, so a missing / mis-shaped one fails every time, not only on errors.
        held = self._fallback_chunk(fallback) if on_error == "hold" else None
        try:
            codes = self._decode_codes(tokens)
        except FASTDecodeError:
            if on_error == "raise":
                raise
            if on_error == "hold":
                return held, False  # type: ignore[return-value]
            return np.zeros((self.action_horizon, self.action_dim)), False
        q = (codes + self.min_token).reshape(self.action_horizon, self.action_dim)
        return coefficients_to_chunk(q, self.scale), True

    def decode_batch(
        self, sequences: Sequence[Any], *, on_error: str = "raise", fallback: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Decode several sequences: chunks ``(B, H, D)`` and ``ok`` ``(B,)`` bool.

        For ``on_error="hold"``, ``fallback`` is one action ``(D,)`` for all, one per sequence
        ``(B, D)``, or per-sequence chunks ``(B, T, D)`` (last row held).
        """
        if hasattr(sequences, "tolist"):
            sequences = sequences.tolist()
        seqs = list(sequences)
        per_item: list[Any] = [None] * len(seqs)
        if on_error == "hold":
            if fallback is None:
                raise ValueError("on_error='hold' needs fallback=")
            f = np.asarray(fallback, dtype=np.float64)
            if f.shape == (self.action_dim,):
                per_item = [f] * len(seqs)
            elif f.ndim in (2, 3) and f.shape[0] == len(seqs) and f.shape[-1] == self.action_dim:
                per_item = list(f)
            else:
                raise ValueError(
                    f"fallback for {len(seqs)} sequences must have shape ({self.action_dim},), "
                    f"({len(seqs)}, {self.action_dim}) or ({len(seqs)}, T, {self.action_dim}), got {f.shape}"
                )
        out = np.zeros((len(seqs), self.action_horizon, self.action_dim))
        ok = np.zeros(len(seqs), dtype=bool)
        for i, s in enumerate(seqs):
            out[i], ok[i] = self.decode(s, on_error=on_error, fallback=per_item[i])
        return out, ok

    # ------------------------------------------------------------------ metrics
    def compression_ratio(self, chunks: Any) -> float:
        """``(H * D) / mean tokens per chunk`` over ``chunks`` ``(N, H, D)`` (or one ``(H, D)``)."""
        ids = self.encode(chunks)
        seqs = ids if ids and isinstance(ids[0], list) else [ids]
        mean_len = float(np.mean([len(s) for s in seqs]))
        return self.num_coefficients / mean_len

    # ------------------------------------------------------------------ persistence
    def config(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "scale": self.scale,
            "min_token": self.min_token,
            "max_token": self.max_token,
            "action_horizon": self.action_horizon,
            "action_dim": self.action_dim,
            "vocab_size": self.vocab_size,
            "num_tokens": self.num_tokens,
            **({"normalization": self.normalization} if self.normalization is not None else {}),
        }

    def save(self, directory: str | Path) -> Path:
        """Write ``tokenizer.json`` (HF tokenizers) and ``fast_config.json`` into ``directory``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self._bpe.save(str(d / TOKENIZER_FILE))
        (d / CONFIG_FILE).write_text(json.dumps(self.config(), indent=2) + "\n")
        return d

    @classmethod
    def load(cls, directory: str | Path) -> FASTTokenizer:
        from tokenizers import Tokenizer

        d = Path(directory)
        for name in (TOKENIZER_FILE, CONFIG_FILE):
            if not (d / name).is_file():
                raise FileNotFoundError(f"{d / name} not found: not a saved FAST tokenizer directory")
        cfg = json.loads((d / CONFIG_FILE).read_text())
        if cfg.get("format") != FORMAT or int(cfg.get("version", -1)) > FORMAT_VERSION:
            raise ValueError(f"{d / CONFIG_FILE}: unsupported format {cfg.get('format')!r} v{cfg.get('version')}")
        tok = cls(
            Tokenizer.from_file(str(d / TOKENIZER_FILE)),
            scale=cfg["scale"],
            min_token=cfg["min_token"],
            max_token=cfg["max_token"],
            action_horizon=cfg["action_horizon"],
            action_dim=cfg["action_dim"],
            vocab_size=cfg["vocab_size"],
            normalization=cfg.get("normalization"),
        )
        if "num_tokens" in cfg and int(cfg["num_tokens"]) != tok.num_tokens:
            raise ValueError(f"{d}: config says {cfg['num_tokens']} tokens, tokenizer.json has {tok.num_tokens}")
        return tok


def smooth_action_chunks(n: int, horizon: int, dim: int, seed: int = 0) -> np.ndarray:
    """``n`` random smooth normalized chunks (offset + ramp + half cosine per dimension, in [-1, 1]):
    a stand-in for real action data in tests and random-weight benchmarks."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, horizon)[None, :, None]
    a, b, c = (rng.uniform(-s, s, (n, 1, dim)) for s in (0.8, 0.5, 0.3))
    return np.clip(a + b * t + c * np.cos(np.pi * t), -1.0, 1.0)
