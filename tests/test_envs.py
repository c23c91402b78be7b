"""Cheap checks of the tabletop suites: scene structure, task tables, initial states.

No MJX compile here; see test_tabletop.py (MJX) and test_expert.py (demonstrators).
"""

import itertools

import mujoco
import numpy as np
import pytest

from driftjax.envs import scene as sc
from driftjax.envs import tabletop as tt
from driftjax.envs import tasks as tk


@pytest.fixture(scope="module", params=tt.SUITE_NAMES)
def suite(request):
  return tt.make_suite(request.param)


def test_ten_tasks_with_unique_names_and_instructions(suite):
  assert len(suite.tasks) == 10
  assert len({t.name for t in suite.tasks}) == 10
  assert len({t.instruction for t in suite.tasks}) == 10
  assert all(t.max_steps == tk.MAX_STEPS[suite.name] for t in suite.tasks)


def test_goals_reference_active_entities(suite):
  for ti, t in enumerate(suite.tasks):
    assert 1 <= len(t.goals) <= 2
    for kind, a, b in t.goals:
      ia, ib = suite.entity_names.index(a), suite.entity_names.index(b)
      assert suite.active[ti, ia] and suite.active[ti, ib], (t.name, a, b)
      assert suite.movable[ia], f"{t.name}: goal object {a} must be movable"
      assert kind in (tk.ON, tk.IN, tk.PUSH, tk.LIFT)
  if suite.name == "long":
    assert all(len(t.goals) == 2 for t in suite.tasks)


def test_scene_has_cameras_material_and_no_cylinders(suite):
  m = suite.mj_model
  hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
  assert m.cam_bodyid[suite.camera_ids["wrist"]] == hand
  assert m.cam_bodyid[suite.camera_ids["agentview"]] == 0
  assert m.nmat >= 1
  assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
  assert m.opt.timestep == pytest.approx(0.005)
  assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
  # Each finger pad is a collision box, as menagerie's fingertip pad.
  for pad in suite.pad_geoms:
    assert m.geom_type[pad] == mujoco.mjtGeom.mjGEOM_BOX and m.geom_conaffinity[pad] == 1


def test_eval_init_states_fixed_distinct_and_collision_free(suite):
  a, b = suite.init_states(0), suite.init_states(0)
  np.testing.assert_array_equal(a["poses"], b["poses"])
  assert a["poses"].shape == (tt.NUM_INIT_STATES, len(suite.entities), 3)
  assert a["arm_qpos"].shape == (tt.NUM_INIT_STATES, 7)
  assert len({s.tobytes() for s in a["poses"]}) == tt.NUM_INIT_STATES  # 50 different states
  for t in range(len(suite.tasks)):
    poses = suite.init_states(t)["poses"]
    objs = [i for i in range(len(suite.entities)) if suite.active[t, i] and suite.movable[i]]
    for i, j in itertools.combinations(objs, 2):
      gap = np.linalg.norm(poses[:, i, :2] - poses[:, j, :2], axis=-1)
      # Footprints (by their largest half extent) must not overlap in any eval state.
      need = suite.half_extent[i].max() + suite.half_extent[j].max()
      assert gap.min() > need, (suite.name, suite.tasks[t].name, suite.entity_names[i], suite.entity_names[j])
    xy = poses[:, objs, :2]
    assert np.all(xy[..., 0] > tt.WORKSPACE_LO[0] + 0.1) and np.all(xy[..., 0] < tt.WORKSPACE_HI[0] - 0.1)
    assert np.all(np.abs(xy[..., 1]) < tt.WORKSPACE_HI[1] - 0.1)


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="unknown suite"):
    tt.make_suite("nope")
  with pytest.raises(ValueError, match="out of range"):
    tt.make_suite("spatial").init_states(10)


def test_mjcf_follows_menagerie_numbers():
  m = sc.build_model([])
  kp = m.actuator_gainprm[:7, 0]
  np.testing.assert_allclose(kp, [1000, 1000, 750, 750, 300, 300, 300])
  np.testing.assert_allclose(m.jnt_range[:7], sc.ARM_RANGES, atol=1e-4)
  assert m.jnt_range[7, 1] == pytest.approx(0.04)
  j1 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link1")
  assert m.body_mass[j1] == pytest.approx(4.970684)


def test_milestones_track_the_task_object_only():
    """moved: the first goal's object shifted >= 2 cm in xy; raised: lifted >= 3 cm above its
    start; other_raised: another object of the task lifted that far (the spatial suite's
    second red cube). Fixtures and parked objects count for nothing."""
    import jax.numpy as jnp

    suite = tt.make_suite("spatial", image_size=32)
    task = 0
    target = int(suite.goals[task, 0, 1])
    other = next(i for i in range(len(suite.entities)) if i != target and suite.movable[i] and suite.active[task, i])
    assert suite.entity_names[target] == "cube_a" and suite.entity_names[other] == "cube_b"
    fixture = suite.entity_names.index("plate")
    start = jnp.asarray(suite.nominal[task])
    shift = lambda i, d: start.at[i].add(jnp.asarray(d))  # noqa: E731
    m = lambda pos: tuple(bool(v) for v in suite.milestones_from_pos(pos, start, task))  # noqa: E731
    assert m(start) == (False, False, False)
    assert m(shift(target, (tt.MOVED_XY * 0.8, tt.MOVED_XY * 0.8, 0.0))) == (True, False, False)  # 2.26 cm diagonally
    assert m(shift(target, (0.0, 0.01, tt.RAISED_Z + 0.001))) == (False, True, False)
    assert m(shift(other, (0.1, 0.1, 0.1))) == (False, False, True)
    assert m(shift(other, (0.1, 0.1, tt.RAISED_Z * 0.9))) == (False, False, False)
    assert m(shift(fixture, (0.0, 0.0, 0.1))) == (False, False, False)
