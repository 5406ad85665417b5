"""Per-episode variants of the built-in tasks: colours, front-camera pose, light, instruction wording.

For pretraining a base policy on a mixture of tasks (``make_env(name, variants=True)``): every
``reset`` samples a variant from a random stream of its own, derived from the reset seed
(:func:`variant_rng`), so the task's layout sampling (``env.np_random``: object positions, the
gripper start, every ``task_params`` entry the expert reads) is untouched: the same seed gives the
same layout with and without variants. What varies (applied to the compiled model in place, no
recompilation; the canonical values are kept and every variant starts from them):

- colours (``model.geom_rgba``): each colour group below is shifted in hue and scaled in
  saturation and value around its canonical colour, within ranges that keep its identity (the
  red plate stays red, the blue plate blue, the cube green, the cups yellow); both cover-stack
  cups are one group, so they stay identical to each other (the task depends on it);
- the ``front`` camera's pose (``model.cam_pos`` / ``model.cam_quat``): +-2 cm per axis and a
  rotation of +-3 degrees about each of its own axes; the ``wrist`` camera stays on the hand;
- the light: the top light's and the headlight's intensity scaled by one factor in [0.85, 1.15];
- the instruction: one of the task's :data:`PARAPHRASES` (the canonical ``task_description`` is
  the first), returned as ``obs["task"]``.

``env.variant`` records the sampled values (a JSON-able dict; :func:`apply_variant` re-applies
one exactly) and ``info["variant"]`` at reset holds :func:`compact` of it.
"""

from __future__ import annotations

import colorsys
from typing import Any

import mujoco
import numpy as np

VARIANT_STREAM = 0x5A17  # mixed into the reset seed: the variant stream is not the layout's stream
CAMERA = "front"
CAMERA_SHIFT = 0.02  # m, per axis
CAMERA_TILT_DEG = 3.0  # per camera axis
LIGHT_SCALE = (0.85, 1.15)

# group -> (("geom" | "body", names), max hue shift (fraction of the colour circle),
#           saturation scale range, value scale range). Groups missing from a scene are skipped.
COLOR_GROUPS: dict[str, tuple[tuple[str, tuple[str, ...]], float, tuple[float, float], tuple[float, float]]] = {
    "table": (("geom", ("table",)), 0.03, (0.6, 1.3), (0.75, 1.2)),
    "floor": (("geom", ("floor",)), 0.05, (0.5, 1.5), (0.7, 1.3)),
    "plate_a": (("geom", ("plate_a",)), 0.02, (0.85, 1.2), (0.8, 1.15)),  # red: hue 0.01
    "plate_b": (("geom", ("plate_b",)), 0.03, (0.85, 1.2), (0.8, 1.15)),  # blue: hue 0.62
    "cube": (("body", ("cube",)), 0.04, (0.8, 1.2), (0.8, 1.2)),  # green: hue 0.36
    "cups": (("body", ("cup_0", "cup_1")), 0.025, (0.8, 1.15), (0.85, 1.05)),  # yellow: hue 0.13
    "robot": (("geom", ("palm", "column", "finger_left", "finger_right")), 0.0, (0.8, 1.2), (0.8, 1.25)),
}

# Instructions that mean the same; the canonical task_description first (a test checks it).
PARAPHRASES: dict[str, tuple[str, ...]] = {
    "pnp-twice": (
        "move the cube from the red plate to the blue plate, then back to the red plate, then stop",
        "put the cube on the blue plate, then bring it back to the red plate and stop",
        "take the cube from the red plate to the blue plate and back again, then hold still",
        "carry the cube over to the blue plate, return it to the red plate, then stay still",
        "place the cube on the blue plate, then put it back on the red plate and stop there",
    ),
    "clench": (
        "close and open the gripper repeatedly, at least five times",
        "open and close the gripper at least five times without moving the arm",
        "clench the gripper five or more times",
        "repeatedly close the gripper and open it again, five times or more",
        "squeeze the gripper shut and reopen it, at least five times",
    ),
    "cover-stack": (
        "cover the cube with the nearer cup, then stack the other cup on top of it",
        "put the closer cup over the cube, then place the other cup on top of it",
        "hide the cube under the nearest cup and stack the second cup on that one",
        "cover the cube using the cup next to it, then put the remaining cup on top",
        "place the nearer cup over the cube, then stack the far cup onto it",
    ),
    "cue-place": (
        "pick up the cube and put it on the pad that was lit",
        "place the cube on the pad that lit up",
        "put the cube onto the pad that was highlighted at the start",
        "take the cube to the pad that was glowing and set it down there",
        "move the cube to the pad that was lit before you picked it up",
    ),
    "pick-place": (
        "pick up the cube from the red plate and place it on the blue plate",
        "put the cube that is on the red plate onto the blue plate",
        "take the cube off the red plate and put it on the blue one",
        "transfer the cube from the red plate to the blue plate",
        "grasp the cube on the red plate and set it down on the blue plate",
    ),
}


def variant_rng(seed: int) -> np.random.Generator:
    """The variant stream for reset seed ``seed`` (independent of the layout's ``np_random``)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), VARIANT_STREAM]))


def paraphrases(task: str, canonical: str) -> tuple[str, ...]:
    """The task's instructions; a task without an entry (e.g. a subclass) has only ``canonical``."""
    table = PARAPHRASES.get(task)
    if table is None:
        return (canonical,)
    if table[0] != canonical:
        raise ValueError(f"{task}: the first paraphrase {table[0]!r} is not the task_description {canonical!r}")
    return table


