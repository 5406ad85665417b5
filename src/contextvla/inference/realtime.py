"""Asynchronous chunk execution: the robot keeps executing while the next chunk is computed.

``RealTimeRunner(policy, strategy="rtc" | "naive")`` is the robot-side runner: call
``select_action(obs)`` once per control step, as with ``ContextVLAPolicy.select_action``; it
returns at once. At control step k:

- a chunk is requested every ``execution_horizon`` s steps (default ``n_action_steps``), or, when
  the previous request is still running then, as soon as it has arrived (one request in flight);
- the request pushes the step's frame and takes the window on the control thread
  (``StreamingPolicy.begin_chunk``); the computation (current frame + text through the backbone,
  then the head) runs on the runner's own thread, while the frames of the next steps keep
  arriving and are pushed into the history (the next call's past is prepared off the critical
  path, as ``StreamingPolicy`` does);
- a chunk requested at step r has index 0 = step r. It replaces the executing chunk at the step k
  where it becomes available (k - r is the realized delay) and step k executes its action k - r.
  ``"naive"`` just switches; ``"rtc"`` computed it with real-time chunking guidance toward the
  previous chunk's left-over (``contextvla.heads.rtc``), so that the switch is smooth;
- when the executing chunk runs out before the next one arrives, its last action is held
  (``stats["starved_steps"]``); the episode's first chunk is waited for (nothing to execute yet).

Delays. ``delay_steps=None`` (a robot): a finished chunk is installed at the next control step,
and the RTC inference delay sent with a request is the tracked estimate (``DelayTracker``: the
maximum of the recent realized delays, and of the recent latencies times ``fps``, as LeRobot's
latency tracker). ``delay_steps=d``: a chunk is installed exactly d steps after its request (a
step waits for it if it is late), a deterministic schedule; with ``threaded=False`` the chunk is
computed at request time, on the caller's thread, and applied d steps later: the exact
semantics of a delay of d steps, which the simulated evaluation uses (``contextvla eval
--delay-steps``) so that results do not depend on the machine's speed.

The runner owns its worker thread (``close()`` stops it; ``with RealTimeRunner(...)`` too) and,
when given a plain ``ContextVLAPolicy``, the ``StreamingPolicy`` it wraps it in. The policy
itself keeps no state: the previous chunk's left-over travels as a call argument (``RTCInputs``).
"""

from __future__ import annotations

import math
import time
import weakref
from collections import deque
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import torch

from ..heads.rtc import DEFAULT_MAX_GUIDANCE_WEIGHT, SCHEDULES, RTCInputs
from .streaming import StreamingPolicy

STRATEGIES = ("naive", "rtc")


class DelayTracker:
    """Recent inference latencies (seconds) and realized delays (control steps)."""

    def __init__(self, maxlen: int = 100):
        self.latencies_s: deque[float] = deque(maxlen=maxlen)
        self.delays: deque[int] = deque(maxlen=maxlen)

    def reset(self) -> None:
        self.latencies_s.clear()
        self.delays.clear()

    def add(self, latency_s: float, delay_steps: int | None = None) -> None:
        if latency_s >= 0:
            self.latencies_s.append(float(latency_s))
        if delay_steps is not None:
            self.delays.append(int(delay_steps))

    def estimate_steps(self, fps: float | None = None) -> int:
        """The delay to plan for: max of the recent realized delays and of ceil(latency * fps)."""
        est = max(self.delays, default=0)
        if fps and self.latencies_s:
            est = max(est, math.ceil(max(self.latencies_s) * float(fps) - 1e-9))
        return int(est)


@dataclass
class _Chunk:
    actions: torch.Tensor  # (B, H, D) raw actions
    start: int  # control step of index 0 (the step of the request's observation)


@dataclass
class _Pending:
    step: int
    future: Future  # -> (chunk, compute seconds)
    inference_delay: int | None


def _timed(job) -> tuple[torch.Tensor, float]:
    t = time.perf_counter()
    out = job()
    return out, time.perf_counter() - t


