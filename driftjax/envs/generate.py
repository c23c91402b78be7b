"""Generate LeRobot-format demonstration datasets with the scripted experts.

    python -m driftjax.envs.generate --suite all --episodes-per-task 50 --out DIR

Per suite, episodes run in batches (every task and random initial state of a batch in one
jitted ``lax.scan``); only successful episodes are kept, each truncated a few steps after its
first success. Episodes are written through ``driftjax.data.lerobot.LeRobotWriter`` (v2.1
layout, images as PNG in parquet like openpi's LIBERO conversion) at 20 fps with features
"image", "wrist_image" (H, W, 3) uint8, "state" (8,) float32 and "actions" (7,) float32.
With ``--suite all`` each suite goes to ``DIR/<suite>`` (one dataset per suite, like LIBERO).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.envs import expert as ex
from driftjax.envs import tabletop as tt

EXTRA_STEPS_AFTER_SUCCESS = 5


def features(image_size: tuple[int, int]) -> dict:
  h, w = image_size
  return {
      "image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channel"]},
      "wrist_image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channel"]},
      "state": {"dtype": "float32", "shape": (8,), "names": ["state"]},
      "actions": {"dtype": "float32", "shape": (7,), "names": ["actions"]},
  }


def source() -> dict:
  """What a generated dataset records about its making (info.json, "driftjax_source"): the
  scripted demonstrator's version, which changes whenever its demonstrations do."""
  return {"generator": "driftjax.envs.generate", "demonstrator": ex.DEMONSTRATOR_VERSION}


def _make_rollout(suite: tt.Suite, num_steps: int, images: bool):
  return jax.jit(lambda t, i, k: ex.rollout(suite, t, i, k, num_steps, images=images))


def generation_jobs(suite_names, image_size: int, batch_size: int = 50) -> list:
  """The generation rollouts of several suites with example arguments: one
  ``(jitted_fn, (task_ids (B,), initial states, keys (B,)))`` pair per suite, in the given
  order, as `start_compiling_generation` compiles them (``B = batch_size`` episodes)."""
  jobs = []
  for name in suite_names:
    suite = tt.make_suite(name, image_size)
    tids = jnp.zeros((batch_size,), jnp.int32)
    keys = jax.random.split(jax.random.key(0), batch_size)
    inits = jax.jit(jax.vmap(suite.sample_init))(keys, tids)
    jobs.append((_make_rollout(suite, suite.max_steps, images=True), (tids, inits, keys)))
  return jobs


def start_compiling_generation(suite_names, image_size: int, batch_size: int = 50,
                               cache_keys: dict | None = None) -> dict:
  """Starts compiling the generation rollouts of several suites side by side (lowered one
  after another in the given order, each compiled in a thread of its own) and returns at
  once: suite name -> future of the executable (``None`` where the compile failed) for
  ``generate_suite(..., compiled_rollout=...)``. A suite's generation can start on the
  accelerator while the later ones still lower and compile on the host.

  ``cache_keys``: a dict that gets, per suite, the list of persistent-cache keys its
  compile computed (``compile_cache.CacheKey``), filled before the suite's future is done.
  """
  from driftjax.compile_cache import start_compiles

  keys = None
  if cache_keys is not None:
    keys = [cache_keys.setdefault(name, []) for name in suite_names]
  jobs = generation_jobs(suite_names, image_size, batch_size)
  return dict(zip(suite_names, start_compiles(jobs, cache_keys=keys)))


def episodes_from_traj(traj: dict, max_len: int | None = None):
  """Split a batched trajectory (T, B, ...) into successful per-episode frame dicts.

  Yields (batch_index, frames) where frames holds (T_i, ...) numpy arrays truncated
  ``EXTRA_STEPS_AFTER_SUCCESS`` steps after the first success.
  """
  succ = np.asarray(traj["success"])
  num_steps = succ.shape[0]
  for b in range(succ.shape[1]):
    if not succ[:, b].any():
      continue
    end = min(int(np.argmax(succ[:, b])) + 1 + EXTRA_STEPS_AFTER_SUCCESS, num_steps)
    if max_len is not None:
      end = min(end, max_len)
    frames = {k: np.asarray(traj[k][:end, b]) for k in ("image", "wrist_image", "state", "actions")
              if k in traj}
    yield b, frames


