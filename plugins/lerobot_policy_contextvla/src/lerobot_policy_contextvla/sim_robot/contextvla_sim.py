"""A contextvla built-in task behind LeRobot's ``Robot`` interface.

Observations are what a real follower arm gives LeRobot: one float per state dimension (the task's
``STATE_NAMES`` with LeRobot's ``.pos`` suffix, which ``lerobot-rollout`` keeps as state) and one
(H, W, 3) uint8 image per camera (``front``, ``wrist``), so LeRobot builds ``observation.state`` and
``observation.images.<camera>`` from them exactly as for hardware; an action is one float per
``ACTION_NAMES`` (``target_x.pos``, ...), in the order of the dataset's ``action`` vector. ``send_action`` steps the simulator; when the episode ends
(terminated, truncated or ``max_episode_steps``), its result is logged (``log_path``) and the next
episode starts with the next seed. ``episodes`` keeps the results in memory as well.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots import Robot

from .config_contextvla_sim import ContextVLASimConfig

SUFFIX = ".pos"  # LeRobot's scalar-feature convention (lerobot-rollout keeps only .pos / .vel floats)


class ContextVLASim(Robot):
    config_class = ContextVLASimConfig
    name = "contextvla_sim"

    def __init__(self, config: ContextVLASimConfig):
        super().__init__(config)
        from contextvla.sim import ACTION_NAMES, STATE_NAMES

        self.config = config
        self.state_names = [f"{n}{SUFFIX}" for n in STATE_NAMES]
        self.action_names = [f"{n}{SUFFIX}" for n in ACTION_NAMES]
        self.env = None
        self.episodes: list[dict[str, Any]] = []
        self._obs: dict[str, Any] | None = None
        self._info: dict[str, Any] = {}
        self._steps = 0

    @property
    def observation_features(self) -> dict:
        s = self.config.image_size
        return {**{n: float for n in self.state_names}, **{c: (s, s, 3) for c in self.config.camera_names}}

    @property
    def action_features(self) -> dict:
        return {n: float for n in self.action_names}

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        from contextvla.sim import make_env

        self.env = make_env(self.config.task, image_size=self.config.image_size,
                            cameras=tuple(self.config.camera_names))
        self._reset()

    @property
    def task_description(self) -> str:
        return str(getattr(self.env, "task_description", ""))

    def _reset(self) -> None:
        seed = self.config.seed + len(self.episodes)
        self._obs, self._info = self.env.reset(seed=seed)
        self._steps = 0

    def get_observation(self) -> dict[str, Any]:
        if self._obs is None:
            raise ConnectionError("contextvla_sim is not connected (call connect())")
        state = np.asarray(self._obs["observation.state"], dtype=np.float32)
        out: dict[str, Any] = {n: float(state[i]) for i, n in enumerate(self.state_names)}
        for cam in self.config.camera_names:
            out[cam] = np.asarray(self._obs[f"observation.images.{cam}"], dtype=np.uint8)
        return out

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if self.env is None:
            raise ConnectionError("contextvla_sim is not connected (call connect())")
        missing = [n for n in self.action_names if n not in action]
        if missing:
            raise ValueError(f"action is missing {missing} (contextvla_sim takes {self.action_names})")
        a = np.asarray([float(action[n]) for n in self.action_names], dtype=np.float32)
        self._obs, _, terminated, truncated, self._info = self.env.step(a)
        self._steps += 1
        limit = self.config.max_episode_steps or getattr(self.env, "max_episode_steps", None)
        if terminated or truncated or (limit is not None and self._steps >= limit):
            self._finish()
        return {n: float(a[i]) for i, n in enumerate(self.action_names)}

    def _finish(self) -> None:
        result = {"task": self.config.task, "seed": self.config.seed + len(self.episodes), "steps": self._steps,
                  "success": bool(self._info.get("success", False)),
                  "partial_success": bool(self._info.get("partial_success", False))}
        self.episodes.append(result)
        if self.config.log_path:
            with Path(self.config.log_path).open("a") as f:
                f.write(json.dumps(result) + "\n")
        self._reset()

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
        self.env, self._obs = None, None
