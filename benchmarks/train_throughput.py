"""Training cost of the sibling count G: step time and peak device memory, drift vs flow.

The paper (Sec. V, Fig. efficiency): going from G=2 to G=8 siblings costs +3.78% training
time and +9.54% peak memory, because the prefix (SigLIP + Gemma backbone) is encoded once
per condition and only the action expert runs G times. This script measures the same
ratios for driftjax's real train step (``driftjax.train.build_training``: AdamW, EMA,
grad clip, bf16 compute with fp32 params, remat), on one device, at a fixed batch:

  * drift (PDTD) with G in {1, 2, 4, 8, 16}, and the flow objective (pi0.5) as reference;
  * presets ``small`` and the largest that fits one GPU (``pi05``; if its batch OOMs the
    batch is halved until a step fits, and every OOM is recorded).

Each (preset, objective, G, batch) runs in a fresh subprocess, because JAX cannot reset a
device's peak-memory counter: its ``peak_bytes_in_use`` is that configuration's peak.
Step time is the median over ``--steps`` timed steps after compile and ``--warmup`` steps.
G=1 is timed through ``objectives.drift_loss`` directly: ``make_loss`` rejects G < 2
(one sibling has no repulsion, so it is not a usable training setting), but its cost is
the natural baseline of the G curve.

GPU (one card):
    python benchmarks/train_throughput.py --out results/train_throughput
CPU smoke test (tiny preset, float32, 2 steps):
    python benchmarks/train_throughput.py --quick --out /tmp/train_throughput

Writes ``<out>/train_throughput.json`` after every configuration (a timeout keeps what was
measured); running the same command again skips the configurations already in that file
(``--fresh`` starts over). ``--budget-s`` bounds the whole run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import types

import numpy as np

from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path

HERE = os.path.dirname(os.path.abspath(__file__))
GIB = 2**30
DEFAULT_MEM_FRACTION = "0.95"  # of the card for JAX's pool: "does it fit" means the whole card


# --------------------------------------------------------------------------------------
# Pieces shared with benchmarks/scaling.py (imported there).


def synthetic_batch(model_config, batch_size: int, seed: int = 0) -> dict:
    """A model batch (numpy) with the training step's layout, no dataset needed.

    Random images in [-1, 1], random token ids with a random valid prefix, normal actions
    (B, H, 32) with 7 valid dims, one sample's chunk cut short (exercises PDTD's masks).
    """
    from driftjax import models

    rng = np.random.default_rng(seed)
    s, n, length = model_config.image_size, model_config.num_cameras, model_config.max_token_len
    h, a = model_config.action_horizon, model_config.action_dim
    obs = models.Observation(
        images=rng.uniform(-1, 1, (batch_size, n, s, s, 3)).astype(np.float32),
        image_mask=np.ones((batch_size, n), bool),
        tokens=rng.integers(1, min(200, model_config.vocab_size), (batch_size, length)).astype(np.int32),
        token_mask=np.arange(length)[None] < rng.integers(min(5, length), length + 1, (batch_size, 1)),
    )
    step_mask = np.ones((batch_size, h), bool)
    step_mask[0, h // 2 :] = False
    return {
        "obs": obs,
        "actions": rng.normal(size=(batch_size, h, a)).astype(np.float32),
        "dim_mask": np.arange(a)[None].repeat(batch_size, 0) < 7,
        "step_mask": step_mask,
    }


def training_config(preset: str, *, method: str, siblings: int, batch: int, dtype: str, remat: bool = True,
                    image_size: int = 0, min_shard_size: int | None = None, extra: tuple[str, ...] = ()):
    """The LIBERO recipe's config (configs/libero.py) with the preset, objective, G, batch,
    and camera size in pixels (0: the preset's own)."""
    from driftjax import configlib, train

    args = [
        "--config", "libero",
        "--config.data.path=/unused",
        f"--config.model.preset={preset}",
        f"--config.model.dtype={dtype}",
        "--config.model.max_token_len=0",  # the preset's own text length
        f"--config.method={method}",
        f"--config.drift.num_siblings={max(siblings, 2)}",
        f"--config.train.batch_size={batch}",
        *extra,
    ]
    if image_size:
        args.append(f"--config.model.image_size={image_size}")
    if min_shard_size is not None:
        args.append(f"--config.train.min_shard_size={min_shard_size}")
    config, _ = configlib.parse_config_args(args)
    model_config = train.model_config_from(config).replace(remat=remat)
    return config, model_config


@contextlib.contextmanager
def allow_one_sibling(siblings: int):
    """For G=1 only: `build_training` gets a `make_loss` without the G >= 2 guard.

    The loss is `objectives.drift_loss` with num_siblings=1, i.e. the same computation a
    G=1 run would do; everything else (optimizer, EMA, sharding, donation) is unchanged.
    """
    from driftjax import objectives, train
    from driftjax.objectives import common

    if siblings >= 2:
        yield
        return

    def make_loss(method, config, *, geometry, num_siblings, temperatures, freeze_backbone=False, **_):
        assert method == "drift" and not freeze_backbone

        def loss_fn(params, batch, key):
            common.check_batch(config, batch)
            return objectives.drift_loss(params, config, batch, key, geometry=geometry, num_siblings=siblings,
                                         temperatures=temperatures)

        return loss_fn

    shim = types.SimpleNamespace(**{k: getattr(objectives, k) for k in dir(objectives) if not k.startswith("__")})
    shim.make_loss = make_loss
    saved = train.objectives
    train.objectives = shim
    try:
        yield
    finally:
        train.objectives = saved


def is_oom(err: BaseException) -> bool:
    text = f"{type(err).__name__}: {err}"
    return any(s in text for s in ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "OOM"))


