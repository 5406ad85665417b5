"""``--policy.init_from``: the first weights of a fresh plugin policy.

- ``pi0:<dir or hub id>``: a pi0 checkpoint in LeRobot's or openpi's PyTorch layout, through
  :func:`contextvla.weights.pi0.load_pi0` (preset ``--policy.preset``, default dims of that preset,
  with ``--policy.overrides`` and the fields given on the command line, and the dataset's cameras,
  state and action sizes). In ``mode=single`` this computes what LeRobot's own pi0 computes.
- a contextvla checkpoint directory (``contextvla train`` output): its config with the fields given
  on the command line and the dataset's features, its weights loaded strictly.

The inner model always normalizes nothing itself (LeRobot's processor does), so the weights are
moved into a model built with identity normalization. The result must read the same history
window and chunk as the config (the dataset was built from them before the policy existed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from contextvla import ContextVLAConfig as CoreConfig
from contextvla import ContextVLAPolicy as CorePolicy

from .configuration_contextvla import IDENTITY, ContextVLAConfig

WINDOW_FIELDS = (("n_obs_steps", "input_frames"), ("frame_stride", "frame_stride"), ("chunk_size", "action_horizon"))


def _features(config: ContextVLAConfig) -> dict[str, Any]:
    feats = config.core_config()
    return dict(cameras=list(feats.cameras), state_dim=feats.state_dim, action_dim=feats.action_dim)


def _rebuilt(loaded: CorePolicy, cfg: CoreConfig) -> CorePolicy:
    core = CorePolicy(cfg, load_backbone_weights=False)
    core.load_state_dict(loaded.state_dict(), strict=True)
    return core


def load_initial(config: ContextVLAConfig) -> CorePolicy:
    spec = str(config.init_from)
    given = config.explicit_core_overrides()
    if spec.startswith("pi0:"):
        from contextvla.weights.pi0 import load_pi0

        loaded = load_pi0(spec[4:], preset=config.preset, dtype=config.init_dtype, stats=False,
                          **{**given, **_features(config), "normalization": dict(IDENTITY)})
        core = loaded
        report = getattr(loaded, "load_report", None)
    else:
        d = Path(spec).expanduser()
        if not (d / "config.json").is_file():
            raise FileNotFoundError(f"--policy.init_from={spec!r}: neither 'pi0:<dir>' nor a contextvla checkpoint "
                                    f"directory ({d / 'config.json'} not found)")
        loaded = CorePolicy.from_pretrained(d)
        cfg = loaded.config.replace(**given, **_features(config), normalization=dict(IDENTITY))
        core, report = _rebuilt(loaded, cfg), None
    for ours, theirs in WINDOW_FIELDS:
        want, got = getattr(config, ours), getattr(core.config, theirs)
        if want != got:
            raise ValueError(f"--policy.init_from={spec!r} gives {theirs}={got}, the config has {ours}={want} (the "
                             f"dataset's windows were built from it): pass --policy.{ours}={got} or "
                             "another --policy.preset")
    core.load_report = report
    return core
