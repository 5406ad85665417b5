"""Checks the harness runs before the first step: env contract, conventions, dimensions, cameras.

A mismatch raises an error naming both sides instead of producing a silently wrong success rate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from ..io_keys import IMAGE_PREFIX, STATE_KEY

CONVENTION_KEYS = ("image_orientation", "gripper", "action_space", "fps")


class IncompatiblePolicyError(ValueError):
    """The policy cannot be run on this env as configured (dimensions, cameras, image size)."""


class ConventionMismatchError(IncompatiblePolicyError):
    """The env and the policy declare different conventions (image orientation, gripper, ...)."""


class EnvContractError(TypeError):
    """The env's observations or info do not follow docs/CONTRACTS.md."""


# ----------------------------------------------------------------------------------------------
# env lookup (through gymnasium wrappers, which do not forward attributes since gymnasium 1.0)
# ----------------------------------------------------------------------------------------------
def env_attr(env: Any, name: str, default: Any = None) -> Any:
    """``env.<name>``, else the first wrapped env's (``get_wrapper_attr``), else ``default``."""
    value = getattr(env, name, None)
    if value is None and hasattr(env, "get_wrapper_attr"):
        try:
            value = env.get_wrapper_attr(name)
        except AttributeError:
            value = None
    return default if value is None else value


def env_cameras(env: Any, obs: Mapping[str, Any] | None = None) -> tuple[str, ...]:
    """The env's cameras: ``env.cameras``, else the ``observation.images.*`` keys of its Dict
    observation space, else those of ``obs``."""
    cams = env_attr(env, "cameras")
    if cams:
        return tuple(cams)
    space = getattr(env, "observation_space", None)
    keys = list(getattr(space, "spaces", None) or {}) or list(obs or {})
    return tuple(k[len(IMAGE_PREFIX):] for k in keys if isinstance(k, str) and k.startswith(IMAGE_PREFIX))


def env_max_steps(env: Any) -> int | None:
    """``env.max_episode_steps``, else the limit of gymnasium's TimeLimit (``gym.make(..., max_episode_steps)``)."""
    value = env_attr(env, "max_episode_steps")
    if value is None:
        value = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    if value is None:
        value = env_attr(env, "_max_episode_steps")
    return int(value) if value is not None else None


def env_fps(env: Any) -> float:
    """``env.fps``, else ``metadata["render_fps"]``, else 20 (used for videos only)."""
    value = env_attr(env, "fps") or (env_attr(env, "metadata") or {}).get("render_fps")
    return float(value or 20.0)


def conventions_of(obj: Any) -> dict[str, Any]:
    """Declared conventions of an env or a policy as a plain dict (undeclared keys left out).

    Looks at ``obj.conventions`` (env, also behind gymnasium wrappers) and ``obj.config.conventions``
    (policy); either may be a dict or a dataclass such as :class:`contextvla.config.ConventionsConfig`.
    """
    conv = env_attr(obj, "conventions")
    if conv is None:
        conv = getattr(getattr(obj, "config", None), "conventions", None)
    if conv is None:
        return {}
    if dataclasses.is_dataclass(conv) and not isinstance(conv, type):
        conv = dataclasses.asdict(conv)
    if not isinstance(conv, Mapping):
        return {}
    return {k: v for k, v in conv.items() if v is not None}


def _norm(value: Any) -> Any:
    if isinstance(value, str):
        return "".join(value.lower().split())
    return value


def check_conventions(env_conventions: Mapping[str, Any], policy_conventions: Mapping[str, Any]) -> None:
    """Raise :class:`ConventionMismatchError` where both sides declare a key with different values.

    Compared keys: ``image_orientation``, ``gripper``, ``action_space``, ``fps`` (and any other key
    both declare). Strings compare case- and whitespace-insensitively, fps to 1e-3. An env may declare
    ``fps_dataset_labels``: other fps values that datasets recorded at its control rate carry in their
    metadata (LIBERO: 20 Hz data that LeRobot's LIBERO datasets label 10 fps); a policy declaring one of
    them matches, since one dataset frame is still one env step.
    """
    problems = []
    labels = [float(x) for x in env_conventions.get("fps_dataset_labels") or ()]
    for key in sorted(set(env_conventions) & set(policy_conventions) - {"fps_dataset_labels"}):
        e, p = env_conventions[key], policy_conventions[key]
        if e is None or p is None:
            continue
        if key == "fps":
            same = any(math.isclose(float(x), float(p), abs_tol=1e-3) for x in (float(e), *labels))
        else:
            same = _norm(e) == _norm(p)
        if not same:
            also = f" (or a dataset label {labels})" if key == "fps" and labels else ""
            problems.append(f"{key}: env {e!r}{also} vs policy {p!r}")
    if problems:
        raise ConventionMismatchError(
            "the env and the policy disagree on conventions -- " + "; ".join(problems)
            + ". Fix the env options (e.g. image transform), retrain/convert the data, or pass "
              "check=False / --no-check if you know the difference is harmless."
        )


