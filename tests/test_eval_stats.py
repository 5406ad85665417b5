import math

import pytest

from contextvla.eval.stats import latency_summary, mcnemar_exact_p, rate_summary, wilson_interval


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [
        (5, 10, 0.2366, 0.7634),  # textbook values
        (0, 10, 0.0, 0.2775),
        (10, 10, 0.7225, 1.0),
        (0, 20, 0.0, 0.1611),
        (19, 20, 0.7639, 0.9911),
        (81, 263, 0.2553, 0.3662),  # Wilson (1927) / Newcombe (1998) style example, rounded
    ],
)
def test_wilson_known_values(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert a == pytest.approx(lo, abs=1e-4)
    assert b == pytest.approx(hi, abs=1e-4)


def test_wilson_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    for k, n in [(0, 7), (3, 7), (7, 7), (12, 50), (49, 50)]:
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        a, b = wilson_interval(k, n)
        assert a == pytest.approx(ci.low, abs=1e-9) and b == pytest.approx(ci.high, abs=1e-9)


def test_wilson_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    lo, hi = wilson_interval(1, 1)
    assert 0 < lo < 1 and hi == 1.0


def test_rate_summary():
    s = rate_summary([True, False, True, True])
    assert (s["k"], s["n"], s["rate"]) == (3, 4, 0.75)
    assert s["ci95"] == list(wilson_interval(3, 4))
    assert math.isnan(rate_summary([])["rate"])


def test_latency_summary():
    s = latency_summary([float(i) for i in range(1, 11)])
    assert s["n_calls"] == 10 and s["median_ms"] == 5.5 and s["p90_ms"] == pytest.approx(9.1)
    assert s["mean_ms"] == 5.5 and s["max_ms"] == 10.0
    assert latency_summary([])["n_calls"] == 0


def test_mcnemar():
    a = [True] * 4 + [False]
    b = [False] * 5
    assert mcnemar_exact_p(a, b) == pytest.approx(0.125)  # 4 discordant, all one way: 2 / 2**4
    assert mcnemar_exact_p(a, a) == 1.0
    assert mcnemar_exact_p([True, False], [False, True]) == 1.0
    with pytest.raises(ValueError):
        mcnemar_exact_p([True], [True, False])
