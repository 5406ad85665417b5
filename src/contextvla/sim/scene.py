"""MJCF builder for the built-in tasks: a table, plates, cubes, inverted cups and a gantry gripper.

Every scene shares one robot and one coordinate frame:

- World frame: z up, the table top is the plane z = 0, +x to the right of the front camera,
  +y away from it. Lengths in metres.
- The robot is a gravity-compensated x/y/z slide gantry (three prismatic joints on position
  actuators) carrying a hand with two parallel slide fingers that close along the world y axis.
  Both finger actuators receive the same target, so the fingers move symmetrically.
- The end effector (``ee``) is the point midway between the fingertips' inner faces, 15 mm above
  their lower edges: the gantry joints' positions *are* the ee coordinates (the gantry bodies sit at
  the world origin), so an absolute ee target is directly the actuators' control.
- Cameras: ``front`` is fixed, looking at the table from the front (-y side) and above; ``wrist``
  moves with the hand, mounted beside the palm (+x side) and looking down at the fingertips.
- Rendering: shadows are off (``shadowsize=0``, ``castshadow=false``); software rendering with
  shadows is ~60x slower.

The builder only produces XML text; :func:`Scene.compile` turns it into a ``mujoco.MjModel``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Gantry / gripper geometry (metres) shared by all tasks and the experts.
WORKSPACE_LOW = np.array([-0.30, -0.20, 0.01])
WORKSPACE_HIGH = np.array([0.30, 0.20, 0.30])
FINGER_MAX = 0.055  # travel of each finger from the centre line: max opening 0.11 m
FINGER_HALF = (0.012, 0.005, 0.025)  # finger box half-sizes (x, y thickness, z)
FINGER_Z = 0.010  # finger box centre above the ee point: the fingertips' bottom is 15 mm below ee
PALM_HALF = (0.02, 0.07, 0.008)
PALM_Z = FINGER_Z + FINGER_HALF[2] + PALM_HALF[2]  # palm centre above the ee point

TABLE_HALF = (0.42, 0.30, 0.02)
PLATE_A = (-0.13, 0.0)
PLATE_B = (0.13, 0.0)
PLATE_TOP = 0.006
PLATE_RADIUS = 0.07

# Colours (rgba); the two cups are identical on purpose (cover-stack).
RGBA = {
    "table": (0.62, 0.55, 0.45, 1),
    "plate_a": (0.85, 0.25, 0.22, 1),
    "plate_b": (0.22, 0.40, 0.85, 1),
    "cube": (0.20, 0.75, 0.30, 1),
    "cup": (0.95, 0.78, 0.20, 1),
    "gantry": (0.35, 0.35, 0.38, 1),
    "finger": (0.12, 0.12, 0.14, 1),
}


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.atleast_1d(values))


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF ``xyaxes`` for a camera at ``pos`` looking at ``target`` (image up ~ ``up``)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return _fmt(np.concatenate([right, cam_up]))


@dataclass
class Scene:
    """Accumulates MJCF fragments; call the ``add_*`` methods, then :meth:`compile`."""

    name: str
    image_size: tuple[int, int] = (64, 64)
    timestep: float = 0.002
    _world: list[str] = field(default_factory=list)
    _actuators: list[str] = field(default_factory=list)
    _contact: list[str] = field(default_factory=list)
    free_bodies: list[str] = field(default_factory=list)

    # ------------------------------------------------------------------ static scenery
    def add_table(self) -> None:
        hx, hy, hz = TABLE_HALF
        self._world.append(
            f'<geom name="table" type="box" size="{_fmt((hx, hy, hz))}" pos="0 0 {-hz}" '
            f'rgba="{_fmt(RGBA["table"])}" friction="1 0.005 0.0001"/>'
        )
        # a dark floor far below, so the background is not pure black
        self._world.append(
            '<geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.25 0.27 0.3 1" '
            'contype="0" conaffinity="0"/>'
        )

    def add_plate(self, name: str, xy, radius: float = 0.07, thickness: float = 0.006, rgba=None) -> None:
        """A thin static disc on the table (its top at z = ``thickness``)."""
        rgba = rgba or RGBA.get(name, (0.8, 0.8, 0.8, 1))
        self._world.append(
            f'<geom name="{name}" type="cylinder" size="{radius} {thickness / 2}" '
            f'pos="{_fmt((xy[0], xy[1], thickness / 2))}" rgba="{_fmt(rgba)}" friction="1 0.005 0.0001"/>'
        )

    # ------------------------------------------------------------------ free objects
    def add_cube(self, name: str = "cube", half: float = 0.02, mass: float = 0.05, rgba=None) -> None:
        """A free box; place it with ``set_free_pose`` at reset."""
        rgba = rgba or RGBA["cube"]
        self.free_bodies.append(name)
        self._world.append(
            f'<body name="{name}" pos="0 0 {half}"><freejoint name="{name}_joint"/>'
            f'<geom name="{name}_geom" type="box" size="{half} {half} {half}" mass="{mass}" '
            f'rgba="{_fmt(rgba)}" friction="2 0.01 0.001" solref="0.01 1"/></body>'
        )

    def add_cup(
        self,
        name: str,
        half_width: float = 0.035,
        height: float = 0.06,
        wall: float = 0.005,
        mass: float = 0.08,
        rgba=None,
    ) -> None:
        """An inverted square cup (open side down): a top plate and four walls.

        The body frame is at the centre of the rim, so a cup standing on the table has z = 0.
        """
        rgba = _fmt(rgba or RGBA["cup"])
        self.free_bodies.append(name)
        w, h, t = half_width, height, wall
        wall_hz = (h - t) / 2
        m = mass / 5
        geoms = [
            (f"{name}_top", (w, w, t / 2), (0, 0, h - t / 2)),
            (f"{name}_wx0", (t / 2, w, wall_hz), (-(w - t / 2), 0, wall_hz)),
            (f"{name}_wx1", (t / 2, w, wall_hz), (w - t / 2, 0, wall_hz)),
            (f"{name}_wy0", (w - t, t / 2, wall_hz), (0, -(w - t / 2), wall_hz)),
            (f"{name}_wy1", (w - t, t / 2, wall_hz), (0, w - t / 2, wall_hz)),
        ]
        parts = [f'<body name="{name}" pos="0 0 0"><freejoint name="{name}_joint"/>']
        for gname, size, pos in geoms:
            parts.append(
                f'<geom name="{gname}" type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" mass="{m:.6g}" '
                f'rgba="{rgba}" friction="1.5 0.01 0.001" solref="0.01 1"/>'
            )
        parts.append("</body>")
        self._world.append("".join(parts))

    # ------------------------------------------------------------------ robot
    def add_gantry(self) -> None:
        """The x/y/z slide gantry, the hand, two fingers, the wrist camera and the actuators."""
        lo, hi = WORKSPACE_LOW, WORKSPACE_HIGH
        fx, fy, fz = FINGER_HALF
        g, f = _fmt(RGBA["gantry"]), _fmt(RGBA["finger"])
        vis = 'contype="0" conaffinity="0" group="1"'
        wrist_pos = (0.085, 0.0, 0.065)
        wrist_axes = look_at_xyaxes(wrist_pos, (0.0, 0.0, -0.035))
        self._world.append(
            f"""
