"""A tiny CONTRACTS.md env and test policies for the evaluation tests (no tests in this file).

``LineEnv``: a point moves on a line towards a target. state = [x, target, t / T, 0, ...];
action[0] in [-1, 1] moves x by 0.2 * action[0]; success once |x - target| < 0.1, partial once
< 0.4. The front image shows x (red column) and the target (green column); the wrist image's
brightness encodes x. Everything is a deterministic function of the reset seed.
"""

from __future__ import annotations

import string

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

CONVENTIONS = {"image_orientation": "upright", "gripper": "+1=close", "action_space": "line_delta", "fps": 20}


class LineEnv(gym.Env):
    name = "line"
    fps = 20.0
    task_description = "move to the green line"

    def __init__(self, image_size: int = 16, cameras=("front", "wrist"), max_episode_steps: int = 15,
                 action_dim: int = 3, state_dim: int = 4, conventions=None, terminate_on_success: bool = False):
        self.h = self.w = int(image_size)
        self.cameras = tuple(cameras)
        self.max_episode_steps = int(max_episode_steps)
        self.state_dim = state_dim
        self.conventions = dict(CONVENTIONS if conventions is None else conventions)
        self.terminate_on_success = terminate_on_success
        obs = {f"observation.images.{c}": spaces.Box(0, 255, (self.h, self.w, 3), np.uint8) for c in self.cameras}
        obs["observation.state"] = spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        obs["task"] = spaces.Text(max_length=64, charset=string.printable)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.resets = []
        self.closed = False

    def _col(self, v: float) -> int:
        return int(np.clip(round((v + 1) / 2 * (self.w - 1)), 0, self.w - 1))

    def _obs(self):
        out = {}
        for c in self.cameras:
            img = np.zeros((self.h, self.w, 3), np.uint8)
            if c == "front":
                img[:, self._col(self.target), 1] = 255
                img[:, self._col(self.x), 0] = 255
                img[0, :, 2] = 200  # a top marker row (orientation)
            else:
                img[:] = int((self.x + 1) / 2 * 255)
            out[f"observation.images.{c}"] = img
        s = np.zeros(self.state_dim, np.float32)
        s[:3] = [self.x, self.target, self.t / self.max_episode_steps]
        out["observation.state"] = s
        out["task"] = self.task_description
        return out

    def _info(self):
        return {"success": self.success, "partial_success": self.partial}

    def _evaluate(self):
        d = abs(self.x - self.target)
        self.success = self.success or d < 0.1
        self.partial = self.partial or d < 0.4

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.resets.append(seed)
        self.x = float(self.np_random.uniform(-1, 1))
        self.target = float(self.np_random.uniform(-1, 1))
        self.t = 0
        self.success = self.partial = False
        self._evaluate()
        return self._obs(), self._info()

    def step(self, action):
        a = np.asarray(action, np.float32).reshape(-1)
        assert a.shape == self.action_space.shape, a.shape
        self.x = float(np.clip(self.x + 0.2 * np.clip(a[0], -1, 1), -1, 1))
        self.t += 1
        self._evaluate()
        terminated = bool(self.success and self.terminate_on_success)
        truncated = self.t >= self.max_episode_steps
        return self._obs(), float(self.success), terminated, truncated, self._info()

    def close(self):
        self.closed = True


def make_line_env(**kw) -> LineEnv:  # a picklable factory for worker processes
    return LineEnv(**kw)


class GreedyPolicy:
    """Deterministic: moves straight to the target (reads it from the state)."""

    name = "greedy"

    def __init__(self, action_dim: int = 3, conventions=None):
        self.action_dim = action_dim
        self.conventions = conventions

    def reset(self):
        pass

    def select_action(self, obs):
        s = obs["observation.state"]
        a = torch.zeros(1, self.action_dim)
        a[0, 0] = torch.clamp((s[0, 1] - s[0, 0]) / 0.2, -1, 1)
        return a


class RecordingPolicy:
    """Records every reset and select_action call (with what it was given)."""

    name = "recorder"

    def __init__(self, action_dim: int = 3, conventions=None):
        self.action_dim = action_dim
        self.calls = []
        if conventions is not None:
            self.conventions = conventions

    def reset(self):
        self.calls.append(("reset", None))

    def select_action(self, obs):
        self.calls.append(("act", {k: (tuple(v.shape), v.dtype, float(v.min()), float(v.max()))
                                   if isinstance(v, torch.Tensor) else v for k, v in obs.items()}))
        return torch.zeros(1, self.action_dim)
