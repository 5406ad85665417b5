"""Environments the harness can create by name: built-in tasks, LIBERO, and your own (``package.module:callable``).

- ``pnp-twice``, ``cover-stack``, ``clench``, ``pick-place``, ``cue-place``: the built-in MuJoCo tasks
  (:func:`contextvla.sim.make_env`). Created for checkpoints, they render only the cameras the
  policies read (:func:`cameras_for_policies`), so a policy trained on front-only demonstrations
  (``contextvla generate --cameras front``) is evaluated on a front-only env.
- ``libero_<suite>[:<task id>]``: the LIBERO adapter (:mod:`contextvla.sim.libero`).
- ``package.module:callable`` (e.g. ``my_robot.envs:make_env``): ``callable(**env_kwargs)`` must return a
  gymnasium env following docs/CONTRACTS.md ("Your own environment"). The module is imported from
  ``sys.path``, with the current directory appended, so a file ``my_env.py`` next to you works as
  ``my_env:make_env``. :class:`EnvFactory` is the picklable form that worker processes rebuild.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .checks import EnvContractError

ENV_SPEC = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
NO_CAMERAS = ("expert", "random")  # policy specs that never read an image


def is_env_spec(name: str) -> bool:
    """``package.module:callable`` (LIBERO's ``libero_spatial:3`` is not one: a task id is a number)."""
    return bool(ENV_SPEC.match(name)) and not name.startswith("libero_")


def import_callable(spec: str) -> Callable[..., Any]:
    """The object ``spec`` = ``package.module:attribute[.attribute]`` names (clear errors otherwise)."""
    if not is_env_spec(spec):
        raise ValueError(f"env {spec!r}: expected package.module:callable (e.g. my_robot.envs:make_env)")
    module_name, _, attr = spec.partition(":")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.append(cwd)  # like `python -m`: a module next to the caller is importable
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            raise ImportError(f"env {spec!r}: no module named {e.name!r} (on sys.path or in {cwd})") from e
        raise
    for part in attr.split("."):
        if not hasattr(obj, part):
            public = sorted(n for n in dir(obj) if not n.startswith("_") and callable(getattr(obj, n)))
            raise ImportError(f"env {spec!r}: {obj.__name__ if hasattr(obj, '__name__') else obj!r} has no "
                              f"attribute {part!r}; callables there: {public}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"env {spec!r} is a {type(obj).__name__}, not a callable returning an env")
    return obj


@dataclass(frozen=True)
class EnvFactory:
    """``EnvFactory("my_env:make_env", {"size": 64})()`` -> ``make_env(size=64)``, checked to be an env.
    Picklable (it holds names only), so ``evaluate(..., workers=N)`` can rebuild it in each process."""

    spec: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    @property
    def __name__(self) -> str:  # what the harness names a factory-made task after
        return self.spec

    def __call__(self) -> Any:
        env = import_callable(self.spec)(**dict(self.kwargs))
        missing = [m for m in ("reset", "step", "action_space") if not hasattr(env, m)]
        if missing:
            raise EnvContractError(f"env {self.spec!r} returned a {type(env).__name__} without {missing}; it must "
                                   "return a gymnasium.Env following docs/CONTRACTS.md")
        return env


def make_env(name: str, **kwargs: Any):
    """An env by name: ``libero_<suite>[:<task id>]``, ``package.module:callable``, or a built-in task."""
    if name.startswith("libero_"):
        from contextvla.sim.libero import make_libero_env

        return make_libero_env(name, **kwargs)
    if is_env_spec(name):
        return EnvFactory(name, kwargs)()
    try:
        from contextvla.sim import make_env as make_builtin
    except ImportError as e:  # the built-in tasks are an optional part (the `sim` extra)
        raise ImportError(f"cannot create task {name!r}: contextvla.sim.make_env is unavailable ({e}); "
                          "install the sim extra (pip install 'contextvla[sim]')") from e
    return make_builtin(name, **kwargs)


def _declared_cameras(policy: Any, policy_kwargs: Mapping[str, Any]) -> tuple[str, ...] | None:
    """The cameras a policy reads: () for expert / random, None when it cannot be told beforehand."""
    if isinstance(policy, str):
        if policy in NO_CAMERAS:
            return ()
        if "cameras" in policy_kwargs:
            return tuple(policy_kwargs["cameras"])
        config = Path(policy).expanduser() / "config.json"
        if not config.is_file():
            return None  # nn:<dataset>, or not a checkpoint (load_policy reports that)
        try:
            cams = json.loads(config.read_text()).get("cameras")
        except (OSError, json.JSONDecodeError):
            return None
        return tuple(cams) if cams else None
    if type(policy).__name__ in ("ExpertPolicy", "RandomPolicy"):
        return ()
    cams = getattr(getattr(policy, "config", None), "cameras", None)
    return tuple(cams) if cams else None


def cameras_for_policies(env: Any, env_kwargs: Mapping[str, Any] | None, policies: Sequence[Any], *,
                         camera_map: Mapping[str, str] | None = None,
                         policy_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``env_kwargs`` with ``cameras`` set to what the policies read, for a built-in task given by name.

    Left unchanged: other envs, explicit ``cameras``, a policy whose cameras cannot be told beforehand
    (``nn:<dataset>``), or cameras the task does not have (the harness then reports the mismatch).
    """
    kwargs = dict(env_kwargs or {})
    if not isinstance(env, str) or env.startswith("libero_") or is_env_spec(env) or "cameras" in kwargs:
        return kwargs
    camera_map = dict(camera_map or {})
    needed: list[str] = []
    for policy in policies:
        cams = _declared_cameras(policy, policy_kwargs or {})
        if cams is None:
            return kwargs
        needed += [camera_map.get(c, c) for c in cams]
    try:
        from contextvla.sim import CAMERAS
    except ImportError:
        return kwargs
    if not needed or not set(needed) <= set(CAMERAS):
        return kwargs
    kwargs["cameras"] = tuple(c for c in CAMERAS if c in needed)
    return kwargs
