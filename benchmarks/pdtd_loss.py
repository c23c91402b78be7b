"""Time of the jitted pdtd_loss + gradient, vectorised over groups vs a per-group Python loop.

The naive baseline is what one would write first: a Python loop over the drifting groups
(D channels for pdtd, H steps for step), each a jitted call of the single-group loss on that
slice, with the gradients assembled afterwards. Both compute the same loss (checked here).

    python benchmarks/pdtd_loss.py --out runs/bench            # both shapes from the issue
    python benchmarks/pdtd_loss.py --quick                      # tiny smoke run
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.drifting import pdtd_loss
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path

SHAPES = [(32, 8, 50, 32), (256, 8, 10, 32)]


def _vectorised(geometry):
    def f(gen, demo):
        return pdtd_loss(gen, demo, geometry=geometry)[0]

    return jax.jit(jax.value_and_grad(f))


@jax.jit
def _one_group(gen, demo):
    """Loss sum and gradient of one group, given as a (B, G, S, 1) 'chunk' of its coordinates."""

    def f(g):
        loss, _ = pdtd_loss(g, demo, geometry="chunk")
        return loss * g[0, :, ...].size * g.shape[0]  # sum, so groups add up

    return jax.value_and_grad(f)(gen)


def _naive(geometry, gen, demo):
    """Python loop of jitted per-group calls; returns (loss, grad) like the vectorised one."""
    batch, sibs, horizon, dims = gen.shape
    total = batch * sibs * horizon * dims
    grad_parts, loss_sum = [], 0.0
    if geometry == "pdtd":
        for d in range(dims):
            loss_d, grad_d = _one_group(gen[..., d : d + 1], demo[..., d : d + 1])
            loss_sum, grad_parts = loss_sum + loss_d, grad_parts + [grad_d]
        grad = jnp.concatenate(grad_parts, axis=-1)
    elif geometry == "step":
        for h in range(horizon):
            loss_h, grad_h = _one_group(gen[:, :, h : h + 1], demo[:, h : h + 1])
            loss_sum, grad_parts = loss_sum + loss_h, grad_parts + [grad_h]
        grad = jnp.concatenate(grad_parts, axis=2)
    else:
        loss_sum, grad = _one_group(gen, demo)
    return loss_sum / total, grad / total


def _time(fn, repeats):
    jax.block_until_ready(fn())  # compile + warm up
    jax.block_until_ready(fn())
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=None)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--quick", action="store_true", help="tiny shapes, for a smoke test")
    args = parser.parse_args(argv)
    out = None if args.out is None else output_dir(args.out, "pdtd_loss.json")
    shapes = [(4, 4, 5, 3)] if args.quick else SHAPES
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}")

    rows = []
    for shape in shapes:
        key = jax.random.PRNGKey(0)
        gen = jax.random.normal(key, shape)
        demo = jax.random.normal(jax.random.PRNGKey(1), (shape[0], *shape[2:]))
        for geometry in ("pdtd", "chunk", "step"):
            vec = _vectorised(geometry)
            loss_v, _ = vec(gen, demo)
            loss_n, _ = _naive(geometry, gen, demo)
            np.testing.assert_allclose(float(loss_v), float(loss_n), rtol=1e-4)
            t_vec = _time(lambda: vec(gen, demo), args.repeats)
            t_naive = _time(lambda: _naive(geometry, gen, demo), max(3, args.repeats // 4))
            rows.append(
                {
                    "B,G,H,D": list(shape),
                    "geometry": geometry,
                    "vectorised_ms": 1e3 * t_vec,
                    "naive_loop_ms": 1e3 * t_naive,
                    "speedup": t_naive / t_vec,
                }
            )
            r = rows[-1]
            print(
                f"{str(shape):18s} {geometry:6s} vectorised {r['vectorised_ms']:9.3f} ms   "
                f"naive loop {r['naive_loop_ms']:9.3f} ms   speedup {r['speedup']:6.1f}x",
                flush=True,
            )
    if out is not None:
        path = out / "pdtd_loss.json"
        payload = {
            "device": device.device_kind,
            "platform": device.platform,
            "jax": jax.__version__,
            "rows": rows,
        }
        path.write_text(json.dumps(payload, indent=2))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
