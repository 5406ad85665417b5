"""The server's batching scheduler: the robots' calls that arrive together run as one forward.

``PolicyServer(..., batch_window_ms=5, max_batch=16)`` (``contextvla serve --batch-window-ms 5``)
hands every decoded, checked message to one scheduler thread instead of computing it in its
connection's worker thread. The scheduler takes the first waiting message, keeps collecting for
at most ``batch_window_ms`` (or until ``max_batch`` messages, or one from every open connection),
then runs the cycle:

1. per message, in arrival order: its ``reset``, its ``frame_index`` check, its frame pushed
   into its own session (``Session.begin``: the session's own history / cache, noise draw, RTC
   inputs, hold action); a message that fails here gets its error, the others go on;
2. all the calls as one forward (``inference.batched``: each row attends to its own past only;
   rows that cannot share a call, e.g. with and without RTC, form separate groups). If the
   batched forward raises, every call of the cycle is recomputed alone, so only the call that
   really fails gets the error (and its episode is reset, as in the one-by-one path);
3. the replies are released; then the next calls' pasts that the cycle's sessions left pending
   (``StreamingPolicy(defer=True)``) are prepared in one batched ``prepare_past``.

Nothing waits for a robot that has not sent: a message is queued only once it has been received
whole and decoded, so a slow or disconnected robot is simply not in the batch. Every access to
a batched session's state happens on the scheduler thread (resets included), in message order.
"""

from __future__ import annotations

import atexit
import logging
import queue
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import torch

from ..inference.batched import compute_jobs, predict_batches, prepare_pending
from .mapping import ObservationError
from .session import Call, Session

logger = logging.getLogger("contextvla.serve")

_STOP = object()


@dataclass(eq=False)
class Request:
    session: Session
    batch: Mapping[str, Any] | None  # None: a bare reset
    infer: bool = True
    rtc: Any = None
    reset: bool = False
    frame_index: Any = None
    future: Future = field(default_factory=Future)
    t_queued: float = field(default_factory=time.perf_counter)


@dataclass
class Result:
    actions: Any  # (H, action_dim) float32, or None
    warning: str | None
    timing: dict[str, float]


class InternalError(RuntimeError):
    """A call that failed inside the policy; its session's episode has been reset (on the scheduler thread)."""

    def __init__(self, error: BaseException):
        super().__init__(f"{type(error).__name__}: {error}")
        self.error = error


class _FinishAtExit:
    """At interpreter exit: let a scheduler thread that is still running finish its cycle and stop."""

    def __init__(self, thread: threading.Thread, q: queue.SimpleQueue):
        self.thread, self.queue = thread, q

    def __call__(self) -> None:
        if self.thread.is_alive():
            self.queue.put(_STOP)
            self.thread.join()


