"""Every named preset, in one place: what ``--preset NAME`` can name.

- ``PRESETS`` (``policy.py``): policy presets, ``ContextVLAConfig.from_preset(name, **overrides)``
  (``tiny``, ``demo``, ``pi0``, ``qwen_3b``, ...): dicts of overrides on the ``ContextVLAConfig`` defaults.
- ``TRAIN_PRESETS`` (``train.py``): train presets, ``load_config(preset=name)`` / ``contextvla train
  --preset NAME`` (the paper's appendix table and the CPU presets): dicts of overrides on the
  ``TrainConfig`` defaults; each names its policy preset (``policy_preset``).

A preset is a function returning a fresh plain dict (JSON-shaped, nested like ``to_dict()``), merged
by the one merge rule (``contextvla.schema.merge``) and validated by building the config. The YAML
files under ``configs/`` are not presets: they are run configs (a train preset plus a dataset, a run
name, paths) given with ``--config``.

Torch-free, imports nothing outside this package.
"""

from __future__ import annotations

from .policy import PRESETS
from .train import TRAIN_PRESETS, preset_overrides

__all__ = ["PRESETS", "TRAIN_PRESETS", "preset_overrides"]
