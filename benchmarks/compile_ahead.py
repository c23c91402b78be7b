"""What compiling ahead saves a grid cell: its train step and its evaluation, cold and warmed.

`paper_table.py run` compiles each waiting cell's train step from shapes alone
(`driftjax.train.precompile`) beside the demo dataset's generation, and exports and
compiles each training cell's evaluation rollouts from its first checkpoint
(`driftjax.evaluate.export_evaluation`) while it trains, each in a process of its own, into
JAX's persistent compilation cache (the exported programs into the run's `programs/`).
This script checks, on this machine, that the programs the cell later runs are found
there, and times both sides. Every phase runs in a fresh process on one fresh cache:

  1. `precompile` of the cell's train step: the cold compile;
  2. two training steps on a small synthetic dataset: the first step's time (compile
     included) after the precompile, and whether the step came from the cache;
  3. the evaluation's rollouts exported and compiled from that checkpoint with allocation
     on demand (as the grid's compile-ahead process has): the cold compile;
  4. the same rollouts loaded from the exported programs with the card's pool
     preallocated, as the cell's own evaluation does (its chunk size follows the memory
     limit, so a mismatch would miss), from the cache and without tracing them.

GPU (one card; the grid's `small` cell at 64 px, four suites):
    python benchmarks/compile_ahead.py --out results/compile_ahead
CPU smoke test (budget `cpu`: tiny at 32 px, one suite; MJX compiles slowly on a CPU):
    python benchmarks/compile_ahead.py --quick --out /tmp/compile_ahead

Writes ``<out>/compile_ahead.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time

from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path

HERE = pathlib.Path(__file__).resolve().parent
HIT = re.compile(r"Persistent compilation cache hit for '([^']+)'")
LOADED_PROGRAM = "jit_call"  # the cache's name for a program `compile_cache.load_programs` compiles


def cell_config(budget: str, cell: str, data: str, run: str):
    """The grid cell's config (`paper_table.cell_config`) on a synthetic dataset."""
    import paper_table  # noqa: PLC0415

    config = paper_table.cell_config(budget, cell, 0, pathlib.Path(run).parent)
    config.data.path, config.run_dir = data, run
    # Two steps, in every phase: the step count is in the program (the learning-rate
    # schedule's constants), so the precompile must see the training's.
    config.train.steps, config.train.log_every, config.train.save_every = 2, 1, 2
    return config


def phase(args) -> None:
    """One phase, in its own process; prints one JSON line."""
    import logging  # noqa: PLC0415

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    logging.getLogger("jax._src.compiler").setLevel(logging.DEBUG)  # logs each persistent-cache hit
    from driftjax import evaluate, train  # noqa: PLC0415
    from driftjax.compile_cache import enable_compilation_cache, persistent_cache_hits  # noqa: PLC0415
    from driftjax.runtime import load_policy  # noqa: PLC0415

    import paper_table  # noqa: PLC0415

    enable_compilation_cache()
    config = cell_config(args.budget, args.cell, args.data, args.run)
    t0 = time.perf_counter()
    if args.phase == "precompile":
        result = {"compile_s": train.precompile(config)}
    elif args.phase == "train":
        train.train(config)
        result = {}
    else:
        row = paper_table.CELLS[args.cell].rows[0]
        kwargs = paper_table.row_evaluation(args.budget, config, row, 0)
        programs = paper_table.programs_dir(pathlib.Path(args.run))
        if args.phase == "warm_eval":  # as the grid's compile-ahead process
            result = {"programs": evaluate.export_evaluation(load_policy(args.run), programs, **kwargs)}
        else:  # as the cell's evaluation
            result = {"programs": evaluate.compile_evaluation(load_policy(args.run), programs=programs, **kwargs)}
    result["seconds"] = time.perf_counter() - t0
    result["programs_from_cache"] = persistent_cache_hits()
    print("RESULT " + json.dumps(result), flush=True)


