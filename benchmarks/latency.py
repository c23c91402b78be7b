"""Per-chunk inference latency: drifting one-step head vs the flow head at 10 and 1 steps.

Batch 1, jitted and warmed up; each chunk's latency is split into the prefix pass
(SigLIP + backbone over 2 cameras + prompt, KV cache out) and the expert's share (one
drift pass, or K Euler steps over the cached prefix), and also timed end to end through
``sample_actions``. The speedup (flow-10 / drift, end to end) is measured in the same run.
Weights are random (latency does not depend on their values).

GPU (the paper's setting, bf16 compute, 2 cameras at 224^2, H = 10 and 50):
    python benchmarks/latency.py --out results/latency
CPU smoke test (tiny preset):
    python benchmarks/latency.py --quick --out /tmp/latency

Prints a table and writes ``<out>/latency.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from driftjax import models as M
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def _timeit(fn, *args, iters: int, warmup: int) -> dict:
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "min_ms": min(times), "mean_ms": statistics.fmean(times)}


def _observation(cfg: M.ModelConfig, key) -> M.Observation:
    k1, k2 = jax.random.split(key)
    images = jax.random.uniform(k1, (1, cfg.num_cameras, cfg.image_size, cfg.image_size, 3), minval=-1, maxval=1)
    with warnings.catch_warnings():  # tiny's 64 tokens truncate this prompt; latency does not care
        warnings.simplefilter("ignore", UserWarning)
        ids, mask = M.tokenize_prompt("put the bowl on the plate", state=np.zeros(8), max_len=cfg.max_token_len)
    return M.Observation(
        images=images,
        image_mask=jnp.ones((1, cfg.num_cameras), bool),
        tokens=jnp.asarray(ids)[None],
        token_mask=jnp.asarray(mask)[None],
    )


# Timed heads: name -> (parameterization, integration steps). drift is one pass; the
# others are K steps over the cached prefix (meanflow / snapflow jump with K = 1).
METHODS = {
    "drift": ("drift", 1),
    "flow10": ("flow", 10),
    "flow1": ("flow", 1),
    "meanflow1": ("meanflow", 1),
    "snapflow1": ("snapflow", 1),
}
DEFAULT_METHODS = ("drift", "flow10", "flow1")


def bench_config(cfg: M.ModelConfig, *, iters: int, warmup: int, param_dtype: str,
                 methods=DEFAULT_METHODS) -> dict:
    """Median/min/mean ms per chunk at batch 1: the prefix pass, and per method its expert
    share (over a cached prefix) and the end-to-end ``sample_actions`` call."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; choose from {sorted(METHODS)}")
    obs = _observation(cfg, jax.random.key(1))
    noise = jax.random.normal(jax.random.key(2), (1, cfg.action_horizon, cfg.action_dim))
    key = jax.random.key(3)
    prefix = jax.jit(lambda p, o: M.encode_prefix(p, cfg, o))
    out = {}
    params_by_head = {}
    for name in methods:
        head, steps = METHODS[name]
        # meanflow/snapflow carry an extra time MLP; the backbone is the same for all heads.
        family = head if head in ("meanflow", "snapflow") else "drift"
        if family not in params_by_head:
            params = M.init_params(cfg, jax.random.key(0), method=head)
            if param_dtype != "float32":
                # Serving weights: cast once, so each call reads half the bytes (compute dtype
                # is unchanged; the model casts weights at use anyway).
                params = jax.tree.map(lambda x: x.astype(param_dtype), params)
            params_by_head[family] = params
        params = params_by_head[family]
        if "prefix" not in out:  # the backbone is the same for every head: time it once
            out["prefix"] = _timeit(prefix, params, obs, iters=iters, warmup=warmup)
        cache = jax.block_until_ready(prefix(params, obs))
        expert = jax.jit(lambda p, c, n, h=head, k=steps: M.sample_from_cache(p, cfg, c, n, method=h, num_steps=k))
        out[name] = {
            "nfe": steps,
            "expert": _timeit(expert, params, cache, noise, iters=iters, warmup=warmup),
            "total": _timeit(lambda p=params, h=head, k=steps: M.sample_actions(p, cfg, obs, key, method=h, num_steps=k),
                             iters=iters, warmup=warmup),
        }
    if "drift" in out:
        for name in [m for m in methods if m != "drift"]:
            out[f"speedup_{name}_over_drift"] = out[name]["total"]["median_ms"] / out["drift"]["total"]["median_ms"]
        if "flow10" in out:
            out["expert_speedup_flow10_over_drift"] = (
                out["flow10"]["expert"]["median_ms"] / out["drift"]["expert"]["median_ms"]
            )
    out["params"] = M.param_count(cfg, "drift")
    out["prefix_len"] = cfg.prefix_len
    del params_by_head
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output directory for latency.json")
    ap.add_argument("--presets", default="small,pi05")
    ap.add_argument("--horizons", default="10,50")
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    ap.add_argument("--param-dtype", default=None, help="weights dtype while timing (default: the compute dtype)")
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                    help=f"comma-separated heads to time, from {','.join(METHODS)}")
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: tiny preset, float32, H=10, few iters")
    args = ap.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    if args.quick:
        args.presets, args.horizons, args.dtype, args.iters, args.warmup = "tiny", "10", "float32", 3, 1
        args.image_size = M.get_preset("tiny").image_size
    param_dtype = args.param_dtype or args.dtype

    out = output_dir(args.out, "latency.json")
    results = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "dtype": args.dtype,
        "param_dtype": param_dtype,
        "cameras": args.cameras,
        "image_size": args.image_size,
        "batch": 1,
        "iters": args.iters,
        "runs": [],
    }
    header = f"{'preset':8s} {'H':>3s} {'prefix':>8s}" + "".join(f" | {m + ' exp':>14s} {'total':>8s}" for m in methods)
    if "drift" in methods and "flow10" in methods:
        header += f" | {'speedup':>7s}"
    print(f"device={results['device']} dtype={args.dtype} params={param_dtype} (median ms per chunk, batch 1)")
    print(header)
    print("-" * len(header))
    for preset in args.presets.split(","):
        for h in (int(x) for x in args.horizons.split(",")):
            cfg = M.get_preset(
                preset, action_horizon=h, num_cameras=args.cameras, image_size=args.image_size, dtype=args.dtype
            )
            r = bench_config(cfg, iters=args.iters, warmup=args.warmup, param_dtype=param_dtype, methods=methods)
            r.update(preset=preset, horizon=h)
            results["runs"].append(r)
            med = lambda d: d["median_ms"]  # noqa: E731
            line = f"{preset:8s} {h:3d} {med(r['prefix']):8.2f}"
            line += "".join(f" | {med(r[m]['expert']):14.2f} {med(r[m]['total']):8.2f}" for m in methods)
            if "speedup_flow10_over_drift" in r:
                line += f" | {r['speedup_flow10_over_drift']:6.2f}x"
            print(line, flush=True)
            with open(out / "latency.json", "w") as f:
                json.dump(results, f, indent=2)
    print(f"wrote {out / 'latency.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
