"""[MIKASA side] One benchmark env, created the benchmark's way, seen through our conventions.

The env is what ``mikasa_robo_suite.vla.benchmarking.make_benchmark_env`` makes: ``gym.make(env_id,
num_envs=1, obs_mode="rgb", control_mode="pd_ee_delta_pose", reward_mode="normalized_dense")``
wrapped by ``apply_mikasa_vla_wrappers(env, include_overlays=False)`` (the benchmark's own chain,
including the cue-phase no-op action wrapper of the short curriculum tasks), with
``sim_backend="cpu", render_backend="cpu"`` (SAPIEN on lavapipe; nothing else works without a
GPU). Only ``sensor_configs`` may differ: ``image_size`` renders both cameras at that size instead
of the benchmark's 128 px (rendering dominates the cost; physics does not depend on it, measured
in docs/mikasa.md).

What the policy sees (``observation()``), and what it never sees: the wrappers also return
``task_cue`` / ``oracle_info`` (privileged answers, e.g. the colour to remember) and flattened
joints; those are dropped. Kept:

- ``observation.images.front`` = ``base_camera`` (fixed, looking at the table), ``.wrist`` =
  ``hand_camera`` (on the gripper): uint8 (H, W, 3) as SAPIEN renders them, row 0 = top (upright);
- ``observation.state`` float32 (7,) = the benchmark's VLA proprio: TCP xyz (m, robot base frame),
  TCP roll / pitch / yaw (rad), gripper opening (sum of the two finger joints, m; 0.08 = open);
- ``task`` = the env's language instruction (``info["language_instruction"]``: a string, or one per
  sub-env where it changes per episode, as Rotate's angle; else the class's ``LANGUAGE_INSTRUCTION``).

Actions: float (7,) for ``pd_ee_delta_pose``, each in [-1, 1]: TCP translation (3, x 0.1 m) and
rotation (3, axis-angle x 0.1 rad) deltas, gripper (1) with **+1 = open, -1 = close** (ManiSkill's
Panda gripper maps [-1, 1] to finger targets [-0.01, 0.04] m). Success: the benchmark's
``success_once`` (``info["success"]`` at any step so far), as ``benchmarking.run_episode`` counts it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from . import catalog


def quiet_libraries() -> None:
    """Silence the warnings SAPIEN / ManiSkill print on every CPU-only env creation."""
    import logging
    import warnings

    warnings.filterwarnings("ignore")
    for name in ("mani_skill", "gymnasium", "gymnasium.core"):
        logging.getLogger(name).setLevel(logging.ERROR)


class BenchmarkEnv:
    """``BenchmarkEnv(env_id, image_size=None)``: ``reset(seed) -> (obs, info)``, ``step(action) ->
    (obs, reward, terminated, truncated, info)`` with obs as in the module doc and ``info`` holding
    ``success`` (cumulative), ``success_step`` and ``elapsed_steps``."""

    def __init__(self, env_id: str, *, image_size: int | None = None, obs_mode: str = "rgb",
                 sim_backend: str = "cpu", render_backend: str = "cpu", include_overlays: bool = False):
        import gymnasium as gym
        import mikasa_robo_suite.vla.memory_envs  # noqa: F401  (registers the *-VLA-v0 ids)
        from mani_skill.utils import gym_utils
        from mikasa_robo_suite.vla.utils.apply_wrappers import apply_mikasa_vla_wrappers

        missing_assets(env_id)
        kwargs: dict[str, Any] = dict(num_envs=1, obs_mode=obs_mode, control_mode=catalog.CONTROL_MODE,
                                      render_mode="all", reward_mode=catalog.REWARD_MODE,
                                      sim_backend=sim_backend, render_backend=render_backend)
        if image_size:
            kwargs["sensor_configs"] = dict(width=int(image_size), height=int(image_size))
        t0 = time.perf_counter()
        env = gym.make(env_id, **kwargs)
        try:
            self.env = apply_mikasa_vla_wrappers(env, include_overlays=include_overlays) if obs_mode == "rgb" else env
        except BaseException:
            env.close()
            raise
        self.make_s = time.perf_counter() - t0
        self.env_id = env_id
        self.obs_mode = obs_mode
        u = self.env.unwrapped
        self.max_episode_steps = int(getattr(self.env, "max_episode_steps", None)
                                     or gym_utils.find_max_episode_steps_value(self.env))
        self.control_hz = float(u.control_freq)
        self.sensor_order = tuple(u._sensors.keys())  # the order FlattenRGBDObservationWrapper stacks them in
        missing = [s for s in catalog.CAMERAS.values() if s not in self.sensor_order]
        if obs_mode == "rgb" and missing:
            raise RuntimeError(f"{env_id}: cameras {missing} missing (has {list(self.sensor_order)})")
        self.task = getattr(u, "LANGUAGE_INSTRUCTION", "") or ""
        self.success = False
        self.t = 0

    # --------------------------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "make_s": round(self.make_s, 2), "max_episode_steps": self.max_episode_steps,
                "control_hz": self.control_hz, "sensors": list(self.sensor_order), "task": self.task,
                "conventions": catalog.conventions(self.control_hz)}

    def observation(self, obs: Any) -> dict[str, Any]:
        out: dict[str, Any] = {"task": self.task}
        if not isinstance(obs, dict):  # obs_mode="state": a flat tensor, nothing the policy reads
            return out
        if "rgb" in obs:
            rgb = _numpy(obs["rgb"])[0]  # (H, W, 3 * cameras), uint8
            for name, sensor in catalog.CAMERAS.items():
                i = self.sensor_order.index(sensor)
                out[f"observation.images.{name}"] = np.ascontiguousarray(rgb[..., 3 * i: 3 * i + 3])
        if "proprio" in obs:
            out["observation.state"] = _numpy(obs["proprio"])[0].astype(np.float32)
        return out

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        step_success = bool(_scalar(info.get("success", False)))
        self.success = self.success or step_success
        lang = info.get("language_instruction")
        if isinstance(lang, (list, tuple)) and lang:  # per sub-env, e.g. Rotate's "... by {angle} degrees"
            lang = lang[0]
        if isinstance(lang, str) and lang:
            self.task = lang
        return {"success": self.success, "success_step": step_success, "elapsed_steps": self.t}

    def reset(self, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
        self.success, self.t = False, 0
        obs, info = self.env.reset(seed=int(seed))
        info = self._info(info)
        return self.observation(obs), info

    def step(self, action) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        import torch

        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (catalog.ACTION_DIM,):
            raise ValueError(f"{self.env_id}: actions have {catalog.ACTION_DIM} values "
                             f"({', '.join(catalog.ACTION_NAMES)}), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{self.env_id}: non-finite action {a}")
        obs, reward, terminated, truncated, info = self.env.step(torch.as_tensor(a[None]))
        self.t += 1
        info = self._info(info)
        return (self.observation(obs), float(_scalar(reward)), bool(_scalar(terminated)), bool(_scalar(truncated)),
                info)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The physical state (actor / articulation poses and velocities, ``env.get_state()``)."""
        return {"state": _numpy(self.env.unwrapped.get_state())[0].astype(np.float32)}

    def close(self) -> None:
        env, self.env = getattr(self, "env", None), None
        if env is not None:
            env.close()


def missing_assets(env_id: str) -> None:
    """Raise, naming them, when the env needs ManiSkill assets that are not on disk (ManiSkill would ask
    on stdin whether to download them, and the download needs the internet)."""
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    spec = REGISTERED_ENVS.get(env_id)
    missing = []
    for asset_id in getattr(spec, "asset_download_ids", None) or []:
        ids = assets.expand_data_group_into_individual_data_source_ids(asset_id) \
            if asset_id in assets.DATA_GROUPS else [asset_id]
        if any(not assets.is_data_source_downloaded(i) for i in ids):
            missing.append(asset_id)
    if missing:
        raise RuntimeError(f"{env_id} needs ManiSkill assets {missing} that are not downloaded (ManiSkill downloads "
                           f"them on first use: `python -m mani_skill.utils.download_asset {' '.join(missing)}`, "
                           "which needs the internet)")


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _scalar(x: Any) -> Any:
    a = _numpy(x).reshape(-1)
    return a[0].item() if a.size else False