def check_env_observation(obs: Mapping[str, Any], info: Mapping[str, Any], cameras: Sequence[str]) -> None:
    """Validate one reset observation and info against CONTRACTS.md (clear errors)."""
    if not isinstance(obs, Mapping):
        raise EnvContractError(f"env observation must be a dict, got {type(obs).__name__}")
    for cam in cameras:
        key = IMAGE_PREFIX + cam
        if key not in obs:
            raise EnvContractError(f"env observation has no {key!r} (env.cameras = {tuple(cameras)})")
        img = np.asarray(obs[key])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise EnvContractError(f"{key}: expected uint8 (H, W, 3), got {img.dtype} {img.shape}")
    if STATE_KEY not in obs:
        raise EnvContractError(f"env observation has no {STATE_KEY!r}")
    if np.asarray(obs[STATE_KEY]).ndim != 1:
        raise EnvContractError(f"{STATE_KEY}: expected a 1-D vector, got shape {np.asarray(obs[STATE_KEY]).shape}")
    if not isinstance(obs.get("task"), str):
        raise EnvContractError("env observation has no 'task' string")
    if "success" not in info:
        raise EnvContractError("env info has no 'success' entry")


def _policy_cameras(policy: Any) -> tuple[str, ...] | None:
    cams = getattr(getattr(policy, "config", None), "cameras", None)
    return tuple(cams) if cams else None


def check_compatibility(env: Any, policy: Any, obs: Mapping[str, Any], camera_map: Mapping[str, str],
                        resize: bool) -> None:
    """Dimensions, cameras and image size (raises :class:`IncompatiblePolicyError`)."""
    cfg = getattr(policy, "config", None)
    shape = getattr(getattr(env, "action_space", None), "shape", None)
    env_adim = int(shape[0]) if shape else None
    p_adim = getattr(cfg, "action_dim", None)
    if env_adim is not None and p_adim is not None and int(p_adim) != env_adim:
        raise IncompatiblePolicyError(f"action dimension: env {env_adim} vs policy {p_adim}")
    s_dim = int(np.asarray(obs[STATE_KEY]).shape[0])
    p_sdim = getattr(cfg, "state_dim", None)
    if p_sdim is not None and int(p_sdim) != s_dim:
        raise IncompatiblePolicyError(f"state dimension: env {s_dim} vs policy {p_sdim}")
    p_cams = _policy_cameras(policy)
    if p_cams:
        env_cams = env_cameras(env, obs)
        missing = [c for c in p_cams if camera_map.get(c, c) not in env_cams]
        if missing:
            raise IncompatiblePolicyError(
                f"the policy needs camera(s) {missing} that the env does not have (env cameras {env_cams}); "
                "map them with camera_map / --camera-map POLICY_CAM=ENV_CAM")
        size = getattr(cfg, "image_size", None)
        if size is not None and not resize:
            for c in p_cams:
                h, w = np.asarray(obs[IMAGE_PREFIX + camera_map.get(c, c)]).shape[:2]
                if (h, w) != tuple(size):
                    raise IncompatiblePolicyError(
                        f"camera {camera_map.get(c, c)!r}: env images are {h}x{w}, the policy expects "
                        f"{size[0]}x{size[1]}; create the env with that image size, or pass resize=True / --resize")


# ----------------------------------------------------------------------------------------------
# observation conversion
# ----------------------------------------------------------------------------------------------
def to_policy_observation(obs: Mapping[str, Any], cameras: Sequence[str] | None = None,
                          camera_map: Mapping[str, str] | None = None,
                          image_size: tuple[int, int] | None = None,
                          device: torch.device | str | None = None) -> dict[str, Any]:
    """env obs -> policy obs (CONTRACTS.md): images float (1, C, H, W) in [0, 1], state (1, S), task [str].

    ``cameras``: the policy-side camera names to pass (default: every image in ``obs``);
    ``camera_map``: policy camera -> env camera; ``image_size``: (H, W) to resize to (bilinear,
    antialiased) when the env's differs.
    """
    camera_map = dict(camera_map or {})
    if cameras is None:
        cameras = [k[len(IMAGE_PREFIX):] for k in obs if k.startswith(IMAGE_PREFIX)]
    out: dict[str, Any] = {}
    for cam in cameras:
        arr = np.ascontiguousarray(obs[IMAGE_PREFIX + camera_map.get(cam, cam)])
        img = torch.from_numpy(arr).permute(2, 0, 1).unsqueeze(0).to(torch.float32).div_(255.0)
        if image_size is not None and tuple(img.shape[-2:]) != tuple(image_size):
            img = torch.nn.functional.interpolate(img, size=tuple(image_size), mode="bilinear",
                                                  align_corners=False, antialias=True).clamp_(0.0, 1.0)
        out[IMAGE_PREFIX + cam] = img.to(device) if device is not None else img
    state = torch.from_numpy(np.asarray(obs[STATE_KEY], dtype=np.float32).copy()).unsqueeze(0)
    out[STATE_KEY] = state.to(device) if device is not None else state
    out["task"] = [str(obs["task"])]
    return out
