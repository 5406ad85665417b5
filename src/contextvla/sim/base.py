"""The gymnasium environment base shared by the built-in MuJoCo tasks.

Conventions (identical for every task, also in ``env.conventions``):

- control at 20 Hz: one ``step`` = 25 physics steps of 2 ms.
- action: float32 (4,) = absolute end-effector position target ``[x, y, z]`` in metres (world
  frame, see :mod:`contextvla.sim.scene`) + gripper command ``g`` in [-1, 1]: **+1 = close**,
  -1 = fully open; values in between command a proportional finger opening
  ``opening_target = 0.11 m * (1 - g) / 2``. Targets outside the workspace are clipped.
- state (``observation.state``): float32 (4,) = measured ee position ``[x, y, z]`` + measured
  finger opening (distance between the fingers' inner faces, metres, 0 .. 0.11). No velocities
  on purpose: they would give away the direction of motion that the tasks hide from a single frame.
- images: ``observation.images.front`` and ``observation.images.wrist``, uint8 (H, W, 3), upright
  (row 0 = top of the view), default 64 x 64.
- ``info``: ``success`` and ``partial_success`` (cumulative over the episode so far) + task extras.
- episodes end by truncation at ``max_episode_steps``; ``terminated`` is only ever True when the
  env was built with ``terminate_on_success=True`` (the experts keep going until the time limit,
  e.g. pnp-twice's "then stop and hold" phase).
- ``reset(seed=..., options=...)``: identical seeds give identical episodes; ``options`` may
  override a task's sampled initial conditions (each task documents its keys).
- ``variants=True``: every reset also samples colours, the front camera's pose, the light and the
  instruction's wording (``obs["task"]``) from a stream of their own, leaving the layout as it is
  for that seed (:mod:`contextvla.sim.variants`); ``env.variant`` records them. Default off.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import abc
import atexit
import string
import weakref
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .scene import FINGER_MAX, WORKSPACE_HIGH, WORKSPACE_LOW, Scene
from .variants import Variants
from .variants import compact as compact_variant

CONTROL_HZ = 20
N_SUBSTEPS = 25
CAMERAS = ("front", "wrist")  # every task has both; `cameras=` chooses which are rendered
STATE_NAMES = ["ee_x", "ee_y", "ee_z", "gripper_opening"]
ACTION_NAMES = ["target_x", "target_y", "target_z", "gripper"]
CONVENTIONS = {
    "image_orientation": "upright",
    "gripper": "+1=close",
    "action_space": "ee_pos_abs",
    "action_names": ACTION_NAMES,
    "state_names": STATE_NAMES,
    "fps": CONTROL_HZ,
    "units": "m",
}

_LIVE_ENVS: weakref.WeakSet[SimEnv] = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_live_envs() -> None:
    for env in list(_LIVE_ENVS):
        try:
            env.close()
        except Exception:  # at interpreter exit the EGL display may already be gone: nothing left to free
            pass


def _register_cleanup() -> None:
    """Close renderers at exit *before* MuJoCo's EGL module terminates its display.

    atexit runs handlers in reverse order, and MuJoCo registers its EGL teardown when the first
    renderer is created, so this must be registered after that (not at import time).
    """
    global _ATEXIT_REGISTERED
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_live_envs)
        _ATEXIT_REGISTERED = True


def _as_hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        return (image_size, image_size)
    h, w = image_size
    return (int(h), int(w))


class SimEnv(gym.Env, abc.ABC):
    """Base class: a scene with the gantry gripper, 2 cameras, ee-position actions.

    Subclasses set ``name``, ``task_description``, ``default_max_episode_steps`` and implement
    :meth:`build_scene` (add objects), :meth:`sample_episode` (place objects, return the episode's
    task parameters, which the scripted expert reads) and :meth:`evaluate` (instantaneous checks).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}
    name: str = ""
    task_description: str = ""
    default_max_episode_steps: int = 300
    fps: float = float(CONTROL_HZ)
    partial_label: str = "partial"  # what partial_success means, for videos (e.g. "placed on B")

    def __init__(
        self,
        image_size: int | tuple[int, int] = 64,
        cameras: tuple[str, ...] = ("front", "wrist"),
        max_episode_steps: int | None = None,
        terminate_on_success: bool = False,
        render_mode: str | None = "rgb_array",
        variants: bool = False,
    ) -> None:
        super().__init__()
        self.image_hw = _as_hw(image_size)
        self.cameras = tuple(cameras)
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras={self.cameras} names a camera twice")
        for cam in self.cameras:
            if cam not in CAMERAS:
                raise ValueError(f"unknown camera {cam!r}; available: {', '.join(CAMERAS)}")
        self.max_episode_steps = int(max_episode_steps or self.default_max_episode_steps)
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self.conventions = dict(CONVENTIONS)

        scene = Scene(name=self.name or "contextvla", image_size=self.image_hw)
        self.build_scene(scene)
        self.model = scene.compile()
        self.data = mujoco.MjData(self.model)
        self._variants = Variants(self.model, self.name, self.task_description) if variants else None
        self.variant: dict[str, Any] = {}  # this episode's variant (empty without variants)
        self.instruction = self.task_description  # this episode's instruction (obs["task"])
        self._renderer: mujoco.Renderer | None = None
        self._view_renderers: dict[int, mujoco.Renderer] = {}

        m = self.model
        self._qadr = {n: m.jnt_qposadr[m.joint(n).id] for n in ("ee_x", "ee_y", "ee_z", "finger_left", "finger_right")}
        self._vadr = {n: m.jnt_dofadr[m.joint(n).id] for n in self._qadr}
        self._act = [m.actuator(f"act_{a}").id for a in ("x", "y", "z", "finger_left", "finger_right")]
        self._finger_array = np.array([m.geom("finger_left").id, m.geom("finger_right").id])
        self._body_geoms: dict[str, set[int]] = {}

        h, w = self.image_hw
        obs_spaces: dict[str, spaces.Space] = {
            f"observation.images.{c}": spaces.Box(0, 255, (h, w, 3), np.uint8) for c in self.cameras
        }
        margin = 0.05  # measured positions may overshoot the targets' limits slightly
        state_low = np.concatenate([WORKSPACE_LOW - margin, [-margin]]).astype(np.float32)
        state_high = np.concatenate([WORKSPACE_HIGH + margin, [2 * FINGER_MAX + margin]]).astype(np.float32)
        obs_spaces["observation.state"] = spaces.Box(state_low, state_high, dtype=np.float32)
        obs_spaces["task"] = spaces.Text(max_length=512, charset=string.printable)
        self.observation_space = spaces.Dict(obs_spaces)
        low = np.concatenate([WORKSPACE_LOW, [-1.0]]).astype(np.float32)
        high = np.concatenate([WORKSPACE_HIGH, [1.0]]).astype(np.float32)
        self.action_space = spaces.Box(low, high, dtype=np.float32)

        self.task_params: dict[str, Any] = {}
        self.episode_id = 0  # increments at every reset (the experts use it to re-plan)
        self.t = 0
        self.success = False
        self.partial_success = False
        _LIVE_ENVS.add(self)

    # ------------------------------------------------------------------ subclass hooks
    @abc.abstractmethod
    def build_scene(self, scene: Scene) -> None:
        """Add the task's bodies, sites and cameras to ``scene``."""

    @abc.abstractmethod
    def sample_episode(self, rng: np.random.Generator, options: dict) -> dict[str, Any]:
        """Place objects / the gripper (via ``set_free_pose`` / ``set_gripper``); return task params."""

    @abc.abstractmethod
    def evaluate(self) -> dict[str, Any]:
        """Called after every step: update ``self.success`` / ``self.partial_success``; return extras."""

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.t = 0
        self.success = False
        self.partial_success = False
        self.episode_id += 1
        self.task_params = self.sample_episode(self.np_random, dict(options or {}))
        if self._variants is not None:  # its own stream: the layout above is the same without variants
            self.variant = self._variants.new_episode(seed)
            self.instruction = self.variant["instruction"]
        mujoco.mj_forward(self.model, self.data)
        # let objects settle onto their supports (a few ms; the gripper holds its pose)
        mujoco.mj_step(self.model, self.data, nstep=10)
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        extras = self.evaluate()
        if self._variants is not None:
            extras["variant"] = compact_variant(self.variant)
        return self._observation(), self._info(extras)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ValueError(f"action must have 4 values (x, y, z, gripper), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite action {a}")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        ctrl = self.data.ctrl
        ctrl[self._act[0]], ctrl[self._act[1]], ctrl[self._act[2]] = a[0], a[1], a[2]
        finger = FINGER_MAX * (1.0 - a[3]) / 2.0
        ctrl[self._act[3]] = ctrl[self._act[4]] = finger
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        self.t += 1
        extras = self.evaluate()
        truncated = self.t >= self.max_episode_steps
        terminated = bool(self.success and self.terminate_on_success)
        return self._observation(), float(self.success), terminated, truncated, self._info(extras)

    def describe(self) -> dict[str, Any]:
        """Extra facts for evaluation records (``results.json``): ``variants`` when they are on."""
        return {"variants": True} if self._variants is not None else {}

    def render(self):
        return self.render_camera(self.cameras[0])

    def render_view(self, camera: str, size: int) -> np.ndarray:
        """``camera`` rendered at ``size`` x ``size`` for people to watch (videos); the policy's
        observations keep their own size. A renderer per size is kept until ``close``."""
        renderer = self._view_renderers.get(size)
        if renderer is None:
            renderer = self._view_renderers[size] = mujoco.Renderer(self.model, size, size)
            _register_cleanup()
        renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def progress_text(self, info: dict[str, Any]) -> str:
        """One line for videos: the task's progress signals at this step."""
        extras = [f"{k} {v}" for k, v in info.items() if k not in ("success", "partial_success", "step")
                  and isinstance(v, (bool, int, float, str)) and not isinstance(v, np.ndarray)]
        flags = [f"{self.partial_label} {'yes' if info.get('partial_success') else 'no'}",
                 f"success {'yes' if info.get('success') else 'no'}"]
        return "  ".join(flags + extras)

    def close(self) -> None:
        for r in [self._renderer, *self._view_renderers.values()]:
            if r is not None:
                r.close()
        self._renderer = None
        self._view_renderers = {}

    # ------------------------------------------------------------------ observations
    def render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            h, w = self.image_hw
            self._renderer = mujoco.Renderer(self.model, h, w)
            _register_cleanup()
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def state(self) -> np.ndarray:
        q = self.data.qpos
        opening = q[self._qadr["finger_left"]] + q[self._qadr["finger_right"]]
        return np.array(
            [q[self._qadr["ee_x"]], q[self._qadr["ee_y"]], q[self._qadr["ee_z"]], opening], dtype=np.float32
        )

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {f"observation.images.{c}": self.render_camera(c) for c in self.cameras}
        obs["observation.state"] = self.state()
        obs["task"] = self.instruction
        return obs

    def _info(self, extras: dict[str, Any]) -> dict[str, Any]:
        info = {"success": bool(self.success), "partial_success": bool(self.partial_success), "step": self.t}
        info.update(extras)
        return info

    # ------------------------------------------------------------------ helpers for tasks / experts
    @property
    def ee_pos(self) -> np.ndarray:
        q = self.data.qpos
        return np.array([q[self._qadr["ee_x"]], q[self._qadr["ee_y"]], q[self._qadr["ee_z"]]])

    @property
    def gripper_opening(self) -> float:
        q = self.data.qpos
        return float(q[self._qadr["finger_left"]] + q[self._qadr["finger_right"]])

    def set_gripper(self, pos, opening: float = 2 * FINGER_MAX) -> None:
        """Teleport the gantry to ``pos`` with the given finger opening, and hold it there."""
        q = self.data.qpos
        half = float(np.clip(opening / 2, 0.0, FINGER_MAX))
        for name, v in zip(("ee_x", "ee_y", "ee_z"), pos):
            q[self._qadr[name]] = v
        q[self._qadr["finger_left"]] = q[self._qadr["finger_right"]] = half
        for act, v in zip(self._act[:3], pos):
            self.data.ctrl[act] = v
        self.data.ctrl[self._act[3]] = self.data.ctrl[self._act[4]] = half

    def set_free_pose(self, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        m = self.model
        adr = m.jnt_qposadr[m.body(body).jntadr[0]]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat

    def body_pos(self, body: str) -> np.ndarray:
        return self.data.xpos[self.model.body(body).id].copy()

    def body_z_axis(self, body: str) -> np.ndarray:
        return self.data.xmat[self.model.body(body).id].reshape(3, 3)[:, 2].copy()

    def geoms_of(self, body: str) -> set[int]:
        if body not in self._body_geoms:
            bid = self.model.body(body).id
            self._body_geoms[body] = {g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == bid}
        return self._body_geoms[body]

    def fingers_touch(self, body: str) -> bool:
        """True if a finger is in contact with ``body``."""
        if self.data.ncon == 0:
            return False
        g1, g2 = self.data.contact.geom1, self.data.contact.geom2
        fingers, geoms = self._finger_array, np.fromiter(self.geoms_of(body), dtype=np.int64)
        return bool(
            np.any(np.isin(g1, fingers) & np.isin(g2, geoms)) or np.any(np.isin(g2, fingers) & np.isin(g1, geoms))
        )


def sample_away(rng: np.random.Generator, low, high, avoid_xy, min_dist: float, max_tries: int = 1000) -> np.ndarray:
    """Uniform sample in the box [low, high] whose xy is at least ``min_dist`` from ``avoid_xy``."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    for _ in range(max_tries):
        p = rng.uniform(low, high)
        if np.linalg.norm(p[:2] - np.asarray(avoid_xy, float)[:2]) >= min_dist:
            return p
    raise RuntimeError("could not sample a point away from the given position")
