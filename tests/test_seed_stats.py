"""Success over training seeds: the hierarchical bootstrap (seeds, then episodes) and the paired test."""

import numpy as np
import pytest

from contextvla.eval.seed_stats import paired_seed_bootstrap, seed_summary


def _seeds(rates, episodes=50, seed=0):
    rng = np.random.default_rng(seed)
    return [list(rng.random(episodes) < r) for r in rates]


def test_summary_is_the_mean_over_seeds_with_a_covering_interval():
    x = [[True] * 40 + [False] * 10, [True] * 20 + [False] * 30, [True] * 30 + [False] * 20]
    s = seed_summary(x)
    assert s["mean"] == pytest.approx(0.6) and s["per_seed"] == pytest.approx([0.8, 0.4, 0.6])
    assert s["k"] == [40, 20, 30] and s["seeds"] == 3 and s["episodes"] == 50
    lo, hi = s["ci95"]
    assert 0.35 < lo < 0.6 < hi < 0.85
    # seed-to-seed spread widens the interval beyond what the episodes alone give
    same = seed_summary([[True] * 30 + [False] * 20] * 3)
    assert (hi - lo) > 1.5 * (same["ci95"][1] - same["ci95"][0])
    assert seed_summary(x) == s  # deterministic


def test_paired_test_finds_a_real_gap_and_not_a_fake_one():
    a, b = _seeds([0.8, 0.75, 0.85], seed=1), _seeds([0.3, 0.35, 0.25], seed=2)
    r = paired_seed_bootstrap(a, b)
    assert r["diff"] == pytest.approx(np.mean(a) - np.mean(b)) and r["ci95"][0] > 0.3 and r["p"] < 0.001
    rev = paired_seed_bootstrap(b, a)
    assert rev["diff"] == pytest.approx(-r["diff"]) and rev["ci95"][1] < -0.3
    same = _seeds([0.5, 0.5, 0.5], seed=3)
    assert paired_seed_bootstrap(same, same) == {"diff": 0.0, "ci95": [0.0, 0.0], "p": 1.0, "seeds": 3, "episodes": 50}
    noise = paired_seed_bootstrap(_seeds([0.5] * 3, seed=4), _seeds([0.5] * 3, seed=5))
    assert noise["p"] > 0.05 and noise["ci95"][0] < 0 < noise["ci95"][1]


def test_one_seed_that_disagrees_makes_the_gap_uncertain():
    """Two seeds far apart and one reversed: the seed is the unit, so the interval reaches zero."""
    a = _seeds([0.9, 0.9, 0.1], seed=6)
    b = _seeds([0.1, 0.1, 0.9], seed=7)
    r = paired_seed_bootstrap(a, b)
    assert r["diff"] > 0.2 and r["ci95"][0] < 0 and r["p"] > 0.05


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="same, non-zero number of episodes"):
        seed_summary([[True, False], [True]])
    with pytest.raises(ValueError, match="no training seed"):
        seed_summary([])
    with pytest.raises(ValueError, match="A has 2 seed"):
        paired_seed_bootstrap([[True, False]] * 2, [[True, False]] * 3)
