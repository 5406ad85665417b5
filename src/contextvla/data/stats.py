"""Normalization statistics in LeRobot's ``meta/stats.json`` shape, computed in one streaming pass.

Per numeric feature: ``min, max, mean, std, count, q01, q10, q50, q90, q99`` (lists, one value per
dimension; ``count`` = [number of frames]). Camera features get per-channel stats of shape (3, 1, 1)
in [0, 1] like LeRobot. This is the dict :mod:`contextvla.normalize` reads.

How each number is obtained
---------------------------
- ``mean``/``std``/``min``/``max``/``count``: exact (float64 running sums merged with Chan's formula;
  ``std`` is the population std, ``ddof=0``, like ``numpy.std``).
- Quantiles of numeric features (:class:`RunningStats`): a fixed-bin histogram per dimension on a
  power-of-two grid. Bin ``k`` covers ``[k w, (k+1) w)`` with ``w = 2**e``; ``B`` consecutive bins
  are kept. When data falls outside, the window first slides; if the occupied span exceeds ``B``
  bins, ``w`` doubles and pairs of bins merge *exactly* (no count is ever redistributed, so no
  error accumulates over the stream). No first pass is needed.
  Error bound: the reported p-quantile lies in the same bin as the order statistic
  ``x_(floor(p (N-1)))`` (0-based), so ``|q_hat - x_(i)| <= w`` with
  ``w <= 2 (max - min) / (B - 2)`` (``w`` is exposed as :attr:`RunningStats.bin_width`). Against
  ``numpy.quantile`` (linear interpolation between ``x_(i)`` and ``x_(i+1)``) the error is at most
  ``w + (x_(i+1) - x_(i))``. With the default ``B = 5000`` that is about 0.04 % of the range.
- Per-episode statistics (stored in ``meta/episodes``) see the whole episode at once and are exact
  (``numpy.quantile``).
- Images: per-channel statistics of a sample of frames (up to :data:`IMAGE_SAMPLES_PER_EPISODE`
  evenly spaced frames per episode; frames >= 300 px are subsampled by striding to about 150 px),
  computed on the uint8 pixels *before* video compression with 256-level histograms, so the
  quantiles are exact for the sampled pixels. The sampling is the only approximation.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
DEFAULT_BINS = 5000
IMAGE_SAMPLES_PER_EPISODE = 100


def _qkeys(quantiles: Iterable[float]) -> list[str]:
    return [f"q{int(round(q * 100)):02d}" for q in quantiles]


class RunningStats:
    """Streaming per-dimension statistics of vectors (see the module docstring for the error bound)."""

    def __init__(self, num_bins: int = DEFAULT_BINS, quantiles: Iterable[float] = QUANTILES):
        if num_bins < 4 or num_bins % 2:
            raise ValueError(f"num_bins must be an even number >= 4, got {num_bins}")
        self.num_bins = int(num_bins)
        self.quantiles = tuple(quantiles)
        self.count = 0
        self._mean: np.ndarray | None = None
        self._m2: np.ndarray | None = None
        self._min: np.ndarray | None = None
        self._max: np.ndarray | None = None
        self._exp: np.ndarray | None = None  # bin width 2**exp per dim
        self._k0: np.ndarray | None = None  # global index of the first kept bin per dim
        self._hist: np.ndarray | None = None  # (D, B) int64

    @property
    def dim(self) -> int:
        return 0 if self._mean is None else self._mean.size

    @property
    def bin_width(self) -> np.ndarray:
        return np.ldexp(1.0, self._exp)

    def update(self, batch: np.ndarray) -> None:
        """Add a batch of vectors, shape (N, D) (or (N,) for scalars)."""
        x = np.asarray(batch, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        x = x.reshape(-1, x.shape[-1])
        n = x.shape[0]
        if n == 0:
            return
        if not np.isfinite(x).all():
            raise ValueError("statistics input contains NaN or inf")
        bmin, bmax = x.min(0), x.max(0)
        bmean = x.mean(0)
        bm2 = ((x - bmean) ** 2).sum(0)
        if self._mean is None:
            d = x.shape[1]
            self._mean, self._m2, self._min, self._max = bmean, bm2, bmin, bmax
            span = bmax - bmin
            mag = np.maximum(np.abs(bmin), np.abs(bmax))
            # smallest power-of-two width that fits the first batch in B-1 bins; constant dims get a
            # tiny width (relative to their magnitude) that doubles as data spreads out.
            exp = np.where(span > 0, np.ceil(np.log2(np.where(span > 0, span, 1.0) / (self.num_bins - 2))),
                           np.floor(np.log2(np.where(mag > 0, mag, 1.0))) - 40)
            self._exp = exp.astype(np.int32)
            self._k0 = np.floor(np.ldexp(bmin, -self._exp)).astype(np.int64)
            self._hist = np.zeros((d, self.num_bins), dtype=np.int64)
            self._fit(np.arange(d))
            self.count = n
        else:
            if x.shape[1] != self.dim:
                raise ValueError(f"vector length {x.shape[1]} does not match the first batch ({self.dim})")
            total = self.count + n
            delta = bmean - self._mean
            self._mean = self._mean + delta * (n / total)
            self._m2 = self._m2 + bm2 + delta ** 2 * (self.count * n / total)
            self.count = total
            grew = (bmin < self._min) | (bmax > self._max)
            self._min = np.minimum(self._min, bmin)
            self._max = np.maximum(self._max, bmax)
            if grew.any():
                self._fit(np.nonzero(grew)[0])
        self._add(x)

    def _fit(self, dims: np.ndarray) -> None:
        """Slide / coarsen the histogram window of ``dims`` so that [min, max] fits in it."""
        b = self.num_bins
        for d in dims:
            while True:
                lo = int(np.floor(np.ldexp(self._min[d], -int(self._exp[d]))))
                hi = int(np.floor(np.ldexp(self._max[d], -int(self._exp[d]))))
                if hi - lo + 1 <= b:
                    break
                # double the width: global bin k -> k // 2 (exact merge of aligned pairs)
                ks = np.arange(self._k0[d], self._k0[d] + b) // 2
                new_k0 = int(self._k0[d]) // 2
                self._hist[d] = np.bincount(ks - new_k0, weights=self._hist[d], minlength=b)[:b].astype(np.int64)
                self._k0[d] = new_k0
                self._exp[d] += 1
            k0 = int(self._k0[d])
            if lo < k0 or hi >= k0 + b:  # slide the window (occupied bins all lie within [lo, hi])
                new_k0 = lo if lo < k0 else hi - b + 1
                old = self._hist[d].copy()
                self._hist[d] = 0
                shift = k0 - new_k0
                src = slice(max(0, -shift), min(b, b - shift))
                dst = slice(src.start + shift, src.stop + shift)
                self._hist[d, dst] = old[src]
                self._k0[d] = new_k0

    def _add(self, x: np.ndarray) -> None:
        b = self.num_bins
        k = np.floor(np.ldexp(x, -self._exp[None, :])).astype(np.int64) - self._k0[None, :]
        k = np.clip(k, 0, b - 1)  # only float edge cases; the window covers [min, max]
        flat = (k + np.arange(self.dim)[None, :] * b).ravel()
        self._hist += np.bincount(flat, minlength=self.dim * b).reshape(self.dim, b)

    def quantile(self, p: float) -> np.ndarray:
        """Estimate of the p-quantile per dimension (error bound in the module docstring)."""
        if self.count == 0:
            raise ValueError("no data")
        r = p * (self.count - 1)
        i = int(np.floor(r))
        out = np.empty(self.dim)
        w = self.bin_width
        for d in range(self.dim):
            cum = np.cumsum(self._hist[d])
            j = int(np.searchsorted(cum, i, side="right"))  # bin holding order statistic i
            before = cum[j - 1] if j > 0 else 0
            cnt = self._hist[d, j]
            lo = (self._k0[d] + j) * w[d]
            # the cnt samples of bin j are assumed spread evenly (at the centres of cnt sub-bins)
            est = lo + w[d] * (r - before + 0.5) / cnt
            out[d] = min(max(est, lo, self._min[d]), lo + w[d], self._max[d])
        return out

    def result(self) -> dict[str, np.ndarray]:
        if self.count == 0:
            raise ValueError("no data")
        res = {
            "min": self._min.copy(),
            "max": self._max.copy(),
            "mean": self._mean.copy(),
            "std": np.sqrt(np.maximum(self._m2 / self.count, 0.0)),
            "count": np.array([self.count], dtype=np.int64),
        }
        for key, q in zip(_qkeys(self.quantiles), self.quantiles):
            res[key] = self.quantile(q)
        return res


def array_stats(x: np.ndarray, quantiles: Iterable[float] = QUANTILES) -> dict[str, np.ndarray]:
    """Exact statistics of a whole array (N, D) or (N,) along axis 0 (per-episode stats)."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    quantiles = tuple(quantiles)
    res = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0),
           "count": np.array([x.shape[0]], dtype=np.int64)}
    qs = np.quantile(x, quantiles, axis=0)
    for key, q in zip(_qkeys(quantiles), qs):
        res[key] = q
    return res