class VariantModel:
    """The canonical values of what variants change in one compiled model, and the colour groups present."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.groups: dict[str, np.ndarray] = {}
        for group, ((kind, names), *_ranges) in COLOR_GROUPS.items():
            if kind == "geom":
                ids = [model.geom(n).id for n in names if _has(model, mujoco.mjtObj.mjOBJ_GEOM, n)]
            else:
                bodies = {model.body(n).id for n in names if _has(model, mujoco.mjtObj.mjOBJ_BODY, n)}
                ids = [g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies]
            if ids:
                self.groups[group] = np.array(ids)
        self.rgba = model.geom_rgba.copy()
        self.cam = model.cam(CAMERA).id
        self.cam_pos = model.cam_pos[self.cam].copy()
        self.cam_quat = model.cam_quat[self.cam].copy()
        self.light_diffuse = model.light_diffuse.copy()
        self.head_diffuse = model.vis.headlight.diffuse.copy()
        self.head_ambient = model.vis.headlight.ambient.copy()


def _has(model: mujoco.MjModel, obj: int, name: str) -> bool:
    return mujoco.mj_name2id(model, obj, name) >= 0


def sample_variant(rng: np.random.Generator, base: VariantModel, instructions: tuple[str, ...]) -> dict[str, Any]:
    """Draw one variant (a JSON-able dict; values rounded, so the record re-applies exactly)."""

    def r(x) -> Any:
        return [round(float(v), 6) for v in x] if np.ndim(x) else round(float(x), 6)

    colors = {}
    for group, (_members, dh, s_range, v_range) in COLOR_GROUPS.items():
        draw = {"hue": r(rng.uniform(-dh, dh)), "sat": r(rng.uniform(*s_range)), "val": r(rng.uniform(*v_range))}
        if group in base.groups:  # drawn for every group, so a task's stream does not depend on its scene
            colors[group] = draw
    index = int(rng.integers(len(instructions)))
    return {
        "instruction": instructions[index],
        "instruction_index": index,
        "colors": colors,
        "camera": {"shift_m": r(rng.uniform(-CAMERA_SHIFT, CAMERA_SHIFT, 3)),
                   "tilt_deg": r(rng.uniform(-CAMERA_TILT_DEG, CAMERA_TILT_DEG, 3))},
        "light": r(rng.uniform(*LIGHT_SCALE)),
    }


def jitter_rgb(rgb, hue: float, sat: float, val: float) -> np.ndarray:
    """``rgb`` (in [0, 1]) with its hue shifted by ``hue`` and saturation / value scaled (clipped to 1)."""
    h, s, v = colorsys.rgb_to_hsv(*(float(c) for c in rgb[:3]))
    return np.array(colorsys.hsv_to_rgb((h + hue) % 1.0, min(1.0, s * sat), min(1.0, v * val)))


def apply_variant(model: mujoco.MjModel, base: VariantModel, variant: dict[str, Any]) -> None:
    """Set the model's colours, front-camera pose and light to ``variant`` (from the canonical values)."""
    rgba = base.rgba.copy()
    for group, draw in variant["colors"].items():
        for g in base.groups[group]:
            rgba[g, :3] = jitter_rgb(base.rgba[g], draw["hue"], draw["sat"], draw["val"])
    model.geom_rgba[:] = rgba
    cam = variant["camera"]
    model.cam_pos[base.cam] = base.cam_pos + np.asarray(cam["shift_m"])
    tilt = np.deg2rad(np.asarray(cam["tilt_deg"], float))
    dq = np.zeros(4)
    angle = float(np.linalg.norm(tilt))
    if angle > 0:
        mujoco.mju_axisAngle2Quat(dq, tilt / angle, angle)
    else:
        dq[0] = 1.0
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, base.cam_quat, dq)  # the tilt about the camera's own axes
    model.cam_quat[base.cam] = quat
    scale = float(variant["light"])
    model.light_diffuse[:] = base.light_diffuse * scale
    model.vis.headlight.diffuse[:] = base.head_diffuse * scale
    model.vis.headlight.ambient[:] = base.head_ambient * scale


def compact(variant: dict[str, Any]) -> dict[str, Any]:
    """The short form for ``info["variant"]``: instruction index, camera shift (cm) and tilt (deg), light."""
    cam = variant["camera"]
    return {
        "instruction": variant["instruction_index"],
        "camera_cm": [round(100 * v, 2) for v in cam["shift_m"]],
        "camera_deg": [round(v, 2) for v in cam["tilt_deg"]],
        "light": round(variant["light"], 3),
    }


class Variants:
    """One env's variant sampler: its own random stream, reseeded from every seeded reset."""

    def __init__(self, model: mujoco.MjModel, task: str, canonical: str) -> None:
        self.model = model
        self.base = VariantModel(model)
        self.instructions = paraphrases(task, canonical)
        self.rng: np.random.Generator | None = None

    def new_episode(self, seed: int | None) -> dict[str, Any]:
        """Sample and apply the variant of the episode that a reset with ``seed`` starts."""
        if seed is not None:
            self.rng = variant_rng(seed)
        elif self.rng is None:  # unseeded first reset: fresh entropy, as gymnasium does
            self.rng = np.random.default_rng()
        variant = sample_variant(self.rng, self.base, self.instructions)
        variant["seed"] = None if seed is None else int(seed)
        apply_variant(self.model, self.base, variant)
        return variant