def device_memory(devices) -> list[dict | None]:
    """Per device: peak / in-use / limit bytes from ``memory_stats()`` (None on CPU)."""
    out = []
    for d in devices:
        stats = d.memory_stats()
        if not stats:
            out.append(None)
            continue
        out.append({k: int(stats[k]) for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats})
    return out


def compiled_memory(compiled) -> dict | None:
    """XLA's static memory analysis of a compiled step (bytes per device; also on CPU)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes",
            "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def state_bytes_per_device(abstract_state) -> dict[str, int]:
    """Bytes of each state group held by one device, from the leaves' shardings."""
    import jax

    out = {}
    for group, tree in abstract_state.items():
        total = 0
        for leaf in jax.tree.leaves(tree):
            shape = leaf.sharding.shard_shape(leaf.shape) if leaf.sharding is not None else leaf.shape
            total += int(np.prod(shape, dtype=np.int64)) * np.dtype(leaf.dtype).itemsize
        out[group] = total
    out["total"] = sum(out.values())
    return out


def time_steps(step, state, batch, *, warmup: int, steps: int):
    """Runs warmup then timed steps; returns (state, per-step seconds, last metrics)."""
    import jax

    metrics = None
    for _ in range(warmup):
        state, metrics = step(state, batch)
    jax.block_until_ready((state, metrics))
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = step(state, batch)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t0)
    return state, times, metrics


def timing_summary(times: list[float]) -> dict:
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "mean_s": statistics.fmean(times),
        "max_s": max(times),
        "n": len(times),
    }


def run_child(script: str, spec: dict, timeout_s: float) -> dict:
    """Runs ``script --child SPEC`` in a fresh process; returns its result dict.

    The child writes its result to a file (not stdout, which JAX may litter). A timeout or
    a crash without a result (e.g. the process killed for host memory) is reported too.
    """
    env = dict(os.environ)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", DEFAULT_MEM_FRACTION)
    with tempfile.TemporaryDirectory() as tmp:
        result_path = os.path.join(tmp, "result.json")
        spec = dict(spec, result_path=result_path)
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([sys.executable, script, "--child", json.dumps(spec)], env=env, capture_output=True,
                                  text=True, timeout=max(timeout_s, 1))
        except subprocess.TimeoutExpired as err:
            tail = (err.stderr or b"")[-2000:]
            tail = tail.decode(errors="replace") if isinstance(tail, bytes) else tail
            return {"status": "timeout", "wall_s": time.perf_counter() - t0, "stderr_tail": tail}
        wall = time.perf_counter() - t0
        if os.path.exists(result_path):
            with open(result_path) as f:
                result = json.load(f)
        else:
            result = {"status": "crashed", "returncode": proc.returncode, "stderr_tail": proc.stderr[-3000:]}
    result["wall_s"] = wall
    return result