# --------------------------------------------------------------------------------------------------
# Images: 256-level histograms per channel (exact for the sampled pixels).
# --------------------------------------------------------------------------------------------------
def sample_frame_indices(length: int, max_samples: int = IMAGE_SAMPLES_PER_EPISODE) -> np.ndarray:
    n = min(length, max_samples)
    return np.unique(np.round(np.linspace(0, length - 1, n)).astype(np.int64))


def _subsample_pixels(frames: np.ndarray) -> np.ndarray:
    h, w = frames.shape[1:3]
    if max(h, w) < 300:
        return frames
    step = max(1, max(h, w) // 150)
    return frames[:, ::step, ::step]


def image_histogram(frames: np.ndarray) -> np.ndarray:
    """(3, 256) pixel-value counts of uint8 frames (T, H, W, 3)."""
    frames = _subsample_pixels(np.asarray(frames))
    if frames.dtype != np.uint8:
        raise ValueError(f"image statistics expect uint8 frames, got {frames.dtype}")
    c = frames.shape[-1]
    flat = frames.reshape(-1, c)
    return np.stack([np.bincount(flat[:, i], minlength=256) for i in range(c)]).astype(np.int64)


def histogram_stats(hist: np.ndarray, num_frames: int, quantiles: Iterable[float] = QUANTILES) -> dict[str, np.ndarray]:
    """LeRobot-shaped image stats (values in [0, 1], shape (C, 1, 1)) from (C, 256) counts."""
    hist = np.asarray(hist, dtype=np.int64)
    levels = np.arange(hist.shape[1], dtype=np.float64) / 255.0
    n = hist.sum(1).astype(np.float64)
    mean = (hist * levels).sum(1) / n
    var = (hist * (levels[None, :] - mean[:, None]) ** 2).sum(1) / n
    nz = hist > 0
    res = {
        "min": np.array([levels[np.argmax(r)] for r in nz]),
        "max": np.array([levels[len(r) - 1 - np.argmax(r[::-1])] for r in nz]),
        "mean": mean,
        "std": np.sqrt(var),
    }
    quantiles = tuple(quantiles)
    cum = np.cumsum(hist, axis=1)
    for key, q in zip(_qkeys(quantiles), quantiles):
        vals = []
        for c in range(hist.shape[0]):
            r = q * (n[c] - 1)
            lo_i, hi_i = int(np.floor(r)), int(np.ceil(r))
            a = levels[np.searchsorted(cum[c], lo_i, side="right")]
            b = levels[np.searchsorted(cum[c], hi_i, side="right")]
            vals.append(a + (r - lo_i) * (b - a))  # numpy's linear interpolation, exactly
        res[key] = np.array(vals)
    out = {k: v.reshape(-1, 1, 1) for k, v in res.items()}
    out["count"] = np.array([int(num_frames)], dtype=np.int64)
    return out


# --------------------------------------------------------------------------------------------------
# Shapes and (de)serialization
# --------------------------------------------------------------------------------------------------
def to_jsonable(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, list]]:
    out: dict[str, dict[str, list]] = {}
    for key, st in stats.items():
        out[key] = {}
        for name, v in st.items():
            arr = np.asarray(v)
            out[key][name] = arr.astype(np.int64).tolist() if name == "count" else arr.astype(np.float64).tolist()
    return out


