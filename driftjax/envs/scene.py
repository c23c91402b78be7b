"""MJCF for the tabletop scene: a primitive-geom Franka Panda, a table, objects and fixtures.

The arm follows the kinematics, joint ranges, inertias, damping/armature and position-actuator
gains of MuJoCo Menagerie's ``franka_emika_panda/mjx_panda.xml`` (numbers re-entered by hand;
no mesh assets exist offline). As in that file, the arm links never collide: only the hand
capsule and one box pad per finger touch objects. Links are drawn with non-colliding capsules.

Collision filtering (MuJoCo rule: a pair collides when ``contype_a & conaffinity_b`` or
``contype_b & conaffinity_a`` is non-zero) keeps MJX's static pair list short:

* table plane, fixtures (plate, basket walls), hand capsule, finger pads: contype 0, conaffinity 1;
* movable objects: contype 1|2, conaffinity 2, so objects touch the table, fixtures, the
  gripper and each other, while the gripper never touches the table or fixtures (the controller
  keeps the tool centre point above the table instead).

Objects are free bodies; fixtures are mocap bodies, so where a plate or basket sits is *data*
(``mjx.Data.mocap_pos``) and one compiled model serves every task of a suite.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

# Physics options MJX likes (DESIGN.md): dt 5 ms, few solver iterations, implicitfast.
TIMESTEP = 0.005
# Contact solref 0.01 needs dt <= solref/2 = 0.005, so 20 Hz control = 10 substeps.
SUBSTEPS = 10

# Panda joint ranges (rad) as in menagerie; fingers in metres.
ARM_RANGES = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ],
    dtype=np.float32,
)
FINGER_RANGE = (0.0, 0.04)
# Menagerie's "home" keyframe: gripper pointing down in front of the base.
HOME_QPOS = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853], dtype=np.float32)

# Where unused entities are parked: behind the agent-view camera, out of every view.
PARK_X = 3.0


@dataclasses.dataclass(frozen=True)
class Geom:
  """One primitive geom of an entity, in the entity's body frame (MJCF units: metres)."""

  type: str  # "box" | "sphere" | "capsule" | "ellipsoid"
  size: tuple[float, ...]
  rgba: tuple[float, float, float, float]
  pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
  quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
  collide: bool = True


@dataclasses.dataclass(frozen=True)
class Entity:
  """A movable object (free joint) or a fixture (mocap body) of a suite's scene.

  Attributes:
    name: body name, also used in instructions' bookkeeping.
    movable: free-joint object (True) or mocap fixture (False).
    geoms: its primitive geoms.
    half_height: object: centre height above the table when resting (m). Fixture: height of
      its support surface above its body origin (plate top, basket floor), for ``On``.
    half_extent: (x, y) half sizes of the footprint (m): the region an ``In`` predicate checks
      for fixtures; for objects the grasp half width (used by the expert).
    rim: fixtures only: height of a container's rim above its origin (0 for flat regions).
    mass: objects only (kg).
    mutual: objects only: collides with the suite's other objects.
    grasp: how the expert orients the fingers: "cube" (either face pair), "bar" (across the
      long axis) or "any" (rotation symmetric).
  """

  name: str
  movable: bool
  geoms: tuple[Geom, ...]
  half_height: float
  half_extent: tuple[float, float]
  rim: float = 0.0
  mass: float = 0.05
  mutual: bool = True
  grasp: str = "cube"


# ----------------------------------------------------------------------------- colours
COLORS = {
    "red": (0.85, 0.12, 0.10, 1.0),
    "green": (0.12, 0.70, 0.20, 1.0),
    "blue": (0.12, 0.30, 0.90, 1.0),
    "yellow": (0.95, 0.85, 0.10, 1.0),
    "orange": (0.98, 0.50, 0.05, 1.0),
    "purple": (0.55, 0.20, 0.75, 1.0),
    "cyan": (0.10, 0.80, 0.85, 1.0),
    "white": (0.93, 0.93, 0.90, 1.0),
    "brown": (0.55, 0.35, 0.18, 1.0),
    "pink": (0.95, 0.45, 0.65, 1.0),
}


