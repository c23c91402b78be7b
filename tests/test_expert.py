"""Scripted demonstrators: small CPU checks (MuJoCo C backend) plus GPU-only MJX sweeps.

The full >= 95% per-task measurement is `python -m driftjax.envs.measure_experts` (docs/envs.md).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax.envs import cpu_sim
from driftjax.envs import expert as ex
from driftjax.envs import tabletop as tt


@pytest.mark.parametrize("suite_name,task", [("spatial", 0), ("goal", 4)])
def test_expert_solves_task_on_mujoco_c(suite_name, task):
  suite = tt.make_suite(suite_name)
  inits = {k: v[:3] for k, v in suite.init_states(task).items()}
  ok, steps, finite = cpu_sim.expert_rollout_c(suite, np.full(3, task), inits, jax.random.key(1))
  assert finite.all()
  assert ok.all(), f"{suite_name}/{suite.tasks[task].name}: steps to success {steps}"
  assert (steps < suite.max_steps).all()


@pytest.mark.parametrize("suite_name,task_name", [("goal", "push_blue_cube_to_zone"),
                                                 ("long", "push_blue_to_zone_red_on_plate")])
def test_a_push_that_is_the_first_goal_is_pushed_not_carried(suite_name, task_name):
  """Demonstrator version 1 began every task with the pick-and-place approach, so a task
  whose first goal is a push was demonstrated by carrying the cube there; it must push it
  along the table (never lifted), and still succeed."""
  suite = tt.make_suite(suite_name)
  task = [t.name for t in suite.tasks].index(task_name)
  es = ex.expert_init(suite, jax.random.key(0), task, None)
  assert int(es["phase"]) == ex.PUSH_PRE
  assert int(ex.expert_init(suite, jax.random.key(0), 0, None)["phase"]) == ex.VIA  # a pick-and-place
  from driftjax import evaluate

  task_ids = np.full(3, task)
  flat = {k: v[:3] for k, v in suite.init_states(task).items()}
  keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(2), 3)))
  outcomes, _ = evaluate.rollout_c(suite, None, task_ids, flat, keys, expert=True)
  assert outcomes["success"].all() and outcomes["first_goal"].all() and outcomes["moved"].all()
  assert not outcomes["raised"].any()  # pushed, not carried
  assert ex.DEMONSTRATOR_VERSION >= 2


def test_expert_modes_differ_between_episodes():
  suite = tt.make_suite("spatial")
  keys = jax.random.split(jax.random.key(0), 64)
  es = jax.jit(jax.vmap(lambda k: ex.expert_init(suite, k, 0, None)))(keys)
  assert len(np.unique(np.asarray(es["via"][:, 0]))) == 3  # straight / left / right approach
  assert len(np.unique(np.asarray(es["yaw_mode"][:, 0]))) == 3
  assert np.asarray(es["gain"]).std() > 0.05


@pytest.mark.gpu
@pytest.mark.parametrize("suite_name", tt.SUITE_NAMES)
def test_mjx_expert_success_every_task(suite_name):
  suite = tt.make_suite(suite_name)
  episodes = 20
  nt = len(suite.tasks)
  tids = jnp.asarray(np.repeat(np.arange(nt), episodes), jnp.int32)
  keys = jax.random.split(jax.random.key(0), nt * episodes)
  inits = jax.vmap(suite.sample_init)(keys, tids)
  run = jax.jit(lambda t, i, k: ex.rollout(suite, t, i, k, suite.max_steps))
  _, traj = run(tids, inits, jax.random.split(jax.random.key(1), nt * episodes))
  succ = np.asarray(traj["success"]).any(0).reshape(nt, episodes).mean(1)
  assert np.asarray(traj["finite"]).all()
  assert (succ >= 0.9).all(), dict(zip([t.name for t in suite.tasks], succ))


@pytest.mark.gpu
@pytest.mark.parametrize("suite_name", tt.SUITE_NAMES)
def test_random_actions_1000_steps_no_nan(suite_name):
  suite = tt.make_suite(suite_name)
  nt = len(suite.tasks)
  tids = jnp.arange(nt, dtype=jnp.int32)
  inits = jax.tree.map(lambda x: jnp.asarray(x[:, 0]), suite.all_init_states())

  @jax.jit
  def run(key):
    st = jax.vmap(suite.reset)(tids, inits)

    def body(st, k):
      a = jax.random.uniform(k, (nt, 7), minval=-1.0, maxval=1.0)
      st = jax.vmap(suite.step)(st, a)
      return st, jax.vmap(suite.is_finite)(st)

    return jax.lax.scan(body, st, jax.random.split(key, 1000))[1]

  assert np.asarray(run(jax.random.key(0))).all()


def test_generate_keeps_only_successful_episodes_cut_after_success():
  from driftjax.envs import generate as gen

  t, b = 12, 3
  succ = np.zeros((t, b), bool)
  succ[4:, 0] = True  # succeeds at step 4
  succ[11, 2] = True  # succeeds at the last step
  traj = {"success": succ, "state": np.random.rand(t, b, 8).astype(np.float32),
          "actions": np.random.rand(t, b, 7).astype(np.float32),
          "image": np.zeros((t, b, 8, 8, 3), np.uint8), "wrist_image": np.zeros((t, b, 8, 8, 3), np.uint8)}
  eps = dict(gen.episodes_from_traj(traj))
  assert sorted(eps) == [0, 2]
  assert len(eps[0]["actions"]) == 5 + gen.EXTRA_STEPS_AFTER_SUCCESS
  assert len(eps[2]["state"]) == t
  np.testing.assert_array_equal(eps[0]["state"], traj["state"][:10, 0])
  assert set(eps[0]) == {"image", "wrist_image", "state", "actions"}
  feats = gen.features((8, 8))
  assert feats["image"]["shape"] == (8, 8, 3) and feats["state"]["shape"] == (8,)


def test_measure_experts_writes_its_table_and_names_the_demonstrator(tmp_path):
  import json

  from driftjax.envs import measure_experts

  docs = tmp_path / "envs.md"
  docs.write_text("intro\n\n" + measure_experts.BEGIN + "\nold\n" + measure_experts.END + "\n\nrest\n")
  measure_experts.main(["--suite", "spatial", "--episodes", "1", "--backend", "c", "--out", str(tmp_path),
                        "--docs", str(docs)])
  result, = json.loads((tmp_path / "expert_success.json").read_text())
  assert result["demonstrator"] == ex.DEMONSTRATOR_VERSION and len(result["tasks"]) == 10
  assert all(row["episodes"] == 1 and 0.0 <= row["success_rate"] <= 1.0 for row in result["tasks"])
  text = docs.read_text()
  assert "\nold\n" not in text and text.startswith("intro") and text.endswith("rest\n")
  assert f"demonstrator version {ex.DEMONSTRATOR_VERSION}" in text and f"`{result['tasks'][0]['task']}`" in text


def test_generate_starts_the_next_batch_before_writing_this_one(monkeypatch, tmp_path):
  """The demo generation dispatches a batch's MJX rollouts before it writes the previous
  batch's episodes, so the accelerator simulates while the CPU encodes; the next batch is
  still chosen from the counts that include the previous one, and every task ends with
  exactly its episodes."""
  import driftjax.compile_cache
  from driftjax.envs import generate as gen

  per_task, batch, steps = 2, 4, 6
  events, batches = [], []

  def fake_rollout(compiled, fn, tids, inits, keys):
    i = len(batches)
    batches.append(np.asarray(tids))
    events.append(("dispatch", i))
    succ = np.zeros((steps, batch), bool)
    succ[2:, [b for b in range(batch) if (i + b) % 3]] = True  # one in three fails
    frames = {"success": succ, "state": np.full((steps, batch, 8), i, np.float32),
              "actions": np.zeros((steps, batch, 7), np.float32),
              "image": np.zeros((steps, batch, 8, 8, 3), np.uint8), "wrist_image": np.zeros((steps, batch, 8, 8, 3), np.uint8)}
    return None, frames

  class Writer:
    def add_episode(self, frames, task):
      events.append(("write", int(frames["state"][0, 0])))

    def close(self):
      pass

  monkeypatch.setattr(gen, "_make_rollout", lambda *a, **k: None)
  monkeypatch.setattr(driftjax.compile_cache, "call_compiled", fake_rollout)
  summary = gen.generate_suite("spatial", per_task, str(tmp_path), image_size=8, batch_size=batch,
                               writer_factory=lambda _: Writer(), backend="mjx", progress=False)
  assert summary["kept"] == [per_task] * len(summary["tasks"])
  assert sum(kind == "write" for kind, _ in events) == per_task * len(summary["tasks"])
  for i in range(1, len(batches)):  # batch i is on its way before batch i - 1 is written
    assert events.index(("dispatch", i)) < min(j for j, e in enumerate(events) if e == ("write", i - 1)), events
  kept = np.zeros(len(summary["tasks"]), int)
  for i, tids in enumerate(batches):  # and is drawn from the tasks that still needed episodes after it
    if i:
      assert all(kept[t] < per_task for t in tids), (i, tids, kept)
    for b, t in enumerate(tids):
      if (i + b) % 3 and kept[t] < per_task:
        kept[t] += 1