def generate_suite(suite_name: str, episodes_per_task: int, out: str, *, image_size: int = 64,
                   batch_size: int = 50, seed: int = 0, max_attempts: int = 4, progress: bool = True,
                   writer_factory=None, backend: str = "mjx", compiled_rollout=None) -> dict:
  """Generate ``episodes_per_task`` successful demos per task of a suite into ``out``.

  ``backend``: "mjx" (one jitted scan per batch; use on GPU) or "c" (MuJoCo C physics with the
  same controller and expert, images from the same JAX ray caster; practical on a small CPU).
  ``compiled_rollout``: the MJX rollout compiled ahead of time (``start_compiling_generation``).

  Returns a summary dict: per-task attempted / kept counts.
  """
  from tqdm import tqdm

  from driftjax.compile_cache import call_compiled

  suite = tt.make_suite(suite_name, image_size)
  num_tasks = len(suite.tasks)
  if writer_factory is None:
    from driftjax.data.lerobot import LeRobotWriter

    writer_factory = lambda root: LeRobotWriter(root, fps=tt.CONTROL_HZ, features=features(suite.image_size),
                                                 robot_type="panda", source=source())
  writer = writer_factory(out)
  rollout = _make_rollout(suite, suite.max_steps, images=True) if backend == "mjx" else None
  sample = jax.jit(jax.vmap(suite.sample_init))
  kept = np.zeros(num_tasks, int)
  tried = np.zeros(num_tasks, int)
  key = jax.random.key(seed)
  bar = tqdm(total=num_tasks * episodes_per_task, desc=f"{suite_name}", disable=not progress)

  def next_batch():
    """The next batch's task ids, round-robin over the tasks that still need episodes (one
    compiled program for the whole suite), or None when every task has its episodes."""
    need = np.maximum(episodes_per_task - kept, 0)
    if need.sum() == 0:
      return None
    want = np.ceil(need * 1.05).astype(int)  # over-provision: a 5% margin for failures
    task_ids = np.repeat(np.arange(num_tasks), want)[:batch_size]
    if len(task_ids) < batch_size:
      task_ids = np.concatenate([task_ids, np.resize(task_ids, batch_size - len(task_ids))])
    return task_ids

  def launch(task_ids):
    """Starts a batch's episodes; returns a thunk that gives their trajectory (T, B, ...) on
    the host. MJX is dispatched now and runs on the accelerator while the caller writes the
    previous batch; MuJoCo C runs when the thunk is called."""
    nonlocal key
    key, k1, k2 = jax.random.split(key, 3)
    tids = jnp.asarray(task_ids, jnp.int32)
    inits = sample(jax.random.split(k1, batch_size), tids)
    if backend == "c":
      from driftjax.envs import cpu_sim

      return lambda: cpu_sim.expert_episodes_c(suite, task_ids, jax.tree.map(np.asarray, inits), k2)
    _, traj = call_compiled(compiled_rollout, rollout, tids, inits, jax.random.split(k2, batch_size))
    return lambda: jax.device_get(traj)

  max_batches = max_attempts * int(np.ceil(episodes_per_task * num_tasks / batch_size)) + num_tasks
  task_ids = next_batch()
  running = launch(task_ids) if task_ids is not None and max_batches > 0 else None
  launched = int(running is not None)
  while running is not None:
    traj, running = running(), None  # drops the batch's device buffers once on the host
    keep = []
    for b, frames in episodes_from_traj(traj):
      t = int(task_ids[b])
      if kept[t] < episodes_per_task:
        keep.append((t, frames))
        kept[t] += 1
    np.add.at(tried, task_ids, 1)
    # The next batch depends on the counts alone, not on the writing: start it first, so the
    # accelerator simulates it while the CPU encodes this one (the same batches, keys and
    # episodes, in the same order, as one batch after the other).
    task_ids = next_batch() if launched < max_batches else None
    if task_ids is not None:
      running = launch(task_ids)
      launched += 1
    for t, frames in keep:
      writer.add_episode(frames, task=suite.tasks[t].instruction)
      bar.update(1)
  bar.close()
  writer.close()
  return {"suite": suite_name, "tasks": [t.name for t in suite.tasks], "kept": kept.tolist(),
          "attempted": tried.tolist()}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", default="all", help="spatial | object | goal | long | all")
  p.add_argument("--episodes-per-task", type=int, default=50)
  p.add_argument("--out", required=True)
  p.add_argument("--image-size", type=int, default=64, help="square camera resolution (64 on CPU; 128/224 on GPU)")
  p.add_argument("--batch-size", type=int, default=50, help="episodes per jitted rollout")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--backend", default=None, choices=("mjx", "c"),
                 help="physics backend; default mjx on GPU/TPU, c (MuJoCo C) on CPU")
  args = p.parse_args(argv)
  backend = args.backend or ("mjx" if jax.default_backend() != "cpu" else "c")
  names = tt.SUITE_NAMES if args.suite == "all" else tuple(args.suite.split(","))
  for n in names:
    if n not in tt.SUITE_NAMES:
      raise SystemExit(f"unknown suite {n!r}; expected one of {tt.SUITE_NAMES} or 'all'")
  for n in names:
    root = os.path.join(args.out, n) if len(names) > 1 or args.suite == "all" else args.out
    t0 = time.time()
    summary = generate_suite(n, args.episodes_per_task, root, image_size=args.image_size,
                             batch_size=args.batch_size, seed=args.seed, backend=backend)
    print(f"{n} [{backend}]: kept {sum(summary['kept'])} episodes ({summary['kept']}) of "
          f"{sum(summary['attempted'])} attempted in {time.time() - t0:.0f} s -> {root}")


if __name__ == "__main__":
  main()