<body name="gantry_x" gravcomp="1">
  <joint name="ee_x" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" damping="80" armature="0.01"/>
  <inertial pos="0 0 0" mass="0.3" diaginertia="0.001 0.001 0.001"/>
  <body name="gantry_y" gravcomp="1">
    <joint name="ee_y" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" damping="80" armature="0.01"/>
    <inertial pos="0 0 0" mass="0.2" diaginertia="0.001 0.001 0.001"/>
    <body name="hand" gravcomp="1">
      <joint name="ee_z" type="slide" axis="0 0 1" range="{lo[2] - 0.01} {hi[2]}" damping="50" armature="0.01"/>
      <geom name="palm" type="box" size="{_fmt(PALM_HALF)}" pos="0 0 {PALM_Z}" mass="0.3" rgba="{g}"/>
      <geom name="column" type="cylinder" size="0.012 0.25" pos="0 0 {PALM_Z + 0.25}" rgba="{g}" {vis} mass="0.001"/>
      <camera name="wrist" pos="{_fmt(wrist_pos)}" xyaxes="{wrist_axes}" fovy="75"/>
      <site name="ee" pos="0 0 0" size="0.004" rgba="0 0 0 0"/>
      <body name="finger_left" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" damping="3" armature="0.001"/>
        <geom name="finger_left" type="box" size="{_fmt((fx, fy, fz))}" pos="0 {fy} {FINGER_Z}" mass="0.03"
              rgba="{f}" friction="2 0.01 0.001" solref="0.01 1"/>
      </body>
      <body name="finger_right" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" damping="3" armature="0.001"/>
        <geom name="finger_right" type="box" size="{_fmt((fx, fy, fz))}" pos="0 {-fy} {FINGER_Z}" mass="0.03"
              rgba="{f}" friction="2 0.01 0.001" solref="0.01 1"/>
      </body>
    </body>
  </body>
</body>"""
        )
        for axis, i in (("x", 0), ("y", 1), ("z", 2)):
            self._actuators.append(
                f'<position name="act_{axis}" joint="ee_{axis}" kp="2000" ctrlrange="{lo[i]} {hi[i]}" '
                'forcerange="-60 60"/>'
            )
        for side in ("left", "right"):
            self._actuators.append(
                f'<position name="act_finger_{side}" joint="finger_{side}" kp="100" '
                f'ctrlrange="0 {FINGER_MAX}" forcerange="-6 6"/>'
            )
        self._contact.append('<exclude body1="finger_left" body2="finger_right"/>')

    def add_front_camera(self, pos=(0.0, -0.42, 0.40), target=(0.0, 0.03, 0.02), fovy: float = 45) -> None:
        axes = look_at_xyaxes(pos, target)
        self._world.append(f'<camera name="front" pos="{_fmt(pos)}" xyaxes="{axes}" fovy="{fovy}"/>')

    # ------------------------------------------------------------------ output
    def to_xml(self) -> str:
        h, w = self.image_size
        off_w, off_h = max(640, w), max(480, h)
        return f"""<mujoco model="{self.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{self.timestep}" integrator="implicitfast" cone="elliptic" impratio="2"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{off_w}" offheight="{off_h}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <map znear="0.01"/>
  </visual>
  <worldbody>
    <light name="top" pos="0.1 -0.2 1.2" dir="-0.1 0.2 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"/>
    {"".join(self._world)}
  </worldbody>
  <actuator>{"".join(self._actuators)}</actuator>
  <contact>{"".join(self._contact)}</contact>
</mujoco>"""

    def compile(self):
        import mujoco

        return mujoco.MjModel.from_xml_string(self.to_xml())


def add_standard(scene: Scene, plates: bool = True) -> Scene:
    """Table, (optionally) the plates A (left, red) and B (right, blue), the gantry and the front camera."""
    scene.add_table()
    if plates:
        scene.add_plate("plate_a", PLATE_A, radius=PLATE_RADIUS, thickness=PLATE_TOP)
        scene.add_plate("plate_b", PLATE_B, radius=PLATE_RADIUS, thickness=PLATE_TOP)
    scene.add_gantry()
    scene.add_front_camera()
    return scene