def cube(name: str, color: str, half: float = 0.02, mass: float = 0.05) -> Entity:
  return Entity(name, True, (Geom("box", (half, half, half), COLORS[color]),), half, (half, half), mass=mass)


def ball(name: str, color: str, radius: float = 0.022, mass: float = 0.04) -> Entity:
  return Entity(name, True, (Geom("sphere", (radius,), COLORS[color]),), radius, (radius, radius), mass=mass,
                grasp="any")


def bar(name: str, color: str, radius: float = 0.018, half_len: float = 0.035, mass: float = 0.05) -> Entity:
  """A capsule lying along its body x axis (a "can" on its side): rests at z = radius."""
  quat = (0.7071068, 0.0, 0.7071068, 0.0)  # capsule axis (geom z) along body x
  return Entity(
      name, True, (Geom("capsule", (radius, half_len), COLORS[color], quat=quat),), radius,
      (half_len + radius, radius), mass=mass, grasp="bar")


def plate(name: str = "plate", color: str = "white", half: float = 0.07) -> Entity:
  """A flat square plate, 1.2 cm thick; objects rest on its top."""
  thick = 0.006
  return Entity(name, False, (Geom("box", (half, half, thick), COLORS[color], pos=(0, 0, thick)),),
                2 * thick, (half, half))


def basket(name: str = "basket", color: str = "brown", half: float = 0.075, wall_h: float = 0.03) -> Entity:
  """Four walls around a square floor; the floor is the table itself (drawn as a thin box)."""
  t = 0.006
  c = COLORS[color]
  floor = tuple(0.8 * v for v in c[:3]) + (1.0,)
  geoms = (
      Geom("box", (half, half, 0.001), floor, pos=(0, 0, 0.001), collide=False),
      Geom("box", (half + t, t, wall_h), c, pos=(0, half + t, wall_h)),
      Geom("box", (half + t, t, wall_h), c, pos=(0, -half - t, wall_h)),
      Geom("box", (t, half, wall_h), c, pos=(half + t, 0, wall_h)),
      Geom("box", (t, half, wall_h), c, pos=(-half - t, 0, wall_h)),
  )
  return Entity(name, False, geoms, 0.0, (half, half), rim=2 * wall_h)


def zone(name: str, color: str, half: float = 0.06) -> Entity:
  """A painted square on the table (visual only): the region of ``In`` / push goals."""
  return Entity(name, False, (Geom("box", (half, half, 0.0015), COLORS[color], pos=(0, 0, 0.0015),
                                   collide=False),), 0.0, (half, half))


def block(name: str, color: str, half=(0.03, 0.03, 0.04)) -> Entity:
  """A static landmark block (fixture) that objects can bump into."""
  return Entity(name, False, (Geom("box", tuple(half), COLORS[color], pos=(0, 0, half[2])),),
                2 * half[2], (half[0], half[1]))


# ----------------------------------------------------------------------------- MJCF text
def _f(v) -> str:
  return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _geom_xml(g: Geom, name: str | None = None) -> str:
  col = 'contype="0" conaffinity="1"' if g.collide else 'contype="0" conaffinity="0"'
  nm = f'name="{name}" ' if name else ""
  return (f'<geom {nm}type="{g.type}" size="{_f(g.size)}" pos="{_f(g.pos)}" quat="{_f(g.quat)}" '
          f'rgba="{_f(g.rgba)}" {col}/>')


