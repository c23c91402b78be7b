"""MJX tabletop throughput: control steps/s and rendered frames/s vs batch size.

    python benchmarks/env_throughput.py --out DIR [--suite spatial] [--batch-sizes 1,8,64]
                                        [--image-size 64] [--steps 20]

Two modes per batch size, each a jitted ``lax.scan`` of ``--steps`` control steps (20 Hz,
10 physics substeps each) over a vmapped batch of the suite's tasks with random actions:

* ``physics``: control steps/s (env-steps/s) and physics substeps/s;
* ``physics+2cams``: the same plus both cameras rendered every step; frames/s counts
  images (2 per env-step).

Default batch sizes: 1, 8, 32 on CPU; 64 ... 8192 on GPU. Prints a table and writes
``DIR/env_throughput.json``. Compile time is reported separately (first call).
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.envs import scene as sc
from driftjax.envs import tabletop as tt
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def make_run(suite: tt.Suite, steps: int, images: bool):
  def run(task_ids, inits, key):
    states = jax.vmap(suite.reset)(task_ids, inits)

    def body(carry, k):
      st = carry
      a = jax.random.uniform(k, (task_ids.shape[0], 7), minval=-1.0, maxval=1.0)
      st = jax.vmap(suite.step)(st, a)
      if images:
        imgs = jax.vmap(suite.render_cameras)(st)
        # Reduce so the images are computed but not stored for every step.
        return st, jnp.mean(imgs.astype(jnp.float32))
      return st, jnp.mean(st.data.qpos[:, 0])

    st, out = jax.lax.scan(body, states, jax.random.split(key, steps))
    return st.data.qpos, out

  return jax.jit(run)


def bench(suite: tt.Suite, batch: int, steps: int, images: bool, repeats: int) -> dict:
  nt = len(suite.tasks)
  task_ids = jnp.asarray(np.arange(batch) % nt, jnp.int32)
  allinit = suite.all_init_states()
  idx = np.arange(batch)
  inits = {k: jnp.asarray(v[idx % nt, (idx // nt) % v.shape[1]]) for k, v in allinit.items()}
  run = make_run(suite, steps, images)
  t0 = time.perf_counter()
  jax.block_until_ready(run(task_ids, inits, jax.random.key(0)))
  compile_s = time.perf_counter() - t0
  times = []
  for r in range(repeats):
    t0 = time.perf_counter()
    q, _ = run(task_ids, inits, jax.random.key(r + 1))
    jax.block_until_ready(q)
    times.append(time.perf_counter() - t0)
  best = min(times)
  finite = bool(np.isfinite(np.asarray(q)).all())
  steps_s = batch * steps / best
  return {
      "batch": batch, "mode": "physics+2cams" if images else "physics", "steps": steps,
      "seconds": best, "compile_s": compile_s, "control_steps_per_s": steps_s,
      "physics_steps_per_s": steps_s * sc.SUBSTEPS, "frames_per_s": 2 * steps_s if images else 0.0,
      "finite": finite,
  }


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--out", required=True)
  p.add_argument("--suite", default="spatial")
  p.add_argument("--batch-sizes", default=None, help="comma-separated; default depends on the device")
  p.add_argument("--image-size", type=int, default=64)
  p.add_argument("--steps", type=int, default=None, help="control steps per timed scan")
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument("--no-images", action="store_true", help="skip the physics+2cams mode")
  args = p.parse_args(argv)
  out = output_dir(args.out, "env_throughput.json")
  gpu = jax.default_backend() == "gpu"
  if args.batch_sizes:
    sizes = [int(x) for x in args.batch_sizes.split(",")]
  else:
    sizes = [64, 256, 1024, 4096, 8192] if gpu else [1, 8, 32]
  steps = args.steps or (50 if gpu else 5)
  suite = tt.make_suite(args.suite, args.image_size)
  rows = []
  print(f"{'batch':>6} {'mode':>14} {'ctrl steps/s':>13} {'phys steps/s':>13} {'frames/s':>10} {'compile s':>9}")
  for b in sizes:
    for images in ([False] if args.no_images else [False, True]):
      r = bench(suite, b, steps, images, args.repeats)
      rows.append(r)
      print(f"{b:6d} {r['mode']:>14} {r['control_steps_per_s']:13.0f} {r['physics_steps_per_s']:13.0f} "
            f"{r['frames_per_s']:10.0f} {r['compile_s']:9.1f}", flush=True)
  meta = {"suite": args.suite, "image_size": args.image_size, "device": str(jax.devices()[0]),
          "backend": jax.default_backend(), "jax": jax.__version__, "python": platform.python_version(),
          "substeps": sc.SUBSTEPS, "timestep": sc.TIMESTEP}
  with open(out / "env_throughput.json", "w") as f:
    json.dump({"meta": meta, "rows": rows}, f, indent=2)


if __name__ == "__main__":
  main()