def run_phase(args, name: str, cache: str, env_extra: dict | None = None) -> dict:
    env = {**os.environ, "DRIFTJAX_JAX_CACHE": cache, "PYTHONUNBUFFERED": "1", **(env_extra or {})}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE.parent), env.get("PYTHONPATH", "")) if p)
    cmd = [sys.executable, __file__, "_phase", name, "--budget", args.budget, "--cell", args.cell,
           "--data", args.data, "--run", args.run]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"phase {name} failed (rc {out.returncode}):\n{out.stderr[-3000:]}")
    result = json.loads(next(line for line in out.stdout.splitlines() if line.startswith("RESULT "))[7:])
    result["process_s"] = time.perf_counter() - t0
    result["cache_hits"] = HIT.findall(out.stderr)  # one name per program loaded (four suites: four)
    if first := re.search(r"first step \(compile included\) in (\d+) s(, its program from the persistent cache)?",
                          out.stdout):
        result["first_step_s"], result["first_step_from_cache"] = int(first.group(1)), bool(first.group(2))
    print(f"{name}: {json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in result.items()})}",
          flush=True)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: budget `cpu`")
    ap.add_argument("--budget", default=None, help="paper_table budget (default gpu-pilot; cpu with --quick)")
    ap.add_argument("--cell", default="drift-pdtd", help="paper_table cell")
    ap.add_argument("--out", default="results/compile_ahead")
    ap.add_argument("--no-eval", dest="eval", action="store_false", help="time the train step only")
    ap.add_argument("--mem-fraction", default="0.18",
                    help="XLA_PYTHON_CLIENT_MEM_FRACTION of every phase (gpu_session.sh's, for the cells)")
    sub = ap.add_subparsers(dest="command")
    p = sub.add_parser("_phase")
    p.add_argument("phase", choices=("precompile", "train", "warm_eval", "eval"))
    for flag in ("--budget", "--cell", "--data", "--run"):
        p.add_argument(flag, required=True)
    args = ap.parse_args(argv)
    if args.command == "_phase":
        phase(args)
        return 0
    out = output_dir(args.out, "compile_ahead.json")
    import paper_table  # noqa: PLC0415

    from driftjax.data.synthetic import write_synthetic_dataset  # noqa: PLC0415

    args.budget = args.budget or ("cpu" if args.quick else "gpu-pilot")
    if args.budget not in paper_table.BUDGETS or args.cell not in paper_table.CELLS:
        ap.error(f"--budget from {sorted(paper_table.BUDGETS)}, --cell from {sorted(paper_table.CELLS)}")
    image_size = paper_table.BUDGETS[args.budget]["overrides"]["model.image_size"]
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="compile_ahead_"))
    args.data = str(write_synthetic_dataset(tmp / "data", lengths=(40, 30, 50, 20), image_size=image_size))
    args.run = str(tmp / "runs" / "cell")
    cache = str(tmp / "cache")  # fresh: nothing compiled before this run
    mem = {"XLA_PYTHON_CLIENT_MEM_FRACTION": args.mem_fraction}
    import jax  # noqa: PLC0415

    report = {"budget": args.budget, "cell": args.cell, "device": jax.devices()[0].device_kind,
              "mem_fraction": args.mem_fraction, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    on_demand = {**mem, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}  # as the grid's compile-ahead processes

    def measure(key: str, name: str, env: dict) -> None:  # the file is rewritten after each phase
        report[key] = run_phase(args, name, cache, env)
        (out / "compile_ahead.json").write_text(json.dumps(report, indent=2))

    measure("precompile", "precompile", on_demand)
    measure("train", "train", mem)
    report["train_step_from_cache"] = "jit_step_with_raw_rng" in report["train"]["cache_hits"]
    if args.eval:
        measure("warm_eval", "warm_eval", on_demand)
        measure("eval", "eval", mem)
        # jax names a cache entry by its function: an exported program loads as `jit(call)`
        report["eval_from_cache"] = report["eval"]["cache_hits"].count(LOADED_PROGRAM) == report["eval"]["programs"]
    (out / "compile_ahead.json").write_text(json.dumps(report, indent=2))
    print(f"train step: cold compile {report['precompile']['compile_s']:.0f} s, first step after it "
          f"{report['train'].get('first_step_s')} s (from the cache: {report['train_step_from_cache']})")
    if args.eval:
        print(f"evaluation: exported and compiled cold in {report['warm_eval']['seconds']:.0f} s, loaded with the pool "
              f"preallocated in {report['eval']['seconds']:.0f} s (from the cache: {report['eval_from_cache']})")
    print(f"wrote {out / 'compile_ahead.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
