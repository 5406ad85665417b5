"""A dataset's declared conventions: which are missing, declaring them for a run, writing them into ``info.json``.

Datasets written by :class:`~contextvla.data.LeRobotWriter` declare their conventions in
``meta/info.json`` under ``contextvla.conventions`` (LeRobot ignores that key). A dataset written
elsewhere (LeRobot's own writer, a converter) has none, so the image orientation, the gripper sign
and the action space of its policy cannot be checked against the envs and robots it meets later.
``fps`` needs no declaration: every LeRobot ``info.json`` has it.

Two ways to declare them:

- for one training run: ``dataset.conventions.<key>=<value>`` in the train config
  (:func:`declare` applies them to the loaded metadata, never to the files);
- in the dataset: ``contextvla dataset annotate DIR --image-orientation ... --gripper ...
  --action-space ...`` (:func:`annotate` rewrites ``info.json`` atomically, every other field kept).

A value that contradicts one the dataset already declares is an error (``annotate --force`` replaces it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from . import format as fmt
from .compat import CONVENTION_KEYS

GRIPPER_VALUES = ("+1=close", "+1=open")
PLACEHOLDERS = {"image_orientation": "<upright|rot180|...>", "gripper": "<+1=close|+1=open>",
                "action_space": "<ee_pos_abs|ee_delta|joint_pos_abs|...>"}
LABELS = {"image_orientation": "image orientation", "gripper": "gripper sign", "action_space": "action space"}


def _normalized(key: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"conventions.{key}: expected a non-empty string, got {value!r}")
    value = "".join(value.split())
    if key == "gripper" and value.lower() not in GRIPPER_VALUES:
        raise ValueError(f"conventions.gripper={value!r} is not one of {list(GRIPPER_VALUES)}")
    return value.lower() if key == "gripper" else value


def _given(values: Mapping[str, Any]) -> dict[str, str]:
    unknown = sorted(set(values) - set(CONVENTION_KEYS))
    if unknown:
        raise ValueError(f"unknown convention key(s) {unknown}; known: {list(CONVENTION_KEYS)}")
    return {k: _normalized(k, v) for k, v in values.items() if v is not None}


def missing_conventions(declared: Mapping[str, Any]) -> list[str]:
    """The convention keys (:data:`~contextvla.data.compat.CONVENTION_KEYS`) a dataset leaves undeclared."""
    return [k for k in CONVENTION_KEYS if declared.get(k) is None]


def missing_conventions_warning(root: str | Path, missing: list[str]) -> str:
    """One line: what will not be checked, and both ways to declare it."""
    what = ", ".join(LABELS[k] for k in missing)
    override = " ".join(f"dataset.conventions.{k}={PLACEHOLDERS[k]}" for k in missing)
    flags = " ".join(f"--{k.replace('_', '-')} {PLACEHOLDERS[k]}" for k in missing)
    return (f"warning: dataset {root} declares no {what} (contextvla.conventions in {fmt.INFO_PATH}), so the policy "
            f"cannot check them against the envs and robots it meets; declare them for this run with {override}, "
            f"or in the dataset with: contextvla dataset annotate {root} {flags}")


def _merged(declared: Mapping[str, Any], given: Mapping[str, str], where: str, force: bool) -> dict[str, Any]:
    conflicts = [f"{k}: {where} declares {declared[k]!r}, given {v!r}" for k, v in given.items()
                 if declared.get(k) is not None and "".join(str(declared[k]).split()).lower() != v.lower()]
    if conflicts and not force:
        raise ValueError("conventions contradict the dataset's: " + "; ".join(conflicts)
                         + " (fix the value, or replace the dataset's with contextvla dataset annotate --force)")
    return {**dict(declared), **given}


def declare(meta: Any, values: Mapping[str, Any]) -> dict[str, Any]:
    """Declare conventions on a loaded :class:`~contextvla.data.reader.DatasetMeta` (in memory only);
    returns the dataset's conventions after that. ``None`` values are skipped."""
    given = _given(values)
    if not given:
        return meta.conventions
    extra = meta.info.setdefault(fmt.EXTRA_KEY, {}) or {}
    meta.info[fmt.EXTRA_KEY] = extra
    extra["conventions"] = _merged(extra.get("conventions") or {}, given, f"{meta.root}/{fmt.INFO_PATH}", False)
    return meta.conventions


def annotate(root: str | Path, values: Mapping[str, Any], *, force: bool = False) -> dict[str, Any]:
    """Write conventions into ``root/meta/info.json`` (atomically; every other field and the key order
    kept). Returns the dataset's conventions after the write."""
    root = Path(root)
    info = fmt.load_info(root)  # validates the dataset layout and version
    given = _given(values)
    if not given:
        flags = ["--" + k.replace("_", "-") for k in CONVENTION_KEYS]
        raise ValueError(f"nothing to annotate: give at least one of {flags}")
    extra = info.get(fmt.EXTRA_KEY) or {}
    extra["conventions"] = _merged(extra.get("conventions") or {}, given, str(root / fmt.INFO_PATH), force)
    info[fmt.EXTRA_KEY] = extra
    fmt.write_json(info, root / fmt.INFO_PATH)
    return dict(json.loads((root / fmt.INFO_PATH).read_text())[fmt.EXTRA_KEY]["conventions"])