def aggregate(stats_list: list[Mapping[str, Mapping[str, Any]]]) -> dict[str, dict[str, np.ndarray]]:
    """Combine stats of disjoint parts: exact for min/max/mean/std/count; quantiles conservatively
    (min of the parts' lower quantiles, max of the upper ones, like LeRobot's ``aggregate_stats``).
    Only used when raw data is not available (e.g. merging stats files)."""
    keys = {k for s in stats_list for k in s}
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in keys:
        parts = [s[key] for s in stats_list if key in s]
        counts = np.array([float(np.asarray(p["count"]).ravel()[0]) for p in parts])
        means = np.stack([np.asarray(p["mean"], dtype=np.float64) for p in parts])
        var = np.stack([np.asarray(p["std"], dtype=np.float64) ** 2 for p in parts])
        w = counts.reshape(-1, *([1] * (means.ndim - 1)))
        mean = (means * w).sum(0) / counts.sum()
        total_var = ((var + (means - mean) ** 2) * w).sum(0) / counts.sum()
        agg = {"min": np.min([np.asarray(p["min"]) for p in parts], 0),
               "max": np.max([np.asarray(p["max"]) for p in parts], 0),
               "mean": mean, "std": np.sqrt(total_var), "count": np.array([int(counts.sum())])}
        for qk in {k for p in parts for k in p if k.startswith("q") and k[1:].isdigit()}:
            if all(qk in p for p in parts):
                vals = np.stack([np.asarray(p[qk]) for p in parts])
                agg[qk] = vals.min(0) if int(qk[1:]) <= 50 else vals.max(0)
        out[key] = agg
    return out


