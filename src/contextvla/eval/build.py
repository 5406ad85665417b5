"""What every evaluation entry point builds first: the env and the policy from what it was given
(a name / spec, a factory, or the object itself), and the seeds of an episode. Used by the harness,
the comparison, the delayed-execution pieces (``eval/realtime.py``) and ``contextvla inspect``."""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from .envs import make_env

EnvLike = Any  # a gymnasium.Env following CONTRACTS.md, an env name, or a factory () -> env
PolicyLike = Any  # an object with reset()/select_action(), a spec string, or a factory (env) -> policy


def build_env(env: EnvLike, env_kwargs: Mapping[str, Any] | None):
    """(env, created_here)."""
    if isinstance(env, str):
        return make_env(env, **dict(env_kwargs or {})), True
    if callable(env) and not hasattr(env, "step"):
        return env(), True
    if env_kwargs:
        raise ValueError("env_kwargs only apply when the env is given by name")
    return env, False


def build_policy(policy: PolicyLike, env, device: str | None, policy_kwargs: Mapping[str, Any] | None = None):
    """(policy, default name)."""
    if isinstance(policy, str):
        from .policies import load_policy

        kwargs = {} if policy in ("random", "expert") else dict(policy_kwargs or {})  # options are for nn:/checkpoints
        return load_policy(policy, env=env, device=device, **kwargs)
    if callable(policy) and not hasattr(policy, "select_action"):
        p = policy(env)
        return p, policy_name(p)
    return policy, policy_name(policy)


def policy_name(policy: Any) -> str:
    return str(getattr(policy, "name", None) or type(policy).__name__)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
