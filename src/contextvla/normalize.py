"""Feature normalization at the policy boundary.

Statistics use LeRobot's ``meta/stats.json`` shape: ``{feature: {"mean": [...], "std": [...],
"min": [...], "max": [...], "q01": [...], "q99": [...], "count": [N]}}`` (lists, one value per
dimension). Modes, chosen per feature:

- ``mean_std``:  (x - mean) / (std + eps)                      (pi0)
- ``quantile``:  2 (x - q01) / (q99 - q01 + eps) - 1           (pi0-FAST, pi0.5)
- ``identity``:  x

Styles (``normalization_style``) say where eps enters, so that a checkpoint's actions come out as
its own tooling computed them:

- ``openpi`` (default; openpi ``transforms.Normalize`` / ``Unnormalize``): eps = 1e-6 as above,
  and un-normalizing multiplies by the same ``std + eps`` / ``q99 - q01 + eps``;
- ``lerobot`` (LeRobot's ``NormalizerProcessorStep`` / ``UnnormalizerProcessorStep``, eps 1e-8):
  ``(x - mean) / (std + eps)`` but un-normalized with ``x * std + mean``; quantiles divide by
  ``q99 - q01`` (eps only where it is 0) both ways.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from .config import NORM_MODES, NORM_STYLES

EPS = 1e-6
LEROBOT_EPS = 1e-8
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

    def __init__(self, modes: Mapping[str, str], stats: Stats | None = None, dims: Mapping[str, int] | None = None,
                 style: str = "openpi"):
        super().__init__()
        if style not in NORM_STYLES:
            raise ValueError(f"normalization style {style!r} is not one of {NORM_STYLES}")
        self.modes = dict(modes)
        self.style = style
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

    def _range(self, key: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(q01, q99 - q01 with this style's eps)."""
        lo, hi = self._get(key, "q01", x), self._get(key, "q99", x)
        if self.style == "lerobot":
            return lo, torch.where(hi == lo, torch.full_like(lo, LEROBOT_EPS), hi - lo)
        return lo, hi - lo + EPS

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "mean_std":
            eps = LEROBOT_EPS if self.style == "lerobot" else EPS
            return (x - self._get(key, "mean", x)) / (self._get(key, "std", x) + eps)
        if mode == "quantile":
            lo, width = self._range(key, x)
            return 2.0 * (x - lo) / width - 1.0
        return x

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        mode = self.modes.get(key, "identity")
        if mode == "mean_std":
            std = self._get(key, "std", x)
            return x * (std if self.style == "lerobot" else std + EPS) + self._get(key, "mean", x)
        if mode == "quantile":
            lo, width = self._range(key, x)
            if self.style == "lerobot":  # LeRobot's order of operations, so the floats agree bit for bit
                return (x + 1.0) * width / 2.0 + lo
            return (x + 1.0) / 2.0 * width + lo
        return x


def _buf(key: str, name: str) -> str:
    return "stat__" + key.replace(".", "__") + "__" + name
