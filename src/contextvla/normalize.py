"""Feature normalization at the policy boundary.

Statistics use LeRobot's ``meta/stats.json`` shape: ``{feature: {"mean": [...], "std": [...],
"min": [...], "max": [...], "q01": [...], "q99": [...], "count": [N]}}`` (lists, one value per
dimension). Modes, chosen per feature:

- ``mean_std``:  (x - mean) / (std + eps)                      (pi0)
- ``quantile``:  2 (x - q01) / (q99 - q01 + eps) - 1           (pi0-FAST, pi0.5)
- ``identity``:  x
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import torch
from torch import nn

from .config import NORM_MODES

EPS = 1e-6
REQUIRED = {"mean_std": ("mean", "std"), "quantile": ("q01", "q99"), "identity": ()}

Stats = dict[str, dict[str, list[float]]]


def load_stats(path: str | Path) -> Stats:
    data = json.loads(Path(path).read_text())
    # openpi's norm_stats.json nests everything under "norm_stats".
    return data.get("norm_stats", data)


def save_stats(stats: Stats, path: str | Path) -> None:
    Path(path).write_text(json.dumps(stats, indent=2) + "\n")


class Normalizer(nn.Module):
    """Normalizes and un-normalizes named features with fixed statistics.

    Statistics are stored as buffers (so they move with ``.to(device)`` and live in the
    checkpoint) and also as the original JSON dict (``self.stats``) for saving and checks.
    """

    def __init__(self, modes: Mapping[str, str], stats: Stats | None = None, dims: Mapping[str, int] | None = None):
        super().__init__()
        self.modes = dict(modes)
        self.stats: Stats = {}
        for key, mode in self.modes.items():
            if mode not in NORM_MODES:
                raise ValueError(f"normalization mode {mode!r} for {key!r} is not one of {NORM_MODES}")
        if stats is not None:
            self.set_stats(stats, dims)

    def set_stats(self, stats: Stats, dims: Mapping[str, int] | None = None) -> None:
        for key, mode in self.modes.items():
            if mode == "identity":
                continue
            if key not in stats:
                raise ValueError(
                    f"normalization stats have no entry for {key!r} (mode {mode!r}); "
                    f"stats cover {sorted(stats)}"
                )
            for name in REQUIRED[mode]:
                if name not in stats[key]:
                    raise ValueError(f"normalization stats for {key!r} lack {name!r}, needed by mode {mode!r}")
                values = torch.as_tensor(stats[key][name], dtype=torch.float32).flatten()
                if dims is not None and key in dims and values.numel() != dims[key]:
                    raise ValueError(
                        f"normalization stats {key!r}.{name} have {values.numel()} values, "
                        f"the policy expects {dims[key]}"
                    )
                self.register_buffer(_buf(key, name), values, persistent=False)
        self.stats = {k: {n: list(map(float, torch.as_tensor(v).flatten().tolist())) for n, v in d.items()}
                      for k, d in stats.items() if k in self.modes}

    @property
    def has_stats(self) -> bool:
        return bool(self.stats) or all(m == "identity" for m in self.modes.values())

    def _get(self, key: str, name: str, like: torch.Tensor) -> torch.Tensor:
        buf = getattr(self, _buf(key, name), None)
        if buf is None:
            raise ValueError(
                f"no normalization stats for {key!r}: pass stats to the policy (policy.set_stats) "
                f"or set normalization[{key!r}]='identity'"
            )
        return buf.to(dtype=like.dtype, device=like.device)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "mean_std":
            return (x - self._get(key, "mean", x)) / (self._get(key, "std", x) + EPS)
        if mode == "quantile":
            lo, hi = self._get(key, "q01", x), self._get(key, "q99", x)
            return 2.0 * (x - lo) / (hi - lo + EPS) - 1.0
        return x

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "mean_std":
            return x * (self._get(key, "std", x) + EPS) + self._get(key, "mean", x)
        if mode == "quantile":
            lo, hi = self._get(key, "q01", x), self._get(key, "q99", x)
            return (x + 1.0) / 2.0 * (hi - lo + EPS) + lo
        return x


def _buf(key: str, name: str) -> str:
    return "stat__" + key.replace(".", "__") + "__" + name
