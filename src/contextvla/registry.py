"""Name -> class registries of the policy's parts (action heads, backbones).

A ``Registry`` maps the name a config field holds (``action_head="flow"``, ``backbone.family=
"paligemma"``) to the class that implements it, written as ``"module:Class"`` and imported only
when a part is built, so that ``contextvla.config`` can validate names without importing torch.
An entry may also declare *traits* (capabilities the config must know about before any class is
imported, e.g. a backbone with space-time vision layers for ``mode="mem"``); the class declares
the same capability as a class attribute, and the registry's ``check`` (run when a class is first
resolved) refuses a class that is not of the right kind, has another ``name``, or disagrees.

The registries themselves live next to the parts: ``contextvla.heads.HEADS`` and
``contextvla.backbones.BACKBONES``. An out-of-tree part registers itself with ``register``.
Torch-free; imports nothing of ours.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any


class Registry:
    """``field``: the config field naming an entry (in messages). ``traits``: name -> trait names
    (each one of ``known_traits``). ``check``: called with (registry, name, class) when a class is
    first resolved; it raises ``TypeError`` when the class does not fit (e.g. is no ActionHead)."""

    def __init__(self, field: str, entries: Mapping[str, str | type], *,
                 traits: Mapping[str, Iterable[str]] | None = None, known_traits: Iterable[str] = (),
                 check: Callable[[Registry, str, type], None] | None = None):
        self.field = field
        self._targets: dict[str, str | type] = {}
        self._traits: dict[str, frozenset[str]] = {}
        self.known_traits = frozenset(known_traits)
        self._check = check
        self._classes: dict[str, type] = {}
        for name, target in entries.items():
            self.register(name, target, traits=(traits or {}).get(name, ()))

    # ------------------------------------------------------------------------------------------
    def register(self, name: str, target: str | type, *, traits: Iterable[str] = ()) -> None:
        """Add (or replace) an entry: ``target`` a class or ``"package.module:Class"``."""
        if not isinstance(target, type) and (not isinstance(target, str) or target.count(":") != 1):
            raise ValueError(f"{self.field}: entry {name!r} must be a class or 'module:Class', got {target!r}")
        unknown = set(traits) - self.known_traits
        if unknown:
            raise ValueError(f"{self.field}: unknown trait(s) {sorted(unknown)} for {name!r}; "
                             f"known: {sorted(self.known_traits)}")
        self._targets[name] = target
        self._traits[name] = frozenset(traits)
        self._classes.pop(name, None)

    def unregister(self, name: str) -> None:
        self._targets.pop(name)
        self._traits.pop(name)
        self._classes.pop(name, None)

    def names(self) -> tuple[str, ...]:
        return tuple(self._targets)

    def __contains__(self, name: object) -> bool:
        return name in self._targets

    def problem(self, name: Any) -> str | None:
        """Why ``name`` is not an entry (None if it is)."""
        return None if name in self._targets else f"{self.field}={name!r} is not one of {self.names()}"

    def has_trait(self, name: str, trait: str) -> bool:
        return trait in self._traits.get(name, frozenset())

    def with_trait(self, trait: str) -> tuple[str, ...]:
        return tuple(n for n in self._targets if trait in self._traits[n])

    # ------------------------------------------------------------------------------------------
    def get(self, name: str) -> type:
        """The class of entry ``name`` (imported on first use)."""
        if name in self._classes:
            return self._classes[name]
        problem = self.problem(name)
        if problem:
            raise ValueError(problem)
        target = self._targets[name]
        if isinstance(target, str):
            module, _, attr = target.partition(":")
            target = getattr(importlib.import_module(module), attr)
        if self._check is not None:
            self._check(self, name, target)
        self._classes[name] = target
        return target
