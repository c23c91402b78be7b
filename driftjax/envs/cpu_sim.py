"""Reference backend: the same scene, controller and expert on MuJoCo's C simulator.

MJX is built for accelerators; on a small shared CPU its compile and step times make large
expert sweeps slow. This backend steps the *same* compiled ``mujoco.MjModel`` with
``mujoco.mj_step`` (one env at a time, in numpy), uses the same differential-IK law as
``Suite.action_to_ctrl`` and the same JAX expert (``expert_act_privileged``, vmapped over the
batch). MuJoCo C and MJX implement the same physics, but collision routines differ in detail,
so numbers from here are a CPU cross-check of the MJX measurement, labelled as such.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from driftjax.envs import expert as ex
from driftjax.envs import scene as sc
from driftjax.envs import tabletop as tt


def _yaw_quat(yaw: float) -> np.ndarray:
  return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class CBatch:
  """B copies of a suite's scene stepped by MuJoCo C."""

  def __init__(self, suite: tt.Suite, task_ids: np.ndarray, inits: dict[str, np.ndarray]):
    self.suite = suite
    self.m = suite.mj_model
    self.task_ids = np.asarray(task_ids, np.int32)
    self.datas = []
    for b, t in enumerate(self.task_ids):
      d = mujoco.MjData(self.m)
      d.qpos[:7] = inits["arm_qpos"][b]
      d.qpos[7:9] = sc.FINGER_RANGE[1]
      for i, e in enumerate(suite.entities):
        active = suite.active[t, i]
        x, y, yaw = inits["poses"][b, i]
        if e.movable:
          a = suite._qadr[i]
          d.qpos[a:a + 3] = (x, y, e.half_height + 0.001) if active else suite.park[i]
          d.qpos[a + 3:a + 7] = _yaw_quat(yaw) if active else (1, 0, 0, 0)
        else:
          d.mocap_pos[suite._mocap[i]] = (x, y, 0.0) if active else suite.park[i]
      d.ctrl[:7] = d.qpos[:7]
      d.ctrl[7] = sc.FINGER_RANGE[1]
      mujoco.mj_forward(self.m, d)
      self.datas.append(d)
    self._jacp = np.zeros((3, self.m.nv))
    self._jacr = np.zeros((3, self.m.nv))

  def privileged(self) -> dict[str, np.ndarray]:
    s = self.suite
    pos, yaw, eef, rot, fin = [], [], [], [], []
    for d in self.datas:
      pos.append(d.xpos[s.body_ids].copy())
      q = d.xquat[s.body_ids]
      yaw.append(np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2)))
      eef.append(d.site_xpos[s.site_id].copy())
      rot.append(d.site_xmat[s.site_id].reshape(3, 3).copy())
      fin.append(d.qpos[7])
    f = lambda x: np.asarray(x, np.float32)
    return {"pos": f(pos), "yaw": f(yaw), "eef": f(eef), "rot": f(rot), "finger": f(fin)}

  def _ctrl(self, d: mujoco.MjData, action: np.ndarray) -> np.ndarray:
    """Numpy twin of ``Suite.action_to_ctrl``."""
    s = self.suite
    action = np.clip(action, -1.0, 1.0)
    pos = d.site_xpos[s.site_id]
    target = np.clip(pos + tt.POS_SCALE * action[:3], tt.WORKSPACE_LO, tt.WORKSPACE_HI)
    err = np.concatenate([target - pos, tt.ROT_SCALE * action[3:6]])
    mujoco.mj_jac(self.m, d, self._jacp, self._jacr, pos, s.hand_body)
    jac = np.concatenate([self._jacp, self._jacr])[:, :7]
    pinv = jac.T @ np.linalg.inv(jac @ jac.T + tt.IK_DAMPING * np.eye(6))
    q = d.qpos[:7]
    null = (np.eye(7) - pinv @ jac) @ (tt.HOME_QPOS - q)
    dq = pinv @ err + tt.NULLSPACE_GAIN * null
    q_target = np.clip(q + dq, sc.ARM_RANGES[:, 0], sc.ARM_RANGES[:, 1])
    finger = sc.FINGER_RANGE[1] * (1.0 - action[6]) / 2.0
    return np.concatenate([q_target, [finger]])

  def step(self, actions: np.ndarray) -> None:
    for d, a in zip(self.datas, actions):
      d.ctrl[:] = self._ctrl(d, np.asarray(a, np.float64))
      for _ in range(sc.SUBSTEPS):
        mujoco.mj_step(self.m, d)
      # mj_step leaves positions one substep stale; refresh like the start of the next step.
      mujoco.mj_kinematics(self.m, d)
      mujoco.mj_comPos(self.m, d)

  def finite(self) -> np.ndarray:
    return np.array([np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() for d in self.datas])


