"""Streaming inference: one control step at a time, with the past computed off the critical path.

Blocks < n are causal over frames, so the past window o[t-k..t-1] of the next inference call
can be run through them (``context.encode_past``: per-layer keys/values and the context token)
as soon as its last frame has arrived, before o[t] exists. At the call only the current frame
(all views) + text (+ state) go through the backbone (``context.encode_current`` attending to
the cached ``PastCache``) and the head decodes. The same two functions serve training and
uncached inference, so cached and uncached actions agree (tests check it, fp32, every mode).

Timeline (frame_stride s, a call every N = n_action_steps control steps, a frame every step)::

    step:     ... t-s ........ t (call) ...... t+N-s ........ t+N (call)
    work:          past(t) ready   current(t)      past(t+N) ready   current(t+N)

- Each frame's image tokens are computed once (the vision tower on that frame only) and kept in
  a ``FrameHistory`` (episode start: the first frame replicated and flagged as padding, exactly
  as the policy and the dataset do).
- After a call at step t the next call is expected at t + N (``select_action``: when the action
  queue runs out; ``predict_chunk``: ``next_call_in`` steps later). The past of that call is
  prepared as soon as its frames have all arrived: inline at the end of the public call that
  completed it (``background=False``), or in a worker thread (``background=True``; on CUDA the
  worker uses its own stream). A call that finds no matching prepared past (first step, a call
  at an unexpected step) computes it on the critical path: the result is the same, only slower.
- Modes: ``single`` (nothing to cache), ``full_causal`` (the past through all blocks),
  ``contextvla`` and ``drop`` (the past through blocks < n), ``full`` on a natively causal
  backbone (Qwen2.5-VL), and ``mem``: there the per-frame work kept in the history is the vision
  tower up to its first space-time layer (``memory_path.memory_features``), the prepared past is the
  past frames' keys/values at the space-time layers (``memory_path.memory_past``), and the call runs
  the current frame through the rest of the tower attending to them (``memory_path.memory_current``),
  then the VLM on [current frame, text] as ``single`` does. ``full`` on PaliGemma attends
  bidirectionally over every frame, the current one and the text, so its past cannot be computed
  before the current frame: the wrapper says so (a warning at construction, ``caches_past`` False,
  ``timings["past_cached"]`` False) and runs every call's window jointly (``context.encode_joint``),
  keeping only each frame's image tokens (the vision tower sees each frame once either way).

Asynchronous calls (``begin_chunk``, used by ``inference.realtime.RealTimeRunner``): the call is
split in two. ``begin_chunk(obs)`` runs on the caller's (control) thread: it pushes the frame and
takes everything the call needs (the window's frames, the prepared past, text and state); the
returned job computes the chunk on any thread, while the caller keeps pushing the frames of the
next steps (``push_observation``) and the next call's past is prepared as usual. Image tokens are
computed under a lock (each frame exactly once, whichever thread gets there first; on CUDA the
consumer's stream waits for the producer's event), so nothing else needs to wait. ``rtc=``
(``contextvla.heads.rtc.RTCInputs``) passes real-time chunking inputs through to the head.

Several ``StreamingPolicy`` objects may share one policy (e.g. one per client connection): the
policy is only read; each wrapper owns its history, queue, prepared cache, worker and stream.
The policy should be in eval mode. ``defer=True`` (the server's batching, ``inference.batched``):
the next call's past is left pending (``take_pending``) for one batched call over several wrappers.
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import torch

from .. import context, inputs
from ..backbones.siglip_memory import TemporalCache
from ..history import FrameHistory
from ..modes import JOINT

log = logging.getLogger(__name__)


@dataclass(eq=False)  # identity semantics: the same frame pads several window slots
class _Frame:
    """One control step's frames: pixels until embedded, then the image tokens."""

    step: int
    pixels: torch.Tensor | None  # (B, V, 3, H, W) float in [0, 1] on the policy's device
    tokens: torch.Tensor | None = None  # (B, V*P, D); mode="mem": the features before the first space-time layer
    ready: Any = None  # CUDA: event recorded after the tokens were computed (on the producer's stream)


@dataclass
class _Prepared:
    key: tuple[int, ...]  # episode steps of the past slots (negative = padding)
    future: Future


def _now() -> float:
    return time.perf_counter()