# --------------------------------------------------------------------------------------------------
# Recomputing the statistics of an existing dataset (one streaming pass over data/)
# --------------------------------------------------------------------------------------------------
def compute_stats(root: str | Path, *, images: bool = False, write: bool = True,
                  num_bins: int = DEFAULT_BINS) -> dict[str, dict[str, np.ndarray]]:
    """Statistics of every numeric feature of a local dataset, reading ``data/`` once in batches.

    ``images=True`` also recomputes camera statistics from up to
    :data:`IMAGE_SAMPLES_PER_EPISODE` decoded frames per episode (after compression, unlike the
    writer's); otherwise camera entries of the existing ``meta/stats.json`` are kept.
    ``write=True`` saves the result to ``meta/stats.json``.
    """
    import json

    import pyarrow.parquet as pq

    from . import format as fmt

    root = Path(root)
    info = fmt.load_info(root)
    keys = fmt.numeric_keys(info["features"])
    running = {k: RunningStats(num_bins) for k in keys}
    paths = sorted((root / fmt.DATA_DIR).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise FileNotFoundError(f"no parquet files in {root / fmt.DATA_DIR}")
    from .reader import column_to_numpy

    for path in paths:
        for batch in pq.ParquetFile(path).iter_batches(batch_size=65536, columns=keys):
            for key in keys:
                values = column_to_numpy(batch.column(key)).astype(np.float64)
                running[key].update(values.reshape(len(values), -1))
    out: dict[str, dict[str, np.ndarray]] = {k: r.result() for k, r in running.items() if r.count}
    stats_path = root / fmt.STATS_PATH
    old = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
    for key in fmt.video_keys(info["features"]):
        if images:
            out[key] = _video_stats(root, key)
        elif key in old:
            out[key] = {n: np.asarray(v) for n, v in old[key].items()}
    if write:
        fmt.write_json(to_jsonable(out), stats_path)
    return out


def _video_stats(root: Path, key: str) -> dict[str, np.ndarray]:
    from .reader import LeRobotDataset

    ds = LeRobotDataset(root, keys=[key])
    hist = np.zeros((3, 256), dtype=np.int64)
    count = 0
    for ep in ds.episodes:
        start, end = ds.episode_bounds(ep)
        rows = start + sample_frame_indices(end - start)
        frames = ds.decode(key, rows)
        hist += image_histogram(frames)
        count += len(rows)
    return histogram_stats(hist, count)
