"""Streaming statistics against numpy: exact moments, quantiles within the documented bound."""

import json

import numpy as np
import pytest

from contextvla.data import LeRobotWriter, RunningStats, compute_stats
from contextvla.data.stats import array_stats, histogram_stats, image_histogram
from contextvla.normalize import Normalizer


def stream(rng):
    """Batches whose range keeps growing in both directions (forces sliding and re-binning)."""
    out = []
    for i in range(30):
        scale = 1.0 + i
        b = np.stack([
            rng.normal(0.0, scale, 500),  # widening
            rng.normal(50.0 - 3 * i, 0.1, 500),  # drifting, narrow
            np.full(500, 7.25),  # constant
            rng.exponential(2.0, 500) * (1 if i < 20 else 100),  # heavy jump late
            rng.integers(-3, 4, 500).astype(float),  # discrete
        ], axis=1)
        out.append(b)
    return out


@pytest.mark.parametrize("num_bins", [5000, 64])
def test_running_stats_vs_numpy(num_bins):
    rng = np.random.default_rng(1)
    batches = stream(rng)
    rs = RunningStats(num_bins=num_bins)
    for b in batches:
        rs.update(b)
    x = np.concatenate(batches)
    res = rs.result()
    np.testing.assert_allclose(res["mean"], x.mean(0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res["std"], x.std(0), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(res["min"], x.min(0))
    np.testing.assert_array_equal(res["max"], x.max(0))
    assert res["count"].tolist() == [len(x)]
    w = rs.bin_width
    bound = 2 * (x.max(0) - x.min(0)) / (num_bins - 2)
    assert np.all(w[x.max(0) > x.min(0)] <= bound[x.max(0) > x.min(0)])
    for key, p in (("q01", 0.01), ("q10", 0.10), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)):
        lower = np.quantile(x, p, axis=0, method="lower")  # the order statistic x_(floor(p (N-1)))
        assert np.all(np.abs(res[key] - lower) <= w + 1e-12), (key, res[key], lower, w)
        lin = np.quantile(x, p, axis=0)
        upper = np.quantile(x, p, axis=0, method="higher")
        assert np.all(np.abs(res[key] - lin) <= w + (upper - lower) + 1e-12)
    # the constant dimension is exact
    assert res["q01"][2] == res["q99"][2] == 7.25


def test_default_bins_error_is_tiny_relative_to_range():
    rng = np.random.default_rng(2)
    rs = RunningStats()
    parts = [rng.uniform(-1, 1, (4000, 3)) * (k + 1) for k in range(10)]
    for p in parts:
        rs.update(p)
    x = np.concatenate(parts)
    rel = np.abs(rs.quantile(0.99) - np.quantile(x, 0.99, axis=0)) / (x.max(0) - x.min(0))
    assert rel.max() < 5e-4


def test_histogram_image_stats_exact():
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (7, 10, 12, 3), dtype=np.uint8)
    st = histogram_stats(image_histogram(frames), len(frames))
    px = frames.reshape(-1, 3).astype(np.float64) / 255
    assert st["mean"].shape == (3, 1, 1) and st["count"].tolist() == [7]
    np.testing.assert_allclose(st["mean"].ravel(), px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(st["std"].ravel(), px.std(0), rtol=1e-10)
    np.testing.assert_array_equal(st["min"].ravel(), px.min(0))
    np.testing.assert_array_equal(st["max"].ravel(), px.max(0))
    for key, p in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        np.testing.assert_allclose(st[key].ravel(), np.quantile(px, p, axis=0), rtol=1e-12)


def test_array_stats_exact():
    x = np.random.default_rng(4).normal(size=(33, 2))
    st = array_stats(x)
    np.testing.assert_allclose(st["q01"], np.quantile(x, 0.01, axis=0))
    assert st["count"].tolist() == [33]
    assert array_stats(np.arange(5.0))["mean"].shape == (1,)


def test_dataset_stats_file_and_recompute(tmp_path):
    rng = np.random.default_rng(5)
    root = tmp_path / "ds"
    features = {"observation.images.cam": {"dtype": "video", "shape": [16, 16, 3]},
                "observation.state": {"dtype": "float32", "shape": [3]},
                "action": {"dtype": "float64", "shape": [2]}}
    states, actions = [], []
    with LeRobotWriter(root, fps=5, features=features) as w:
        for e in range(4):
            n = 15 + 5 * e
            s = (rng.normal(size=(n, 3)) * (e + 1)).astype(np.float32)
            a = rng.normal(size=(n, 2)) + e
            states.append(s)
            actions.append(a)
            w.add_episode({"observation.images.cam": rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),
                           "observation.state": s, "action": a}, task="t")
    stats = json.loads((root / "meta/stats.json").read_text())
    for key, arrs in (("observation.state", states), ("action", actions)):
        x = np.concatenate(arrs).astype(np.float64)
        np.testing.assert_allclose(stats[key]["mean"], x.mean(0), rtol=1e-9)
        np.testing.assert_allclose(stats[key]["std"], x.std(0), rtol=1e-9)
        assert stats[key]["count"] == [len(x)]
        w = 2 * (x.max(0) - x.min(0)) / (5000 - 2)
        gap = np.quantile(x, 0.99, axis=0, method="higher") - np.quantile(x, 0.99, axis=0, method="lower")
        assert np.all(np.abs(np.array(stats[key]["q99"]) - np.quantile(x, 0.99, axis=0)) <= w + gap)
    assert np.array(stats["observation.images.cam"]["mean"]).shape == (3, 1, 1)
    assert stats["index"]["max"] == [sum(15 + 5 * e for e in range(4)) - 1]
    # one streaming pass over data/ gives the same numbers; camera stats are kept
    (root / "meta/stats.json").unlink()
    again = compute_stats(root)
    x = np.concatenate(states).astype(np.float64)
    tol = 2 * 2 * (x.max(0) - x.min(0)) / (5000 - 2)  # both estimates within one bin of the same sample
    assert np.all(np.abs(again["observation.state"]["q01"] - np.array(stats["observation.state"]["q01"])) <= tol)
    np.testing.assert_allclose(again["action"]["std"], stats["action"]["std"])
    vid = compute_stats(root, images=True, write=False)["observation.images.cam"]
    np.testing.assert_allclose(vid["mean"], np.array(stats["observation.images.cam"]["mean"]), atol=0.02)
    # the shape the policy's Normalizer reads
    norm = Normalizer({"observation.state": "quantile", "action": "mean_std"},
                      stats=json.loads((root / "meta/stats.json").read_text()), dims={"observation.state": 3})
    assert norm.has_stats
