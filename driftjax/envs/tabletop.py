"""MJX tabletop suites: one compiled model per suite, the task index is data.

A suite bundles a scene (Panda + table + the suite's objects and fixtures), ten tasks and
pure, vmappable functions over a small state pytree::

    suite = make_suite("spatial", image_size=64)
    init = suite.init_states(task_id)                  # dict of (50, ...) fixed eval states
    state = suite.reset(task_id, jax.tree.map(lambda x: x[0], init))
    state = suite.step(state, action)                  # action (7,) in [-1, 1]
    obs = suite.observe(state)                         # {"image", "wrist_image", "state"}
    ok = suite.success(state)                          # bool, conjunction of goal predicates

``task_id`` may be a traced int32, so ``jax.vmap(suite.reset)(task_ids, inits)`` covers every
(task, initial state) pair of a suite in one jitted program. Unused entities of a task are
parked off-scene.

Actions follow LIBERO: ``[dx dy dz dax day daz grip]``, clipped to [-1, 1]; translation is
scaled to 5 cm and rotation (world-frame axis-angle) to 0.5 rad per 20 Hz control step; the
gripper maps -1 -> open, +1 -> closed (continuous in between). A damped-least-squares
differential-IK step turns the end-effector delta into joint position targets for the
Panda's position servos; 10 physics substeps of 5 ms make one control step.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from driftjax.envs import geometry as geo
from driftjax.envs import scene as sc
from driftjax.envs import tasks as tk

CONTROL_HZ = 20
NUM_INIT_STATES = 50
POS_SCALE = 0.05  # m per control step at |action| = 1
ROT_SCALE = 0.5  # rad per control step at |action| = 1
# Tool-centre-point workspace box (m): keeps the (table-transparent) pads above the table.
WORKSPACE_LO = np.array([0.20, -0.45, 0.012], np.float32)
WORKSPACE_HI = np.array([0.85, 0.45, 0.55], np.float32)
# Arm pose with the tool centre point at (0.45, 0, 0.25), gripper pointing down, fingers
# closing along world x (solved once by IK from menagerie's "home" keyframe).
HOME_QPOS = np.array([0.0, -0.1789, 0.0, -2.5005, 0.0, 2.3215, -0.7854], np.float32)
ARM_NOISE = 0.02  # rad, per-joint uniform noise of initial arm poses
# Gripper pointing down with yaw 0 (hand x = world y, finger axis = world x).
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], np.float32)
IK_DAMPING = 1e-3
NULLSPACE_GAIN = 0.05
# Predicate tolerances (LIBERO's On: above, in contact, xy within 3 cm).
ON_XY_TOL = 0.03
CONTACT_Z_TOL = 0.012
LIFT_HEIGHT = 0.10
# Progress milestones of an episode (driftjax.evaluate reports them beside success): the
# task's first object was pushed this far in xy, or raised this far above where it started
# (grasped and off its support); or an object no goal asks to manipulate was raised.
MOVED_XY = 0.02
RAISED_Z = 0.03


@struct.dataclass
class TabletopState:
  """Environment state (a pytree; every leaf batches under vmap).

  Attributes:
    data: the ``mjx.Data`` of the scene.
    task_id: () int32, index into ``suite.tasks``.
    t: () int32, control steps taken since reset.
  """

  data: mjx.Data
  task_id: jax.Array
  t: jax.Array


@dataclasses.dataclass(frozen=True)
class TaskInfo:
  """Host-side description of a task (``suite.tasks[i]``)."""

  name: str
  instruction: str
  max_steps: int
  goals: tuple[tuple[int, str, str], ...]


class Suite:
  """A suite of ten tasks sharing one MJX model. Build it with ``make_suite``.

  Attributes:
    name: "spatial" | "object" | "goal" | "long".
    tasks: list of ``TaskInfo`` (name, instruction, max_steps, goals).
    entity_names: names of the suite's objects and fixtures, in the order of ``poses``.
    mj_model / mjx_model: the compiled scene (CPU and MJX).
    image_size: (height, width) of the rendered camera images.
    max_steps: the suite's step budget (same for all its tasks).
  """

  def __init__(self, spec: tk.SuiteSpec, image_size: int | tuple[int, int] = 64):
    import mujoco

    self.name = spec.name
    self.spec = spec
    self.entities = spec.entities
    self.entity_names = tuple(e.name for e in spec.entities)
    self.tasks = [TaskInfo(t.name, t.instruction, t.max_steps, t.goals) for t in spec.tasks]
    self.max_steps = max(t.max_steps for t in spec.tasks)
    if isinstance(image_size, int):
      image_size = (image_size, image_size)
    self.image_size = tuple(int(v) for v in image_size)

    m = sc.build_model(spec.entities)
    self.mj_model = m
    self.mjx_model = mjx.put_model(m)
    name2id = lambda kind, n: mujoco.mj_name2id(m, kind, n)
    self.site_id = name2id(mujoco.mjtObj.mjOBJ_SITE, "gripper")
    self.hand_body = name2id(mujoco.mjtObj.mjOBJ_BODY, "hand")
    self.camera_ids = {c: name2id(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in ("agentview", "wrist")}
    self.pad_geoms = (name2id(mujoco.mjtObj.mjOBJ_GEOM, "left_pad"),
                      name2id(mujoco.mjtObj.mjOBJ_GEOM, "right_pad"))
    body_ids, qadr, mocap = [], [], []
    for e in spec.entities:
      b = name2id(mujoco.mjtObj.mjOBJ_BODY, e.name)
      body_ids.append(b)
      if e.movable:
        qadr.append(int(m.jnt_qposadr[name2id(mujoco.mjtObj.mjOBJ_JOINT, e.name + "_joint")]))
        mocap.append(-1)
      else:
        qadr.append(-1)
        mocap.append(int(m.body_mocapid[b]))
    self.body_ids = np.array(body_ids, np.int32)
    self._qadr = qadr
    self._mocap = mocap
    self.movable = np.array([e.movable for e in spec.entities])
    self.half_height = np.array([e.half_height for e in spec.entities], np.float32)
    self.half_extent = np.array([e.half_extent for e in spec.entities], np.float32)
    self.rim = np.array([e.rim for e in spec.entities], np.float32)
    self.grasp_kind = np.array([{"cube": 0, "bar": 1, "any": 2}[e.grasp] for e in spec.entities], np.int32)
    self.park = np.stack([sc.park_position(i, e) for i, e in enumerate(spec.entities)])

    # Per-task tables, stacked so a traced task id can index them.
    idx = {n: i for i, n in enumerate(self.entity_names)}
    nt, ne = len(spec.tasks), len(spec.entities)
    self.active = np.zeros((nt, ne), bool)
    self.nominal = np.zeros((nt, ne, 3), np.float32)
    self.noise = np.zeros((nt, ne, 3), np.float32)
    self.goals = np.zeros((nt, 2, 3), np.int32)  # (kind, a, b); kind 0 = always true
    for ti, t in enumerate(spec.tasks):
      for n, pose in t.layout.items():
        if n not in idx:
          raise ValueError(f"task {t.name}: unknown entity {n!r} in layout")
        i = idx[n]
        self.active[ti, i] = True
        self.nominal[ti, i] = pose
        default = tk.OBJ_NOISE if spec.entities[i].movable else tk.FIX_NOISE
        self.noise[ti, i] = t.noise.get(n, default)
      if not 1 <= len(t.goals) <= 2:
        raise ValueError(f"task {t.name}: needs one or two goals")
      for gi, (kind, a, b) in enumerate(t.goals):
        self.goals[ti, gi] = (kind, idx[a], idx[b])
    self._init_cache: dict[int, dict[str, np.ndarray]] = {}

  # ------------------------------------------------------------------ initial states
  def sample_init(self, key: jax.Array, task_id: jax.Array) -> dict[str, jax.Array]:
    """A random initial state of a task (pure; vmappable over keys and task ids).

    Returns:
      {"poses": (E, 3) float32 [x, y, yaw] per entity (ignored for parked ones),
       "arm_qpos": (7,) float32 arm joint angles}.
    """
    k1, k2 = jax.random.split(key)
    task_id = jnp.asarray(task_id, jnp.int32)
    nominal = jnp.asarray(self.nominal)[task_id]
    noise = jnp.asarray(self.noise)[task_id]
    u = jax.random.uniform(k1, nominal.shape, minval=-1.0, maxval=1.0)
    arm = jnp.asarray(HOME_QPOS) + ARM_NOISE * jax.random.uniform(k2, (7,), minval=-1.0, maxval=1.0)
    return {"poses": nominal + noise * u, "arm_qpos": arm}

  def init_states(self, task_id: int) -> dict[str, np.ndarray]:
    """The task's 50 fixed evaluation initial states (seeded by suite and task index).

    Returns a dict like ``sample_init`` with a leading axis of 50 (numpy, float32). The seed
    is disjoint from anything demonstrations use (they draw from ``jax.random`` keys).
    """
    task_id = int(task_id)
    if not 0 <= task_id < len(self.tasks):
      raise ValueError(f"task_id {task_id} out of range for suite {self.name}")
    if task_id not in self._init_cache:
      rng = np.random.default_rng([tk.SUITE_NAMES.index(self.name), task_id, 20260101])
      u = rng.uniform(-1.0, 1.0, (NUM_INIT_STATES,) + self.nominal.shape[1:]).astype(np.float32)
      v = rng.uniform(-1.0, 1.0, (NUM_INIT_STATES, 7)).astype(np.float32)
      self._init_cache[task_id] = {
          "poses": self.nominal[task_id] + self.noise[task_id] * u,
          "arm_qpos": HOME_QPOS + ARM_NOISE * v,
      }
    return {k: v.copy() for k, v in self._init_cache[task_id].items()}

  def all_init_states(self) -> dict[str, np.ndarray]:
    """Every task's eval states stacked: leaves (num_tasks, 50, ...)."""
    per = [self.init_states(t) for t in range(len(self.tasks))]
    return {k: np.stack([p[k] for p in per]) for k in per[0]}

  # ------------------------------------------------------------------------ dynamics
  def reset(self, task_id: jax.Array, init: dict[str, jax.Array]) -> TabletopState:
    """State at an initial state ``init`` (from ``init_states`` / ``sample_init``) of a task."""
    m = self.mjx_model
    task_id = jnp.asarray(task_id, jnp.int32)
    active = jnp.asarray(self.active)[task_id]
    poses = jnp.asarray(init["poses"], jnp.float32)
    arm = jnp.asarray(init["arm_qpos"], jnp.float32)
    d = mjx.make_data(m)
    qpos = d.qpos.at[:7].set(arm).at[7:9].set(sc.FINGER_RANGE[1])
    mocap_pos, mocap_quat = d.mocap_pos, d.mocap_quat
    for i, e in enumerate(self.entities):
      park = jnp.asarray(self.park[i])
      if e.movable:
        # 1 mm above the table so nothing starts in contact.
        pos = jnp.array([poses[i, 0], poses[i, 1], e.half_height + 0.001])
        pos = jnp.where(active[i], pos, park)
        quat = jnp.where(active[i], geo.yaw_quat(poses[i, 2]), jnp.array([1.0, 0, 0, 0]))
        a = self._qadr[i]
        qpos = qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(quat)
      else:
        pos = jnp.where(active[i], jnp.array([poses[i, 0], poses[i, 1], 0.0]), park)
        mocap_pos = mocap_pos.at[self._mocap[i]].set(pos)
    ctrl = jnp.concatenate([arm, jnp.array([sc.FINGER_RANGE[1]])])
    d = d.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=ctrl)
    # Positions and the com-based quantities the IK Jacobian needs; the first mjx.step runs
    # the full forward pass (a full mjx.forward here would double the compile time).
    d = mjx.camlight(m, mjx.com_pos(m, mjx.kinematics(m, d)))
    return TabletopState(data=d, task_id=task_id, t=jnp.zeros((), jnp.int32))

  def action_to_ctrl(self, d: mjx.Data, action: jax.Array) -> jax.Array:
    """Differential IK: (7,) normalized action -> (8,) actuator targets (pure)."""
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    pos = d.site_xpos[self.site_id]
    target = jnp.clip(pos + POS_SCALE * action[:3], WORKSPACE_LO, WORKSPACE_HI)
    err = jnp.concatenate([target - pos, ROT_SCALE * action[3:6]])
    jacp, jacr = mjx.jac(self.mjx_model, d, pos, self.hand_body)
    jac = jnp.concatenate([jacp.T, jacr.T])[:, :7]  # (6, 7)
    jjt = jac @ jac.T + IK_DAMPING * jnp.eye(6)
    pinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))
    q = d.qpos[:7]
    # The secondary task pulls the redundant degree of freedom back to the home posture.
    null = (jnp.eye(7) - pinv @ jac) @ (jnp.asarray(HOME_QPOS) - q)
    dq = pinv @ err + NULLSPACE_GAIN * null
    lo, hi = jnp.asarray(sc.ARM_RANGES[:, 0]), jnp.asarray(sc.ARM_RANGES[:, 1])
    q_target = jnp.clip(q + dq, lo, hi)
    finger = sc.FINGER_RANGE[1] * (1.0 - action[6]) / 2.0
    return jnp.concatenate([q_target, finger[None]])

  def step(self, state: TabletopState, action: jax.Array) -> TabletopState:
    """One 20 Hz control step (10 physics substeps of 5 ms). ``action``: (7,) in [-1, 1]."""
    ctrl = self.action_to_ctrl(state.data, action)
    d = state.data.replace(ctrl=ctrl)
    d = jax.lax.fori_loop(0, sc.SUBSTEPS, lambda _, x: mjx.step(self.mjx_model, x), d)
    return state.replace(data=d, t=state.t + 1)

  # --------------------------------------------------------------------- observation
  def entity_pos(self, state: TabletopState) -> jax.Array:
    """(E, 3) world positions of the suite's entities (object centres, fixture origins)."""
    return state.data.xpos[jnp.asarray(self.body_ids)]

  def entity_yaw(self, state: TabletopState) -> jax.Array:
    return geo.quat_yaw(state.data.xquat[jnp.asarray(self.body_ids)])

  def eef_state(self, state: TabletopState) -> jax.Array:
    """(8,) float32 proprioception like openpi's LIBERO: eef pos (3), axis-angle (3), fingers (2)."""
    d = state.data
    pos = d.site_xpos[self.site_id]
    aa = geo.mat_to_axis_angle(d.site_xmat[self.site_id].reshape(3, 3))
    return jnp.concatenate([pos, aa, d.qpos[7:9]]).astype(jnp.float32)

  def render_cameras(self, state: TabletopState) -> jax.Array:
    """(2, H, W, 3) uint8 images of the "agentview" and "wrist" cameras (driftjax.envs.render)."""
    from driftjax.envs import render as rd  # the renderer is optional for physics-only use

    h, w = self.image_size
    ids = (self.camera_ids["agentview"], self.camera_ids["wrist"])
    return rd.render_cameras(self.mjx_model, state.data, ids, h, w)

  def observe(self, state: TabletopState, images: bool = True) -> dict[str, jax.Array]:
    """Observation dict: "image" / "wrist_image" (H, W, 3) uint8 and "state" (8,) float32.

    With ``images=False`` only "state" is returned (physics-only rollouts, no renderer).
    """
    obs = {"state": self.eef_state(state)}
    if images:
      imgs = self.render_cameras(state)
      obs["image"], obs["wrist_image"] = imgs[0], imgs[1]
    return obs

  # ------------------------------------------------------------------------- success
  def predicates(self, state: TabletopState) -> jax.Array:
    """(2,) bool: each goal predicate of the state's task (unused slots are True)."""
    return self.predicates_from_pos(self.entity_pos(state), state.task_id)

  def predicates_from_pos(self, pos: jax.Array, task_id: jax.Array) -> jax.Array:
    """Goal predicates from (E, 3) entity positions (any simulator backend)."""
    goals = jnp.asarray(self.goals)[task_id]
    hh = jnp.asarray(self.half_height)
    ext = jnp.asarray(self.half_extent)
    rim = jnp.asarray(self.rim)

    def one(g):
      kind, a, b = g[0], g[1], g[2]
      pa, pb = pos[a], pos[b]
      dxy = pa[:2] - pb[:2]
      # On: above b, resting on its top surface (contact within 1.2 cm), xy within 3 cm.
      on = (jnp.linalg.norm(dxy) < ON_XY_TOL) & (jnp.abs(pa[2] - (pb[2] + hh[b]) - hh[a]) < CONTACT_Z_TOL)
      # In: centre inside b's footprint and below its rim (or resting on a flat region).
      inside = jnp.all(jnp.abs(dxy) < ext[b] - 0.005)
      low = pa[2] < pb[2] + jnp.maximum(rim[b], hh[a] + CONTACT_Z_TOL)
      in_ = inside & low
      lifted = pa[2] > hh[a] + LIFT_HEIGHT
      return jnp.select([kind == tk.ON, (kind == tk.IN) | (kind == tk.PUSH), kind == tk.LIFT],
                        [on, in_, lifted], True)

    return jax.vmap(one)(goals)

  def milestones_from_pos(self, pos: jax.Array, start_pos: jax.Array, task_id: jax.Array) -> jax.Array:
    """(3,) bool progress from (E, 3) entity positions now and at the episode's start:

      moved:        the task's first object (entity ``a`` of its first goal) is >= MOVED_XY
                    from its start in xy;
      raised:       that object is >= RAISED_Z above its start;
      other_raised: a movable object of the task that no goal asks to manipulate (the
                    other red cube of a spatial task, say) is >= RAISED_Z above its start.

    A policy scores these long before it completes a task, so they show learning at budgets
    where every success rate is still zero; other_raised tells going for the named object
    apart from grabbing whatever is there.
    """
    goals = jnp.asarray(self.goals)[task_id]  # (2, 3): kind, a, b
    target = goals[0, 1]
    delta = pos[target] - start_pos[target]
    # entity a of every used goal slot (kind NONE pads a task with one goal)
    manipulated = jnp.zeros(pos.shape[0], jnp.int32).at[goals[:, 1]].add((goals[:, 0] != tk.NONE).astype(jnp.int32)) > 0
    others = jnp.asarray(self.active)[task_id] & jnp.asarray(self.movable) & ~manipulated
    other_raised = jnp.any(others & (pos[:, 2] - start_pos[:, 2] >= RAISED_Z))
    return jnp.stack([jnp.linalg.norm(delta[:2]) >= MOVED_XY, delta[2] >= RAISED_Z, other_raised])

  def success(self, state: TabletopState) -> jax.Array:
    """() bool: the conjunction of the task's goal predicates holds now."""
    return jnp.all(self.predicates(state))

  def is_finite(self, state: TabletopState) -> jax.Array:
    d = state.data
    return jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))


@functools.lru_cache(maxsize=None)
def _cached_suite(name: str, image_size: tuple[int, int]) -> Suite:
  return Suite(tk.suite_spec(name), image_size)


def make_suite(name: str, image_size: int | tuple[int, int] = 64) -> Suite:
  """The suite ``name`` ("spatial" | "object" | "goal" | "long"), cached per image size."""
  if isinstance(image_size, int):
    image_size = (image_size, image_size)
  return _cached_suite(name, tuple(int(v) for v in image_size))


SUITE_NAMES = tk.SUITE_NAMES
