"""Run a MIKASA side process (``.side/mikasa/bin/python -m contextvla.mikasa.<module>``) with limits.

The side process prints ``records`` on stdout; everything else it writes (stderr, stray stdout)
goes to a log file. A process that prints no record for ``idle_timeout`` seconds is killed (its
whole process group), and so is one past ``total_timeout``: both then end like a crash, with the
reason and the log's tail, instead of hanging the caller.

:func:`supervise` runs a list of work items (env ids, seeds) through such processes: each record
that finishes an item is handed on; when a process dies or hangs before all its items are done, the
item it was on is recorded as failed by ``fail(item, reason)`` and a fresh process takes the rest.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..side_envs import MIKASA_VAR, mikasa_env
from . import records

SRC = Path(__file__).resolve().parents[2]  # the folder holding the contextvla package
SIDE_MODULES = ("probe", "client", "oracle")


def _module_name(module: str) -> str:
    return f"contextvla.mikasa.{module}" if module in SIDE_MODULES else module


class SideEnvMissing(RuntimeError):
    pass


def side_python() -> Path:
    """The side environment's interpreter, or :class:`SideEnvMissing` saying how to build it."""
    py = mikasa_env() / "bin" / "python"
    if not py.is_file():
        raise SideEnvMissing(f"no MIKASA side environment at {mikasa_env()}: build it with `make mikasa` "
                             f"(or point {MIKASA_VAR} at one)")
    return py


@dataclass
class SideRun:
    """How one side process ended: its records, return code (None: killed by us) and why it stopped."""

    records: list[dict[str, Any]] = field(default_factory=list)
    returncode: int | None = None
    reason: str | None = None  # None = it printed `done` and exited 0
    log: Path | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None

    def log_tail(self, lines: int = 6) -> str:
        if self.log is None or not self.log.is_file():
            return ""
        tail = [ln.strip() for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        return " | ".join(tail[-lines:])


def run_side(module: str, args: Sequence[str], *, idle_timeout: float, total_timeout: float | None = None,
             log: Path | None = None, on_record: Callable[[dict[str, Any]], None] | None = None,
             env: dict[str, str] | None = None) -> SideRun:
    """Run ``python -m contextvla.mikasa.<module> ARGS`` in the side environment; see the module doc.
    ``module``: one of :data:`SIDE_MODULES`, or any importable module name (tests run fakes this way)."""
    py = side_python()
    penv = {**os.environ, **(env or {})}
    penv["PYTHONPATH"] = str(SRC) + (os.pathsep + penv["PYTHONPATH"] if penv.get("PYTHONPATH") else "")
    penv.setdefault("OMP_NUM_THREADS", "1")
    penv["PYTHONUNBUFFERED"] = "1"
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
    logf = open(log, "a") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    run = SideRun(log=log)
    proc = subprocess.Popen([str(py), "-m", _module_name(module), *args], stdout=subprocess.PIPE,
                            stderr=logf, stdin=subprocess.DEVNULL, env=penv, text=True, bufsize=1,
                            start_new_session=True)
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    t_start = time.monotonic()
    last = t_start
    done = False
    try:
        while True:
            now = time.monotonic()
            wait = idle_timeout - (now - last)
            if total_timeout is not None:
                wait = min(wait, total_timeout - (now - t_start))
            if wait <= 0:
                what = "no output" if now - last >= idle_timeout else "still running"
                limit = idle_timeout if now - last >= idle_timeout else total_timeout
                run.reason = f"side process {what} after {limit:.0f} s (killed)"
                _kill(proc)
                break
            try:
                line = lines.get(timeout=wait)
            except queue.Empty:
                continue
            if line is None:  # stdout closed: the process ended
                break
            rec = records.parse(line.rstrip("\n"))
            if rec is None:
                if logf is not subprocess.DEVNULL:
                    logf.write(line)
                continue
            last = time.monotonic()
            if rec["kind"] == "done":
                done = True
                continue
            if rec["kind"] != "step":
                run.records.append(rec)
            if on_record is not None:
                on_record(rec)
    finally:
        try:
            run.returncode = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            _kill(proc)
            run.returncode = proc.wait()
        if logf is not subprocess.DEVNULL:
            logf.close()
    if run.reason is None and not (done and run.returncode == 0):
        sig = -run.returncode if run.returncode is not None and run.returncode < 0 else None
        how = f"killed by signal {signal.Signals(sig).name}" if sig else f"exit code {run.returncode}"
        run.reason = f"side process ended early ({how})"
    return run


def _kill(proc: subprocess.Popen) -> None:
    """End the process we started and its children (its own session's process group)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()


def supervise(items: Sequence[Any], argv: Callable[[Sequence[Any]], list[str]], *, module: str,
              item_of: Callable[[dict[str, Any]], Any], fail: Callable[[Any, str], dict[str, Any]],
              idle_timeout: float, log: Path | None = None, abort: Callable[[dict[str, Any]], str | None] = None,
              on_record: Callable[[dict[str, Any]], None] | None = None, max_restarts: int | None = None
              ) -> list[dict[str, Any]]:
    """Every item ends with one record: the side's, or ``fail(item, reason)`` when its process died on it.

    ``item_of(rec)``: the item a record finishes (None: a record that finishes none). ``abort(rec)``: a
    reason to stop altogether (e.g. the env cannot be created), every item left then fails with it.
    """
    left = list(items)
    out: list[dict[str, Any]] = []
    restarts = 0
    while left:
        finished: list[dict[str, Any]] = []
        stop: list[str] = []

        def seen(rec: dict[str, Any]) -> None:
            # called by run_side within this iteration: the lists are this iteration's
            if rec["kind"] != "step" and item_of(rec) is not None:
                finished.append(rec)  # noqa: B023
            if abort is not None and rec["kind"] != "step" and not stop:  # noqa: B023
                why = abort(rec)
                if why:
                    stop.append(why)  # noqa: B023
            if on_record is not None:
                on_record(rec)

        run = run_side(module, argv(left), idle_timeout=idle_timeout, log=log, on_record=seen)
        for rec in finished:
            item = item_of(rec)
            if item in left:
                left.remove(item)
                out.append(rec)
        if stop:
            out += [fail(item, stop[0]) for item in left]
            break
        if left and not run.ok and run.returncode == records.RESTART_EXIT:  # it ended between items
            restarts += 1
            if max_restarts is not None and restarts > max_restarts:
                out += [fail(item, f"gave up after {restarts} side-process restarts") for item in left]
                break
            continue
        if left and not run.ok:
            tail = run.log_tail()
            out.append(fail(left.pop(0), run.reason + (f"; log: {tail}" if tail else "")))
            restarts += 1
            if max_restarts is not None and restarts > max_restarts:
                out += [fail(item, f"gave up after {restarts} side-process failures ({run.reason})") for item in left]
                break
        elif left and run.ok:  # finished cleanly without covering every item: a bug on the side
            out += [fail(item, "the side process finished without a record for it") for item in left]
            break
    return out