def add_sweep_args(ap: argparse.ArgumentParser, what: str) -> None:
    """The arguments every subprocess sweep takes: time bounds, --fresh, the hidden --child."""
    ap.add_argument("--budget-s", type=float, default=560.0, help=f"wall-clock budget of the whole {what}")
    ap.add_argument("--config-timeout-s", type=float, default=400.0, help="per-configuration limit")
    ap.add_argument("--fresh", action="store_true", help="ignore results already in the output file")
    ap.add_argument("--child", help=argparse.SUPPRESS)


def refuse_other_settings(ap: argparse.ArgumentParser, path: str, recorded: dict, wanted: dict,
                          assumed: dict | None = None) -> None:
    """Stops the sweep (``ap.error``) when the results file ``path`` was measured under other
    ``wanted`` settings than this run's: continuing it would skip its configurations as done
    and report their figures as this run's. ``assumed`` gives the value of a setting that
    files written before it existed lack."""
    theirs = {k: {**(assumed or {}), **recorded}.get(k) for k in wanted}
    if theirs != wanted:
        ap.error(f"{path} was measured with {theirs}, not {wanted}: pass another --out, or --fresh")


def child_main(spec_json: str, body) -> int:
    """Child side: ``body(spec, result) -> dict`` fills ``result`` as it goes; OOM and other
    errors become results (with what was measured before them), not crashes."""
    spec = json.loads(spec_json)
    from driftjax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    partial: dict = {}
    try:
        result = body(spec, partial)
        result.setdefault("status", "ok")
    except Exception as err:  # noqa: BLE001 - reported to the parent
        import jax

        result = {
            **partial,
            "status": "oom" if is_oom(err) else "error",
            "error": f"{type(err).__name__}: {str(err)[:1500]}",
            "memory": device_memory(jax.local_devices()[:1]),
        }
        if result["status"] == "error":
            result["traceback"] = traceback.format_exc()[-3000:]
    with open(spec["result_path"], "w") as f:
        json.dump(result, f)
    return 0


