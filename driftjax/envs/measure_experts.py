"""Measure the scripted demonstrators' success rate per task and write the table to docs.

    python -m driftjax.envs.measure_experts --suite all --episodes 100 [--out DIR] [--docs docs/envs.md]

Episodes start from randomized demonstration initial states (``suite.sample_init``) with
random expert modes; physics only (no cameras), every task of a suite in one jitted
``lax.scan`` of the suite's step budget. Writes ``DIR/expert_success.json`` and replaces the
table between the ``<!-- expert-table -->`` markers of the docs file.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.envs import expert as ex
from driftjax.envs import tabletop as tt

BEGIN, END = "<!-- expert-table:begin -->", "<!-- expert-table:end -->"


def measure_suite(name: str, episodes: int, seed: int = 0, batch_size: int | None = None,
                  backend: str = "mjx") -> dict:
  """Success rate and mean episode length (steps to first success) per task of a suite, with
  the demonstrator's version (``expert.DEMONSTRATOR_VERSION``).

  ``backend``: "mjx" (the jitted, vmapped MJX rollout) or "c" (MuJoCo C reference, CPU).
  """
  suite = tt.make_suite(name)
  nt = len(suite.tasks)
  total = nt * episodes
  batch_size = batch_size or total
  run = jax.jit(lambda t, i, k: ex.rollout(suite, t, i, k, suite.max_steps))
  sample = jax.jit(jax.vmap(suite.sample_init))
  task_ids = np.repeat(np.arange(nt), episodes)
  succ_all, len_all, finite_all = [], [], []
  key = jax.random.key(seed)
  pad = (-total) % batch_size
  ids = np.concatenate([task_ids, task_ids[:pad]])
  t0 = time.time()
  for start in range(0, len(ids), batch_size):
    key, k1, k2 = jax.random.split(key, 3)
    tids = jnp.asarray(ids[start:start + batch_size], jnp.int32)
    inits = sample(jax.random.split(k1, batch_size), tids)
    if backend == "c":
      from driftjax.envs import cpu_sim

      ok, first, fin = cpu_sim.expert_rollout_c(suite, np.asarray(tids), jax.tree.map(np.asarray, inits), k2)
      succ_all.append(ok)
      len_all.append(first)
      finite_all.append(fin)
      continue
    _, traj = run(tids, inits, jax.random.split(k2, batch_size))
    s = np.asarray(traj["success"])
    succ_all.append(s.any(0))
    len_all.append(np.where(s.any(0), np.argmax(s, 0) + 1, -1))
    finite_all.append(np.asarray(traj["finite"]).all(0))
  succ = np.concatenate(succ_all)[:total]
  lens = np.concatenate(len_all)[:total]
  fin = np.concatenate(finite_all)[:total]
  rows = []
  for t in range(nt):
    m = task_ids == t
    ok = lens[m][succ[m]]
    rows.append({
        "task": suite.tasks[t].name,
        "instruction": suite.tasks[t].instruction,
        "episodes": int(m.sum()),
        "success_rate": float(succ[m].mean()),
        "mean_steps": float(ok.mean()) if len(ok) else float("nan"),
        "max_steps_used": int(ok.max()) if len(ok) else -1,
        "budget": suite.tasks[t].max_steps,
        "all_finite": bool(fin[m].all()),
    })
  device = "MuJoCo C (CPU reference backend)" if backend == "c" else f"MJX on {jax.devices()[0]}"
  return {"suite": name, "seconds": time.time() - t0, "device": device, "backend": backend,
          "demonstrator": ex.DEMONSTRATOR_VERSION, "tasks": rows}


def random_action_check(name: str, steps: int, seed: int = 0, backend: str = "mjx") -> bool:
  """Uniform random actions for ``steps`` control steps on every task (eval state 0): no NaN?"""
  suite = tt.make_suite(name)
  nt = len(suite.tasks)
  tids = np.arange(nt, dtype=np.int32)
  inits = jax.tree.map(lambda x: x[:, 0], suite.all_init_states())
  rng = np.random.default_rng(seed)
  if backend == "c":
    from driftjax.envs import cpu_sim

    sim = cpu_sim.CBatch(suite, tids, inits)
    for _ in range(steps):
      sim.step(rng.uniform(-1, 1, (nt, 7)))
    return bool(sim.finite().all())

  @jax.jit
  def run(key):
    st = jax.vmap(suite.reset)(jnp.asarray(tids), jax.tree.map(jnp.asarray, inits))

    def body(st, k):
      st = jax.vmap(suite.step)(st, jax.random.uniform(k, (nt, 7), minval=-1.0, maxval=1.0))
      return st, jax.vmap(suite.is_finite)(st)

    return jax.lax.scan(body, st, jax.random.split(key, steps))[1]

  return bool(np.asarray(run(jax.random.key(seed))).all())


def table_markdown(results: list[dict]) -> str:
  lines = ["| suite | task | success | episodes | mean steps | max steps | budget |",
           "|---|---|---|---|---|---|---|"]
  for r in results:
    for row in r["tasks"]:
      lines.append(f"| {r['suite']} | `{row['task']}` | {100 * row['success_rate']:.0f}% | {row['episodes']} | "
                   f"{row['mean_steps']:.0f} | {row['max_steps_used']} | {row['budget']} |")
  return "\n".join(lines)


def write_docs(path: str, results: list[dict], note: str) -> None:
  text = open(path).read() if os.path.exists(path) else ""
  block = f"{BEGIN}\n{note}\n\n{table_markdown(results)}\n{END}"
  if BEGIN in text and END in text:
    text = re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _: block, text, flags=re.S)
  else:
    text = text + "\n" + block + "\n"
  with open(path, "w") as f:
    f.write(text)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", default="all")
  p.add_argument("--episodes", type=int, default=100, help="episodes per task")
  p.add_argument("--batch-size", type=int, default=None, help="envs per jitted rollout (default: all)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=None, help="directory for expert_success.json")
  p.add_argument("--docs", default=None, help="markdown file whose expert table to replace")
  p.add_argument("--backend", default="mjx", choices=("mjx", "c"),
                 help="mjx (default; use on GPU) or c (MuJoCo C reference, fast on a small CPU)")
  p.add_argument("--random-steps", type=int, default=0,
                 help="also run this many uniform-random-action steps per task and check for NaN")
  args = p.parse_args(argv)
  names = tt.SUITE_NAMES if args.suite == "all" else tuple(args.suite.split(","))
  results = []
  for n in names:
    r = measure_suite(n, args.episodes, args.seed, args.batch_size, args.backend)
    if args.random_steps:
      r["random_actions"] = {"steps": args.random_steps,
                             "finite": random_action_check(n, args.random_steps, args.seed, args.backend)}
      print(f"{n}: random actions {args.random_steps} steps, all finite: {r['random_actions']['finite']}")
    results.append(r)
    for row in r["tasks"]:
      print(f"{n:8s} {row['task']:45s} {100 * row['success_rate']:5.1f}%  steps {row['mean_steps']:.0f}"
            f"/{row['budget']}  finite={row['all_finite']}", flush=True)
    print(f"{n}: {r['seconds']:.0f} s", flush=True)
  if args.out:
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "expert_success.json"), "w") as f:
      json.dump(results, f, indent=2)
  if args.docs:
    note = (f"Measured with `python -m driftjax.envs.measure_experts --suite {args.suite} --episodes "
            f"{args.episodes} --backend {args.backend}` on {results[0]['device']} (demonstrator version "
            f"{ex.DEMONSTRATOR_VERSION}, randomized demo initial states, seed {args.seed}).")
    rnd = [r for r in results if "random_actions" in r]
    if rnd:
      note += " Random actions, {} steps per task: {}.".format(
          rnd[0]["random_actions"]["steps"],
          ", ".join(f"{r['suite']} {'no NaN' if r['random_actions']['finite'] else 'NaN FOUND'}" for r in rnd))
    write_docs(args.docs, results, note)


if __name__ == "__main__":
  main()
