"""Scaling of the sharded train step over the devices of one host: data parallel vs FSDP.

The same step as training (``driftjax.train.build_training``: drift PDTD, G=8, AdamW, EMA,
remat, bf16 compute with fp32 params) at a fixed per-device batch on 1, 2, 4, 8 devices:

  * ``dp``:   mesh (n, 1): params and optimizer state replicated, batch split n ways;
  * ``fsdp``: mesh (1, n): every state leaf of at least ``--min-shard-size`` elements split
              over the fsdp axis (``driftjax.sharding``), batch split n ways.

Per configuration: step time (median of ``--steps`` after compile and warm-up), samples/s,
scaling efficiency (samples/s over n x the 1-device samples/s), peak memory per device
(``memory_stats``; None on CPU, where XLA's static ``memory_analysis`` is reported instead),
the state bytes each device holds, and the sharding layout (which leaves are split how).

Correctness: for each n > 1 a reference runs the same first step on ONE device with the
same global batch (n x per-device batch). Its loss, grad norm and a fingerprint of the new
state (per-leaf L2 norms of params, EMA and Adam's moments, which hold the gradient) must
match the sharded runs' within a tolerance (float32: 1e-5 loss / 1e-4 leaves; bfloat16:
1e-2 / 5e-2). If the reference does not fit one device, it falls back to the forward loss.

Each configuration runs in a fresh subprocess (fresh peak-memory counter); the JSON is
rewritten after each, and running the same command again skips what is already in it
(``--fresh`` starts over), so ``--budget-s`` can cut a long sweep into several calls.
Device counts above what exists are skipped with a note.

GPU (all cards of the host):
    python benchmarks/scaling.py --out results/scaling
Does pi05 full fine-tuning (bf16 compute, fp32 params + EMA + AdamW, remat) fit one card?
    python benchmarks/scaling.py --fit-check --out results/scaling
CPU correctness + layout (forced host devices; tiny preset, float32, min shard size 64):
    XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu \\
        python benchmarks/scaling.py --preset tiny --devices 1,2,4,8 --out /tmp/scaling
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from train_throughput import (  # noqa: E402  (shared benchmark helpers, same folder)
    GIB,
    add_sweep_args,
    child_main,
    compiled_memory,
    device_memory,
    environment,
    refuse_other_settings,
    run_child,
    state_bytes_per_device,
    synthetic_batch,
    time_steps,
    timing_summary,
    training_config,
    write_json,
)
from outdir import output_dir  # noqa: E402  (same folder)

TOLERANCE = {"float32": {"loss": 1e-5, "leaf": 1e-4}, "bfloat16": {"loss": 1e-2, "leaf": 5e-2}}


# --------------------------------------------------------------------------------------
# Child: one (mode, n) configuration.


def _fingerprint(state) -> dict[str, float]:
    """Per-leaf float32 L2 norms of params, EMA params and optimizer state (host floats)."""
    import jax
    import jax.numpy as jnp

    tree = {k: state[k] for k in ("params", "ema_params", "opt_state")}
    norms = jax.jit(lambda t: jax.tree.map(
        lambda x: jnp.sqrt(jnp.sum(jnp.square(x.astype(jnp.float32)))) if jnp.issubdtype(x.dtype, jnp.floating)
        else jnp.zeros((), jnp.float32), t))(tree)
    flat = jax.tree_util.tree_flatten_with_path(jax.device_get(norms))[0]
    return {jax.tree_util.keystr(p): float(v) for p, v in flat}


def _layout(parts) -> dict:
    from driftjax import sharding

    params = sharding.describe(parts.state_shardings["params"])
    opt = sharding.describe(parts.state_shardings["opt_state"])
    count = lambda d: {"leaves": len(d), "sharded": sum("fsdp" in v for v in d.values())}  # noqa: E731
    return {"params": params, "params_summary": count(params), "opt_state_summary": count(opt),
            "batch": str(sharding.batch_sharding(parts.state_shardings["step"].mesh).spec)}


def _forward_loss(config, model_config, mesh, batch) -> float:
    """The first step's loss without gradients or optimizer state (reference fallback).

    Mirrors build_training's keys: params from split(key(seed))[0], step key
    fold_in(split(key(seed))[1], 0).
    """
    import jax

    from driftjax import models, objectives

    k_params, k_rng = jax.random.split(jax.random.key(config.seed))
    params = jax.jit(lambda k: models.init_params(model_config, k, method=config.method))(k_params)
    loss_fn = objectives.make_loss(config.method, model_config, geometry=config.drift.geometry,
                                   num_siblings=config.drift.num_siblings, temperatures=tuple(config.drift.temperatures))
    loss, _ = jax.jit(loss_fn)(params, batch, jax.random.fold_in(k_rng, 0))
    return float(loss)


def measure(spec: dict, result: dict) -> dict:
    """One configuration; fills ``result`` as it goes (kept if the step OOMs)."""
    import jax

    from driftjax import sharding, train

    n = spec["n"]
    devices = jax.devices()[:n]
    if len(devices) < n:
        return {"status": "skipped", "note": f"needs {n} devices, have {len(devices)}"}
    batch_size = spec["per_device_batch"] * n if spec["mode"] != "reference" else spec["global_batch"]
    config, model_config = training_config(spec["preset"], method="drift", siblings=spec["siblings"], batch=batch_size,
                                           dtype=spec["dtype"], remat=True, min_shard_size=spec["min_shard_size"])
    mesh = sharding.make_mesh(n if spec["mode"] == "fsdp" else 1, devices=devices)
    parts = train.build_training(config, model_config, mesh)
    result.update(global_batch=batch_size, mesh=dict(mesh.shape), layout=_layout(parts),
                  state_bytes_per_device=state_bytes_per_device(parts.abstract_state))
    host_batch = synthetic_batch(model_config, batch_size)
    batch = sharding.global_batch_from_local(host_batch, mesh)
    state = compiled = None
    try:
        state = parts.init_state()
        t0 = time.perf_counter()
        compiled = parts.step_fn.lower(state, batch).compile()
        result["compile_s"] = time.perf_counter() - t0
        result["compiled_memory"] = compiled_memory(compiled)
        state, metrics = compiled(state, batch)
        jax.block_until_ready((state, metrics))
    except Exception as err:  # noqa: BLE001
        from train_throughput import is_oom

        if spec["mode"] != "reference" or not is_oom(err):
            raise
        # The reference does not fit one device as a full step: compare the loss only.
        del parts, state, compiled
        result["first_step"] = {"loss": _forward_loss(config, model_config, mesh, batch)}
        result["reference_kind"] = "forward loss only (full step OOM on one device)"
        return result
    result["first_step"] = {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}
    result["fingerprint"] = _fingerprint(state)
    result["reference_kind"] = "full step"
    if spec["steps"] > 0:
        state, times, metrics = time_steps(compiled, state, batch, warmup=spec["warmup"], steps=spec["steps"])
        result["step"] = timing_summary(times)
        result["samples_per_s"] = batch_size / result["step"]["median_s"]
    result["memory_per_device"] = device_memory(devices)
    return result


# --------------------------------------------------------------------------------------
# Parent: the sweep, the checks, the table.


def compare(run: dict, ref: dict, dtype: str) -> dict:
    """Loss / grad-norm / per-leaf fingerprint differences of a run against its reference."""
    tol = TOLERANCE[dtype]
    a, b = run["first_step"], ref["first_step"]
    rel = lambda x, y: abs(x - y) / max(abs(y), 1e-12)  # noqa: E731
    out = {"reference": ref.get("key"), "reference_kind": ref.get("reference_kind"), "tolerance": tol,
           "loss": a["loss"], "reference_loss": b["loss"], "loss_rel_diff": rel(a["loss"], b["loss"])}
    ok = out["loss_rel_diff"] <= tol["loss"]
    if "grad_norm" in b:
        out["grad_norm_rel_diff"] = rel(a["grad_norm"], b["grad_norm"])
        ok &= out["grad_norm_rel_diff"] <= tol["leaf"]
    if "fingerprint" in ref:
        fa, fb = run["fingerprint"], ref["fingerprint"]
        scale = max(fb.values()) if fb else 1.0
        # Relative per leaf, floored at 1e-6 of the largest leaf (near-zero leaves are noise).
        diffs = {k: abs(fa[k] - fb[k]) / max(abs(fb[k]), 1e-6 * scale) for k in fb}
        worst = max(diffs, key=diffs.get)
        out["leaves_compared"] = len(diffs)
        out["leaf_max_rel_diff"] = diffs[worst]
        out["leaf_worst"] = worst
        ok &= diffs[worst] <= tol["leaf"]
    out["match"] = bool(ok)
    return out


def _efficiency_base(runs: list[dict], mode: str):
    """The 1-device run; if that failed (e.g. OOM), the same mode's smallest device count."""
    timed = [r for r in runs if r["mode"] != "reference" and r.get("status") == "ok" and "step" in r]
    one = [r for r in timed if r["n"] == 1]
    if one:
        return one[0]
    same = sorted((r for r in timed if r["mode"] == mode), key=lambda r: r["n"])
    return same[0] if same else None