class RealTimeRunner:
    """Robot-side asynchronous execution over a ``StreamingPolicy`` (see the module doc).

    ``requests`` logs one dict per chunk of the episode: ``step`` (request), ``window`` (episode
    steps of the frames the call saw; negative = padding), ``installed_at``, ``delay`` (realized,
    control steps), ``inference_delay`` (what RTC planned for), ``latency_ms`` (compute time),
    ``cache_hit`` (its past was prepared off the path), ``chunk`` (the actions). ``chunk_switched``
    tells whether the action just returned is the first of a newly installed chunk.
    """

    def __init__(self, policy: Any, *, strategy: str = "rtc", delay_steps: int | None = None,
                 execution_horizon: int | None = None, threaded: bool = True, fps: float | None = None,
                 max_guidance_weight: float = DEFAULT_MAX_GUIDANCE_WEIGHT, schedule: str = "exp",
                 background: bool = False):
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if delay_steps is not None and (isinstance(delay_steps, bool) or int(delay_steps) != delay_steps
                                        or delay_steps < 0):
            raise ValueError(f"delay_steps must be None or an int >= 0, got {delay_steps!r}")
        if not threaded and delay_steps is None:
            raise ValueError("threaded=False needs delay_steps (the simulated delay in control steps)")
        self._owns_stream = not isinstance(policy, StreamingPolicy)
        self.stream = StreamingPolicy(policy, background=background) if self._owns_stream else policy
        self.policy = self.stream.policy
        self.config = self.stream.config
        if strategy == "rtc":
            self.policy.head.require_rtc("strategy 'rtc'")
        self.strategy = strategy
        self.delay_steps = None if delay_steps is None else int(delay_steps)
        self.execution_horizon = int(execution_horizon or self.config.n_action_steps)
        if not 1 <= self.execution_horizon <= self.config.action_horizon:
            raise ValueError(f"execution_horizon={self.execution_horizon} must be in [1, action_horizon="
                             f"{self.config.action_horizon}]")
        self.threaded = bool(threaded)
        conv_fps = getattr(getattr(self.config, "conventions", None), "fps", None)
        self.fps = float(fps) if fps else (float(conv_fps) if conv_fps else None)
        self.max_guidance_weight = float(max_guidance_weight)
        self.schedule = schedule
        self.name = f"{getattr(self.policy, 'name', 'policy')}+{strategy}"
        self.tracker = DelayTracker()
        self._executor: ThreadPoolExecutor | None = None
        self._finalizer: weakref.finalize | None = None
        self.stream.next_call_in = self.execution_horizon
        self._new_episode()

    # ------------------------------------------------------------------------------------------
    # public API
    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """New episode: the running request (if any) is finished and dropped, history and chunk cleared."""
        self._settle()
        self.stream.reset()
        self.stream.next_call_in = self.execution_horizon
        self._new_episode()

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any], noise: torch.Tensor | None = None) -> torch.Tensor:
        """One control step: push the frame (requesting a chunk when one is due), return this step's action."""
        k = self._k
        switched = self._arrive(k)
        self.last_call_requested = self._due(k)
        if self.last_call_requested:
            self._request(obs, k, noise)
            switched = self._arrive(k) or switched  # a zero delay (or a chunk nothing else can run before)
        else:
            self.stream.push_observation(obs)
        action = self._action(k)
        self.chunk_switched = switched
        self._k += 1
        return action

    @property
    def stats(self) -> dict[str, Any]:
        """This episode's counters: chunks, realized delays, starved (held) steps."""
        delays = [r["delay"] for r in self.requests[1:] if r.get("delay") is not None]
        return {"chunks": len(self.requests), "delays": delays, "starved_steps": self._starved,
                "switch_steps": list(self._switch_steps)}

    def describe(self) -> dict[str, Any]:
        return {"strategy": self.strategy, "delay_steps": self.delay_steps, "execution_horizon": self.execution_horizon,
                "threaded": self.threaded, "fps": self.fps, "max_guidance_weight": self.max_guidance_weight,
                "schedule": self.schedule}

    def close(self) -> None:
        """Finish the running request and stop the worker thread (and the wrapped StreamingPolicy's)."""
        self._settle()
        if self._finalizer is not None:
            self._finalizer()
            self._finalizer = None
        self._executor = None
        if self._owns_stream:
            self.stream.close()

    def __enter__(self) -> RealTimeRunner:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------
    # the schedule
    # ------------------------------------------------------------------------------------------
    def _new_episode(self) -> None:
        self._k = 0
        self._chunk: _Chunk | None = None
        self._pending: _Pending | None = None
        self._last_request: int | None = None
        self._last_action: torch.Tensor | None = None
        self._starved = 0
        self._switch_steps: list[int] = []
        self.requests: list[dict[str, Any]] = []
        self.chunk_switched = False
        self.last_call_requested = False
        self.tracker.reset()

    def _due(self, k: int) -> bool:
        if self._pending is not None:
            return False
        return self._last_request is None or k - self._last_request >= self.execution_horizon

    def _planned_delay(self) -> int:
        d = self.delay_steps if self.delay_steps is not None else self.tracker.estimate_steps(self.fps)
        return min(int(d), self.config.action_horizon)

    def _left_over(self, k: int, delay: int) -> torch.Tensor:
        """The previous chunk from step k on, held at its last action up to ``delay`` steps."""
        chunk = self._chunk
        rest = chunk.actions[:, min(k - chunk.start, chunk.actions.shape[1]):]
        if rest.shape[1] < delay:
            last = (rest[:, -1:] if rest.shape[1] else self._last_action[:, None])
            rest = torch.cat([rest, last.expand(-1, delay - rest.shape[1], -1)], dim=1)
        return rest

    def _request(self, obs: Mapping[str, Any], k: int, noise: torch.Tensor | None) -> None:
        rtc, planned = None, None
        if self._chunk is not None:
            planned = self._planned_delay()
            if self.strategy == "rtc":
                rtc = RTCInputs(self._left_over(k, planned), planned, max_guidance_weight=self.max_guidance_weight,
                                schedule=self.schedule)
        # the next request comes after s steps, or once this chunk arrived (the first one is waited for):
        # that call's past is prepared off the path
        arrival = 0 if self._chunk is None else (self.delay_steps if self.delay_steps is not None
                                                 else self.tracker.estimate_steps(self.fps))
        self.stream.next_call_in = max(self.execution_horizon, arrival)
        job = self.stream.begin_chunk(obs, noise=noise, rtc=rtc, hold_action=self._last_action)
        if self.threaded:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contextvla-realtime")
                self._finalizer = weakref.finalize(self, self._executor.shutdown, wait=True)
            future = self._executor.submit(_timed, job)
        else:
            future = Future()
            try:
                future.set_result(_timed(job))
            except Exception as e:  # surfaced at installation, as from a thread
                future.set_exception(e)
        self._pending = _Pending(step=k, future=future, inference_delay=planned)
        self._last_request = k
        self.requests.append({"step": k, "window": job.window, "inference_delay": planned})

    def _arrive(self, k: int) -> bool:
        """Install the pending chunk if it is available at step k; True when it was installed."""
        p = self._pending
        if p is None:
            return False
        first = self._chunk is None
        if first:
            ready = True  # nothing to execute before the first chunk: wait for it
        elif self.delay_steps is not None:
            ready = k - p.step >= self.delay_steps
        else:
            ready = p.future.done()
        if not ready:
            return False
        actions, latency = p.future.result()  # waits when due (fixed delay, first chunk); raises the job's error
        self._pending = None
        delay = k - p.step
        self.tracker.add(latency, None if first else delay)
        rec = self.requests[-1]
        rec.update(installed_at=k, delay=delay, latency_ms=latency * 1e3, chunk=actions,
                   cache_hit=self.stream.timings.get("cache_hit"))  # the stream's last call was this one
        self._chunk = _Chunk(actions=actions, start=p.step)
        if not first:
            self._switch_steps.append(k)
        return not first

    def _action(self, k: int) -> torch.Tensor:
        chunk = self._chunk
        i = k - chunk.start
        if i < chunk.actions.shape[1]:
            action = chunk.actions[:, i]
        else:  # ran out before the next chunk arrived: hold
            action = self._last_action
            self._starved += 1
        self._last_action = action
        return action

    def _settle(self) -> None:
        p, self._pending = self._pending, None
        if p is not None:
            try:
                p.future.result()
            except Exception:  # an episode being abandoned: its error no longer matters
                pass