def _object_xml(e: Entity, park: np.ndarray) -> str:
  geoms = []
  for i, g in enumerate(e.geoms):
    aff = 2 if e.mutual else 0
    col = f'contype="3" conaffinity="{aff}"' if g.collide else 'contype="0" conaffinity="0"'
    geoms.append(
        f'<geom name="{e.name}_g{i}" type="{g.type}" size="{_f(g.size)}" pos="{_f(g.pos)}" '
        f'quat="{_f(g.quat)}" rgba="{_f(g.rgba)}" {col} mass="{e.mass / len(e.geoms):.6g}" '
        f'friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" condim="3"/>')
  return (f'<body name="{e.name}" pos="{_f(park)}"><freejoint name="{e.name}_joint"/>'
          + "".join(geoms) + "</body>")


def _fixture_xml(e: Entity, park: np.ndarray) -> str:
  geoms = "".join(_geom_xml(g, f"{e.name}_g{i}") for i, g in enumerate(e.geoms))
  return f'<body name="{e.name}" mocap="true" pos="{_f(park)}">{geoms}</body>'


def park_position(index: int, entity: Entity) -> np.ndarray:
  """Resting pose of an unused entity: a row at x = PARK_X, out of sight."""
  z = entity.half_height if entity.movable else 0.0
  return np.array([PARK_X, -1.0 + 0.25 * index, z], np.float32)


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """MJCF ``xyaxes`` for a camera at ``pos`` looking at ``target`` (camera looks along -z)."""
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, up)
  x /= np.linalg.norm(x)
  y = np.cross(x, f)
  return np.concatenate([x, y])


AGENTVIEW_POS = (0.98, 0.0, 0.52)
AGENTVIEW_TARGET = (0.47, 0.0, 0.0)

_PANDA = """
<body name="link0" childclass="panda">
  <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974" fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
  <geom class="viz" type="capsule" fromto="-0.04 0 0.02 -0.01 0 0.14" size="0.07" rgba="{white}"/>
  <body name="link1" pos="0 0 0.333">
    <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
    <joint name="joint1" damping="40"/>
    <geom class="viz" type="capsule" fromto="0 0 -0.17 0 0 -0.02" size="0.06" rgba="{white}"/>
    <body name="link2" quat="1 -1 0 0">
      <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
      <joint name="joint2" range="-1.7628 1.7628" damping="40"/>
      <geom class="viz" type="capsule" fromto="0 0 0 0 -0.2 0" size="0.06" rgba="{white}"/>
      <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
        <joint name="joint3" damping="40"/>
        <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2" fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
        <geom class="viz" type="capsule" fromto="0 0 -0.1 0.06 0 0" size="0.055" rgba="{white}"/>
        <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
          <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2" fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
          <joint name="joint4" range="-3.0718 -0.0698" damping="40"/>
          <geom class="viz" type="capsule" fromto="0 0 0 -0.08 0.1 0" size="0.055" rgba="{dark}"/>
          <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
            <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2" fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
            <joint name="joint5" damping="2"/>
            <geom class="viz" type="capsule" fromto="0 0 -0.25 0 0.03 -0.02" size="0.05" rgba="{white}"/>
            <body name="link6" quat="1 1 0 0">
              <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2" fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
              <joint name="joint6" range="-0.0175 3.7525" damping="2"/>
              <geom class="viz" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045" rgba="{white}"/>
              <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2" fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                <joint name="joint7" damping="2"/>
                <geom class="viz" type="capsule" fromto="0 0 -0.03 0 0 0.06" size="0.042" rgba="{dark}"/>
                <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                  <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                  <geom name="hand_capsule" type="capsule" size="0.04 0.06" quat="1 1 0 0" pos="0 0 0.03"
                        contype="0" conaffinity="1" rgba="{white}" condim="3" friction="1 0.005 0.0001"/>
                  <site name="gripper" pos="0 0 0.1" size="0.005"/>
                  <camera name="wrist" pos="0.075 0 0.03" xyaxes="0 -1 0 -0.94 0 -0.34" fovy="75"/>
                  <body name="left_finger" pos="0 0 0.0584">
                    <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                    <joint name="finger_joint1" class="finger" damping="10"/>
                    <geom class="viz" type="box" size="0.009 0.006 0.018" pos="0 0.012 0.018" rgba="{white}"/>
                    <geom name="left_pad" class="pad"/>
                  </body>
                  <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                    <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
                    <joint name="finger_joint2" class="finger" damping="10"/>
                    <geom class="viz" type="box" size="0.009 0.006 0.018" pos="0 0.012 0.018" rgba="{white}"/>
                    <geom name="right_pad" class="pad"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>
</body>
"""