def summarize(runs: list[dict]) -> list[dict]:
    """Per timed run: samples/s, efficiency = (samples/s per device) / (the base's), memory."""
    rows = []
    for r in runs:
        if r["mode"] == "reference" or r.get("status") != "ok" or "step" not in r:
            continue
        base = _efficiency_base(runs, r["mode"])
        mem = r.get("memory_per_device") or []
        peaks = [m["peak_bytes_in_use"] for m in mem if m and "peak_bytes_in_use" in m]
        row = {"key": r["key"], "mode": r["mode"], "n": r["n"], "global_batch": r["global_batch"],
               "step_median_s": r["step"]["median_s"], "samples_per_s": r["samples_per_s"],
               "efficiency": (r["samples_per_s"] / r["n"]) / (base["samples_per_s"] / base["n"]) if base else None,
               "efficiency_base": base["key"] if base else None,
               "peak_bytes_max_device": max(peaks) if peaks else None,
               "state_bytes_per_device": r["state_bytes_per_device"]["total"],
               "xla_temp_bytes": (r.get("compiled_memory") or {}).get("temp_size_in_bytes"),
               "check": (r.get("check") or {}).get("match")}
        rows.append(row)
    return rows


def print_table(rows, backend: str) -> None:
    print(f"\n{'mode':5s} {'n':>2s} {'B':>4s} {'step ms':>9s} {'samples/s':>10s} {'eff':>6s} {'peak GiB/dev':>12s} "
          f"{'state GiB/dev':>13s} {'loss == 1-dev':>13s}")
    for r in rows:
        peak = "-" if r["peak_bytes_max_device"] is None else f"{r['peak_bytes_max_device'] / GIB:.2f}"
        eff = "-" if r["efficiency"] is None else f"{r['efficiency'] * 100:.0f}%"
        check = {True: "yes", False: "NO", None: "(baseline)" if r["n"] == 1 else "-"}[r["check"]]
        print(f"{r['mode']:5s} {r['n']:2d} {r['global_batch']:4d} {r['step_median_s'] * 1e3:9.1f} "
              f"{r['samples_per_s']:10.2f} {eff:>6s} {peak:>12s} {r['state_bytes_per_device'] / GIB:13.3f} {check:>13s}")
    if backend == "cpu":
        print("(CPU host devices share the same cores: times show correctness runs, not scaling)")


