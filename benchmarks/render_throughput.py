"""Rendered images per second of driftjax.envs.render vs batch size and resolution.

The scene is a tabletop of 12 primitive geoms (floor plane, table, cubes, spheres, capsules,
an ellipsoid, a cylinder) seen by one camera, with a different object layout in every
environment of the batch. One "image" is one camera's RGB frame of one environment.

  python benchmarks/render_throughput.py --mode cpu --out /tmp/render_bench   # ~5 min, 2 cores
  python benchmarks/render_throughput.py --mode gpu --compare-mjx-ray --out $OUT/render

With --compare-mjx-ray it also times depth images from `mjx.ray` vmapped over pixels against
this caster's depth (`cast_camera`), the measurement behind choosing our own ray caster.
Writes DIR/render_throughput_<mode>.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from driftjax.envs import render as R
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path

SCENE_XML = """
<mujoco>
  <asset><material name="wood" rgba="0.55 0.4 0.25 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.6 0.6 0.62 1"/>
    <geom name="table" type="box" size="0.5 0.4 0.02" pos="0 0 0.4" material="wood"/>
    <camera name="agentview" pos="0 -0.9 1.05" xyaxes="1 0 0 0 0.6 0.8" fovy="55"/>
    {objects}
  </worldbody>
</mujoco>
"""

# (type, size, rgba): ten movable objects on the table, 12 geoms with floor and table.
OBJECTS = [
    ("box", "0.025 0.025 0.025", "0.9 0.15 0.1 1"),
    ("box", "0.03 0.03 0.03", "0.1 0.7 0.2 1"),
    ("box", "0.02 0.02 0.02", "0.15 0.3 0.9 1"),
    ("box", "0.08 0.08 0.005", "0.9 0.9 0.85 1"),
    ("sphere", "0.03", "0.95 0.8 0.1 1"),
    ("sphere", "0.025", "0.8 0.2 0.8 1"),
    ("capsule", "0.015 0.04", "0.1 0.8 0.8 1"),
    ("capsule", "0.02 0.03", "0.9 0.5 0.1 1"),
    ("ellipsoid", "0.05 0.03 0.02", "0.5 0.9 0.3 1"),
    ("cylinder", "0.03 0.03", "0.6 0.3 0.9 1"),
]


def build_scene() -> mujoco.MjModel:
  bodies = []
  for i, (gtype, size, rgba) in enumerate(OBJECTS):
    bodies.append(
        f'<body name="obj{i}" pos="0 0 0.5"><freejoint/>'
        f'<geom type="{gtype}" size="{size}" rgba="{rgba}" contype="0" conaffinity="0"/></body>')
  return mujoco.MjModel.from_xml_string(SCENE_XML.format(objects="\n    ".join(bodies)))


def batch_of_layouts(m: mujoco.MjModel, batch: int, seed: int = 0, distinct: int = 64):
  """A batch of mjx.Data: `distinct` random object layouts on the table, tiled to `batch`."""
  rng = np.random.default_rng(seed)
  datas = []
  for _ in range(min(batch, distinct)):
    d = mujoco.MjData(m)
    for i in range(len(OBJECTS)):
      q = d.qpos[7 * i: 7 * i + 7]
      q[0:2] = rng.uniform([-0.4, -0.3], [0.4, 0.3])
      q[2] = 0.47
      q[3:7] = rng.normal(size=4)
      q[3:7] /= np.linalg.norm(q[3:7])
    mujoco.mj_kinematics(m, d)
    mujoco.mj_camlight(m, d)
    datas.append(mjx.put_data(m, d))
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *datas)
  reps = -(-batch // len(datas))
  return jax.tree.map(lambda x: jnp.concatenate([x] * reps)[:batch], stacked)


def time_fn(fn, *args, min_time: float, max_iters: int = 50):
  """(compile seconds, seconds per call) of a jitted fn, timed over >= min_time."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(fn(*args))  # warm-up
  iters, t0 = 0, time.perf_counter()
  while True:
    jax.block_until_ready(fn(*args))
    iters += 1
    elapsed = time.perf_counter() - t0
    if elapsed >= min_time or iters >= max_iters:
      return compile_s, elapsed / iters


def bench_render(mx, m, resolutions, batches, shadows_opts, max_pixels, min_time):
  rows = []
  for res in resolutions:
    for shadows in shadows_opts:
      style = R.RenderStyle(shadows=shadows)
      fn = jax.jit(jax.vmap(lambda d: R.render(mx, d, 0, res, res, style=style)))
      for b in batches:
        row = dict(resolution=res, batch=b, shadows=shadows)
        if b * res * res > max_pixels:
          row["skipped"] = f"batch x pixels > --max-pixels {max_pixels:.3g}"
          rows.append(row)
          continue
        try:
          data = batch_of_layouts(m, b)
          compile_s, per_call = time_fn(fn, data, min_time=min_time)
          row.update(images_per_s=b / per_call, ms_per_batch=1e3 * per_call,
                     compile_s=compile_s)
        except Exception as e:  # pylint: disable=broad-except
          # An out-of-memory at the largest shapes is a result to record, not a crash.
          row["error"] = f"{type(e).__name__}: {str(e)[:200]}"
        print(_fmt(row), flush=True)
        rows.append(row)
  return rows


