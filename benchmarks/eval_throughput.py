"""Wall time of the full tabletop benchmark: 4 suites x 10 tasks x 50 episodes, one device.

openpi's LIBERO evaluation steps a CPU simulator one episode at a time (hours for 2,000
episodes); `driftjax.evaluate` runs every (task, initial state) of a suite in one jitted MJX
scan with the policy inside. This script times that, end to end, with the `small` model:

    python benchmarks/eval_throughput.py --out OUT                      # random weights
    python benchmarks/eval_throughput.py --out OUT --checkpoint RUN     # a trained run

Success rates of random weights mean nothing; the cost of an episode does not depend on
the weights (every episode runs to its step budget when nothing succeeds, the worst case).
Reports the wall time (model set-up, the side-by-side compile of the suites' rollouts, the
rollouts), episodes/s of the rollouts alone, and writes ``OUT/eval_throughput.json`` with
the evaluator's full report. CPU smoke test: ``--quick`` (tiny, one suite, 1 episode per
task, MuJoCo C physics).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

import jax

from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def random_policy_of(preset: str, image_size: int, dtype: str | None, method: str):
    """A `LoadedPolicy` with random weights and unit norm stats (no checkpoint needed)."""
    from driftjax import models
    from driftjax.data import NormStats
    from driftjax.runtime import LoadedPolicy

    overrides = {"image_size": image_size, "action_horizon": 10, "max_token_len": 160}
    if dtype:
        overrides["dtype"] = dtype
    cfg = models.get_preset(preset, **overrides)
    params = jax.jit(lambda k: models.init_params(cfg, k, method=method))(jax.random.key(0))
    unit = lambda d: {"mean": [0.0] * d, "std": [1.0] * d, "q01": [-1.0] * d, "q99": [1.0] * d}  # noqa: E731
    return LoadedPolicy(
        run_dir=pathlib.Path("."), step=0, method=method, model_config=cfg, params=params,
        norm_stats=NormStats.from_json({"state": unit(8), "actions": unit(7)}),
        config={"data": {"tokenizer": "byte", "tokenizer_path": ""}, "eval": {"num_steps": 10}},
        action_dim=7, state_dim=8, num_cameras_trained=2, cameras=("image", "wrist_image"),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--checkpoint", default=None, help="a trained run (default: random weights)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--dtype", default=None, help="compute dtype (default: bfloat16 on GPU, the preset's on CPU)")
    ap.add_argument("--method", default="drift", choices=("drift", "flow", "meanflow", "snapflow"))
    ap.add_argument("--suite", default="all")
    ap.add_argument("--episodes-per-task", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="CPU smoke test: tiny, spatial, 1 episode per task")
    args = ap.parse_args(argv)
    out = output_dir(args.out, "eval_throughput.json")
    if args.quick:
        args.preset, args.image_size, args.suite, args.episodes_per_task = "tiny", 32, "spatial", 1
    from driftjax import evaluate
    from driftjax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    gpu = jax.default_backend() != "cpu"
    t0 = time.perf_counter()
    if args.checkpoint:
        from driftjax.runtime import load_policy

        policy = load_policy(args.checkpoint)
    else:
        policy = random_policy_of(args.preset, args.image_size, args.dtype or ("bfloat16" if gpu else None),
                                  args.method)
    setup_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    report = evaluate.evaluate_run(args.checkpoint, policy=policy, suites=args.suite,
                                   episodes_per_task=args.episodes_per_task, seed=args.seed, out_dir=out)
    wall_s = time.perf_counter() - t1
    episodes = report["overall"]["episodes"]
    summary = {
        "benchmark": "eval_throughput",
        "device": jax.devices()[0].device_kind, "backend": report["backend"], "jax": jax.__version__,
        "python": platform.python_version(), "checkpoint": args.checkpoint,
        "preset": policy.model_config.name,
        "image_size": policy.model_config.image_size, "dtype": policy.model_config.dtype, "method": policy.method,
        "suites": [r["suite"] for r in report["suites"]], "episodes": episodes,
        "setup_s": setup_s, "evaluate_wall_s": wall_s, "rollout_s": report["seconds"],
        "compile_and_overhead_s": wall_s - report["seconds"],
        "episodes_per_s_wall": episodes / wall_s, "episodes_per_s_rollouts": report["episodes_per_s"],
        "success_rate": report["overall"]["rate"], "report": report,
        "xla_mem_fraction": os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION"),
    }
    (out / "eval_throughput.json").write_text(json.dumps(summary, indent=2))
    print(f"{summary['device']} ({summary['backend']}): {episodes} episodes of {', '.join(summary['suites'])} "
          f"in {wall_s:.1f} s wall ({summary['episodes_per_s_wall']:.1f} episodes/s), of which rollouts "
          f"{report['seconds']:.1f} s ({report['episodes_per_s']:.1f} episodes/s) and compile + set-up "
          f"{summary['compile_and_overhead_s']:.1f} s; model set-up {setup_s:.1f} s")
    print(f"wrote {out / 'eval_throughput.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
