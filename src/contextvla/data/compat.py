"""Checks that a dataset and a policy agree on the metadata that silently breaks training when it differs.

:func:`check_compatible` raises ``ValueError`` naming the key, the dataset's value and the
policy's value for the first disagreement found, and lists all of them:

- cameras: every policy camera exists in the dataset (the available ones are listed, with the
  ``policy.cameras=[...]`` override that matches them);
- image size of each camera (unless the loader resizes);
- ``observation.state`` / ``action`` dims: equal to the policy's ``state_dim`` / ``action_dim``
  and within ``max_state_dim`` / ``max_action_dim``;
- fps (when the policy declares ``conventions.fps``) and with it the time span of ``frame_stride``;
- normalization statistics present (with the needed entries) for every feature in ``mean_std``
  or ``quantile`` mode;
- declared conventions (image orientation, gripper sign, action space) when both sides declare them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from . import format as fmt
from .reader import DatasetMeta

NORM_NEEDS = {"mean_std": ("mean", "std"), "quantile": ("q01", "q99"), "identity": ()}
CONVENTION_KEYS = ("image_orientation", "gripper", "action_space")


def as_policy_config(policy_config: Any) -> Any:
    """A ``ContextVLAConfig`` from a config object, a dict, or a path to a config JSON."""
    from ..config import ContextVLAConfig

    if isinstance(policy_config, (str, Path)):
        return ContextVLAConfig.from_json(policy_config)
    if isinstance(policy_config, Mapping):
        return ContextVLAConfig.from_dict(dict(policy_config))
    return policy_config


def _conventions(obj: Any) -> dict[str, Any]:
    if obj is None:
        return {}
    if dataclasses.is_dataclass(obj):
        obj = dataclasses.asdict(obj)
    return {k: v for k, v in dict(obj).items() if v is not None}


def compatibility_problems(dataset_meta: DatasetMeta | str | Path, policy_config: Any, *,
                           resize_images: bool = False) -> list[str]:
    """Every disagreement between dataset and policy, as messages (empty when compatible)."""
    meta = dataset_meta if isinstance(dataset_meta, DatasetMeta) else DatasetMeta(dataset_meta)
    cfg = as_policy_config(policy_config)
    problems: list[str] = []
    where = f"(dataset {meta.root})"

    # cameras and image size
    missing = []
    for cam in cfg.cameras:
        try:
            key = meta.camera_key(cam)
        except ValueError:
            missing.append(cam)
            continue
        if not resize_images:
            size = tuple(meta.shape(key)[:2])
            if size != tuple(cfg.image_size):
                problems.append(f"image_size of {key!r}: dataset {size}, policy {tuple(cfg.image_size)} "
                                f"(resize with resize_images=True or change the policy's image_size) {where}")
    if missing:
        names = ", ".join(repr(c) for c in missing)
        verb = f"cameras {names} are" if len(missing) > 1 else f"camera {names} is"
        problems.insert(0, f"cameras: policy {verb} not in the dataset; dataset cameras: {meta.cameras}, policy "
                           f"cameras: {list(cfg.cameras)}; train with policy.cameras=[{','.join(meta.cameras)}] "
                           f"(or a subset), or leave policy.cameras unset to take the dataset's {where}")

    # dims
    for key, dim_name, max_name in ((fmt.STATE_KEY, "state_dim", "max_state_dim"),
                                    (fmt.ACTION_KEY, "action_dim", "max_action_dim")):
        want, most = getattr(cfg, dim_name), getattr(cfg, max_name)
        if key not in meta.features:
            problems.append(f"{key}: not in the dataset (features: {sorted(meta.features)}); "
                            f"policy {dim_name}={want} {where}")
            continue
        shape = meta.shape(key)
        have = int(shape[0]) if len(shape) == 1 else None
        if have is None:
            problems.append(f"{key}: dataset shape {list(shape)} is not a vector; policy {dim_name}={want} {where}")
        elif have != want or have > most:
            problems.append(f"{key} dim: dataset {have}, policy {dim_name}={want} ({max_name}={most}) {where}")

    # fps and frame stride (time between two frames of the window)
    policy_fps = getattr(cfg.conventions, "fps", None)
    if policy_fps is not None and float(policy_fps) != float(meta.fps):
        stride = cfg.frame_stride
        msg = (f"fps: dataset {meta.fps}, policy {policy_fps} (frame_stride={stride} spans "
               f"{stride / float(policy_fps):.4g} s for the policy but {stride / meta.fps:.4g} s on this dataset")
        equiv = stride * meta.fps / float(policy_fps)
        if equiv == int(equiv) and equiv >= 1:
            msg += f"; frame_stride={int(equiv)} at {meta.fps} fps would match"
        problems.append(msg + f") {where}")
    dataset_fps_conv = meta.conventions.get("fps")
    if policy_fps is not None and dataset_fps_conv is not None and float(dataset_fps_conv) != float(policy_fps):
        problems.append(f"conventions.fps: dataset {dataset_fps_conv}, policy {policy_fps} {where}")

    # normalization statistics
    for key, mode in cfg.normalization.items():
        needs = NORM_NEEDS.get(mode, ())
        if not needs:
            continue
        if key not in meta.stats:
            problems.append(f"normalization[{key!r}]={mode!r}: the dataset has no stats for {key!r} "
                            f"(meta/stats.json covers {sorted(meta.stats)}; recompute with "
                            f"contextvla.data.compute_stats) {where}")
            continue
        lacking = [n for n in needs if n not in meta.stats[key]]
        if lacking:
            problems.append(f"normalization[{key!r}]={mode!r}: dataset stats for {key!r} lack {lacking} "
                            f"(present: {sorted(meta.stats[key])}) {where}")

    # conventions declared on both sides
    ds_conv, pol_conv = meta.conventions, _conventions(cfg.conventions)
    for key in CONVENTION_KEYS:
        if key in ds_conv and key in pol_conv and ds_conv[key] != pol_conv[key]:
            problems.append(f"conventions.{key}: dataset {ds_conv[key]!r}, policy {pol_conv[key]!r} {where}")
    return problems


def check_compatible(dataset_meta: DatasetMeta | str | Path, policy_config: Any, *,
                     resize_images: bool = False) -> None:
    """Raise ``ValueError`` if the dataset and the policy disagree (see the module docstring)."""
    problems = compatibility_problems(dataset_meta, policy_config, resize_images=resize_images)
    if problems:
        head = problems[0]
        rest = "".join(f"\n  - {p}" for p in problems[1:])
        more = f"\nother problems:{rest}" if rest else ""
        raise ValueError(f"dataset and policy are incompatible: {head}{more}")
