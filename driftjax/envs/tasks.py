"""The four LIBERO-style suites: entities, per-task layouts, goals and instructions.

Everything here is plain Python/numpy description; ``tabletop.py`` turns a suite into stacked
arrays indexed by a traced task id. Coordinates: the robot base is at the origin, +x points
away from the robot toward the agent-view camera, the table top is z = 0 (metres, radians).
"""

from __future__ import annotations

import dataclasses

from driftjax.envs import scene as sc

# Goal predicate kinds (also select the demonstrator's skill).
NONE, ON, IN, PUSH, LIFT = 0, 1, 2, 3, 4
KIND_NAMES = {ON: "On", IN: "In", PUSH: "In (pushed)", LIFT: "Lifted"}

# Per-suite step budgets at 20 Hz: LIBERO's 220/280/300/520, scaled to this controller
# (about 0.7x: the scripted experts finish in roughly half of each budget).
MAX_STEPS = {"spatial": 160, "object": 200, "goal": 210, "long": 360}


@dataclasses.dataclass(frozen=True)
class Task:
  """One task of a suite.

  Attributes:
    name: short snake_case identifier, unique in the suite.
    instruction: the language instruction given to the policy.
    max_steps: step budget (control steps at 20 Hz).
    goals: up to two ``(kind, entity_a, entity_b)`` predicates; success is their conjunction.
    layout: entity name -> nominal (x, y, yaw) of its initial pose; entities absent from the
      layout are parked off-scene.
    noise: entity name -> half-range of the uniform (x, y, yaw) noise added per initial state;
      defaults per kind of entity.
  """

  name: str
  instruction: str
  max_steps: int
  goals: tuple[tuple[int, str, str], ...]
  layout: dict[str, tuple[float, float, float]]
  noise: dict[str, tuple[float, float, float]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class SuiteSpec:
  name: str
  entities: tuple[sc.Entity, ...]
  tasks: tuple[Task, ...]


OBJ_NOISE = (0.015, 0.015, 0.4)
FIX_NOISE = (0.01, 0.01, 0.0)


# ------------------------------------------------------------------------------- spatial
def _spatial() -> SuiteSpec:
  """Same objects, different layouts: which of two identical red cubes goes on the plate."""
  ents = (sc.cube("cube_a", "red"), sc.cube("cube_b", "red"), sc.plate(),
          sc.block("green_block", "green"), sc.zone("blue_pad", "blue", 0.045))
  rows = [
      ("between_plate_and_block", "between the plate and the green block",
       dict(cube_a=(0.50, 0.0), cube_b=(0.38, 0.13), plate=(0.50, -0.20), green_block=(0.50, 0.20),
            blue_pad=(0.66, -0.02))),
      ("next_to_block", "next to the green block",
       dict(cube_a=(0.40, 0.06), cube_b=(0.62, 0.20), plate=(0.55, -0.15), green_block=(0.40, 0.16),
            blue_pad=(0.38, -0.20))),
      ("table_center", "at the center of the table",
       dict(cube_a=(0.50, 0.0), cube_b=(0.63, -0.22), plate=(0.40, -0.17), green_block=(0.38, 0.20),
            blue_pad=(0.65, 0.18))),
      ("on_blue_pad", "on the blue pad",
       dict(cube_a=(0.60, 0.15), cube_b=(0.42, 0.10), plate=(0.50, -0.15), green_block=(0.66, -0.05),
            blue_pad=(0.60, 0.15))),
      ("next_to_plate", "next to the plate",
       dict(cube_a=(0.50, -0.02), cube_b=(0.40, -0.22), plate=(0.50, 0.11), green_block=(0.65, -0.18),
            blue_pad=(0.38, 0.22))),
      ("closest_to_robot", "closest to the robot",
       dict(cube_a=(0.36, 0.05), cube_b=(0.62, -0.05), plate=(0.50, 0.20), green_block=(0.50, -0.20),
            blue_pad=(0.68, 0.20))),
      ("farthest_from_robot", "farthest from the robot",
       dict(cube_a=(0.66, -0.10), cube_b=(0.40, 0.0), plate=(0.50, 0.18), green_block=(0.42, -0.20),
            blue_pad=(0.36, 0.22))),
      ("behind_block", "behind the green block",
       dict(cube_a=(0.43, 0.05), cube_b=(0.66, -0.15), plate=(0.42, -0.18), green_block=(0.55, 0.05),
            blue_pad=(0.66, 0.22))),
      ("in_front_of_plate", "in front of the plate",
       dict(cube_a=(0.61, -0.10), cube_b=(0.45, 0.15), plate=(0.45, -0.10), green_block=(0.62, 0.18),
            blue_pad=(0.36, 0.25))),
      ("next_to_blue_pad", "next to the blue pad",
       dict(cube_a=(0.40, -0.08), cube_b=(0.65, 0.20), plate=(0.60, -0.05), green_block=(0.45, 0.17),
            blue_pad=(0.40, -0.19))),
  ]
  tasks = []
  for name, where, lay in rows:
    tasks.append(Task(
        name=f"pick_cube_{name}_place_plate",
        instruction=f"pick up the red cube {where} and place it on the plate",
        max_steps=MAX_STEPS["spatial"],
        goals=((ON, "cube_a", "plate"),),
        layout={k: (x, y, 0.0) for k, (x, y) in lay.items()},
    ))
  return SuiteSpec("spatial", ents, tuple(tasks))


# -------------------------------------------------------------------------------- object
def _object() -> SuiteSpec:
  """Which object to move: six distinct objects, a basket and a plate."""
  objs = [sc.cube("red_cube", "red"), sc.cube("blue_block", "blue", 0.026),
          sc.cube("purple_cube", "purple", 0.016), sc.cube("orange_cube", "orange", 0.022),
          sc.ball("green_ball", "green"), sc.bar("yellow_bar", "yellow")]
  # Objects of this suite do not collide with each other (only one moves per task), which
  # keeps MJX's pair list short; they do collide with the table, fixtures and gripper.
  objs = [dataclasses.replace(o, mutual=False) for o in objs]
  ents = tuple(objs) + (sc.basket(), sc.plate())
  slots = [(0.36, 0.0), (0.49, -0.06), (0.61, 0.02), (0.47, 0.09), (0.70, -0.08), (0.72, 0.11)]
  names = {"red_cube": "red cube", "blue_block": "big blue cube", "purple_cube": "small purple cube",
           "orange_cube": "orange cube", "green_ball": "green ball", "yellow_bar": "yellow bar"}
  goals = [(o, "basket") for o in names] + [(o, "plate") for o in
                                            ("red_cube", "blue_block", "purple_cube", "orange_cube")]
  tasks = []
  for t, (obj, target) in enumerate(goals):
    # A different assignment of objects to slots per task (a fixed rotation + swap).
    order = [(i * 5 + t) % 6 for i in range(6)]
    lay = {o: slots[order[i]] + (0.0,) for i, o in enumerate(names)}
    lay["basket"] = (0.45, -0.235, 0.0)
    lay["plate"] = (0.45, 0.245, 0.0)
    noun = names[obj]
    where = "in the basket" if target == "basket" else "on the plate"
    tasks.append(Task(
        name=f"pick_{obj}_place_{target}",
        instruction=f"pick up the {noun} and place it {where}",
        max_steps=MAX_STEPS["object"],
        goals=(((IN if target == "basket" else ON), obj, target),),
        layout=lay,
        noise={o: (0.01, 0.01, 0.4) for o in names},
    ))
  return SuiteSpec("object", ents, tuple(tasks))


# ---------------------------------------------------------------------------------- goal
_GOAL_LAYOUT = dict(red_cube=(0.42, 0.0, 0.0), blue_cube=(0.55, 0.10, 0.0), green_cube=(0.58, -0.08, 0.0),
                    plate=(0.40, 0.21, 0.0), basket=(0.43, -0.23, 0.0), yellow_zone=(0.68, 0.24, 0.0))


def _goal() -> SuiteSpec:
  """Same scene, different goals: place, put in, stack, push to a region."""
  ents = (sc.cube("red_cube", "red"), sc.cube("blue_cube", "blue"), sc.cube("green_cube", "green"),
          sc.plate(), sc.basket(), sc.zone("yellow_zone", "yellow"))
  rows = [
      ("put_red_cube_on_plate", "put the red cube on the plate", (ON, "red_cube", "plate")),
      ("put_red_cube_in_basket", "put the red cube in the basket", (IN, "red_cube", "basket")),
      ("put_green_cube_in_basket", "put the green cube in the basket", (IN, "green_cube", "basket")),
      ("put_blue_cube_on_plate", "put the blue cube on the plate", (ON, "blue_cube", "plate")),
      ("stack_red_on_green", "stack the red cube on the green cube", (ON, "red_cube", "green_cube")),
      ("stack_blue_on_red", "stack the blue cube on the red cube", (ON, "blue_cube", "red_cube")),
      ("stack_green_on_blue", "stack the green cube on the blue cube", (ON, "green_cube", "blue_cube")),
      ("push_blue_cube_to_zone", "push the blue cube into the yellow zone", (PUSH, "blue_cube", "yellow_zone")),
      ("put_green_cube_on_zone", "put the green cube on the yellow zone", (IN, "green_cube", "yellow_zone")),
      ("put_blue_cube_in_basket", "put the blue cube in the basket", (IN, "blue_cube", "basket")),
  ]
  tasks = tuple(Task(n, ins, MAX_STEPS["goal"], (g,), dict(_GOAL_LAYOUT)) for n, ins, g in rows)
  return SuiteSpec("goal", ents, tasks)


# ---------------------------------------------------------------------------------- long
_LONG_LAYOUT = dict(red_cube=(0.40, 0.02, 0.0), blue_cube=(0.53, 0.10, 0.0), green_cube=(0.56, -0.07, 0.0),
                    yellow_ball=(0.68, 0.03, 0.0), plate=(0.40, 0.22, 0.0), basket=(0.44, -0.23, 0.0),
                    purple_zone=(0.68, 0.23, 0.0))


def _long() -> SuiteSpec:
  """Two-stage tasks: both predicates must hold at the same time."""
  ents = (sc.cube("red_cube", "red"), sc.cube("blue_cube", "blue"), sc.cube("green_cube", "green"),
          sc.ball("yellow_ball", "yellow"), sc.plate(), sc.basket(), sc.zone("purple_zone", "purple"))
  rows = [
      ("red_on_plate_blue_in_basket", "put the red cube on the plate and the blue cube in the basket",
       ((ON, "red_cube", "plate"), (IN, "blue_cube", "basket"))),
      ("red_and_green_in_basket", "put both the red cube and the green cube in the basket",
       ((IN, "red_cube", "basket"), (IN, "green_cube", "basket"))),
      ("stack_red_on_blue_green_on_plate", "stack the red cube on the blue cube and put the green cube on the plate",
       ((ON, "red_cube", "blue_cube"), (ON, "green_cube", "plate"))),
      ("ball_in_basket_blue_on_plate", "put the yellow ball in the basket and the blue cube on the plate",
       ((IN, "yellow_ball", "basket"), (ON, "blue_cube", "plate"))),
      ("green_on_zone_red_in_basket", "put the green cube on the purple zone and the red cube in the basket",
       ((IN, "green_cube", "purple_zone"), (IN, "red_cube", "basket"))),
      ("stack_blue_on_green_ball_in_basket", "stack the blue cube on the green cube and put the yellow ball in the basket",
       ((ON, "blue_cube", "green_cube"), (IN, "yellow_ball", "basket"))),
      ("red_on_plate_green_on_red", "put the red cube on the plate and stack the green cube on it",
       ((ON, "red_cube", "plate"), (ON, "green_cube", "red_cube"))),
      ("push_blue_to_zone_red_on_plate", "push the blue cube into the purple zone and put the red cube on the plate",
       ((PUSH, "blue_cube", "purple_zone"), (ON, "red_cube", "plate"))),
      ("red_on_zone_ball_in_basket", "put the red cube on the purple zone and the yellow ball in the basket",
       ((IN, "red_cube", "purple_zone"), (IN, "yellow_ball", "basket"))),
      ("blue_and_ball_in_basket", "put both the blue cube and the yellow ball in the basket",
       ((IN, "blue_cube", "basket"), (IN, "yellow_ball", "basket"))),
  ]
  tasks = tuple(Task(n, ins, MAX_STEPS["long"], g, dict(_LONG_LAYOUT)) for n, ins, g in rows)
  return SuiteSpec("long", ents, tasks)


SUITES = {"spatial": _spatial, "object": _object, "goal": _goal, "long": _long}
SUITE_NAMES = tuple(SUITES)


def suite_spec(name: str) -> SuiteSpec:
  if name not in SUITES:
    raise ValueError(f"unknown suite {name!r}; expected one of {SUITE_NAMES}")
  return SUITES[name]()
