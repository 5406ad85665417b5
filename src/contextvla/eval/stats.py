"""Small statistics for evaluation reports (no scipy needed).

- :func:`wilson_interval`: the Wilson score interval for a binomial rate. Unlike the normal
  ("Wald") interval it stays inside [0, 1] and is not degenerate at 0/n or n/n, which is exactly
  where robot success rates often sit with 20-50 trials.
- :func:`rate_summary`: k, n, rate and its 95% interval in one dict.
- :func:`latency_summary`: median / p90 / mean of per-call latencies.
- :func:`mcnemar_exact_p`: a paired test for two policies run on the *same* seeds (the harness
  runs every compared policy on identical episode seeds, so the pairing is real).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

Z95 = 1.959963984540054  # the standard normal 97.5% quantile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for ``k`` successes out of ``n`` trials (default: 95%).

    Returns ``(0.0, 1.0)`` when ``n == 0`` (nothing is known).
    """
    k, n = int(k), int(n)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    # Exact ends at the boundaries (rounding otherwise leaves e.g. 1e-17 instead of 0).
    if k == 0:
        lo = 0.0
    if k == n:
        hi = 1.0
    return lo, hi


def rate_summary(outcomes: Iterable[bool], z: float = Z95) -> dict[str, float | int | list[float]]:
    """``{"k", "n", "rate", "ci95": [lo, hi]}`` for a sequence of boolean outcomes."""
    values = [bool(v) for v in outcomes]
    k, n = sum(values), len(values)
    lo, hi = wilson_interval(k, n, z)
    return {"k": k, "n": n, "rate": (k / n) if n else float("nan"), "ci95": [lo, hi]}


def latency_summary(latencies_ms: Sequence[float]) -> dict[str, float | int]:
    """Median, 90th percentile, mean and max of per-call latencies (milliseconds)."""
    x = np.asarray(list(latencies_ms), dtype=np.float64)
    if x.size == 0:
        nan = float("nan")
        return {"n_calls": 0, "median_ms": nan, "p90_ms": nan, "mean_ms": nan, "max_ms": nan}
    return {
        "n_calls": int(x.size),
        "median_ms": float(np.median(x)),
        "p90_ms": float(np.percentile(x, 90)),
        "mean_ms": float(x.mean()),
        "max_ms": float(x.max()),
    }


def mcnemar_exact_p(a: Sequence[bool], b: Sequence[bool]) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes ``a[i]`` vs ``b[i]``.

    Only discordant pairs count: with ``n01`` (a failed, b succeeded) and ``n10`` (the reverse),
    the p-value is the two-sided binomial tail of ``min(n01, n10)`` under Binomial(n01 + n10, 1/2).
    Returns 1.0 when there is no discordant pair.
    """
    if len(a) != len(b):
        raise ValueError(f"mcnemar_exact_p: paired outcomes must have the same length ({len(a)} vs {len(b)})")
    n01 = sum(1 for x, y in zip(a, b) if not x and y)
    n10 = sum(1 for x, y in zip(a, b) if x and not y)
    m = n01 + n10
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(n01, n10) + 1)) / 2.0**m
    return min(1.0, 2.0 * tail)