def expert_controller(suite: tt.Suite, keys: jax.Array, task_ids: np.ndarray):
  """The scripted experts of a batch: ``(state, act)`` with jitted
  ``act(state, sim.privileged()) -> (actions (B, 7), state)``; ``keys``: (B,) typed keys."""
  tids = jnp.asarray(task_ids, jnp.int32)
  state = jax.vmap(lambda k, t: ex.expert_init(suite, k, t, None))(keys, tids)
  return state, jax.jit(jax.vmap(lambda e, p: ex.expert_act_privileged(suite, e, p)))


def goal_reached_fn(suite: tt.Suite):
  """Jitted ``(sim: CBatch, task_ids (B,)) -> (B,) bool``: every goal predicate holds."""
  pred = jax.jit(jax.vmap(lambda p, t: jnp.all(suite.predicates_from_pos(p, t))))
  return lambda sim, task_ids: np.asarray(pred(jnp.asarray(sim.privileged()["pos"]), jnp.asarray(task_ids, jnp.int32)))


def proprio_fn():
  """``(sim: CBatch) -> (B, 8) float32`` state: eef position, axis-angle, finger openings."""
  state = jax.jit(jax.vmap(_state_from_priv))
  return lambda sim: np.asarray(state(sim.privileged(), np.stack([d.qpos[7:9] for d in sim.datas])))


def expert_rollout_c(suite: tt.Suite, task_ids: np.ndarray, inits: dict, key: jax.Array,
                     num_steps: int | None = None):
  """Expert episodes on MuJoCo C. Returns (success (B,) bool, steps to success (B,), finite (B,))."""
  num_steps = num_steps or suite.max_steps
  b = len(task_ids)
  sim = CBatch(suite, task_ids, inits)
  es, act = expert_controller(suite, jax.random.split(key, b), task_ids)
  reached = goal_reached_fn(suite)
  first = np.full(b, -1)
  for t in range(num_steps):
    a, es = act(es, sim.privileged())
    sim.step(np.asarray(a))
    ok = reached(sim, task_ids)
    first = np.where((first < 0) & ok, t + 1, first)
    if (first > 0).all():
      break
  return first > 0, first, sim.finite()


def make_renderer(suite: tt.Suite):
  """Jitted (B, 2, H, W, 3) uint8 camera images of a CBatch (agentview, wrist).

  The ray caster only reads geom and camera poses, so those are copied from the C data into a
  template ``mjx.Data`` (no full ``put_data`` per step).
  """
  from mujoco import mjx

  template = mjx.make_data(suite.mjx_model)

  @jax.jit
  def render(geom_xpos, geom_xmat, cam_xpos, cam_xmat):
    def one(gp, gm, cp, cm):
      d = template.replace(geom_xpos=gp, geom_xmat=gm, cam_xpos=cp, cam_xmat=cm)
      return suite.render_cameras(tt.TabletopState(data=d, task_id=jnp.zeros((), jnp.int32),
                                                   t=jnp.zeros((), jnp.int32)))

    return jax.vmap(one)(geom_xpos, geom_xmat, cam_xpos, cam_xmat)

  def call(sim: CBatch) -> np.ndarray:
    f = lambda name, shape: np.stack([getattr(d, name).reshape(shape) for d in sim.datas]).astype(np.float32)
    ng, nc = suite.mj_model.ngeom, suite.mj_model.ncam
    return np.asarray(render(f("geom_xpos", (ng, 3)), f("geom_xmat", (ng, 3, 3)), f("cam_xpos", (nc, 3)),
                             f("cam_xmat", (nc, 3, 3))))

  return call


def expert_episodes_c(suite: tt.Suite, task_ids: np.ndarray, inits: dict, key: jax.Array,
                      images: bool = True, num_steps: int | None = None) -> dict:
  """Expert rollout on MuJoCo C recording a (T, B, ...) trajectory like ``expert.rollout``."""
  num_steps = num_steps or suite.max_steps
  b = len(task_ids)
  sim = CBatch(suite, task_ids, inits)
  es, act = expert_controller(suite, jax.random.split(key, b), task_ids)
  reached, proprio = goal_reached_fn(suite), proprio_fn()
  render = make_renderer(suite) if images else None
  out = {k: [] for k in ("state", "actions", "success", "finite") + (("image", "wrist_image") if images else ())}
  for _ in range(num_steps):
    out["state"].append(proprio(sim))
    if images:
      imgs = render(sim)
      out["image"].append(imgs[:, 0])
      out["wrist_image"].append(imgs[:, 1])
    a, es = act(es, sim.privileged())
    a = np.asarray(a)
    out["actions"].append(a)
    sim.step(a)
    out["success"].append(reached(sim, task_ids))
    out["finite"].append(sim.finite())
  return {k: np.stack(v) for k, v in out.items()}


def _state_from_priv(priv, fingers):
  from driftjax.envs import geometry as geo

  return jnp.concatenate([priv["eef"], geo.mat_to_axis_angle(priv["rot"]), fingers]).astype(jnp.float32)