ARM_BODIES = ("link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand", "left_finger",
              "right_finger")


def build_model(entities: Sequence[Entity]):
  """Compiled ``mujoco.MjModel`` of the scene."""
  import mujoco

  return mujoco.MjModel.from_xml_string(build_mjcf(entities))


def build_mjcf(entities: Sequence[Entity]) -> str:
  """MJCF text of the Panda, the table and the given entities (all parked off-scene)."""
  white = _f(COLORS["white"])
  dark = _f((0.25, 0.25, 0.27, 1.0))
  panda = _PANDA.replace("{white}", white).replace("{dark}", dark)
  bodies = []
  for i, e in enumerate(entities):
    park = park_position(i, e)
    bodies.append(_object_xml(e, park) if e.movable else _fixture_xml(e, park))
  xy = look_at_xyaxes(AGENTVIEW_POS, AGENTVIEW_TARGET)
  # Gravity compensation stands in for the Panda's own controller cancelling its weight, so
  # the position servos track the differential-IK targets without sag.
  for name in ARM_BODIES:
    panda = panda.replace(f'<body name="{name}"', f'<body name="{name}" gravcomp="1"', 1)
  return f"""<mujoco model="driftjax_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" iterations="5" ls_iterations="8" integrator="implicitfast">
    <flag eulerdamp="disable"/>
  </option>
  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <position forcerange="-100 100"/>
      <default class="finger">
        <joint axis="0 1 0" type="slide" range="0 0.04"/>
      </default>
      <default class="viz">
        <geom contype="0" conaffinity="0" group="2"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.00875 0.0076 0.00825" pos="0 0.00758 0.04525" contype="0" conaffinity="1"
              condim="3" solimp="0.99 0.995 0.01" solref="0.01 1" friction="1 0.005 0.0001"
              rgba="0.2 0.2 0.22 1"/>
      </default>
    </default>
  </default>
  <asset>
    <!-- mjx.ray needs at least one material in the model. -->
    <material name="matte" rgba="1 1 1 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="0 0 0.05" rgba="0.72 0.62 0.50 1" contype="0" conaffinity="1"
          friction="1 0.005 0.0001"/>
    <camera name="agentview" pos="{_f(AGENTVIEW_POS)}" xyaxes="{_f(xy)}" fovy="50"/>
    {panda}
    {''.join(bodies)}
  </worldbody>
  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>
  <actuator>
    <position class="panda" name="actuator1" joint="joint1" kp="1000" kv="20" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator2" joint="joint2" kp="1000" kv="20" ctrlrange="-1.7628 1.7628"/>
    <position class="panda" name="actuator3" joint="joint3" kp="750" kv="4" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator4" joint="joint4" kp="750" kv="4" ctrlrange="-3.0718 -0.0698"/>
    <position class="panda" name="actuator5" joint="joint5" kp="300" kv="2" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <position class="panda" name="actuator6" joint="joint6" kp="300" kv="2" forcerange="-12 12" ctrlrange="-0.0175 3.7525"/>
    <position class="panda" name="actuator7" joint="joint7" kp="300" kv="2" forcerange="-12 12" ctrlrange="-2.8973 2.8973"/>
    <general class="panda" name="actuator8" joint="finger_joint1" ctrlrange="0 0.04" gainprm="350 0 0"
             biasprm="0 -350 -10" forcerange="-200 200" dyntype="none" biastype="affine"/>
  </actuator>
</mujoco>
"""


