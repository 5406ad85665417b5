"""Policy features from a dataset, as LeRobot builds a policy's input/output features from ``meta/info.json``.

The fields a policy takes from the dataset it trains on (:data:`FEATURE_FIELDS`):

- ``cameras``: every camera feature of the dataset (``video`` / ``image`` dtype), in the order
  ``info.json`` lists them, named without the ``observation.images.`` prefix;
- ``state_dim`` / ``action_dim``: the length of the ``observation.state`` / ``action`` vectors;
- ``max_state_dim`` / ``max_action_dim`` (the width the action head pads to): raised to the
  dimension when the dimension is larger, never lowered.

**Set by the user** means the field is named in the explicit overrides (the train config's
``policy:`` mapping, from its YAML file or a ``policy.<field>=...`` command-line override). A value
that only comes from the policy preset (``policy_preset``) is a default: the dataset's value
replaces it. An explicit value always wins and is then checked against the dataset by
:func:`contextvla.data.compat.check_compatible` (a wrong ``policy.cameras`` is an error that shows
the override to use). An explicit dimension larger than the preset's ``max_*_dim`` raises the max too.

When the max widths are fixed by weights the run starts from (a pi0 checkpoint's state and action
projections, a contextvla checkpoint), ``fixed_by`` names that source: a dimension larger than the
fixed width is an error instead of a wider max.

Not taken from the dataset: ``image_size`` (it sets the compute cost and the vision tower's position
embeddings; a different dataset image size is an error suggesting ``dataset.resize_images=true``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from . import format as fmt

FEATURE_FIELDS = ("cameras", "state_dim", "action_dim", "max_state_dim", "max_action_dim")
_DIMS = ((fmt.STATE_KEY, "state_dim", "max_state_dim"), (fmt.ACTION_KEY, "action_dim", "max_action_dim"))


def _vector_dim(meta: Any, key: str) -> int | None:
    """The length of a 1-D numeric feature, None when absent or not a vector (the compat check reports it)."""
    feature = meta.features.get(key)
    if feature is None:
        return None
    shape = [int(s) for s in feature.get("shape", ())]
    return shape[0] if len(shape) == 1 else None


def policy_features(meta: Any | None, base: Any, explicit: Mapping[str, Any], *,
                    fixed_by: str | None = None, hint: str | None = None) -> dict[str, Any]:
    """The :data:`FEATURE_FIELDS` values to set on ``base`` (a ``ContextVLAConfig``), as a dict.

    ``meta``: the dataset's :class:`~contextvla.data.reader.DatasetMeta` (None: only the max widths
    implied by explicit dimensions). ``explicit``: the user's overrides (only their keys matter;
    fields named there are never returned). ``fixed_by``: what fixes ``max_*_dim`` (e.g.
    ``"init_from=pi0:lerobot/pi0_base"``); ``hint`` is appended to that error.
    Raises ``ValueError`` for a dataset without cameras, or a dimension above a fixed max width.
    """
    out: dict[str, Any] = {}
    if meta is not None and "cameras" not in explicit:
        cameras = list(meta.cameras)
        if not cameras:
            raise ValueError(f"dataset {meta.root} has no camera feature (dtype video or image; features: "
                             f"{sorted(meta.features)}); a policy needs at least one camera")
        out["cameras"] = cameras
    for key, dim_name, max_name in _DIMS:
        if dim_name in explicit:
            dim = int(explicit[dim_name])
        else:
            dim = _vector_dim(meta, key) if meta is not None else None
            if dim is None:
                continue
            out[dim_name] = dim
        most = int(explicit.get(max_name, getattr(base, max_name)))
        if dim <= most or max_name in explicit:
            continue  # an explicit max that is too small is reported by the config / the compat check
        if fixed_by is not None:
            source = "the dataset" if dim_name in out else f"policy.{dim_name}"
            raise ValueError(f"{key} has {dim} dims ({source}), more than {max_name}={most} fixed by {fixed_by} "
                             f"(its weights take {most} values); reduce the {key} vector to at most {most} dims"
                             + (f", or {hint}" if hint else ""))
        out[max_name] = dim
    return out


def describe(features: Mapping[str, Any]) -> str:
    """``cameras ['agentview'], state_dim 6, action_dim 7`` (for the trainer's log line)."""
    return ", ".join(f"{k} {list(v) if isinstance(v, (list, tuple)) else v}" for k, v in features.items())
