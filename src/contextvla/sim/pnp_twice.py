"""``pnp-twice``: move the cube from plate A to plate B, then back to A, then stop and hold.

Follows ``shared/design/calibration.md`` (the measured design under which history pays off):
64 x 64 images, 300 control steps at 20 Hz, the cube starts on A (+-2 cm per axis), the gripper
starts open at a random point away from the cube, the drop point on B and the **final drop point
on A are randomised with the same +-2 cm spread** as the cube's start, and the expert ends by
lifting to the same hover height it approached the cube from at the start and holding still
there until the episode ends.

Scene: identical to ``pick-place`` (table, red plate A at x = -0.13, blue plate B at x = +0.13,
a 4 cm cube, gantry gripper, ``front`` + ``wrist`` cameras).

``reset(options=...)`` keys: ``cube_xy``, ``gripper_start``, ``drop_b``, ``drop_a``.

Signals: ``partial_success`` = the cube was placed on B (resting on plate B, released);
``success`` = after that, the cube was placed back on A (resting on A, released).

Single-frame ambiguities (identical frames, different expert actions):
1. **Start vs end above A**: "cube on A, open gripper hovering 10 cm above it" is the frame at
   the end of the expert's 3-step pause above the cube before the first grasp (expert action:
   descend) and every frame of the final hold (action: stay). The cube's start offset and the final
   drop point have the same distribution, so the cube's position does not tell them apart.
2. **Transport direction**: "cube in the closed gripper at carry height between the plates" occurs
   on the way A -> B (action: move +x) and on the way B -> A (action: move -x) at the same height,
   speed and (in distribution) the same y.
3. **Release / re-grasp at B**: after placing on B the gripper lifts 4 cm and comes straight back
   down: on the same open-gripper frames the expert goes up, then down.
A single-frame policy averages these: it hovers over A at the start, stalls between the plates.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .pick_place import PickPlaceEnv
from .scene import PLATE_A, PLATE_B


class PnPTwiceEnv(PickPlaceEnv):
    name = "pnp-twice"
    partial_label = "placed on B"
    task_description = "move the cube from the red plate to the blue plate, then back to the red plate, then stop"
    default_max_episode_steps = 300

    def _sample_extra(self, rng: np.random.Generator) -> dict[str, Any]:
        return {"drop_a": self._sample_offset(rng, PLATE_A)}

    def evaluate(self) -> dict[str, Any]:
        if not self.partial_success and self.cube_placed_on(PLATE_B):
            self.partial_success = True
        elif self.partial_success and not self.success and self.cube_placed_on(PLATE_A):
            self.success = True
        return {}
