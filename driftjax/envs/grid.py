"""Picture grid of every task's first evaluation initial state, per suite.

    python -m driftjax.envs.grid --out docs/images --image-size 128

Writes ``tasks_<suite>.png``: for each task the agent view (left) and the wrist view (right).
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.envs import render as rd
from driftjax.envs import tabletop as tt


def suite_images(name: str, image_size: int) -> tuple[np.ndarray, list[str]]:
  suite = tt.make_suite(name, image_size)
  inits = suite.all_init_states()
  first = jax.tree.map(lambda x: jnp.asarray(x[:, 0]), inits)
  tids = jnp.arange(len(suite.tasks), dtype=jnp.int32)
  fn = jax.jit(jax.vmap(lambda t, i: suite.render_cameras(suite.reset(t, i))))
  imgs = np.asarray(fn(tids, first))  # (T, 2, H, W, 3)
  pairs = np.concatenate([imgs[:, 0], imgs[:, 1]], axis=2)  # side by side
  labels = [f"{i}: {t.name}"[:40] for i, t in enumerate(suite.tasks)]
  return pairs, labels


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__)
  p.add_argument("--out", default="docs/images")
  p.add_argument("--image-size", type=int, default=128)
  p.add_argument("--suite", default="all")
  args = p.parse_args(argv)
  names = tt.SUITE_NAMES if args.suite == "all" else tuple(args.suite.split(","))
  os.makedirs(args.out, exist_ok=True)
  for n in names:
    pairs, labels = suite_images(n, args.image_size)
    path = os.path.join(args.out, f"tasks_{n}.png")
    rd.save_grid(pairs, path, ncols=5, labels=labels)
    print("wrote", path, flush=True)


if __name__ == "__main__":
  main()
