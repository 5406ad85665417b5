"""Success rates over several training seeds, and paired comparisons whose unit of replication is
the training seed.

One cell of a ranking grid (a method on a task) is trained with S seeds and each run is evaluated
on the same E episode seeds. Two sources of noise move its success rate: which episodes were drawn
(what a Wilson interval over E episodes covers) and which training run came out (what only more
training seeds show; two runs of one recipe have differed by 7 of 20 episodes here). Both are
resampled by a **hierarchical bootstrap**: draw S training seeds with replacement, then, inside each
drawn seed, E episodes with replacement; the statistic is the mean over the drawn seeds.

- :func:`seed_summary`: a cell's mean success over its seeds with the bootstrap 95% interval and
  the per-seed rates.
- :func:`paired_seed_bootstrap`: method A minus method B on the same task. Seeds are paired by
  index (seed s of A and of B share the data order and initialization seed) and episodes by index
  (identical episode seeds), so one draw resamples the same seeds and the same episodes for both.
  Returns the mean difference, its 95% interval and a two-sided bootstrap p-value
  (``2 * min(P(d <= 0), P(d >= 0))``, capped at 1).

With 3 seeds the interval is wide by construction: it says how much a 3-seed mean can be trusted.
Everything is deterministic for a given ``rng_seed``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

REPS = 10_000  # bootstrap draws
RNG_SEED = 0


def _matrix(per_seed: Sequence[Sequence[bool]], what: str) -> np.ndarray:
    rows = [np.asarray(list(r), dtype=bool) for r in per_seed]
    if not rows:
        raise ValueError(f"{what}: no training seed")
    lengths = {len(r) for r in rows}
    if len(lengths) != 1 or 0 in lengths:
        raise ValueError(f"{what}: every training seed needs the same, non-zero number of episodes "
                         f"(got {[len(r) for r in rows]})")
    return np.stack(rows).astype(np.float64)


def _draws(n_seeds: int, n_episodes: int, reps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Seed indices (reps, S) and, inside each drawn seed, episode indices (reps, S, E)."""
    seeds = rng.integers(0, n_seeds, size=(reps, n_seeds))
    episodes = rng.integers(0, n_episodes, size=(reps, n_seeds, n_episodes))
    return seeds, episodes


def _resampled_means(x: np.ndarray, seeds: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Mean over drawn seeds of the mean over drawn episodes, per draw: (reps,)."""
    picked = x[seeds[..., None], episodes]  # (reps, S, E)
    return picked.mean(axis=(1, 2))


def seed_summary(per_seed: Sequence[Sequence[bool]], reps: int = REPS, rng_seed: int = RNG_SEED) -> dict:
    """``{"mean", "ci95": [lo, hi], "per_seed": [rate, ...], "k": [k, ...], "seeds", "episodes"}``."""
    x = _matrix(per_seed, "seed_summary")
    s, e = x.shape
    seeds, episodes = _draws(s, e, reps, np.random.default_rng(rng_seed))
    means = _resampled_means(x, seeds, episodes)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"mean": float(x.mean()), "ci95": [float(lo), float(hi)], "per_seed": [float(v) for v in x.mean(axis=1)],
            "k": [int(v) for v in x.sum(axis=1)], "seeds": s, "episodes": e}


def paired_seed_bootstrap(a: Sequence[Sequence[bool]], b: Sequence[Sequence[bool]], reps: int = REPS,
                          rng_seed: int = RNG_SEED) -> dict:
    """A minus B: ``{"diff", "ci95": [lo, hi], "p", "seeds", "episodes"}`` (see the module docstring)."""
    xa, xb = _matrix(a, "paired_seed_bootstrap (A)"), _matrix(b, "paired_seed_bootstrap (B)")
    if xa.shape != xb.shape:
        raise ValueError(f"paired_seed_bootstrap: A has {xa.shape[0]} seed(s) x {xa.shape[1]} episodes, "
                         f"B {xb.shape[0]} x {xb.shape[1]}: pairing needs the same seeds and episodes")
    s, e = xa.shape
    seeds, episodes = _draws(s, e, reps, np.random.default_rng(rng_seed))
    d = _resampled_means(xa - xb, seeds, episodes)
    lo, hi = np.percentile(d, [2.5, 97.5])
    p = 1.0 if np.all(d == 0) else min(1.0, 2.0 * min(float(np.mean(d <= 0)), float(np.mean(d >= 0))))
    return {"diff": float((xa - xb).mean()), "ci95": [float(lo), float(hi)], "p": p, "seeds": s, "episodes": e}
