"""Scripted multimodal demonstrators: waypoint state machines with privileged state, in JAX.

Usage (pure, vmappable over environments)::

    es = expert_init(suite, key, task_id, state)
    action, es = expert_act(suite, es, state)          # action (7,) in [-1, 1]

Each goal of a task becomes one skill: ``On``/``In`` goals a pick-and-place (approach, descend,
grasp, lift, carry, lower, release, retreat), ``In (pushed)`` goals a push. The expert reads
object poses from the simulator every step (closed loop) and re-grasps when an object slips.

Modes drawn per episode and per stage (so a one-mode regressor cannot fit the demos):

* approach: straight, or via a waypoint 9 cm to the left or right of the object;
* grasp yaw: for cubes either pair of faces (0 or 90 degrees), balls any of three yaws;
* grasp height: uniform within a band below the object's top (cubes) or about its equator;
* hover and carry heights, a lateral carry arc (none / left / right), place jitter of
  +-1.2 cm, release clearance, and the speed (gain 0.55-1.0 of the 5 cm/step maximum).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.envs import geometry as geo
from driftjax.envs import tabletop as tt
from driftjax.envs import tasks as tk

# Phases of the state machine.
VIA, ABOVE, DESCEND, CLOSE, LIFT, CARRY_VIA, CARRY, LOWER, RELEASE, RETREAT, DONE = range(11)
PUSH_PRE, PUSH_DOWN, PUSH_GO, PUSH_BACK = 11, 12, 13, 14
NUM_PHASES = 15
# Bumped whenever the demonstrations change; generated datasets record it (meta/info.json,
# "driftjax_source") so results can say which demonstrator they learned from.
#   1: until session 30 a task whose first goal is a push began with the pick-and-place
#      approach, so "push the blue cube into the yellow zone" was demonstrated as a place;
#   2: every skill starts with its own first phase (a push is pushed).
DEMONSTRATOR_VERSION = 2
PHASE_TIMEOUT = 45  # control steps before a phase gives up waiting and moves on


def expert_init(suite: tt.Suite, key: jax.Array, task_id: jax.Array, state: tt.TabletopState) -> dict:
  """Expert state for one episode: phase counters plus this episode's randomly drawn modes.

  Args:
    suite: the suite (static).
    key: PRNG key choosing the episode's modes.
    task_id: () int32.
    state: the environment state right after reset (unused today; kept for symmetry).
  Returns:
    dict pytree of arrays (per-stage parameters have a leading axis of 2).
  """
  del state
  ks = jax.random.split(key, 12)
  # The first skill is the first goal's: a push starts behind the object, every other kind
  # with the approach (a later stage picks its own first phase in `expert_act`).
  first_kind = jnp.asarray(suite.goals)[jnp.asarray(task_id, jnp.int32), 0, 0]
  u = lambda k, shape=(2,), lo=0.0, hi=1.0: jax.random.uniform(k, shape, minval=lo, maxval=hi)
  via_side = jax.random.randint(ks[0], (2,), -1, 2)  # -1 / 0 / +1
  arc_side = jax.random.randint(ks[1], (2,), -1, 2)
  return {
      "phase": jnp.where(first_kind == tk.PUSH, PUSH_PRE, VIA).astype(jnp.int32),
      "stage": jnp.zeros((), jnp.int32),
      "timer": jnp.zeros((), jnp.int32),
      "anchor": jnp.zeros((2,), jnp.float32),
      "task_id": jnp.asarray(task_id, jnp.int32),
      "via": via_side.astype(jnp.float32) * 0.09,
      "arc": arc_side.astype(jnp.float32) * u(ks[2], lo=0.05, hi=0.09),
      "yaw_mode": jax.random.randint(ks[3], (2,), 0, 3),
      "depth": u(ks[4]),
      "hover": u(ks[5], lo=0.06, hi=0.11),
      "carry": u(ks[6], lo=0.0, hi=0.05),
      "jitter": u(ks[7], (2, 2), -0.012, 0.012),
      "clearance": u(ks[8], lo=0.004, hi=0.014),
      "gain": u(ks[9], (), 0.55, 1.0),
      "push_off": u(ks[10], lo=0.03, hi=0.045),
  }


def _grasp_yaw(kind, obj_yaw, mode):
  """Finger-axis yaw for an object: cubes by face pair, bars across the axis, balls free."""
  cube = geo.wrap_angle(4 * obj_yaw) / 4 + jnp.where(mode % 2 == 1, jnp.pi / 2, 0.0)
  bar = obj_yaw + jnp.pi / 2
  ball = (mode.astype(jnp.float32) - 1.0) * 0.5
  yaw = jnp.select([kind == 0, kind == 1], [cube, bar], ball)
  # Fingers are symmetric under a half turn: pick the representative closest to zero.
  return geo.wrap_angle(2 * yaw) / 2


def privileged(suite: tt.Suite, state: tt.TabletopState) -> dict:
  """What the expert reads from the simulator: entity poses and the gripper's pose."""
  return {
      "pos": suite.entity_pos(state),
      "yaw": suite.entity_yaw(state),
      "eef": state.data.site_xpos[suite.site_id],
      "rot": state.data.site_xmat[suite.site_id].reshape(3, 3),
      "finger": state.data.qpos[7],
  }


