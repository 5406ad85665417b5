"""The records a MIKASA side process prints, one JSON object per line on stdout, and their reading.

Every record has ``"kind"``; what else it carries is documented where it is made. The kinds:

- ``env``: the env was created (``env_id``, ``make_s``, ``max_episode_steps``, ``conventions``, ...).
- ``env_error``: the env could not be created (``env_id``, ``error``): every episode asked of it fails.
- ``step``: a heartbeat during an episode (``env_id``, ``seed``, ``t``); carries nothing else.
- ``episode``: one finished episode (``env_id``, ``seed``, ``success``, ...), or one that failed
  (``error`` set, ``success`` false).
- ``probe``: the outcome of creating / resetting / stepping one env id (``probe.py``).
- ``done``: the process finished what it was asked.

Lines that are not JSON objects (a library printing to stdout) are ignored by the reader. Standard
library only: the benchmark side imports this module too.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Iterator
from typing import Any

PREFIX = "@mikasa "  # marks our lines among whatever the benchmark's libraries print
# The exit status of a side process that printed the record of the item it was on and cannot go on (e.g. a
# stage stuck past its timeout): the supervisor starts a fresh process on the items left, failing none of them.
RESTART_EXIT = 75


def emit(kind: str, **fields: Any) -> None:
    """Print one record (flushed at once: the main side reads it while the process runs)."""
    sys.stdout.write(PREFIX + json.dumps({"kind": kind, **fields}, default=_plain) + "\n")
    sys.stdout.flush()


def _plain(obj: Any) -> Any:
    for attr in ("item", "tolist"):  # numpy / torch scalars and arrays
        if hasattr(obj, attr):
            try:
                return getattr(obj, attr)()
            except (TypeError, ValueError):
                pass
    return str(obj)


def parse(line: str) -> dict[str, Any] | None:
    """The record on ``line``, or None when the line is not one of ours. A record may follow text a library
    printed without a newline (ManiSkill's ``(y|n): `` download prompt does)."""
    at = line.find(PREFIX)
    if at < 0:
        return None
    try:
        rec = json.loads(line[at + len(PREFIX):])
    except json.JSONDecodeError:
        return None
    return rec if isinstance(rec, dict) and "kind" in rec else None


def parse_all(lines: Iterable[str]) -> Iterator[dict[str, Any]]:
    for line in lines:
        rec = parse(line.rstrip("\n"))
        if rec is not None:
            yield rec


def short_error(exc: BaseException, limit: int = 400) -> str:
    """``Type: first lines of the message`` (tracebacks stay in the process's stderr log)."""
    text = f"{type(exc).__name__}: {exc}".strip()
    text = " | ".join(line.strip() for line in text.splitlines() if line.strip())
    return text if len(text) <= limit else text[: limit - 3] + "..."
