"""MJX tabletop dynamics: one shared compiled rollout (module fixture), tiny batch, short horizon.

Checks the jitted, vmapped MJX path end to end (reset -> expert / random actions -> step) and
that it tracks MuJoCo C driven by the same actions (the numpy twin of the IK controller).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax.envs import cpu_sim
from driftjax.envs import expert as ex
from driftjax.envs import tabletop as tt
from driftjax.envs import tasks as tk

STEPS = 12


@pytest.fixture(scope="module")
def suite():
  """The spatial suite cut down to its target cube and the plate: the same code paths with a
  shorter MJX collision list, so the one compile of this module stays small on a 2-core CPU."""
  full = tk.suite_spec("spatial")
  keep = ("cube_a", "plate")
  ents = tuple(e for e in full.entities if e.name in keep)
  tasks = tuple(dataclasses.replace(t, layout={k: v for k, v in t.layout.items() if k in keep})
                for t in full.tasks)
  return tt.Suite(tk.SuiteSpec("spatial", ents, tasks), image_size=32)


@pytest.fixture(scope="module")
def rollout(suite):
  """Env 0: expert on task 0; env 1: uniform random actions on task 3. One compile."""
  task_ids = jnp.array([0, 3], jnp.int32)
  inits = {k: jnp.asarray(np.stack([suite.init_states(0)[k][0], suite.init_states(3)[k][1]]))
           for k in ("poses", "arm_qpos")}

  @jax.jit
  def run(task_ids, inits, key):
    st = jax.vmap(suite.reset)(task_ids, inits)
    es = jax.vmap(lambda k, t, s: ex.expert_init(suite, k, t, s))(jax.random.split(key, 2), task_ids, st)
    st0 = st

    def body(carry, k):
      st, es = carry
      a_exp, es = jax.vmap(lambda e, s: ex.expert_act(suite, e, s))(es, st)
      a_rand = jax.random.uniform(k, (2, 7), minval=-1.0, maxval=1.0)
      a = jnp.stack([a_exp[0], a_rand[1]])
      st = jax.vmap(suite.step)(st, a)
      obs = jax.vmap(lambda s: suite.observe(s, images=False))(st)
      return (st, es), (a, obs["state"], jax.vmap(suite.is_finite)(st))

    (st, es), (actions, states, finite) = jax.lax.scan(body, (st, es), jax.random.split(key, STEPS))
    pos0 = jax.vmap(suite.entity_pos)(st0)
    success0 = jax.vmap(suite.success)(st0)
    return st0, st, actions, states, finite, pos0, success0

  st0, st, actions, states, finite, pos0, success0 = run(task_ids, inits, jax.random.key(0))
  return dict(task_ids=np.asarray(task_ids), inits=jax.tree.map(np.asarray, inits), st0=st0, st=st,
              actions=np.asarray(actions), states=np.asarray(states), finite=np.asarray(finite),
              pos0=np.asarray(pos0), success0=np.asarray(success0))


def test_reset_places_task_entities(suite, rollout):
  st0 = rollout["st0"]
  pos = rollout["pos0"]
  for b, t in enumerate(rollout["task_ids"]):
    for i, e in enumerate(suite.entities):
      if suite.active[t, i]:
        np.testing.assert_allclose(pos[b, i, :2], rollout["inits"]["poses"][b, i, :2], atol=1e-5)
      else:
        assert pos[b, i, 0] > 2.0  # parked
  assert st0.t.shape == (2,) and st0.task_id.dtype == jnp.int32
  assert not rollout["success0"].any()


def test_state_observation_and_finiteness(rollout):
  states = rollout["states"]
  assert states.shape == (STEPS, 2, 8) and states.dtype == np.float32
  assert rollout["finite"].all()
  assert np.isfinite(states).all()
  # Fingers stay within their joint range (small constraint violation allowed).
  assert states[..., 6:].min() > -0.005 and states[..., 6:].max() < 0.045
  assert int(rollout["st"].t[0]) == STEPS


def test_expert_moves_toward_the_target_cube(suite, rollout):
  cube = rollout["pos0"][0, 0]
  eef0 = np.asarray(rollout["st0"].data.site_xpos)[0, suite.site_id]
  eef1 = rollout["states"][-1, 0, :3]
  # From 25 cm above the table down toward the hover point above the cube.
  assert np.linalg.norm(eef1 - cube) < np.linalg.norm(eef0 - cube) - 0.05


def test_mjx_tracks_mujoco_c_under_the_same_actions(suite, rollout):
  sim = cpu_sim.CBatch(suite, rollout["task_ids"], rollout["inits"])
  eef_c = []
  for t in range(STEPS):
    sim.step(rollout["actions"][t])
    eef_c.append(sim.privileged()["eef"])
  eef_c = np.stack(eef_c)
  # The expert env (smooth actions) agrees closely; random actions diverge a bit more.
  np.testing.assert_allclose(rollout["states"][:, 0, :3], eef_c[:, 0], atol=0.01)
  np.testing.assert_allclose(rollout["states"][:, 1, :3], eef_c[:, 1], atol=0.03)


def test_moving_an_object_moves_it_in_the_image(suite, rollout):
  st = jax.tree.map(lambda x: x[0], rollout["st0"])
  d = st.data
  a = suite._qadr[0]  # cube_a's free joint
  moved = st.replace(data=d.replace(qpos=d.qpos.at[a + 1].add(0.12)))
  from mujoco import mjx

  moved = moved.replace(data=mjx.camlight(suite.mjx_model, mjx.kinematics(suite.mjx_model, moved.data)))
  imgs = jax.jit(jax.vmap(suite.render_cameras))(jax.tree.map(lambda *x: jnp.stack(x), st, moved))
  imgs = np.asarray(imgs)  # (2 states, 2 cameras, H, W, 3)
  assert imgs.shape == (2, 2, 32, 32, 3) and imgs.dtype == np.uint8
  diff = np.abs(imgs[0, 0].astype(int) - imgs[1, 0].astype(int)).sum(-1)
  assert (diff > 30).sum() >= 4, "moving the cube 12 cm must change the agent view"
  red = lambda im: ((im[..., 0] > 120) & (im[..., 1] < 90) & (im[..., 2] < 90))
  cols0 = np.nonzero(red(imgs[0, 0]))[1]
  cols1 = np.nonzero(red(imgs[1, 0]))[1]
  assert len(cols0) and len(cols1)
  # +y is image-right in the agent view: the red pixels shift right.
  assert cols1.mean() > cols0.mean()
