"""Scripted waypoint experts for the built-in tasks.

An expert reads the simulator's ground truth (object poses, the episode's sampled parameters in
``env.task_params``) and returns the same action type a policy does: float32 (4,) = absolute ee
target xyz + gripper command (+1 = close). Each plan is a Python generator of actions built from
three primitives: ``move`` (the commanded target travels in a straight line at a fixed speed),
``wait`` (hold the target, optionally switching the gripper) and ``hold`` (forever). Targets
that depend on where an object ended up (e.g. re-grasping the cube on B) are read when that
segment starts, so a plan adapts to small physics deviations. Plans are deterministic: the same
env seed gives the same actions.

Usage::

    env = make_env("pnp-twice"); expert = make_expert(env)
    obs, info = env.reset(seed=0)
    action = expert.act(obs)            # or expert(obs); re-plans automatically after env.reset

``expert.phase`` names the current plan segment (used by tests and for analysis).
"""

from __future__ import annotations

import abc
from collections.abc import Iterator

import numpy as np

from .base import SimEnv
from .scene import PLATE_TOP

OPEN, CLOSE = -1.0, 1.0


class ScriptedExpert(abc.ABC):
    """Base class: subclasses implement :meth:`plan` (a generator of actions)."""

    speed = 0.009  # metres per control step (0.18 m/s) for the commanded target

    def __init__(self, env: SimEnv) -> None:
        self.env = env
        self._episode = -1
        self._plan: Iterator[np.ndarray] | None = None
        self.phase = ""

    def reset(self) -> None:
        self._episode = -1

    def act(self, obs=None) -> np.ndarray:
        if self._episode != self.env.episode_id:
            self._episode = self.env.episode_id
            self.target = self.env.ee_pos.copy()
            self.grip = OPEN
            self._plan = self.plan()
        return next(self._plan)  # type: ignore[arg-type]

    __call__ = act

    @abc.abstractmethod
    def plan(self) -> Iterator[np.ndarray]:
        """The episode's actions, one per control step (a generator over the task's waypoints)."""

    # ------------------------------------------------------------------ primitives
    def _action(self) -> np.ndarray:
        return np.array([*self.target, self.grip], dtype=np.float32)

    def move(
        self, target, grip: float | None = None, speed: float | None = None, phase: str = "", settle: int = 0
    ) -> Iterator[np.ndarray]:
        """Move the commanded target in a straight line to ``target`` at ``speed`` m/step, then
        hold it for ``settle`` steps (the gantry catches up: ~7 mm of tracking lag at full speed)."""
        self.phase = phase or self.phase
        if grip is not None:
            self.grip = grip
        start = self.target.copy()
        goal = np.asarray(target, dtype=float)
        n = max(1, int(np.ceil(np.linalg.norm(goal - start) / (speed or self.speed))))
        for i in range(1, n + 1):
            self.target = start + (goal - start) * (i / n)
            yield self._action()
        for _ in range(settle):
            yield self._action()

    def wait(self, steps: int, grip: float | None = None, phase: str = "") -> Iterator[np.ndarray]:
        self.phase = phase or self.phase
        if grip is not None:
            self.grip = grip
        for _ in range(steps):
            yield self._action()

    def hold(self, phase: str = "hold") -> Iterator[np.ndarray]:
        self.phase = phase
        while True:
            yield self._action()


# ---------------------------------------------------------------------- cube on plates
HOVER_Z = 0.10  # ee height when approaching the cube and for the final hold (pnp-twice)
CARRY_Z = 0.10  # ee height while carrying the cube
CLEAR_Z = 0.065  # ee height after a release before re-grasping (fingertips ~1 cm above the cube)
GRASP_Z = PLATE_TOP + 0.02  # ee at the cube's centre height
PLACE_Z = GRASP_Z + 0.003
CLOSE_STEPS, OPEN_STEPS = 5, 4
SETTLE_STEPS = 3  # pause at decision points, so the frame there matches the final hold exactly


class _CubeExpert(ScriptedExpert):
    def cube_xy(self) -> np.ndarray:
        return self.env.body_pos("cube")[:2]

    def pick(self, tag: str) -> Iterator[np.ndarray]:
        xy = self.cube_xy()
        yield from self.move((*xy, GRASP_Z), OPEN, phase=f"descend_{tag}")
        yield from self.wait(CLOSE_STEPS, CLOSE, phase=f"grasp_{tag}")
        yield from self.move((*xy, CARRY_Z), phase=f"lift_{tag}")

    def place(self, xy, tag: str, lift_to: float) -> Iterator[np.ndarray]:
        yield from self.move((*xy, CARRY_Z), CLOSE, phase=f"carry_to_{tag}")
        yield from self.move((*xy, PLACE_Z), phase=f"lower_{tag}")
        yield from self.wait(OPEN_STEPS, OPEN, phase=f"release_{tag}")
        yield from self.move((*xy, lift_to), phase=f"retreat_{tag}")


