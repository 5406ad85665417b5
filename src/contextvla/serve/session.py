"""One connection = one robot's episode: its frame history or streaming cache, noise generator, counters.

``Session.step`` computes one message alone (the server's default); ``begin`` / ``end`` split it
around the computation so that the batching scheduler (``serve/batching.py``) can compute several
sessions' calls as one forward (``inference.batched``) in between.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..history import FrameHistory
from ..io_keys import IMAGE_KEY
from .mapping import ObservationError

logger = logging.getLogger("contextvla.serve")


@dataclass(eq=False)
class Call:
    """One inference of a session, taken by ``Session.begin``: a streaming ``ChunkJob`` (``job``), or the
    whole window batch (``batch``: client-side history, no cache) with its noise and RTC inputs."""

    session: Session
    job: Any = None
    batch: Mapping[str, Any] | None = None
    noise: torch.Tensor | None = None
    rtc: Any = None


def _streaming_class():
    try:
        from ..inference import StreamingPolicy
    except ImportError:
        return None
    return StreamingPolicy


class Session:
    """Per-connection state: frame history (or the streaming cache), noise generator, counters.

    ``step(batch)`` takes a converted batch of one (see ``mapping.convert_observation``) and
    returns the un-normalized chunk (H, action_dim) as float32 numpy. Sessions share the
    policy's weights and never touch the policy's own history / action queue.
    """

    def __init__(self, policy, *, history: str = "server", seed: int | None = None, use_cache: bool = True,
                 background: bool | None = None, defer: bool = False):
        if history not in ("server", "client"):
            raise ValueError(f"history must be 'server' or 'client', got {history!r}")
        self.policy = policy
        self.config = policy.config
        self.history = history
        self.seed = seed
        self.generator = torch.Generator()
        self.stream = None
        self.frames: FrameHistory | None = None
        if history == "server":
            cls = _streaming_class() if use_cache else None
            if cls is not None:
                if background is None:  # off-path preparation pays on a GPU; on a CPU it competes for the cores
                    background = policy.device.type == "cuda"
                try:
                    self.stream = cls(policy, background=background, defer=defer)
                except (ValueError, NotImplementedError) as e:  # a mode the cache does not support
                    logger.info("streaming cache unavailable (%s); using uncached inference", e)
            if self.stream is None:
                self.frames = FrameHistory(self.config.num_frames, self.config.frame_stride)
        self.frames_seen = 0
        self.chunks = 0
        self.last_frame_index: int | None = None
        self._last_chunk_frame: int | None = None
        self.timings: dict[str, Any] = {}
        self.reset()

    def close(self) -> None:
        """Release the streaming cache's worker (the connection is gone)."""
        if self.stream is not None and hasattr(self.stream, "close"):
            self.stream.close()

    @property
    def cached(self) -> bool:
        return self.stream is not None

    def reset(self) -> None:
        if self.seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(self.seed))
        if self.stream is not None:
            self.stream.reset()
        if self.frames is not None:
            self.frames.reset()
        self.frames_seen = 0
        self.chunks = 0
        self.last_frame_index = None
        self._last_chunk_frame = None
        self.timings = {}
        self.warned = False

    def sample_noise(self) -> torch.Tensor:
        cfg = self.config
        return torch.randn((1, cfg.action_horizon, cfg.max_action_dim), generator=self.generator)

    def check_frame_index(self, frame_index: Any) -> str | None:
        if frame_index is None:
            return None
        try:
            fi = int(frame_index)
        except (TypeError, ValueError):
            raise ObservationError(f"frame_index: expected an int, got {frame_index!r}") from None
        last, self.last_frame_index = self.last_frame_index, fi
        if last is None or self.history != "server":
            return None
        if fi == 0:
            return ("frame_index restarted at 0 without 'reset': True; the history still holds the previous "
                    "episode's frames")
        if fi != last + 1:
            return (f"frame_index jumped from {last} to {fi}: the server-side history assumes one message per "
                    "control step (with openpi's ActionChunkBroker the server sees only every H-th frame); send "
                    "every frame (infer=False when no actions are needed) or use client-side history")
        return None

    def step(self, batch: Mapping[str, Any], *, infer: bool = True, rtc: Any = None) -> np.ndarray | None:
        """``rtc``: ``RTCInputs`` for real-time chunking (None: plain sampling)."""
        call = self.begin(batch, infer=infer, rtc=rtc)
        if call is None:
            return None
        with torch.no_grad():
            chunk = call.job() if call.job is not None else self.policy.predict_action_chunk(
                call.batch, noise=call.noise, rtc=call.rtc)
        return self.end(call, chunk)

    def begin(self, batch: Mapping[str, Any], *, infer: bool = True, rtc: Any = None) -> Call | None:
        """Record the message's frame and take its call's inputs (None: ``infer=False``, nothing to compute)."""
        device = self.policy.device
        with torch.no_grad():
            if self.history == "client":
                self.frames_seen += 1
                if not infer:
                    return None
                return Call(self, batch=batch, noise=self.sample_noise().to(device), rtc=rtc)
            if self.stream is not None:
                self.frames_seen += 1
                if not infer:
                    self.stream.push_observation(batch)
                    return None
                # the cache prepares the past for the call it expects next: guess the client's cadence
                # (frames between two chunk requests) from the last two requests; a wrong guess is only slower
                if self._last_chunk_frame is not None:
                    self.stream.next_call_in = max(1, self.frames_seen - self._last_chunk_frame)
                self._last_chunk_frame = self.frames_seen
                noise = self.sample_noise().to(device)
                return Call(self, job=self.stream.begin_chunk(batch, noise=noise, rtc=rtc,
                                                              hold_action=self.stream.last_action))
            frames = {IMAGE_KEY.format(c): batch[IMAGE_KEY.format(c)] for c in self.config.cameras}
            self.frames.push(frames)
            self.frames_seen += 1
            if not infer:
                return None
            items, pads = self.frames.window()
            full = {k: v for k, v in batch.items() if not k.startswith("observation.images.")}
            for key in frames:
                full[key] = torch.stack([it[key] for it in items], dim=1)
                full[key + "_is_pad"] = torch.tensor(pads, dtype=torch.bool)[None]
            return Call(self, batch=full, noise=self.sample_noise().to(device), rtc=rtc)

    def end(self, call: Call, chunk: torch.Tensor) -> np.ndarray:
        """The call's chunk (1, H, action_dim) -> the reply's (H, action_dim) float32."""
        if call.job is not None:
            self.stream.end_chunk(chunk)
            t = getattr(self.stream, "timings", {}) or {}
            self.timings = {k: float(t[k]) for k in ("critical_ms", "waited_ms", "prepare_ms", "batch_ms") if k in t}
            if t.get("cache_hit") is not None:
                self.timings["cache_hit"] = bool(t["cache_hit"])
            for k in ("batch_rows", "forward_rows"):
                if k in t:
                    self.timings[k] = int(t[k])
        self.chunks += 1
        return chunk[0].detach().to("cpu", torch.float32).numpy()