class BatchScheduler:
    """One thread that computes the waiting calls of several sessions as one forward (see the module doc)."""

    def __init__(self, *, window_ms: float = 5.0, max_batch: int = 16, expected: Callable[[], int] | None = None):
        if window_ms < 0:
            raise ValueError(f"batch window {window_ms} ms must be >= 0")
        if max_batch < 1:
            raise ValueError(f"max_batch={max_batch} must be >= 1")
        self.window_s = window_ms / 1e3
        self.max_batch = int(max_batch)
        self.expected = expected  # how many sessions could send (the open connections): no need to wait longer
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self.cycles = 0
        self.rows = 0

    def start(self) -> BatchScheduler:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="contextvla-batch", daemon=True)
            self._thread.start()
            self._at_exit = _FinishAtExit(self._thread, self._queue)
            atexit.register(self._at_exit)
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Stop after the cycle in flight; waits ``timeout`` seconds for it. A cycle still running then
        (a long forward) finishes in the background, and the interpreter's exit waits for it: a daemon
        thread killed inside a torch op aborts the process ('terminate called without an active exception')."""
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout)
            if not self._thread.is_alive():
                atexit.unregister(self._at_exit)
            self._thread = None

    def submit(self, request: Request) -> Future:
        if self._thread is None:
            raise RuntimeError("the batching scheduler is not running")
        request.future.set_running_or_notify_cancel()  # a waiter that goes away cannot cancel it under the cycle
        self._queue.put(request)
        return request.future

    # ------------------------------------------------------------------------------------------
    def _collect(self, first: Request) -> tuple[list[Request], bool]:
        reqs, stop = [first], False
        deadline = time.perf_counter() + self.window_s
        while len(reqs) < self.max_batch:
            if self.expected is not None and len(reqs) >= self.expected():
                break
            remaining = deadline - time.perf_counter()
            try:
                r = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if r is _STOP:
                stop = True
                break
            reqs.append(r)
        return reqs, stop

    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            reqs, stop = self._collect(first)
            try:
                with torch.no_grad():
                    self.run(reqs)
            except BaseException as e:  # never leave a connection waiting
                logger.exception("batching cycle failed")
                for r in reqs:
                    if not r.future.done():
                        r.future.set_exception(e)
            if stop:
                return

    def run(self, reqs: list[Request]) -> None:
        """One cycle (on the scheduler thread; public for tests): begin, compute as one, end, prepare."""
        t_start = time.perf_counter()
        self.cycles += 1
        calls: list[tuple[Request, Call, str | None]] = []
        for r in reqs:
            try:
                if r.reset:
                    r.session.reset()
                if r.batch is None:
                    self._done(r, None, None, t_start)
                    continue
                warning = r.session.check_frame_index(r.frame_index)
                call = r.session.begin(r.batch, infer=r.infer, rtc=r.rtc)
            except ObservationError as e:
                r.future.set_exception(e)
                continue
            except Exception as e:
                self._fail(r, e)
                continue
            if call is None:
                self._done(r, None, warning, t_start)
            else:
                calls.append((r, call, warning))
        if calls:
            self.rows += len(calls)
            chunks = self._compute([c for _, c, _ in calls])
            for (r, call, warning), chunk in zip(calls, chunks):
                if isinstance(chunk, BaseException):
                    self._fail(r, chunk)
                    continue
                try:
                    self._done(r, r.session.end(call, chunk), warning, t_start, rows=len(calls))
                except Exception as e:
                    self._fail(r, e)
        streams = [r.session.stream for r in reqs if r.session.stream is not None and r.session.stream.defer]
        try:  # off the replies' path: they have been released above
            prepare_pending(streams)
        except Exception:  # each session's next call computes its own past on its path instead
            logger.exception("batched past preparation failed; the sessions' next calls compute their pasts themselves")

    def _compute(self, calls: list[Call]) -> list[Any]:
        """The chunks (or the exception of each call that fails) of one cycle's calls."""
        out: list[Any] = [None] * len(calls)
        jobs = [i for i, c in enumerate(calls) if c.job is not None]
        wins = [i for i, c in enumerate(calls) if c.job is None]
        try:
            if jobs:
                for i, chunk in zip(jobs, compute_jobs([calls[i].job for i in jobs])):
                    out[i] = chunk
            if wins:
                policy = calls[wins[0]].session.policy
                chunks = predict_batches(policy, [calls[i].batch for i in wins], [calls[i].noise for i in wins],
                                         [calls[i].rtc for i in wins])
                for i, chunk in zip(wins, chunks):
                    out[i] = chunk
            return out
        except Exception:
            if len(calls) == 1:
                return [_alone(calls[0])]
            logger.warning("a batched forward of %d calls failed; computing each alone", len(calls), exc_info=True)
            return [_alone(c) for c in calls]

    def _done(self, r: Request, actions: Any, warning: str | None, t_start: float, rows: int = 0) -> None:
        timing = {"batch_wait_ms": (t_start - r.t_queued) * 1e3, "batch_rows": rows}
        r.future.set_result(Result(actions, warning, timing))

    def _fail(self, r: Request, e: BaseException) -> None:
        logger.error("inference failed (%s: %s); resetting this connection's episode", type(e).__name__, e)
        try:
            r.session.reset()
        finally:
            r.future.set_exception(InternalError(e))


def _alone(call: Call) -> Any:
    try:
        if call.job is not None:
            return call.job()
        return call.session.policy.predict_action_chunk(call.batch, noise=call.noise, rtc=call.rtc)
    except Exception as e:
        return e
