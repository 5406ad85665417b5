"""Config dataclasses from plain dicts: one builder (with type coercion) and one merge rule.

Both config systems use these two functions: the policy's ``ContextVLAConfig`` (``config.py``)
and the training run's ``TrainConfig`` (``train/config.py``).

``build(cls, d)``
    A dataclass from a JSON / YAML shaped dict. Every key must be a field (an unknown key is an
    error naming it by its dotted path and listing the known keys); a field typed as a dataclass
    is built from its sub-dict; other values are coerced to the field's type hint (YAML reads
    ``1e-4`` as a string: ``"1e-4"`` -> 1e-4 for a float, ``6e1`` -> 60 for an int, ``"true"`` ->
    True, a number -> a string for a str field, a list -> a tuple for a tuple field). A value that
    cannot be coerced is an error naming its key. Errors are ``ConfigError`` (a ``ValueError``).

``merge(base, overrides)``
    The one merge rule, used for presets, files, dotted overrides and checkpoint configs: a key
    whose value is a mapping on both sides merges key by key (recursively); any other value
    (scalar, list, ``None``) replaces the base's, copied. One exception, the same everywhere:
    keys in ``WHOLE`` (``normalization``: feature name -> mode) are one value and are replaced
    whole, because their keys are data, not fields: a checkpoint's modes must be replaceable by
    the user's (a mode the config rejects must be removable), and a merged mix of two feature sets
    would be a normalization nobody wrote. ``strict=True`` refuses keys that ``base`` lacks
    (``ContextVLAConfig.replace`` / ``from_preset``: ``base`` is a complete ``to_dict()``).

Imports nothing of ours (``contextvla.config`` stays torch-free).
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from typing import Any

WHOLE = frozenset({"normalization"})


class ConfigError(ValueError):
    """A config that cannot be used (unknown key, bad value, bad override)."""


def merge(base: dict[str, Any], overrides: dict[str, Any], *, strict: bool = False, where: str = "") -> dict[str, Any]:
    """Merge ``overrides`` into ``base`` in place (and return it); the rule is the module's docstring."""
    for k, v in overrides.items():
        key = join(where, k)
        if strict and k not in base:
            raise ConfigError(f"unknown config field {key!r}; known: {sorted(base)}")
        if isinstance(v, dict) and isinstance(base.get(k), dict) and k not in WHOLE:
            merge(base[k], v, strict=strict, where=key)
        else:
            base[k] = copy.deepcopy(v)
    return base


def build(cls: type, d: Any, where: str = "") -> Any:
    """A ``cls`` dataclass from the dict ``d`` (``where``: its dotted path, for messages)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(d).__name__}: {d!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown config key(s) {[join(where, k) for k in unknown]}; "
                          f"known keys{' under ' + where if where else ''}: {sorted(fields)}")
    kwargs = {}
    for name, value in d.items():
        hint = hints[name]
        key = join(where, name)
        if dataclasses.is_dataclass(hint):
            kwargs[name] = value if isinstance(value, hint) else build(hint, value, key)
        else:
            kwargs[name] = coerce(hint, value, key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        text = str(e)  # a dataclass's own validation names itself ("ContextVLAConfig: ...")
        raise ConfigError(text if text.startswith(cls.__name__) else f"{where or cls.__name__}: {text}") from e


def join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def coerce(hint: Any, value: Any, key: str) -> Any:
    """``value`` as the type ``hint`` says (see the module's docstring); ``ConfigError`` naming ``key``."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(arg, value, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key}: bad value {value!r}")
    if hint is Any:
        return value
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "1", "0"):
            return value.lower() in ("true", "yes", "1")
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected an integer, got {value!r}") from None
        if f != int(f):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(f)
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a number, got {value!r}") from None
    if hint is str:
        if isinstance(value, (dict, list)):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return str(value)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        item = args[0] if args else Any
        out = [coerce(item, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    return value