def expert_act(suite: tt.Suite, es: dict, state: tt.TabletopState) -> tuple[jax.Array, dict]:
  """One expert decision: (7,) action in [-1, 1] and the next expert state."""
  return expert_act_privileged(suite, es, privileged(suite, state))


def expert_act_privileged(suite: tt.Suite, es: dict, priv: dict) -> tuple[jax.Array, dict]:
  """``expert_act`` on the privileged-state dict of ``privileged`` (any simulator backend)."""
  f32 = jnp.float32
  pos, yaws, eef, rot, finger = priv["pos"], priv["yaw"], priv["eef"], priv["rot"], priv["finger"]
  hh = jnp.asarray(suite.half_height)
  rim = jnp.asarray(suite.rim)
  s = jnp.minimum(es["stage"], 1)
  goal = jnp.asarray(suite.goals)[es["task_id"], s]
  kind, a, b = goal[0], goal[1], goal[2]
  phase = es["phase"]
  # A missing second goal means the task is done after the first stage.
  phase = jnp.where(kind == tk.NONE, DONE, phase)

  pa, pb = pos[a], pos[b]
  ha = hh[a]
  gkind = jnp.asarray(suite.grasp_kind)[a]
  # Grasp height: below the top for cubes, about the equator for balls and bars.
  depth_cube = 0.006 + 0.008 * es["depth"][s]
  z_grasp = jnp.where(gkind == 0, pa[2] + ha - depth_cube, pa[2] + 0.006 * (es["depth"][s] - 0.5))
  above_off = jnp.where(gkind == 0, 2 * ha - depth_cube, ha)  # TCP above the object's bottom
  z_grasp = jnp.maximum(z_grasp, 0.014)
  yaw_des = _grasp_yaw(gkind, yaws[a], es["yaw_mode"][s])
  hover_z = z_grasp + es["hover"][s]

  # Where the object goes: on b's top surface, or dropped into b from just above its rim.
  is_in = (kind == tk.IN) | (kind == tk.PUSH)
  support = pb[2] + hh[b] + jnp.where(is_in, rim[b], 0.0)
  goal_xy = pb[:2] + es["jitter"][s] * jnp.where(is_in & (rim[b] > 0), 2.0, 1.0)
  z_place = support + above_off + es["clearance"][s]
  # From rest heights only: the live object height rises while it is carried.
  carry_z = jnp.maximum(z_place, 2 * ha + 0.06) + 0.05 + es["carry"][s]

  # Lateral unit vectors for the approach and carry detours.
  lat = jnp.array([0.0, 1.0])
  # The carry arc is anchored where the object was grasped (the live object moves with us).
  anchor = es["anchor"]
  d_carry = goal_xy - anchor
  perp = jnp.array([-d_carry[1], d_carry[0]]) / (jnp.linalg.norm(d_carry) + 1e-6)
  via_xy = pa[:2] + es["via"][s] * lat
  arc_xy = 0.5 * (anchor + goal_xy) + es["arc"][s] * perp

  # Push geometry: stand behind the object on the far side from the region centre.
  push_dir = (pb[:2] - pa[:2]) / (jnp.linalg.norm(pb[:2] - pa[:2]) + 1e-6)
  pre_xy = pa[:2] - push_dir * (ha + es["push_off"][s])
  push_end = pb[:2] - push_dir * (ha + 0.012)
  push_yaw = geo.wrap_angle(2 * (jnp.arctan2(push_dir[1], push_dir[0]) + jnp.pi / 2)) / 2
  push_z = jnp.asarray(0.016, f32)
  # Distance of the object from the push line (re-approach if it slides sideways).
  rel = eef[:2] - pa[:2]
  off_line = jnp.abs(push_dir[0] * rel[1] - push_dir[1] * rel[0])

  # Is the object in the hand? (near the tool centre point, fingers not shut on nothing)
  held = (jnp.linalg.norm(pa - eef) < 0.045) & (finger > 0.004)

  def pt(xy, z):
    return jnp.concatenate([xy, jnp.asarray(z, f32)[None]])

  eef_xy = eef[:2]
  # While holding, aim the object (not the tool centre point) at the goal: correct by where
  # the object sits in the hand.
  in_hand = jnp.where(held, pa[:2] - eef_xy, 0.0)
  place_xy = goal_xy - jnp.clip(in_hand, -0.03, 0.03)
  targets = jnp.stack([
      pt(via_xy, hover_z),            # VIA
      pt(pa[:2], hover_z),            # ABOVE
      pt(pa[:2], z_grasp),            # DESCEND
      pt(pa[:2], z_grasp),            # CLOSE
      pt(eef_xy, carry_z),            # LIFT
      pt(arc_xy, carry_z),            # CARRY_VIA
      pt(place_xy, carry_z),          # CARRY
      pt(place_xy, z_place),          # LOWER
      pt(eef_xy, z_place),            # RELEASE
      pt(eef_xy, z_place + 0.08),     # RETREAT
      eef,                            # DONE
      pt(pre_xy, 0.09),               # PUSH_PRE
      pt(pre_xy, push_z),             # PUSH_DOWN
      pt(push_end, push_z),           # PUSH_GO
      pt(eef_xy, 0.12),               # PUSH_BACK
  ])
  grips = jnp.array([-1, -1, -1, 1, 1, 1, 1, 1, -1, -1, -1, 1, 1, 1, 1], f32)
  yaw_targets = jnp.array([yaw_des] * 4 + [yaw_des] * 7 + [push_yaw] * 4)
  tol = jnp.array([0.03, 0.012, 0.006, 0.0, 0.02, 0.03, 0.012, 0.007, 0.0, 0.02, 0.0,
                   0.012, 0.008, 0.008, 0.03], f32)
  target = targets[phase]
  err = target - eef
  dist = jnp.linalg.norm(err)
  t = es["timer"]
  yaw_now = geo.quat_yaw(geo.mat_to_quat(rot @ jnp.asarray(tt.R_DOWN).T))
  yaw_ok = jnp.abs(geo.wrap_angle(2 * (yaw_now - yaw_targets[phase]))) < 0.2
  reached = dist < tol[phase]
  timeout = t >= PHASE_TIMEOUT
  in_region = jnp.all(jnp.abs(pa[:2] - pb[:2]) < jnp.asarray(suite.half_extent)[b] - 0.02)

  # Phase transitions: (condition to leave, next phase).
  last_stage = (es["stage"] >= 1) | (jnp.asarray(suite.goals)[es["task_id"], 1, 0] == tk.NONE)
  leave = jnp.stack([
      reached | (es["via"][s] == 0.0) | timeout,          # VIA
      (reached & yaw_ok) | timeout,                       # ABOVE
      reached | timeout,                                  # DESCEND
      t >= 6,                                             # CLOSE
      (eef[2] > carry_z - 0.02) | timeout,                # LIFT
      reached | (es["arc"][s] == 0.0) | timeout,          # CARRY_VIA
      reached | timeout,                                  # CARRY
      reached | timeout,                                  # LOWER
      t >= 5,                                             # RELEASE
      reached | timeout,                                  # RETREAT
      jnp.asarray(False),                                 # DONE
      (reached & yaw_ok) | timeout,                       # PUSH_PRE
      reached | timeout,                                  # PUSH_DOWN
      reached | in_region | timeout,                      # PUSH_GO
      reached | timeout,                                  # PUSH_BACK
  ])
  nxt = jnp.array([ABOVE, DESCEND, CLOSE, LIFT, CARRY_VIA, CARRY, LOWER, RELEASE, RETREAT, -1, DONE,
                   PUSH_DOWN, PUSH_GO, PUSH_BACK, -1], jnp.int32)
  new_phase = jnp.where(leave[phase], nxt[phase], phase)
  stage_done = leave[phase] & (nxt[phase] == -1)
  new_stage = jnp.where(stage_done, es["stage"] + 1, es["stage"])
  # Next stage's first phase depends on its own kind.
  next_kind = jnp.asarray(suite.goals)[es["task_id"], jnp.minimum(new_stage, 1), 0]
  next_first = jnp.where(next_kind == tk.PUSH, PUSH_PRE, VIA)
  new_phase = jnp.where(stage_done, jnp.where(last_stage, DONE, next_first), new_phase)
  # Recovery: dropped object while carrying -> approach again; pushed object off the line.
  dropped = ((phase == LIFT) | (phase == CARRY_VIA) | (phase == CARRY) | (phase == LOWER)) & ~held & (t > 3)
  new_phase = jnp.where(dropped, ABOVE, new_phase)
  lost = (phase == PUSH_GO) & (off_line > 0.03)
  new_phase = jnp.where(lost, PUSH_BACK, new_phase)
  # After a push retreat that did not succeed, try again (only if the region is not reached).
  retry_push = (phase == PUSH_BACK) & leave[phase] & ~in_region
  new_phase = jnp.where(retry_push, PUSH_PRE, new_phase)
  new_stage = jnp.where(retry_push, es["stage"], new_stage)
  # Once idle, check the task's predicates; if one no longer holds (a stack toppled, an object
  # was bumped), redo that stage.
  preds = suite.predicates_from_pos(pos, es["task_id"])
  failed = jnp.argmin(preds)  # first False (0 if all true, masked below)
  redo = (phase == DONE) & (t >= 8) & ~jnp.all(preds)
  redo_kind = jnp.asarray(suite.goals)[es["task_id"], failed, 0]
  new_stage = jnp.where(redo, failed, new_stage)
  new_phase = jnp.where(redo, jnp.where(redo_kind == tk.PUSH, PUSH_PRE, VIA), new_phase)
  new_timer = jnp.where(new_phase == phase, t + 1, 0)

  # Action: proportional control saturating at the 5 cm / 0.5 rad per-step limits.
  gain = es["gain"]
  slow = jnp.where((phase == PUSH_GO) | (phase == DESCEND) | (phase == LOWER), 0.6, 1.0)
  dpos = jnp.clip(err / tt.POS_SCALE * 1.5, -1.0, 1.0) * gain * slow
  r_des = geo.rot_z(yaw_targets[phase]) @ jnp.asarray(tt.R_DOWN)
  drot = jnp.clip(geo.rotation_error(r_des, rot) / tt.ROT_SCALE, -1.0, 1.0)
  action = jnp.concatenate([dpos, drot, grips[phase][None]])
  action = jnp.where(phase == DONE, jnp.concatenate([jnp.zeros(6), jnp.array([-1.0])]), action)
  anchor = jnp.where(phase == CLOSE, eef[:2], es["anchor"])
  new_es = dict(es, phase=new_phase, stage=new_stage, timer=new_timer, anchor=anchor)
  return action.astype(f32), new_es


