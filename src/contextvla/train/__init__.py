"""Training: ``TrainConfig`` (+ presets from the paper's appendix), the ``Trainer`` (accelerate:
1 CPU process to many GPUs), atomic checkpoints with exact resume, logging, ``contextvla train``.

>>> from contextvla.train import load_config, Trainer
>>> cfg = load_config("configs/cpu_small_pnp.yaml", ["steps=100", "optimizer.lr=1e-4"])
>>> result = Trainer(cfg).train()          # or Trainer(cfg, resume=True).train()
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "TRAIN_PRESETS",
    "CheckpointWriteError",
    "ConfigError",
    "DataLoadError",
    "NonFiniteLossError",
    "TrainConfig",
    "TrainError",
    "TrainResult",
    "Trainer",
    "load_config",
    "loader_vs_step",
    "train",
]

_LAZY = {
    "ConfigError": ".config", "TrainConfig": ".config", "load_config": ".config",
    "TRAIN_PRESETS": "..presets",
    "TrainError": ".errors", "NonFiniteLossError": ".errors", "DataLoadError": ".errors",
    "CheckpointWriteError": ".errors",
    "Trainer": ".loop", "TrainResult": ".loop", "train": ".loop",
    "loader_vs_step": ".bench",
}


def __getattr__(name: str) -> Any:  # lazy: `import contextvla.train.config` stays light
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