def fit_check(args, results, path, t_start) -> int:
    """pi05 full fine-tuning on ONE device at per-device batch 1..4: fits or OOM."""
    rows = results.setdefault("fit_check", [])
    for b in [int(x) for x in args.fit_batches.split(",")]:
        mine = [row for row in rows if row["preset"] == args.preset and row["status"] in ("ok", "oom")]
        if any(row["status"] == "oom" and row["per_device_batch"] <= b for row in mine):
            break  # a smaller batch already did not fit
        if any(row["per_device_batch"] == b for row in mine):
            continue
        left = args.budget_s - (time.perf_counter() - t_start)
        if left < 30:
            results["notes"].append(f"fit check: budget exhausted before batch {b}")
            break
        spec = {"preset": args.preset, "dtype": args.dtype, "siblings": args.siblings, "per_device_batch": b, "n": 1,
                "mode": "dp", "steps": 2, "warmup": 0, "min_shard_size": args.min_shard_size}
        print(f"fit check {args.preset} batch {b} ...", end=" ", flush=True)
        r = run_child(__file__, spec, min(args.config_timeout_s, left))
        mem = (r.get("memory_per_device") or r.get("memory") or [None])[0]
        row = {"preset": args.preset, "per_device_batch": b, "status": r["status"],
               "fits": r["status"] == "ok",
               "peak_bytes": (mem or {}).get("peak_bytes_in_use"), "bytes_limit": (mem or {}).get("bytes_limit"),
               "state_bytes": (r.get("state_bytes_per_device") or {}).get("total"),
               # XLA's own estimate, there even when the step then OOMs: state + temporaries.
               "xla_temp_bytes": (r.get("compiled_memory") or {}).get("temp_size_in_bytes"),
               "compile_s": r.get("compile_s"),
               "step_median_s": (r.get("step") or {}).get("median_s"), "error": r.get("error", "")[:500]}
        rows.append(row)
        write_json(path, results)
        peak = "-" if row["peak_bytes"] is None else f"{row['peak_bytes'] / GIB:.2f} GiB"
        print(f"{r['status']}, peak {peak}", flush=True)
        if r["status"] != "ok":
            break  # a larger batch will not fit either
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="output directory for scaling.json (required)")
    ap.add_argument("--preset", default="pi05")
    ap.add_argument("--per-device-batch", type=int, default=4)
    ap.add_argument("--devices", default="1,2,4,8")
    ap.add_argument("--modes", default="dp,fsdp")
    ap.add_argument("--siblings", type=int, default=8)
    ap.add_argument("--dtype", default=None, choices=["bfloat16", "float32"],
                    help="compute dtype (default bfloat16; float32 for the tiny preset, for a tight check)")
    ap.add_argument("--min-shard-size", type=int, default=None,
                    help="fsdp: leaves with fewer elements stay replicated (default: the config's 2**18; 64 for tiny)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--no-check", action="store_true", help="skip the 1-device reference runs")
    ap.add_argument("--fit-check", action="store_true", help="only: does one step fit one device at batch 1..4")
    ap.add_argument("--fit-batches", default="1,2,3,4")
    add_sweep_args(ap, "run")
    args = ap.parse_args(argv)
    if args.child:
        return child_main(args.child, measure)
    if not args.out:
        ap.error("--out is required")
    args.dtype = args.dtype or ("float32" if args.preset == "tiny" else "bfloat16")
    if args.min_shard_size is None and args.preset == "tiny":
        args.min_shard_size = 64  # tiny's leaves are all below the 2**18 default
    modes = args.modes.split(",")
    if set(modes) - {"dp", "fsdp"}:
        ap.error("--modes takes dp and/or fsdp")
    t_start = time.perf_counter()
    name = "fit_check.json" if args.fit_check else "scaling.json"
    path = os.path.join(output_dir(args.out, name), name)
    env = environment()
    previous = None
    if os.path.exists(path) and not args.fresh:
        with open(path) as f:
            previous = json.load(f)
        refuse_other_settings(ap, path, previous.get("settings", {}),
                              {"preset": args.preset, "dtype": args.dtype, "per_device_batch": args.per_device_batch})
    results = {"benchmark": "fit_check" if args.fit_check else "scaling", "environment": env,
               "settings": {"preset": args.preset, "dtype": args.dtype, "siblings": args.siblings,
                            "per_device_batch": args.per_device_batch, "min_shard_size": args.min_shard_size,
                            "steps": args.steps, "warmup": args.warmup, "remat": True, "param_dtype": "float32",
                            "base_config": "configs/libero.py"},
               "runs": [], "notes": []}
    if previous is not None:
        results["runs"], results["notes"] = previous.get("runs", []), previous.get("notes", [])
        results["fit_check"] = previous.get("fit_check", [])
        print(f"continuing {path}: {len(results['runs'])} runs already there (--fresh starts over)")
    if env.get("backend") == "cpu" and not results["notes"]:
        results["notes"].append("CPU host-platform devices: correctness and sharding layout, not speed")
    print(f"device={env.get('device')} x{env.get('device_count')} backend={env.get('backend')} preset={args.preset} "
          f"dtype={args.dtype} G={args.siblings} per-device batch={args.per_device_batch}", flush=True)
    if args.fit_check:
        return fit_check(args, results, path, t_start)

    counts = [int(x) for x in args.devices.split(",")]
    available = int(env.get("device_count", 1))
    jobs = []  # (mode, n); n=1 is one baseline (dp and fsdp are the same 1x1 mesh)
    for n in counts:
        if n > available:
            results["notes"].append(f"n={n} skipped: only {available} devices")
            continue
        if n == 1:
            jobs.append(("dp", 1))
            continue
        if not args.no_check:
            jobs.append(("reference", n))
        jobs += [(m, n) for m in modes]
    done = {r["key"]: r for r in results["runs"] if r.get("status") in ("ok", "oom", "skipped")}
    refs: dict[int, dict] = {r["global_batch"] // args.per_device_batch: r for r in done.values()
                             if r["mode"] == "reference"}
    for mode, n in jobs:
        key = f"{mode}/n{n}" if mode != "reference" else f"reference/B{args.per_device_batch * n}"
        if key in done:
            continue
        left = args.budget_s - (time.perf_counter() - t_start)
        if left < 30:
            results["notes"].append(f"budget exhausted before {mode} n={n}; rerun with --devices to cover the rest")
            break
        spec = {"preset": args.preset, "dtype": args.dtype, "siblings": args.siblings,
                "per_device_batch": args.per_device_batch, "n": n if mode != "reference" else 1, "mode": mode,
                "global_batch": args.per_device_batch * n, "steps": 0 if mode == "reference" else args.steps,
                "warmup": args.warmup, "min_shard_size": args.min_shard_size}
        print(f"{key} ...", end=" ", flush=True)
        r = run_child(__file__, spec, min(args.config_timeout_s, left))
        r.update(spec, key=key, n=n if mode != "reference" else 1)
        if mode == "reference":
            refs[n] = r
        elif n > 1 and refs.get(n, {}).get("status") == "ok":
            r["check"] = compare(r, refs[n], args.dtype)
        results["runs"].append(r)
        write_json(path, results)
        if r["status"] != "ok":
            print(r["status"], (r.get("error") or r.get("note") or r.get("stderr_tail") or "")[:300], flush=True)
        elif mode == "reference":
            print(f"loss {r['first_step']['loss']:.6f} ({r['reference_kind']})", flush=True)
        else:
            c = r.get("check")
            tail = "" if c is None else f", matches 1-device: {c['match']} (loss rel diff {c['loss_rel_diff']:.1e})"
            print(f"{r['step']['median_s'] * 1e3:.1f} ms/step, {r['samples_per_s']:.1f} samples/s{tail}", flush=True)
    results["summary"] = summarize(results["runs"])
    checks = [r["check"]["match"] for r in results["runs"] if "check" in r]
    results["sharded_equals_single_device"] = (
        all(checks) if checks else None
    )
    results["statement"] = (
        "no multi-device run was checked" if not checks else
        f"{sum(checks)} of {len(checks)} sharded runs match the single-device step on the same global batch "
        f"(tolerance {TOLERANCE[args.dtype]})"
    )
    write_json(path, results)
    print_table(results["summary"], env.get("backend", ""))
    print(results["statement"])
    for note in results["notes"]:
        print("note:", note)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