def rollout(suite: tt.Suite, task_ids: jax.Array, inits: dict, keys: jax.Array, num_steps: int,
            images: bool = False):
  """Batched expert rollout in one jitted ``lax.scan``.

  Args:
    suite: the suite.
    task_ids: (B,) int32.
    inits: initial states with leading (B,).
    keys: (B, 2) PRNG keys (episode modes).
    num_steps: number of control steps (static).
    images: also render both cameras every step.
  Returns:
    (final_state, traj) where traj holds per-step (T, B, ...) "state", "actions", "success",
    "finite" (and "image", "wrist_image" if ``images``).
  """
  reset = jax.vmap(suite.reset)
  init_e = jax.vmap(lambda k, t, s: expert_init(suite, k, t, s))
  act = jax.vmap(lambda e, s: expert_act(suite, e, s))
  step = jax.vmap(suite.step)
  obs_fn = jax.vmap(lambda s: suite.observe(s, images=images))
  succ = jax.vmap(suite.success)
  fin = jax.vmap(suite.is_finite)

  states = reset(task_ids, inits)
  es = init_e(keys, task_ids, states)

  def body(carry, _):
    st, e = carry
    obs = obs_fn(st)
    a, e = act(e, st)
    st = step(st, a)
    out = dict(obs, actions=a, success=succ(st), finite=fin(st), phase=e["phase"])
    return (st, e), out

  (states, es), traj = jax.lax.scan(body, (states, es), None, length=num_steps)
  return states, traj
