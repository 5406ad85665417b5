"""``cover-stack``: cover the cube with the nearer cup, then stack the other cup on top of it.

Scene: table (no plates), a 4 cm green cube, two **identical** inverted square cups (open side
down, 7 cm wide, 6 cm tall, graspable by their side walls), gantry gripper, ``front`` + ``wrist``.

Randomisation (per seed), designed so that after the cube is covered nothing in a single frame
says which cup hides it:
- two sites X and Y are drawn i.i.d. uniformly in x in [-0.17, 0.09], y in [-0.08, 0.10], at
  least 15 cm apart; the cube starts at X and the *far* cup (``cup_1``) at Y;
- the *near* cup (``cup_0``) starts 10-12 cm from the cube, to its right (+x) within +-30
  degrees, and >= 12 cm from the far cup, so it is always clearly the nearer one;
- the gripper starts open at a random point above the cups (z in [0.14, 0.18]).
A layout is kept only if the offset is valid from both sites (the near cup inside its box and
clear of the other site either way), so the acceptance is symmetric in X and Y. Once covered, the
two cups stand at X and Y, and (X, Y) is exchangeable: the distribution of the scene is the same
with the two cups swapped.

Why the near cup's direction is constrained (it was uniform over 360 degrees until the ranking
grid): with a uniform direction, choosing the first cup is a relation between two identical cups
and the cube, and no policy trained here (1M-parameter backbones, 64 px, 120 demonstrations)
learnt it: every method went to the cube and pushed it aside (0/20 covered). With the near cup
on the cube's right, the first target is a fixed function of where the (distinctly coloured) cube
is, and what is left is the memory problem the task is for. The expert tolerates about 2 cm of
error in the cup grasp and in the placement over the cube (measured: 20/20 covered with 2 cm
offsets, 13/20 with 3 cm in the grasp).

``reset(options=...)`` keys: ``cube_xy``, ``near_cup_xy``, ``far_cup_xy``, ``gripper_start``.

Signals: ``partial_success`` = a cup stands on the table over the cube and the fingers have let
go of it; ``success`` = the cube is still covered and the other cup stands on top of the covering
one (aligned within 2 cm), released.

Single-frame ambiguities (identical frames, different expert actions):
1. **Which cup hides the cube**: "two cups on the table, no cube visible, open gripper at carry
   height above one of them" occurs right after covering (the cup below hides the cube: the expert
   moves away, to the other cup) and right before the second grasp (the cup below is the free one:
   the expert descends onto it). A single-frame policy can only guess (and picking up the covering
   cup uncovers the cube).
2. **Travel direction between the cups**: the empty gripper moving between the two cups at carry
   height looks the same whether it heads to one or the other.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import SimEnv
from .scene import Scene, add_standard

CUBE_HALF = 0.02
CUP_HALF = 0.035  # outer half-width
CUP_HEIGHT = 0.06
SITE_LOW = np.array([-0.17, -0.08])
SITE_HIGH = np.array([0.09, 0.10])
NEAR_ANGLE = np.deg2rad(30.0)  # the near cup's direction from the cube: +x within +-30 degrees
NEAR_DIST = (0.10, 0.12)
NEAR_LOW = np.array([-0.20, -0.11])
NEAR_HIGH = np.array([0.20, 0.13])
START_LOW = (-0.15, -0.08, 0.14)
START_HIGH = (0.15, 0.10, 0.18)


class CoverStackEnv(SimEnv):
    name = "cover-stack"
    partial_label = "covered"
    task_description = "cover the cube with the nearer cup, then stack the other cup on top of it"
    default_max_episode_steps = 280
    cups = ("cup_0", "cup_1")  # cup_0 starts near the cube, cup_1 far from it

    def build_scene(self, scene: Scene) -> None:
        add_standard(scene, plates=False)
        scene.add_cube("cube", half=CUBE_HALF)
        for cup in self.cups:
            scene.add_cup(cup, half_width=CUP_HALF, height=CUP_HEIGHT)

    def sample_episode(self, rng: np.random.Generator, options: dict) -> dict[str, Any]:
        def fits(site: np.ndarray, other: np.ndarray, offset: np.ndarray) -> bool:
            near = site + offset
            return bool(np.all(near >= NEAR_LOW) and np.all(near <= NEAR_HIGH) and np.linalg.norm(near - other) >= 0.12)

        for _ in range(10_000):
            x, y = rng.uniform(SITE_LOW, SITE_HIGH), rng.uniform(SITE_LOW, SITE_HIGH)
            if np.linalg.norm(x - y) < 0.15:
                continue
            theta, r = rng.uniform(-NEAR_ANGLE, NEAR_ANGLE), rng.uniform(*NEAR_DIST)
            offset = r * np.array([np.cos(theta), np.sin(theta)])
            if fits(x, y, offset) and fits(y, x, offset):  # symmetric in the two sites: they stay exchangeable
                near = x + offset
                break
        else:  # pragma: no cover - the acceptance rate is high
            raise RuntimeError("could not sample a cover-stack layout")
        start = rng.uniform(START_LOW, START_HIGH)
        params = {"cube_xy": x, "near_cup_xy": near, "far_cup_xy": y, "gripper_start": start}
        for key in params:
            if key in options:
                params[key] = np.asarray(options[key], float)
        self.set_free_pose("cube", (*params["cube_xy"], CUBE_HALF))
        self.set_free_pose("cup_0", (*params["near_cup_xy"], 0.0))
        self.set_free_pose("cup_1", (*params["far_cup_xy"], 0.0))
        self.set_gripper(params["gripper_start"])
        self.covering_cup: str | None = None
        return params

    # ------------------------------------------------------------------ checks
    def _upright(self, cup: str) -> bool:
        return bool(self.body_z_axis(cup)[2] > 0.97)

    def covers_cube(self, cup: str) -> bool:
        """The cup stands on the table (upright, rim down) with the cube under it."""
        p, c = self.body_pos(cup), self.body_pos("cube")
        return bool(
            self._upright(cup)
            and p[2] < 0.006
            and c[2] < CUBE_HALF + 0.006
            and np.all(np.abs(c[:2] - p[:2]) < CUP_HALF)
        )

    def stacked_on(self, top: str, bottom: str) -> bool:
        p, q = self.body_pos(top), self.body_pos(bottom)
        return bool(
            self._upright(top) and abs(p[2] - q[2] - CUP_HEIGHT) < 0.008 and np.all(np.abs(p[:2] - q[:2]) < 0.02)
        )

    def evaluate(self) -> dict[str, Any]:
        covering = next((c for c in self.cups if self.covers_cube(c)), None)
        if covering is not None and not self.fingers_touch(covering):
            self.partial_success = True
            other = self.cups[1 - self.cups.index(covering)]
            if self.stacked_on(other, covering) and not self.fingers_touch(other):
                self.success = True
        return {"covering_cup": covering}
