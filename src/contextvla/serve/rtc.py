"""The optional ``"rtc"`` field of a request: real-time chunking on the server.

An openpi client sends observations only and gets plain chunks; that stays the default. A
client that executes chunks asynchronously (the next one is requested while the current one
runs) may add, in the same message::

    "rtc": {"prev_chunk_left_over": float (L, action_dim),   # raw actions, from this frame's step on
            "inference_delay": int,                          # steps until the new chunk will be used
            "execution_horizon": int,                        # optional, default H - L
            "max_guidance_weight": float,                    # optional, default 5 (the paper's beta)
            "schedule": "exp" | "linear" | "ones" | "zeros"} # optional, default "exp"

and the server computes the chunk with real-time chunking toward ``prev_chunk_left_over``
(``contextvla.heads.rtc``: entry 0 is the action the robot executes at the step of this frame;
its first ``inference_delay`` entries are what it executes while waiting). The reply's chunk has
index 0 = the step of this frame, as always; the client switches to it at its index
``inference_delay`` (or at the realized delay). A malformed field gets an error reply naming the
key and leaves the episode as it was; a head without RTC (FAST) answers with the reason. The
field is ignored in a message with ``"infer": False``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..heads.rtc import DEFAULT_MAX_GUIDANCE_WEIGHT, RTCInputs
from .mapping import ObservationError

FIELDS = ("prev_chunk_left_over", "inference_delay", "execution_horizon", "max_guidance_weight", "schedule")


def _int(raw: Mapping[str, Any], key: str) -> int | None:
    v = raw.get(key)
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ObservationError(f"rtc.{key}: expected an int, got {v!r}")
    return int(v)


def parse_rtc(raw: Any, policy: Any) -> RTCInputs:
    """``RTCInputs`` from a request's ``"rtc"`` value, checked against ``policy`` (batch of one)."""
    if not isinstance(raw, Mapping):
        raise ObservationError(f"rtc: expected a dict with keys {list(FIELDS[:2])} (and optionally "
                               f"{list(FIELDS[2:])}), got {type(raw).__name__}")
    unknown = sorted(set(map(str, raw)) - set(FIELDS))
    if unknown:
        raise ObservationError(f"rtc: unknown field(s) {unknown}; known: {list(FIELDS)}")
    if "prev_chunk_left_over" not in raw or "inference_delay" not in raw:
        raise ObservationError("rtc: needs 'prev_chunk_left_over' (L, action_dim) and 'inference_delay' (int)")
    left = raw["prev_chunk_left_over"]
    try:
        left = np.array(left, dtype=np.float32)  # a writable copy (msgpack arrays are read-only views)
    except (TypeError, ValueError) as e:
        raise ObservationError(f"rtc.prev_chunk_left_over: expected a float array (L, action_dim) ({e})") from None
    weight = raw.get("max_guidance_weight", DEFAULT_MAX_GUIDANCE_WEIGHT)
    if isinstance(weight, (bool, np.bool_)) or not isinstance(weight, (int, float, np.integer, np.floating)):
        raise ObservationError(f"rtc.max_guidance_weight: expected a number, got {weight!r}")
    schedule = raw.get("schedule", "exp")
    if not isinstance(schedule, str):
        raise ObservationError(f"rtc.schedule: expected a str, got {schedule!r}")
    rtc = RTCInputs(prev_chunk_left_over=left, inference_delay=_int(raw, "inference_delay"),
                    execution_horizon=_int(raw, "execution_horizon"), max_guidance_weight=float(weight),
                    schedule=schedule)
    try:  # the same checks the policy runs, before anything touches the episode
        policy.rtc_guide(rtc, 1, policy.device)
    except (TypeError, ValueError) as e:
        raise ObservationError(str(e) if str(e).startswith("rtc") else f"rtc: {e}") from None
    return rtc


def metadata(policy: Any) -> dict[str, Any]:
    head = policy.head
    return {"supported": head.supports_rtc, "fields": list(FIELDS),
            "default_max_guidance_weight": DEFAULT_MAX_GUIDANCE_WEIGHT, "default_schedule": "exp",
            **({} if head.supports_rtc else {"reason": head.rtc_unsupported})}