@dataclass(eq=False)
class ChunkJob:
    """One call's inputs, taken on the caller's thread by ``StreamingPolicy.begin_chunk``; calling
    it computes the un-normalized chunk (B, H, action_dim) on whatever thread runs it.

    ``step``: the episode step of its observation (the chunk's index 0); ``window``: the episode
    steps of the frames it reads (oldest first; negative = episode-start padding)."""

    owner: StreamingPolicy
    step: int
    window: tuple[int, ...]
    frame: _Frame
    items: list[_Frame] | None  # the window's frames, when the past is computed by the job
    pads: list[bool] | None
    prepared: _Prepared | None  # the past prepared off the path (cache hit)
    state: torch.Tensor
    ids: torch.Tensor
    valid: torch.Tensor
    head_inputs: dict[str, Any]
    noise: torch.Tensor | None
    rtc: Any
    hold_action: torch.Tensor | None
    t0: float

    def __call__(self) -> torch.Tensor:
        with torch.no_grad():  # grad mode is per thread
            return self.owner._compute(self)


class StreamingPolicy:
    """Stateful deployment wrapper over a shared, read-only ``ContextVLAPolicy``.

    ``select_action(obs, noise=None) -> (B, action_dim)`` and ``reset()`` as the policy;
    ``predict_chunk(obs, noise=None) -> (B, H, action_dim)`` pushes the frame and returns the
    whole un-normalized chunk now; ``push_observation(obs)`` only pushes a frame (a control step
    without a call); ``prepare()`` waits until the next call's past is ready. ``timings`` holds
    the last call's ``critical_ms`` (its wall time: current frame + text through the backbone,
    and the head), ``waited_ms`` (part of it spent waiting for the worker), ``prepare_ms``
    (off-path work done for it: past frames' image tokens and ``encode_past``), ``cache_hit``.

    ``obs`` holds one frame per camera, ``observation.images.<camera>`` (B, 3, H, W) float in
    [0, 1] or uint8, ``observation.state`` (B, state_dim) and ``task`` (list of B str).
    """

    def __init__(self, policy: Any, *, background: bool = False, next_call_in: int | None = None,
                 defer: bool = False):
        self.policy = policy
        self.config = policy.config
        self.defer = bool(defer)  # leave the next call's past (and past frames' tokens) to a batch
        self.background = bool(background) and not self.defer
        self._pending: tuple[list[_Frame], list[bool], Future] | None = None
        self.next_call_in = int(next_call_in or self.config.n_action_steps)
        if self.next_call_in < 1:
            raise ValueError(f"next_call_in={self.next_call_in} must be >= 1")
        self._history = FrameHistory(self.config.num_frames, self.config.frame_stride)
        self._by_step: dict[int, _Frame] = {}  # the frames a future window may still need
        self._queue: deque[torch.Tensor] = deque()
        self._last_action: torch.Tensor | None = None  # what a "hold" decode fallback (FAST) repeats
        self._prepared: _Prepared | None = None
        self._last_job: Future | None = None
        self._next_call = 0
        self._batch_size: int | None = None
        self._lock = threading.Lock()
        self._embed_lock = threading.Lock()
        self._prep_ms = 0.0
        self._executor: ThreadPoolExecutor | None = None
        self._finalizer: weakref.finalize | None = None
        self._stream = None
        self._main_stream = None
        self.timings: dict[str, Any] = {}
        self.plan = context.plan(policy.backbone, self.config)  # which path every call takes (modes.plan)
        self.caches_past = self.plan.caches_past
        if not self.caches_past:
            log.warning("mode=%r: the past frames attend to the current frame and the text (the backbone's own "
                        "bidirectional attention), so they cannot be cached: every call recomputes its %d frames "
                        "through the backbone (image tokens are still computed once per frame); mode='full_causal' "
                        "is the cacheable variant", self.config.mode, self.config.num_frames)

    # ------------------------------------------------------------------------------------------
    # public API
    # ------------------------------------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Frames pushed since the last reset."""
        return self._history.steps

    def reset(self) -> None:
        """Start a new episode (history, action queue and prepared cache are dropped)."""
        self._drain(raise_errors=False)
        self._history.reset()
        self._by_step.clear()
        self._queue.clear()
        self._last_action = None
        self._prepared = self._pending = None
        self._next_call = 0
        self._batch_size = None
        with self._lock:
            self._prep_ms = 0.0
        self.timings = {}

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any], noise: torch.Tensor | None = None) -> torch.Tensor:
        """One control step: push the frame; when the queue is empty, run the policy and refill it."""
        if self._queue:
            frame = self._push(obs)
            action = self._last_action = self._queue.popleft()
            self._after_push(frame)
            return action
        t0 = _now()
        frame = self._push(obs)
        chunk = self._snapshot(obs, frame, noise, None, self._last_action, t0)()
        n = self.config.n_action_steps
        self._queue.extend(chunk[:, :n].transpose(0, 1))
        self._next_call = frame.step + n
        self._maybe_prepare()
        self._last_action = self._queue.popleft()
        return self._last_action

    @torch.no_grad()
    def predict_chunk(self, obs: Mapping[str, Any], noise: torch.Tensor | None = None, rtc: Any = None) -> torch.Tensor:
        """Push the frame and return the full un-normalized chunk (B, H, action_dim) now.

        The next call is expected ``next_call_in`` pushes later (``push_observation`` for the
        steps in between); a call at another step is still exact, its past is computed on the path.
        ``rtc``: real-time chunking inputs (``contextvla.heads.rtc.RTCInputs``) for the head.
        """
        chunk = self.begin_chunk(obs, noise=noise, rtc=rtc, hold_action=self._last_action)()
        self.end_chunk(chunk)
        return chunk

    def end_chunk(self, chunk: torch.Tensor) -> None:
        """After ``predict_chunk``'s chunk (or a batched one): the client executes its first ``next_call_in``
        actions before it asks again; the last of them is what FAST's "hold" fallback repeats."""
        self._last_action = chunk[:, min(self.next_call_in, chunk.shape[1]) - 1]

    last_action = property(lambda self: self._last_action)  # what the next call's "hold" would repeat

    def take_pending(self) -> tuple[list[_Frame], list[bool], Future] | None:
        """``defer=True``: the next call's past left to the caller (its frames, pad flags, and the future
        to resolve with its ``prepare_past`` output; None when nothing waits)."""
        pending, self._pending = self._pending, None
        return pending if pending is not None and not pending[2].done() else None

    @torch.no_grad()
    def begin_chunk(self, obs: Mapping[str, Any], noise: torch.Tensor | None = None, rtc: Any = None,
                    hold_action: torch.Tensor | None = None) -> ChunkJob:
        """Push the frame and take the call's inputs now; the returned job computes the chunk when
        called, on any thread, while this wrapper keeps taking frames (``push_observation``).
        Jobs must be run in the order they were begun, before the next ``reset()``.

        ``hold_action``: the last executed action (FAST's "hold" fallback repeats it)."""
        t0 = _now()
        frame = self._push(obs)
        job = self._snapshot(obs, frame, noise, rtc, hold_action, t0)
        self._next_call = frame.step + self.next_call_in
        self._maybe_prepare()
        return job

    @torch.no_grad()
    def push_observation(self, obs: Mapping[str, Any]) -> None:
        """A control step without a call: keep the frame (and prepare the next call when it can)."""
        self._after_push(self._push(obs))

    def prepare(self) -> None:
        """Block until the off-critical-path work scheduled so far (the next call's past) is done."""
        self._maybe_prepare()
        self._drain()

    def close(self) -> None:
        """Stop the worker thread (the wrapper still works afterwards, inline)."""
        self._drain(raise_errors=False)
        if self._finalizer is not None:
            self._finalizer()
        self._executor = None
        self.background = False

    def __enter__(self) -> StreamingPolicy:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------
    # frames
    # ------------------------------------------------------------------------------------------
    @property
    def _uses_past(self) -> bool:
        """The calls need past frames: in VLM blocks (past_layers > 0) or in the vision tower (mode="mem")."""
        return self.plan.uses_past

    def _push(self, obs: Mapping[str, Any]) -> _Frame:
        cfg = self.config
        pixels = inputs.frame_images(obs, cfg, self.policy.device)  # (B, V, 3, H, W)
        b = pixels.shape[0]
        if self._batch_size is None:
            self._batch_size = b
        elif b != self._batch_size:
            raise ValueError(f"batch size changed from {self._batch_size} to {b} within an episode (call reset())")
        frame = _Frame(step=self._history.steps, pixels=pixels)
        self._history.push(frame)
        if self._uses_past:
            self._by_step[frame.step] = frame
            oldest = frame.step - (cfg.num_frames - 1) * cfg.frame_stride  # no future window reaches further back
            for s in [s for s in self._by_step if 0 < s < oldest]:
                del self._by_step[s]  # step 0 stays: it pads every window near the episode start
        return frame

    def _after_push(self, frame: _Frame) -> None:
        """A push without a call: embed the frame off the path, and prepare the next call if possible."""
        if self._uses_past:
            if not self.defer:  # deferred: the batch embeds the waiting frames of several wrappers at once
                self._submit(lambda: self._embed([frame]))
            self._maybe_prepare()

    def _embed(self, frames: list[_Frame]) -> None:
        """Image tokens for the frames that have none yet, in one vision-tower call (under the embedding
        lock: a caller's job and the worker may both reach a frame; it is embedded once)."""
        with self._embed_lock:
            todo = [f for f in dict.fromkeys(frames) if f.tokens is None]  # (identity-unique, in order)
            if not todo:
                return
            pixels = torch.stack([f.pixels for f in todo], dim=1)  # (B, m, V, 3, H, W)
            # image tokens; mode="mem": per frame, the vision layers before the first space-time layer
            tokens = context.embed_window(self.policy.backbone, self.config, self.plan, pixels)
            ready = None
            if tokens.is_cuda:  # on the worker's stream: the main stream reads the tokens later, and the pixels'
                producer = torch.cuda.current_stream(tokens.device)
                tokens.record_stream(self._main_stream or producer)  # blocks are released here while this
                for f in todo:  # stream may still be reading them
                    f.pixels.record_stream(producer)
                ready = torch.cuda.Event()
                ready.record(producer)
            for j, f in enumerate(todo):
                f.tokens = tokens[:, j]
                f.ready = ready
                f.pixels = None

    @staticmethod
    def _tokens(frames: list[_Frame]) -> torch.Tensor:
        """(B, len(frames), V*P, D) tokens of embedded frames, usable on the current stream."""
        for f in dict.fromkeys(frames):
            if f.ready is not None:  # produced on another stream (a worker, another thread)
                torch.cuda.current_stream(f.tokens.device).wait_event(f.ready)
        return torch.stack([f.tokens for f in frames], dim=1)

    # ------------------------------------------------------------------------------------------
    # the call
    # ------------------------------------------------------------------------------------------
    def _snapshot(self, obs: Mapping[str, Any], frame: _Frame, noise: torch.Tensor | None, rtc: Any,
                  hold_action: torch.Tensor | None, t0: float) -> ChunkJob:
        """The call's inputs, on the caller's thread (the history changes after this returns)."""
        state, ids, valid = self._text_and_state(obs, frame.pixels.shape[0])
        items = pads = prepared = None
        if self._uses_past:
            if self.caches_past:
                key = tuple(self._history.step_indices()[:-1])
                prepared, self._prepared = self._prepared, None
                if prepared is not None and prepared.key != key:
                    prepared = None  # prepared for a call at another step
            if prepared is None:
                items, pads = self._history.window()
        head_inputs = self.policy.head_inputs(obs)  # e.g. the DiT's embodiment_id
        window = tuple(self._history.step_indices()) if self._uses_past else (frame.step,)  # what the call reads
        return ChunkJob(owner=self, step=frame.step, window=window, frame=frame,
                        items=items, pads=pads, prepared=prepared, state=state, ids=ids, valid=valid,
                        head_inputs=head_inputs, noise=noise, rtc=rtc, hold_action=hold_action, t0=t0)

    def _compute(self, job: ChunkJob) -> torch.Tensor:
        """The call: the stages of ``context.encode`` (``self.plan``), with the per-frame work taken from
        the history and the past from the prepared cache when it is there."""
        policy, cfg, bb, how = self.policy, self.config, self.policy.backbone, self.plan
        frame = job.frame
        waited, hit = 0.0, None
        text = bb.embed_text(job.ids)
        window = pad = past = current = None
        if how.path == JOINT:  # the whole window through the backbone, as one sequence
            self._embed(job.items)
            window = self._tokens(job.items)
            pad = torch.tensor(job.pads, dtype=torch.bool, device=window.device).expand(window.shape[0], -1)
        else:
            self._embed([frame])  # the current frame: the only vision-tower work on the path
            if how.uses_past:
                if job.prepared is not None:
                    self._resolve_pending(job.prepared.future)
                    tw = _now()
                    past = job.prepared.future.result()
                    waited, hit = (_now() - tw) * 1e3, True
                else:
                    past = self._encode_past(job.items[:-1], job.pads[:-1])
                    hit = False
            current = context.current_tokens(bb, cfg, how, self._tokens([frame])[:, 0], past)
        prefix = context.encode_call(bb, cfg, how, current, past, text, job.valid, window=window, frame_pad=pad)
        chunk = policy.decode(prefix, job.state, job.noise, hold_action=job.hold_action, rtc=job.rtc,
                              **job.head_inputs)
        if chunk.is_cuda:
            torch.cuda.current_stream(chunk.device).synchronize()
        with self._lock:
            prep, self._prep_ms = self._prep_ms, 0.0
        self.timings = {"critical_ms": (_now() - job.t0) * 1e3, "waited_ms": waited, "prepare_ms": prep,
                        "cache_hit": hit, "past_cached": self.caches_past, "step": frame.step}
        return chunk

    def _text_and_state(self, obs: Mapping[str, Any], b: int):
        tasks = inputs.tasks_of(obs, "observation", b)
        state = self.policy.prepare_state(obs, b)
        ids, valid = self.policy.prompt_tokens(tasks, state)
        return state, ids, valid

    def _encode_past(self, items: list[_Frame], pads: list[bool]) -> Any:
        """The next call's past (``context.prepare_past``): a ``context.PastCache`` (VLM blocks), or for
        mode="mem" the vision tower's ``siglip_memory.TemporalCache``."""
        self._embed(items)
        embeds = self._tokens(items)  # (B, T-1, V*P, D)
        pad = torch.tensor(pads, dtype=torch.bool, device=embeds.device).expand(embeds.shape[0], -1)
        return context.prepare_past(self.policy.backbone, self.config, self.plan, embeds, pad)

    # ------------------------------------------------------------------------------------------
    # preparation of the next call
    # ------------------------------------------------------------------------------------------
    def _maybe_prepare(self) -> None:
        if not self._uses_past or not self.caches_past or self._history.steps == 0:
            return
        s, newest = self._next_call, self._history.steps - 1
        if s <= newest or s - self.config.frame_stride > newest:
            return  # the expected call has passed, or its last past frame has not arrived yet
        idx = self._history.step_indices(at_step=s)[:-1]
        key = tuple(idx)
        if self._prepared is not None and self._prepared.key == key:
            return
        items = [self._by_step[max(i, 0)] for i in idx]
        pads = [i < 0 for i in idx]
        if self.defer:
            self._pending = (items, pads, Future())
            self._prepared = _Prepared(key, self._pending[2])
            return
        self._prepared = _Prepared(key, self._submit(lambda: self._encode_past(items, pads)))

    def _resolve_pending(self, fut: Future) -> None:
        """A deferred past that no batch prepared: computed here, on the call's path (same result)."""
        pending = self._pending
        if not fut.done() and pending is not None and pending[2] is fut:
            self._pending = None
            fut.set_result(self._timed(lambda: self._encode_past(pending[0], pending[1]), None))

    def _submit(self, fn: Callable[[], Any]) -> Future:
        if not self.background:
            fut: Future = Future()
            fut.set_result(self._timed(fn, None))
        else:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextvla-prepare")
                self._finalizer = weakref.finalize(self, self._executor.shutdown, wait=False)
                if self.policy.device.type == "cuda":
                    self._main_stream = torch.cuda.current_stream(self.policy.device)
                    self._stream = torch.cuda.Stream(device=self.policy.device)
            ready = None
            if self._stream is not None:  # the worker's stream waits for what the main stream queued so far
                ready = torch.cuda.Event()
                ready.record(torch.cuda.current_stream(self.policy.device))
            fut = self._executor.submit(self._timed, fn, ready)
        self._last_job = fut
        return fut

    def _timed(self, fn: Callable[[], Any], ready: Any) -> Any:
        t = _now()
        with torch.no_grad():  # grad mode is per thread
            if ready is None:  # inline, or a CPU worker
                out = fn()
                if self.policy.device.type == "cuda":
                    torch.cuda.current_stream(self.policy.device).synchronize()  # time the work, not its launch
            else:
                with torch.cuda.stream(self._stream):
                    self._stream.wait_event(ready)
                    out = fn()
                self._stream.synchronize()
                _record_stream(out, self._main_stream)  # made on this stream, read on the main one
        with self._lock:
            self._prep_ms += (_now() - t) * 1e3
        return out

    def _drain(self, raise_errors: bool = True) -> None:
        job = self._last_job
        if job is None:
            return
        try:
            job.result()
        except Exception:
            if raise_errors:
                raise
        if self._last_job is job:
            self._last_job = None


def _record_stream(obj: Any, stream: Any) -> None:
    if isinstance(obj, torch.Tensor):
        if obj.is_cuda:
            obj.record_stream(stream)
    elif isinstance(obj, context.PastCache):
        for k, v in obj.kv:
            _record_stream(k, stream)
            _record_stream(v, stream)
        for t in (obj.valid, obj.frame_ids, obj.hidden, obj.context, obj.context_valid):
            _record_stream(t, stream)
    elif isinstance(obj, TemporalCache):
        for k, v in obj.kv:
            _record_stream(k, stream)
            _record_stream(v, stream)
        _record_stream(obj.valid, stream)