def bench_mjx_ray(mx, m, res, batch, min_time):
  """Depth images/s: mjx.ray vmapped over pixels vs cast_camera (cylinder excluded)."""
  cyl = np.nonzero(np.asarray(mx.geom_type) == int(mujoco.mjtGeom.mjGEOM_CYLINDER))[0]
  # mjx.ray has no cylinder routine (it skips them): exclude it from ours too.
  ids = tuple(int(i) for i in range(m.ngeom) if i not in set(cyl.tolist()))
  data = batch_of_layouts(m, batch)

  def ours(d):
    return R.cast_camera(mx, d, 0, res, res, geom_groups=None, geom_ids=ids).dist

  def with_mjx_ray(d):
    origin, dirs = R.camera_rays(mx, d, 0, res, res)
    dist, _ = jax.vmap(lambda v: mjx.ray(mx, d, origin, v))(dirs.reshape(-1, 3))
    return dist.reshape(res, res)

  out = dict(resolution=res, batch=batch)
  for name, f in (("driftjax_cast_camera", ours), ("mjx_ray", with_mjx_ray)):
    fn = jax.jit(jax.vmap(f))
    compile_s, per_call = time_fn(fn, data, min_time=min_time)
    out[name] = dict(depth_images_per_s=batch / per_call, compile_s=compile_s)
    print(f"depth {res}x{res} batch {batch} {name:22s} {batch / per_call:12.1f} images/s",
          flush=True)
  # The two must agree where both hit (mjx.ray returns -1 for a miss, ours inf).
  a = np.asarray(jax.jit(jax.vmap(ours))(data))
  b = np.asarray(jax.jit(jax.vmap(with_mjx_ray))(data))
  b = np.where(b < 0, np.inf, b)
  both = np.isfinite(a) & np.isfinite(b)
  out["fraction_pixels_agreeing"] = float(
      np.mean((np.isfinite(a) == np.isfinite(b)) & (~both | (np.abs(a - b) < 1e-3))))
  return out


def _fmt(row):
  head = f"{row['resolution']:4d}x{row['resolution']:<4d} batch {row['batch']:6d} " \
         f"shadows {str(row['shadows']):5s}"
  if "images_per_s" in row:
    return (f"{head} {row['images_per_s']:12.1f} images/s {row['ms_per_batch']:10.2f} ms/batch"
            f"  (compile {row['compile_s']:.1f} s)")
  return f"{head} {row.get('error') or row.get('skipped')}"


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--out", required=True, help="directory for the JSON result")
  p.add_argument("--mode", choices=("cpu", "gpu"), default="cpu")
  p.add_argument("--resolutions", type=int, nargs="+", default=(64, 128, 224))
  p.add_argument("--batches", type=int, nargs="+", default=None,
                 help="default: 1 16 on cpu, 64 256 1024 4096 on gpu")
  p.add_argument("--shadows", choices=("on", "off", "both"), default="both")
  p.add_argument("--max-pixels", type=float, default=None,
                 help="skip batch x height x width above this (default 2e6 cpu, 1.1e8 gpu)")
  p.add_argument("--min-time", type=float, default=None, help="seconds timed per point")
  p.add_argument("--compare-mjx-ray", action="store_true",
                 help="also time depth from mjx.ray vs ours (default on in cpu mode)")
  args = p.parse_args(argv)
  out = output_dir(args.out, f"render_throughput_{args.mode}.json")

  cpu = args.mode == "cpu"
  if not cpu and jax.default_backend() != "gpu":
    raise SystemExit(f"--mode gpu but JAX's default backend is {jax.default_backend()}")
  batches = args.batches or ((1, 16) if cpu else (64, 256, 1024, 4096))
  max_pixels = args.max_pixels or (2e6 if cpu else 1.1e8)
  min_time = args.min_time or (1.0 if cpu else 2.0)
  shadows_opts = {"on": (True,), "off": (False,), "both": (True, False)}[args.shadows]

  m = build_scene()
  mx = mjx.put_model(m)
  result = dict(
      benchmark="render_throughput", mode=args.mode, device=str(jax.devices()[0]),
      device_kind=jax.devices()[0].device_kind, backend=jax.default_backend(),
      jax=jax.__version__, mujoco=mujoco.__version__, python=platform.python_version(),
      cpu_count=os.cpu_count(), ngeom=m.ngeom, cameras_per_image=1,
      rows=bench_render(mx, m, args.resolutions, batches, shadows_opts, max_pixels, min_time),
  )
  if cpu or args.compare_mjx_ray:
    result["mjx_ray_vs_ours"] = bench_mjx_ray(mx, m, 64, 8 if cpu else 256, min_time)

  path = out / f"render_throughput_{args.mode}.json"
  with open(path, "w") as f:
    json.dump(result, f, indent=2)
  print(f"\n{result['device_kind']} ({result['backend']}), {m.ngeom} geoms, one camera")
  print(f"{'res':>9s} {'batch':>7s} {'shadows':>8s} {'images/s':>12s} {'ms/batch':>10s}")
  for row in result["rows"]:
    if "images_per_s" in row:
      print(f"{row['resolution']:4d}x{row['resolution']:<4d} {row['batch']:7d} "
            f"{str(row['shadows']):>8s} {row['images_per_s']:12.1f} {row['ms_per_batch']:10.2f}")
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