class PickPlaceExpert(_CubeExpert):
    def plan(self) -> Iterator[np.ndarray]:
        p = self.env.task_params
        yield from self.move((*self.cube_xy(), HOVER_Z), OPEN, phase="approach_a", settle=SETTLE_STEPS)
        yield from self.pick("a")
        yield from self.place(p["drop_b"], "b", HOVER_Z)
        yield from self.hold()


class PnPTwiceExpert(_CubeExpert):
    def plan(self) -> Iterator[np.ndarray]:
        p = self.env.task_params
        yield from self.move((*self.cube_xy(), HOVER_Z), OPEN, phase="approach_a", settle=SETTLE_STEPS)
        yield from self.pick("a")
        yield from self.place(p["drop_b"], "b", CLEAR_Z)
        yield from self.move((*self.cube_xy(), CLEAR_Z), OPEN, phase="align_b")
        yield from self.pick("b")
        yield from self.place(p["drop_a"], "a", HOVER_Z)
        yield from self.hold()


class CuePlaceExpert(_CubeExpert):
    """Fetch the cube, carry it to the pad that was lit (``task_params["cue"]``), place it, hold."""

    def plan(self) -> Iterator[np.ndarray]:
        p = self.env.task_params
        yield from self.move((*self.cube_xy(), HOVER_Z), OPEN, phase="approach", settle=SETTLE_STEPS)
        yield from self.pick("cube")
        yield from self.place(p["drop_xy"], f"pad_{p['cue']}", HOVER_Z)
        yield from self.hold()


# ---------------------------------------------------------------------- cover-stack
CUP_GRASP_DZ = 0.035  # ee above a cup's rim when grasping it (palm 1 cm above the cup's top)
CS_CARRY_Z = 0.135  # ee height for every move between sites (a carried cup's rim at 10 cm)
CUP_STEPS = 6


class CoverStackExpert(ScriptedExpert):
    def _xy(self, body: str) -> np.ndarray:
        return self.env.body_pos(body)[:2]

    def transfer(self, cup: str, dest_body: str, dest_rim_z: float, tag: str) -> Iterator[np.ndarray]:
        xy = self._xy(cup)
        yield from self.move((*xy, CS_CARRY_Z), OPEN, phase=f"approach_{tag}", settle=SETTLE_STEPS)
        yield from self.move((*xy, CUP_GRASP_DZ), phase=f"descend_{tag}")
        yield from self.wait(CUP_STEPS, CLOSE, phase=f"grasp_{tag}")
        yield from self.move((*xy, CS_CARRY_Z), phase=f"lift_{tag}")
        dest = self._xy(dest_body)
        yield from self.move((*dest, CS_CARRY_Z), phase=f"carry_{tag}")
        yield from self.move((*dest, dest_rim_z + CUP_GRASP_DZ + 0.003), phase=f"lower_{tag}")
        yield from self.wait(OPEN_STEPS, OPEN, phase=f"release_{tag}")
        yield from self.move((*dest, CS_CARRY_Z), phase=f"retreat_{tag}", settle=SETTLE_STEPS)

    def plan(self) -> Iterator[np.ndarray]:
        from .cover_stack import CUP_HEIGHT

        yield from self.transfer("cup_0", "cube", 0.0, "near")
        yield from self.transfer("cup_1", "cup_0", CUP_HEIGHT, "far")
        yield from self.hold()


# ---------------------------------------------------------------------- clench
CLENCH_HALF_PERIOD = 8  # control steps from open to closed (and back): same speed both ways


class ClenchExpert(ScriptedExpert):
    """Triangle wave on the gripper command, 2 / ``CLENCH_HALF_PERIOD`` per step both ways.

    It starts at the env's sampled opening (``task_params["start_opening"]``) and closes first.
    """

    def plan(self) -> Iterator[np.ndarray]:
        k = CLENCH_HALF_PERIOD
        u = float(self.env.task_params.get("start_opening", 1.0))  # 1 = fully open (g = -1)
        s = k * (1.0 - u)  # position on the cycle: g = -1 + 2 s / k while closing (s in [0, k])
        while True:
            s = (s + 1.0) % (2 * k)
            if s <= k:
                self.phase, self.grip = "closing", -1.0 + 2.0 * s / k
            else:
                self.phase, self.grip = "opening", 1.0 - 2.0 * (s - k) / k
            yield self._action()
