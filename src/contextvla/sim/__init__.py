"""Built-in MuJoCo temporal-context benchmark: tasks a single frame cannot solve, and experts.

| task          | goal                                               | partial_success     | steps |
|---------------|----------------------------------------------------|---------------------|-------|
| ``pnp-twice`` | cube A -> B -> A, then hold still                  | placed on B         | 300   |
| ``cover-stack``| cover the cube with the nearer cup, stack the other| cube covered        | 280   |
| ``clench``    | close and open the gripper >= 5 times              | 1 cycle             | 120   |
| ``pick-place``| cube A -> B once (Markovian control task)          | cube lifted         | 160   |
| ``cue-place`` | cube to the pad that was lit until the lift        | cube lifted         | 160   |

Each task module documents its randomisation, its ``reset(options=...)`` keys and the pairs of
single-frame observations that are identical but need different actions. Shared conventions
(:mod:`contextvla.sim.base`): 20 Hz; action = absolute ee target xyz (m) + gripper command in
[-1, 1] with **+1 = close**; state = measured ee xyz + finger opening (m); uint8 upright images
from ``front`` (fixed) and ``wrist`` (on the hand), 64 x 64 by default (``image_size``).

    from contextvla.sim import make_env, make_expert
    env = make_env("pnp-twice", image_size=64)
    expert = make_expert(env)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(expert.act(obs))

``make_env(name, variants=True)``: per episode, colours, the front camera's pose, the light and the
instruction's wording (``obs["task"]``, one of the task's paraphrases) are randomized from a stream
of their own, so a seed's layout and expert actions stay the same (:mod:`contextvla.sim.variants`;
``env.variant`` records them): for pretraining a base policy on a mixture of all the tasks.

Demonstrations: :func:`contextvla.sim.generate.generate_dataset` / ``contextvla generate`` (one
task, several, or ``all`` interleaved; ``--variants``).
Rendering is headless through EGL: this package sets ``MUJOCO_GL=egl`` unless it is set, which
only works if ``mujoco`` was not imported before it.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from .base import ACTION_NAMES, CAMERAS, CONVENTIONS, STATE_NAMES, SimEnv
from .clench import ClenchEnv
from .cover_stack import CoverStackEnv
from .cue_place import CuePlaceEnv
from .experts import ClenchExpert, CoverStackExpert, CuePlaceExpert, PickPlaceExpert, PnPTwiceExpert, ScriptedExpert
from .pick_place import PickPlaceEnv
from .pnp_twice import PnPTwiceEnv

TASKS: dict[str, type[SimEnv]] = {
    "pnp-twice": PnPTwiceEnv,
    "cover-stack": CoverStackEnv,
    "clench": ClenchEnv,
    "pick-place": PickPlaceEnv,
    "cue-place": CuePlaceEnv,
}
EXPERTS: dict[str, type[ScriptedExpert]] = {
    "pnp-twice": PnPTwiceExpert,
    "cover-stack": CoverStackExpert,
    "clench": ClenchExpert,
    "pick-place": PickPlaceExpert,
    "cue-place": CuePlaceExpert,
}


def make_env(name: str, **kwargs) -> SimEnv:
    """Create a built-in task by name (``image_size``, ``cameras``, ``max_episode_steps``, ``variants``, ...)."""
    key = name.replace("_", "-").lower()
    if key not in TASKS:
        raise KeyError(f"unknown task {name!r}; available: {', '.join(TASKS)}")
    return TASKS[key](**kwargs)


def make_expert(env: SimEnv) -> ScriptedExpert:
    """The scripted expert for ``env`` (reads the simulator's ground truth)."""
    unwrapped = getattr(env, "unwrapped", env)
    return EXPERTS[unwrapped.name](unwrapped)


__all__ = [
    "ACTION_NAMES",
    "CAMERAS",
    "CONVENTIONS",
    "EXPERTS",
    "STATE_NAMES",
    "TASKS",
    "SimEnv",
    "ScriptedExpert",
    "make_env",
    "make_expert",
]
