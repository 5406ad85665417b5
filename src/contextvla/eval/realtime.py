"""Evaluation under inference delay: the env keeps stepping while the policy computes.

Strategies (``evaluate(..., strategy=..., delay_steps=d)``, ``contextvla eval --strategy ...
--delay-steps d``):

- ``sync``: the world waits for every chunk (``select_action`` every step; today's harness);
- ``naive``: a chunk is requested every ``n_action_steps`` steps (or, with a delay longer than
  that, as soon as the previous one arrived); during the d steps it takes, the env executes the
  previous chunk's actions; then the new chunk takes over at its action d (its index 0 is the
  request's step). When the previous chunk runs out first, its last action is held;
- ``rtc``: the same schedule, the chunk computed with real-time chunking toward the previous
  chunk's left-over (``contextvla.heads.rtc``, flow and DiT heads).

The delay is simulated deterministically (``RealTimeRunner(threaded=False)``): the new chunk is
computed from the observation at request time and applied d steps later, the exact semantics of
a delay of d control steps, so results do not depend on the machine's speed. ``"auto"`` measures
the policy's chunk latency for that strategy (median of 5 calls after one warm-up, on the first
observation of the first episode) and converts it to steps at the env's fps, ceil(latency * fps);
the measured values are recorded in ``results.json`` (``realtime.delay_auto``).

:func:`contextvla.eval.grid.realtime_grid` runs policies x strategies x delays (one comparison
per cell).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

STRATEGIES = ("sync", "naive", "rtc")
AUTO_CALLS = 5


def simulated_delay_policy(policy: Any, strategy: str, delay_steps: int):
    """``policy`` (a ContextVLAPolicy or a StreamingPolicy) behind a deterministic simulated delay."""
    from ..inference.realtime import RealTimeRunner
    from ..inference.streaming import StreamingPolicy
    from ..policy import ContextVLAPolicy

    if isinstance(policy, RealTimeRunner):
        raise ValueError("the policy is already a RealTimeRunner: pass the checkpoint policy itself")
    if not isinstance(policy, (StreamingPolicy, ContextVLAPolicy)):
        raise ValueError(f"strategy {strategy!r} needs a checkpoint policy (ContextVLAPolicy or StreamingPolicy), "
                         f"got {type(policy).__name__}")
    return RealTimeRunner(policy, strategy=strategy, delay_steps=int(delay_steps), threaded=False)


def measure_latency_ms(policy: Any, env: Any, strategy: str, *, seed: int = 0, calls: int = AUTO_CALLS,
                       camera_map: Mapping[str, str] | None = None, resize: bool = False,
                       device: Any = None) -> float:
    """Median wall time of one chunk computation for ``strategy`` (after one warm-up call), on the
    first observation of the episode with ``seed``."""
    from .build import seed_everything
    from .checks import _policy_cameras, to_policy_observation

    seed_everything(seed)
    obs, _ = env.reset(seed=seed)
    size = getattr(getattr(policy, "config", None), "image_size", None)
    pobs = to_policy_observation(obs, _policy_cameras(policy), dict(camera_map or {}),
                                 tuple(size) if (resize and size is not None) else None,
                                 device if device is not None else getattr(policy, "device", None))
    runner = simulated_delay_policy(policy, "naive" if strategy == "sync" else strategy, 0)
    try:
        with torch.inference_mode():
            for _ in range((calls + 1) * runner.execution_horizon):  # the same frame: only the time matters
                runner.select_action(pobs)
        return float(np.median([r["latency_ms"] for r in runner.requests[1:]]))
    finally:
        runner.close()


def resolve_delay(delay_steps: int | str, strategy: str, policy: Any, env: Any, *,
                  env_kwargs: Mapping[str, Any] | None = None, device: Any = None,
                  policy_kwargs: Mapping[str, Any] | None = None, seed: int = 0,
                  camera_map: Mapping[str, str] | None = None, resize: bool = False
                  ) -> tuple[int, dict[str, Any] | None]:
    """(delay in control steps, the measurement behind ``"auto"`` or None)."""
    if delay_steps == "auto":
        from .build import build_env, build_policy

        e, own = build_env(env, env_kwargs)
        try:
            p, _ = build_policy(policy, e, device, policy_kwargs)
            fps = float(getattr(e, "fps", None) or 0)
            if fps <= 0:
                raise ValueError("delay 'auto' needs the env's fps (env.fps) to convert latency to control steps")
            ms = measure_latency_ms(p, e, strategy, seed=seed, camera_map=camera_map, resize=resize, device=device)
        finally:
            if own and hasattr(e, "close"):
                e.close()
        d = int(math.ceil(ms / 1e3 * fps - 1e-9))
        info = {"latency_ms": ms, "fps": fps, "delay_steps": d, "calls": AUTO_CALLS}
        return (0 if strategy == "sync" else d), info
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
        raise ValueError(f"delay_steps must be an int >= 0 or 'auto', got {delay_steps!r}")
    if strategy == "sync" and delay_steps:
        raise ValueError(f"strategy 'sync' waits for every chunk: delay_steps={delay_steps} does not apply "
                         "(use strategy 'naive' or 'rtc')")
    return int(delay_steps), None