def environment() -> dict:
    """Platform facts for the JSON header (the parent does not touch the accelerator)."""
    out = {"python": platform.python_version(), "host": platform.node(),
           "XLA_PYTHON_CLIENT_MEM_FRACTION": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", DEFAULT_MEM_FRACTION),
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")}
    probe = subprocess.run(
        [sys.executable, "-c", "import jax, json; d = jax.devices(); print(json.dumps({'jax': jax.__version__, "
         "'backend': jax.default_backend(), 'device': d[0].device_kind, 'device_count': len(d)}))"],
        capture_output=True, text=True, timeout=300,
    )
    try:
        out.update(json.loads(probe.stdout.strip().splitlines()[-1]))
    except (IndexError, json.JSONDecodeError):
        out["probe_error"] = probe.stderr[-1000:]
    return out


def write_json(path: str, data: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------
# One configuration (child process).


def measure(spec: dict, result: dict) -> dict:
    """One (preset, method, G, batch) on one device: compile, warm up, time, peak memory.

    Fills ``result`` as it goes (state bytes, compile time and XLA's memory estimate stay
    in the record if the step then runs out of memory)."""
    import jax

    from driftjax import models, sharding, train

    config, model_config = training_config(spec["preset"], method=spec["method"], siblings=spec["siblings"],
                                           batch=spec["batch"], dtype=spec["dtype"], remat=spec["remat"],
                                           image_size=spec.get("image_size", 0))
    device = jax.local_devices()[0]
    mesh = sharding.make_mesh(1, devices=[device])
    with allow_one_sibling(spec["siblings"] if spec["method"] == "drift" else 2):
        parts = train.build_training(config, model_config, mesh)
    result["state_bytes"] = state_bytes_per_device(parts.abstract_state)
    result["params"] = models.param_count(model_config, config.method)
    t0 = time.perf_counter()
    state = parts.init_state()
    jax.block_until_ready(state)
    result["init_s"] = time.perf_counter() - t0
    result["memory_after_init"] = device_memory([device])[0]
    batch = sharding.global_batch_from_local(synthetic_batch(model_config, spec["batch"]), mesh)
    t0 = time.perf_counter()
    compiled = parts.step_fn.lower(state, batch).compile()
    result["compile_s"] = time.perf_counter() - t0
    result["compiled_memory"] = compiled_memory(compiled)
    t0 = time.perf_counter()
    state, metrics = compiled(state, batch)
    jax.block_until_ready((state, metrics))
    result["first_step_s"] = time.perf_counter() - t0
    state, times, metrics = time_steps(compiled, state, batch, warmup=spec["warmup"], steps=spec["steps"])
    result["step"] = timing_summary(times)
    result["step_times_s"] = times
    result["memory"] = device_memory([device])[0]
    result["loss"] = float(metrics["loss"])
    result["finite"] = bool(np.isfinite(result["loss"]))
    return result


# --------------------------------------------------------------------------------------
# The sweep (parent process).


def _key(r: dict) -> str:
    return f"{r['preset']}/{r['method']}/G{r['siblings']}/B{r['batch']}"


def _peak(r: dict):
    m = r.get("memory") or {}
    return m.get("peak_bytes_in_use")


def ratios(runs: list[dict]) -> list[dict]:
    """Per preset and batch: each ok run's time and peak memory relative to drift G=2 and flow."""
    rows = []
    ok = [r for r in runs if r.get("status") == "ok"]
    for r in ok:
        same = [q for q in ok if q["preset"] == r["preset"] and q["batch"] == r["batch"]]
        g2 = next((q for q in same if q["method"] == "drift" and q["siblings"] == 2), None)
        flow = next((q for q in same if q["method"] == "flow"), None)
        row = {"key": _key(r), "preset": r["preset"], "method": r["method"], "siblings": r["siblings"],
               "batch": r["batch"], "step_median_s": r["step"]["median_s"], "peak_bytes": _peak(r)}
        for name, ref in (("g2", g2), ("flow", flow)):
            row[f"time_vs_{name}"] = r["step"]["median_s"] / ref["step"]["median_s"] if ref else None
            pr, pq = _peak(r), (_peak(ref) if ref else None)
            row[f"mem_vs_{name}"] = pr / pq if pr and pq else None
        rows.append(row)
    return rows


def print_table(runs: list[dict]) -> None:
    def pct(x):
        return "     -" if x is None else f"{(x - 1) * 100:+6.2f}%"

    print(f"\n{'preset':7s} {'objective':9s} {'B':>3s} {'status':>7s} {'step ms':>9s} {'peak GiB':>9s} | "
          f"{'time vs G2':>10s} {'mem vs G2':>10s} | {'time vs flow':>12s} {'mem vs flow':>11s}")
    table = {row["key"]: row for row in ratios(runs)}
    for r in runs:
        label = "flow" if r["method"] == "flow" else f"drift G{r['siblings']}"
        row = table.get(_key(r))
        if row is None:
            print(f"{r['preset']:7s} {label:9s} {r['batch']:3d} {r['status']:>7s}")
            continue
        peak = row["peak_bytes"]
        peak_s = f"{peak / GIB:9.2f}" if peak else "        -"
        print(f"{r['preset']:7s} {label:9s} {r['batch']:3d} {'ok':>7s} {row['step_median_s'] * 1e3:9.1f} {peak_s} | "
              f"{pct(row['time_vs_g2']):>10s} {pct(row['mem_vs_g2']):>10s} | {pct(row['time_vs_flow']):>12s} "
              f"{pct(row['mem_vs_flow']):>11s}")
    print("paper (pi0.5, A800): G2 -> G8 = +3.78% time, +9.54% memory", flush=True)


def plan(presets, siblings) -> list[tuple[str, str, int]]:
    """(preset, method, G) in the order that answers the paper's question first."""
    first = [g for g in (2, 8) if g in siblings]
    order = [("flow", 0)] + [("drift", g) for g in first] + [("drift", g) for g in siblings if g not in first]
    return [(p, m, g) for p in presets for m, g in order]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="output directory for train_throughput.json (required)")
    ap.add_argument("--presets", default="small,pi05")
    ap.add_argument("--siblings", default="1,2,4,8,16", help="drift G values")
    ap.add_argument("--no-flow", action="store_true", help="skip the flow (pi0.5) reference")
    ap.add_argument("--batch", type=int, default=32, help="batch size (conditions) per step")
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    ap.add_argument("--no-remat", action="store_true", help="disable layer rematerialization")
    ap.add_argument("--image-size", type=int, default=0,
                    help="camera size in pixels (0: the preset's; the paper grid's budgets train at 64)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per configuration")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps after the compile")
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: tiny, float32, batch 4, G 1,2,8, 2 steps")
    add_sweep_args(ap, "sweep")
    args = ap.parse_args(argv)
    if args.child:
        return child_main(args.child, measure)
    if not args.out:
        ap.error("--out is required")
    out = output_dir(args.out, "train_throughput.json")
    if args.quick:
        args.presets, args.siblings, args.dtype, args.batch, args.steps, args.warmup = "tiny", "1,2,8", "float32", 4, 2, 1
    t_start = time.perf_counter()
    presets = args.presets.split(",")
    siblings = [int(g) for g in args.siblings.split(",")]
    if any(g < 1 for g in siblings):
        ap.error("--siblings must be positive")
    if args.batch < 1 or args.steps < 1:
        ap.error("--batch and --steps must be positive")
    if args.image_size < 0:
        ap.error("--image-size must be positive (or 0 for the preset's own)")
    settings = {"dtype": args.dtype, "remat": not args.no_remat, "image_size": args.image_size,
                "steps": args.steps, "warmup": args.warmup}

    path = os.path.join(out, "train_throughput.json")
    results = None
    if os.path.exists(path) and not args.fresh:
        with open(path) as f:
            results = json.load(f)
        # Files from before --image-size were measured at the preset's own camera size.
        refuse_other_settings(ap, path, results["settings"], settings, assumed={"image_size": 0})
        print(f"continuing {path}: {len(results['runs'])} configurations already measured")
    if results is None:
        results = {"benchmark": "train_throughput", "environment": environment(),
                   "settings": {**settings, "batch": args.batch, "base_config": "configs/libero.py"},
                   "paper": {"g2_to_g8_time": 0.0378, "g2_to_g8_memory": 0.0954}, "runs": [], "notes": []}
    env = results["environment"]
    print(f"device={env.get('device')} backend={env.get('backend')} jax={env.get('jax')} dtype={args.dtype} "
          f"batch={args.batch} remat={not args.no_remat} image_size={args.image_size or 'preset'}", flush=True)
    done = {_key(r) for r in results["runs"] if r.get("status") in ("ok", "oom")}

    batch_of = {p: args.batch for p in presets}  # halved on OOM for the big preset
    todo = [(p, m, g) for p, m, g in plan(presets, siblings) if not (m == "flow" and args.no_flow)]
    for i, (preset, method, g) in enumerate(todo):
        leads = i == 0 or todo[i - 1][0] != preset  # the preset's first configuration picks its batch
        while True:
            spec = {"preset": preset, "method": method, "siblings": g, "batch": batch_of[preset], **settings}
            if _key(spec) in done:
                prev = next(r for r in results["runs"] if _key(r) == _key(spec) and r["status"] in ("ok", "oom"))
                if prev["status"] == "oom" and spec["batch"] > 1 and leads:
                    batch_of[preset] //= 2
                    continue
                break
            left = args.budget_s - (time.perf_counter() - t_start)
            if left < 30:
                note = f"budget exhausted before {_key(spec)}; rerun the same command to continue"
                print(note, flush=True)
                results["notes"].append(note)
                write_json(path, results)
                print_table(results["runs"])
                return 0
            print(f"{_key(spec)} ...", end=" ", flush=True)
            r = run_child(__file__, spec, min(args.config_timeout_s, left))
            r.update(spec)
            results["runs"].append(r)
            write_json(path, results)
            if r["status"] == "ok":
                peak = _peak(r)
                print(f"{r['step']['median_s'] * 1e3:.1f} ms/step, peak "
                      f"{'-' if peak is None else f'{peak / GIB:.2f} GiB'} (compile {r['compile_s']:.0f}s)", flush=True)
            else:
                print(r["status"], (r.get("error") or r.get("stderr_tail") or "")[:300], flush=True)
            # Fall back to a smaller batch for this preset when its first configuration
            # OOMs; later OOMs (larger G at the chosen batch) are recorded as they are.
            if r["status"] == "oom" and leads and spec["batch"] > 1:
                batch_of[preset] //= 2
                results["notes"].append(f"{preset}: batch {spec['batch']} OOM, trying {batch_of[preset]}")
                continue
            break
    results["ratios"] = ratios(results["runs"])
    write_json(path, results)
    print_table(results["runs"])
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
