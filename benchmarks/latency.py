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
import os
import platform
import statistics
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from driftjax import models as M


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


def bench_config(cfg: M.ModelConfig, *, iters: int, warmup: int, param_dtype: str) -> dict:
    params = M.init_params(cfg, jax.random.key(0), method="drift")
    if param_dtype != "float32":
        # Serving weights: cast once, so each call reads half the bytes (compute dtype is
        # unchanged; the model casts weights at use anyway).
        params = jax.tree.map(lambda x: x.astype(param_dtype), params)
    obs = _observation(cfg, jax.random.key(1))
    noise = jax.random.normal(jax.random.key(2), (1, cfg.action_horizon, cfg.action_dim))
    key = jax.random.key(3)

    prefix = jax.jit(lambda p, o: M.encode_prefix(p, cfg, o))
    cache = jax.block_until_ready(prefix(params, obs))
    expert = {
        "drift": jax.jit(lambda p, c, n: M.generate_chunk(p, cfg, c, n)),
        "flow10": jax.jit(lambda p, c, n: M.sample_from_cache(p, cfg, c, n, method="flow", num_steps=10)),
        "flow1": jax.jit(lambda p, c, n: M.sample_from_cache(p, cfg, c, n, method="flow", num_steps=1)),
    }
    e2e = {
        "drift": lambda: M.sample_actions(params, cfg, obs, key, method="drift", num_steps=1),
        "flow10": lambda: M.sample_actions(params, cfg, obs, key, method="flow", num_steps=10),
        "flow1": lambda: M.sample_actions(params, cfg, obs, key, method="flow", num_steps=1),
    }
    out = {"prefix": _timeit(prefix, params, obs, iters=iters, warmup=warmup)}
    for name in ("drift", "flow10", "flow1"):
        out[name] = {
            "expert": _timeit(expert[name], params, cache, noise, iters=iters, warmup=warmup),
            "total": _timeit(e2e[name], iters=iters, warmup=warmup),
        }
    out["speedup_flow10_over_drift"] = out["flow10"]["total"]["median_ms"] / out["drift"]["total"]["median_ms"]
    out["speedup_flow1_over_drift"] = out["flow1"]["total"]["median_ms"] / out["drift"]["total"]["median_ms"]
    out["expert_speedup_flow10_over_drift"] = (
        out["flow10"]["expert"]["median_ms"] / out["drift"]["expert"]["median_ms"]
    )
    counts = M.param_count(cfg, "drift")
    out["params"] = counts
    out["prefix_len"] = cfg.prefix_len
    del params, cache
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
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: tiny preset, float32, H=10, few iters")
    args = ap.parse_args(argv)
    if args.quick:
        args.presets, args.horizons, args.dtype, args.iters, args.warmup = "tiny", "10", "float32", 3, 1
        args.image_size = M.get_preset("tiny").image_size
    param_dtype = args.param_dtype or args.dtype

    os.makedirs(args.out, exist_ok=True)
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
    header = f"{'preset':8s} {'H':>3s} {'prefix':>8s} | {'drift exp':>9s} {'total':>8s} | {'flow10 exp':>10s} {'total':>8s} | {'flow1 exp':>9s} {'total':>8s} | {'speedup':>7s}"
    print(f"device={results['device']} dtype={args.dtype} params={param_dtype} (median ms per chunk, batch 1)")
    print(header)
    print("-" * len(header))
    for preset in args.presets.split(","):
        for h in (int(x) for x in args.horizons.split(",")):
            cfg = M.get_preset(
                preset, action_horizon=h, num_cameras=args.cameras, image_size=args.image_size, dtype=args.dtype
            )
            r = bench_config(cfg, iters=args.iters, warmup=args.warmup, param_dtype=param_dtype)
            r.update(preset=preset, horizon=h)
            results["runs"].append(r)
            med = lambda d: d["median_ms"]  # noqa: E731
            print(
                f"{preset:8s} {h:3d} {med(r['prefix']):8.2f} | {med(r['drift']['expert']):9.2f} {med(r['drift']['total']):8.2f} | "
                f"{med(r['flow10']['expert']):10.2f} {med(r['flow10']['total']):8.2f} | {med(r['flow1']['expert']):9.2f} "
                f"{med(r['flow1']['total']):8.2f} | {r['speedup_flow10_over_drift']:6.2f}x",
                flush=True,
            )
            with open(os.path.join(args.out, "latency.json"), "w") as f:
                json.dump(results, f, indent=2)
    print(f"wrote {os.path.join(args.out, 'latency.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
