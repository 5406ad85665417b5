"""``cue-place``: put the cube on the pad that was lit; the light goes out when the cube is lifted.

A cue-memory task (what was visible before), next to pnp-twice (the phase of the task) and clench
(a count): the manipulation is pick-place's, which every method learns at the CPU budget, and what
a single frame misses is one fact seen earlier.

Scene: table, three identical grey pads along the back (x = -0.15, 0, +0.15 at y = +0.08, radius
5.5 cm), a 4 cm cube in front of them, the gantry gripper, ``front`` + ``wrist``.

Randomisation (per seed):
- the cued pad ``k`` is uniform over the three; from the reset until the cube is first lifted 2 cm
  off the table, pad ``k`` is lit (bright yellow), then all three pads are grey again;
- the cube starts at (0, -0.08) offset uniformly by +-2 cm in x and y;
- the gripper starts open at a random point (x in [-0.15, 0.15], y in [-0.12, 0.06], z in
  [0.08, 0.16]) at least 8 cm (horizontally) away from the cube;
- the drop point is pad ``k``'s centre offset by +-1.5 cm in x and y.

``reset(options=...)`` keys: ``cue`` (0, 1 or 2), ``cube_xy``, ``gripper_start``, ``drop_xy``.

Signals: ``partial_success`` = the cube was lifted 2 cm off the table (the moment the light goes
out); ``success`` = the cube rests on pad ``k`` and the fingers have let go of it (a cube placed on
another pad is a failure; the episode goes on). ``info["cue_lit"]`` says whether the light is on,
``info["cue"]`` which pad is cued (ground truth for analysis: ``contextvla inspect``'s probe label).

Single-frame ambiguity: from the lift on, the frames of the three cue values are identical
(cube in the gripper above its start, three grey pads) while the expert carries the cube to three
different pads. A policy that sees a frame from before the lift (8 frames at stride 4 reach 1.4 s
back: the grasp and the descent before it) knows the pad; one that sees only the current frame can
at best guess one of three.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import SimEnv, sample_away
from .scene import PLATE_TOP, Scene, add_standard

CUBE_HALF = 0.02
CUBE_REST_Z = PLATE_TOP + CUBE_HALF  # the pads are as thick as the plates
PADS = ((-0.15, 0.08), (0.0, 0.08), (0.15, 0.08))
PAD_RADIUS = 0.055
PAD_RGBA = (0.55, 0.56, 0.6, 1.0)
CUE_RGBA = (1.0, 0.9, 0.25, 1.0)
CUBE_START = (0.0, -0.08)
SPREAD = 0.02  # +- offset of the cube's start, per axis
DROP_SPREAD = 0.015  # +- offset of the drop point on the pad, per axis
LIFT_DZ = 0.02  # the cube counts as lifted (and the light goes out) this far above its rest
GRIPPER_START_LOW = (-0.15, -0.12, 0.08)
GRIPPER_START_HIGH = (0.15, 0.06, 0.16)


class CuePlaceEnv(SimEnv):
    name = "cue-place"
    partial_label = "lifted"
    task_description = "pick up the cube and put it on the pad that was lit"
    default_max_episode_steps = 160

    def build_scene(self, scene: Scene) -> None:
        add_standard(scene, plates=False)
        for i, xy in enumerate(PADS):
            scene.add_plate(f"pad_{i}", xy, radius=PAD_RADIUS, thickness=PLATE_TOP, rgba=PAD_RGBA)
        scene.add_cube("cube", half=CUBE_HALF)

    def sample_episode(self, rng: np.random.Generator, options: dict) -> dict[str, Any]:
        cue = int(rng.integers(len(PADS)))
        cube_xy = np.asarray(CUBE_START) + rng.uniform(-SPREAD, SPREAD, size=2)
        start = sample_away(rng, GRIPPER_START_LOW, GRIPPER_START_HIGH, cube_xy, 0.08)
        drop = rng.uniform(-DROP_SPREAD, DROP_SPREAD, size=2)
        if "cue" in options:
            cue = int(options["cue"])
            if cue not in range(len(PADS)):
                raise ValueError(f"cue-place: options['cue']={options['cue']!r} must be 0, 1 or 2")
        params: dict[str, Any] = {"cue": cue, "cube_xy": cube_xy, "gripper_start": start,
                                  "drop_xy": np.asarray(PADS[cue]) + drop}
        for key in ("cube_xy", "gripper_start", "drop_xy"):
            if key in options:
                params[key] = np.asarray(options[key], float)
        self.set_free_pose("cube", (*params["cube_xy"], CUBE_HALF))
        self.set_gripper(params["gripper_start"])
        self.cue_lit = True
        return params

    # ------------------------------------------------------------------ checks
    def _show_cue(self) -> None:
        """The pads' colours for this step: the cued one lit until the lift (after any variant's colours)."""
        for i in range(len(PADS)):
            lit = self.cue_lit and i == self.task_params["cue"]
            self.model.geom_rgba[self.model.geom(f"pad_{i}").id] = CUE_RGBA if lit else PAD_RGBA

    def cube_on_pad(self, i: int) -> bool:
        c = self.body_pos("cube")
        return bool(np.linalg.norm(c[:2] - np.asarray(PADS[i])) < PAD_RADIUS - 0.01 and c[2] < CUBE_REST_Z + 0.006)

    def evaluate(self) -> dict[str, Any]:
        c = self.body_pos("cube")
        if c[2] > CUBE_HALF + LIFT_DZ:
            self.partial_success = True
            self.cue_lit = False
        if self.partial_success and self.cube_on_pad(self.task_params["cue"]) and not self.fingers_touch("cube"):
            self.success = True
        self._show_cue()
        return {"cue_lit": bool(self.cue_lit), "cue": int(self.task_params["cue"])}
