"""Smoothness of an executed action sequence, at chunk switches and overall.

Actions are the executed ones: clipped to the env's action space (as the env does), then divided
by its range per dimension (``action_space.high - low`` where finite, else 1), so that dimensions
in different units (metres, a gripper command in [-1, 1]) are comparable and every number is
unit-free: a jump of 1.0 is one full range.

- ``switch_jump``: |a_t - a_{t-1}| (L2 norm of the range-normalized difference) at the steps t
  whose action is the first one of a newly computed chunk (the episode's first chunk excluded);
  reported as the mean over those steps and their maximum;
- ``step_jump_mean``: the same difference averaged over every other step (the within-chunk
  baseline the switch jumps compare with);
- ``jerk_mean``: the mean L2 norm of the third difference a_t - 3 a_{t-1} + 3 a_{t-2} - a_{t-3}
  (range-normalized, per step^3; multiply by fps^3 for per second^3).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

EPISODE_KEYS = ("switch_jump_mean", "switch_jump_max", "step_jump_mean", "jerk_mean", "chunk_switches")


def action_bounds(action_space: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the action space, (D,) each (+-inf where unknown)."""
    low, high = getattr(action_space, "low", None), getattr(action_space, "high", None)
    if low is None or high is None:
        return np.full(dim, -np.inf), np.full(dim, np.inf)
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != (dim,) or high.shape != (dim,):
        return np.full(dim, -np.inf), np.full(dim, np.inf)
    return low, high


def action_scale(action_space: Any, dim: int) -> np.ndarray:
    """(D,) per-dimension range used to normalize actions (1 where the range is unknown or infinite)."""
    low, high = action_bounds(action_space, dim)
    rng = high - low
    return np.where(np.isfinite(rng) & (rng > 0), rng, 1.0)


def episode_smoothness(actions: Sequence[np.ndarray], switch_steps: Iterable[int], scale: np.ndarray,
                       low: np.ndarray | None = None, high: np.ndarray | None = None) -> dict[str, Any]:
    """Per-episode metrics (see the module doc); ``switch_steps``: indices t of chunk switches;
    ``low`` / ``high``: the action space's bounds the actions are clipped to."""
    a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    if low is not None and high is not None:
        a = np.clip(a, low, high)
    a = a / scale
    diff = np.linalg.norm(np.diff(a, axis=0), axis=1) if len(a) > 1 else np.zeros(0)  # diff[t-1] = |a_t - a_{t-1}|
    switches = sorted({int(t) for t in switch_steps if 1 <= int(t) < len(a)})
    at_switch = diff[[t - 1 for t in switches]] if switches else np.zeros(0)
    other = np.delete(diff, [t - 1 for t in switches]) if len(diff) else diff
    jerk = np.linalg.norm(a[3:] - 3 * a[2:-1] + 3 * a[1:-2] - a[:-3], axis=1) if len(a) > 3 else np.zeros(0)
    return {
        "switch_jump_mean": float(at_switch.mean()) if len(at_switch) else float("nan"),
        "switch_jump_max": float(at_switch.max()) if len(at_switch) else float("nan"),
        "step_jump_mean": float(other.mean()) if len(other) else float("nan"),
        "jerk_mean": float(jerk.mean()) if len(jerk) else float("nan"),
        "chunk_switches": len(switches),
    }


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and np.isfinite(v)]


def summarize(episodes: Sequence[Any]) -> dict[str, Any]:
    """Aggregate over episodes (objects or dicts with the ``EPISODE_KEYS``): switch jumps weighted by
    the number of switches, the maximum over all episodes, the mean per-episode maximum."""
    def get(e, k):
        return e.get(k) if isinstance(e, dict) else getattr(e, k, None)

    n = [int(get(e, "chunk_switches") or 0) for e in episodes]
    means = [get(e, "switch_jump_mean") for e in episodes]
    total = sum(k for k, m in zip(n, means) if m is not None and np.isfinite(m))
    weighted = sum(k * m for k, m in zip(n, means) if m is not None and np.isfinite(m))
    maxima = _finite(get(e, "switch_jump_max") for e in episodes)
    steps = _finite(get(e, "step_jump_mean") for e in episodes)
    jerks = _finite(get(e, "jerk_mean") for e in episodes)
    return {
        "switch_jump_mean": weighted / total if total else None,
        "switch_jump_max": max(maxima) if maxima else None,
        "switch_jump_episode_max_mean": float(np.mean(maxima)) if maxima else None,
        "step_jump_mean": float(np.mean(steps)) if steps else None,
        "jerk_mean": float(np.mean(jerks)) if jerks else None,
        "chunk_switches": int(sum(n)),
        "units": "range-normalized actions (1.0 = the full action range of a dimension); jerk per step^3",
    }
