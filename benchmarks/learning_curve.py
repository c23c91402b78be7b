"""Success rate against training step: every kept checkpoint of one run, one compile.

How many steps does a budget need before a policy beats the random floor? Train once with
checkpoints kept along the way (``--config.train.keep_every=N``), then evaluate each of them
here. The evaluation programs take the policy's params as an argument, so every suite's
rollout is compiled once (side by side, on MJX) and reused for every checkpoint: a curve
of K points costs one compile plus K evaluations, not K compiles.

    python benchmarks/learning_curve.py --checkpoint RUN --episodes-per-task 10 --out OUT
    python benchmarks/learning_curve.py --checkpoint RUN --steps 2000,4000 --suite spatial --out OUT

Writes ``OUT/learning_curve.json`` (one point per step: per-suite and overall success with
Wilson 95% intervals) and ``OUT/learning_curve.md``, and prints the table. The seed fixes
the initial states and noise, so every point sees the same episodes. MJX on accelerators,
MuJoCo C on CPUs, as ``driftjax.evaluate``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax

from driftjax import evaluate
from driftjax.checkpoint import Checkpointer
from driftjax.compile_cache import enable_compilation_cache
from driftjax.envs import make_suite
from driftjax.runtime import load_policy
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def checkpoint_steps(run_dir: pathlib.Path, wanted: str = "all") -> list[int]:
    """The run's checkpoint steps (``wanted``: "all" or comma-separated steps that must exist)."""
    if not (run_dir / "checkpoints").is_dir():
        raise SystemExit(f"{run_dir}: not a training run (no checkpoints/ directory)")
    checkpointer = Checkpointer(run_dir)
    try:
        have = sorted(checkpointer.all_steps())
    finally:
        checkpointer.close()
    if not have:
        raise SystemExit(f"{run_dir}: no checkpoints")
    if wanted == "all":
        return have
    steps = sorted({int(s) for s in wanted.split(",") if s.strip()})
    missing = [s for s in steps if s not in have]
    if missing:
        raise SystemExit(f"{run_dir}: no checkpoint at steps {missing}; it has {have}")
    return steps


def _same_policy_shape(first, other) -> str | None:
    """Why ``other`` cannot reuse ``first``'s compiled rollouts (None if it can)."""
    if other.model_config != first.model_config or other.method != first.method:
        return "a different model or method"
    if other.norm_stats.to_json() != first.norm_stats.to_json():
        return "different normalization stats (they are compiled into the rollout)"
    if other.cameras != first.cameras:
        return "different cameras"
    return None


def learning_curve(run_dir, *, steps: str = "all", suites: str = "all", episodes_per_task: int = 10,
                   replan_steps: int = 5, num_steps: int | None = None, seed: int = 0, use_ema: bool = True,
                   backend: str | None = None, noise_scale: float = 1.0) -> dict:
    """Evaluates every requested checkpoint of ``run_dir`` on the same episodes.

    ``noise_scale`` is the sampler's noise temperature (``driftjax.evaluate --noise-scale``).

    Returns ``{"run", "device", "backend", ..., "points": [{"step", "suites": {name: {"successes",
    "episodes", "rate", "ci95"}}, "overall": {...}, "seconds"}]}``.
    """
    run_dir = pathlib.Path(run_dir)
    backend = backend or evaluate.default_backend()
    try:
        names = evaluate.suite_names(suites)
    except ValueError as err:  # a script's bad argument: the message, not a traceback
        raise SystemExit(str(err)) from None
    step_list = checkpoint_steps(run_dir, steps)

    first = load_policy(run_dir, step=step_list[0], use_ema=use_ema)
    built = []
    for name in names:
        suite = make_suite(name, image_size=first.model_config.image_size)
        rpolicy = evaluate.vla_policy(first, suite, replan_steps=replan_steps, num_steps=num_steps,
                                      noise_scale=noise_scale)
        chunk = evaluate.default_chunk_size(len(suite.tasks) * episodes_per_task, first.model_config)
        built.append((name, suite, rpolicy, chunk))
    compiled = [None] * len(built)
    compile_s = 0.0
    if backend == "mjx":
        t0 = time.perf_counter()
        compiled = evaluate.compile_rollouts([(b[1], b[2]) for b in built], episodes_per_task=episodes_per_task,
                                             seed=seed, chunk_sizes=[b[3] for b in built])
        compile_s = time.perf_counter() - t0
        print(f"compiled {len(built)} suite rollouts once in {compile_s:.0f} s", flush=True)

    points = []
    for step in step_list:
        policy = first if step == step_list[0] else load_policy(run_dir, step=step, use_ema=use_ema)
        why = _same_policy_shape(first, policy)
        if why:
            raise SystemExit(f"{run_dir} step {step} has {why} than step {step_list[0]}: not one run's curve")
        t0 = time.perf_counter()
        per_suite = {}
        for (name, suite, rpolicy, chunk), executable in zip(built, compiled):
            rp = dataclasses.replace(rpolicy, params=policy.params)
            if backend == "c":
                r = evaluate.evaluate_suite_c(suite, rp, episodes_per_task=episodes_per_task, seed=seed)
            else:
                r = evaluate.evaluate_suite(suite, rp, episodes_per_task=episodes_per_task, seed=seed,
                                            chunk_size=chunk, compiled=executable)
            per_suite[name] = {k: r[k] for k in ("successes", "episodes", "rate", "ci95", *evaluate.COUNTS)}
        total = lambda key: sum(v[key] for v in per_suite.values())  # noqa: E731
        s, n = total("successes"), total("episodes")
        point = {"step": step, "suites": per_suite, "seconds": round(time.perf_counter() - t0, 2),
                 "overall": {"successes": s, "episodes": n, "rate": s / n,
                             "ci95": list(evaluate.wilson_interval(s, n)),
                             **{k: total(k) for k in evaluate.COUNTS}}}
        points.append(point)
        print(f"step {step}: " + ", ".join(f"{k} {100 * v['rate']:.1f}%" for k, v in per_suite.items())
              + f", overall {100 * s / n:.1f}% ("
              + ", ".join(f"{k.replace('_', ' ')} {100 * total(k) / n:.0f}%" for k in evaluate.COUNTS)
              + f"; {point['seconds']:.0f} s)", flush=True)
    return {
        "benchmark": "learning_curve", "run": str(run_dir), "device": jax.devices()[0].device_kind,
        # The steps actually integrated, so a reader of the file never has to guess what `None` meant.
        "backend": backend, "method": first.method, "num_steps": first.num_steps_or_default(num_steps),
        "use_ema": use_ema, "seed": seed, "noise_scale": noise_scale,
        "episodes_per_task": episodes_per_task, "replan_steps": replan_steps, "compile_s": round(compile_s, 1),
        "points": points,
    }


def markdown(curve: dict) -> str:
    names = list(curve["points"][0]["suites"])
    # Every count the evaluator reports, less any an older curve's points lack (first_goal
    # joined in session 25), so an old JSON still renders instead of raising KeyError.
    marks = [k for k in evaluate.COUNTS if all(k in p["overall"] for p in curve["points"])]
    lines = ["| step | " + " | ".join(names) + " | overall | 95% CI | " + " | ".join(k.replace("_", " ") for k in marks) + " |",
             "| ---: | " + " | ".join("---:" for _ in names) + " | ---: | --- | " + " | ".join("---:" for _ in marks) + " |"]
    for p in curve["points"]:
        o = p["overall"]
        lo, hi = o["ci95"]
        cells = " | ".join(f"{100 * p['suites'][n]['rate']:.1f}" for n in names)
        lines.append(f"| {p['step']} | {cells} | **{100 * o['rate']:.1f}** | {100 * lo:.1f}–{100 * hi:.1f} "
                     "| " + " | ".join(f"{100 * o[k] / o['episodes']:.0f}" for k in marks) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a run directory written by driftjax.train")
    ap.add_argument("--out", required=True, help="output directory for learning_curve.{json,md}")
    ap.add_argument("--steps", default="all", help="'all' or comma-separated checkpoint steps")
    ap.add_argument("--suite", default="all")
    ap.add_argument("--episodes-per-task", type=int, default=10)
    ap.add_argument("--replan-steps", type=int, default=5)
    ap.add_argument("--num-steps", type=int, default=None, help="flow integration steps (default: the method's)")
    ap.add_argument("--noise-scale", type=float, default=1.0,
                    help="the sampler's noise temperature (1: as trained, 0: deterministic)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-ema", action="store_true")
    ap.add_argument("--backend", choices=("mjx", "c"), default=None)
    args = ap.parse_args(argv)
    if not args.noise_scale >= 0:
        ap.error(f"--noise-scale must be >= 0, got {args.noise_scale}")
    out = output_dir(args.out, "learning_curve.json and .md")
    enable_compilation_cache()
    curve = learning_curve(args.checkpoint, steps=args.steps, suites=args.suite,
                           episodes_per_task=args.episodes_per_task, replan_steps=args.replan_steps,
                           num_steps=args.num_steps, seed=args.seed, use_ema=not args.no_ema, backend=args.backend,
                           noise_scale=args.noise_scale)
    (out / "learning_curve.json").write_text(json.dumps(curve, indent=2))
    table = markdown(curve)
    (out / "learning_curve.md").write_text(
        f"# Learning curve of `{curve['run']}`\n\n{curve['method']}"
        + f" (NFE = {curve['num_steps']}"
        + ("" if curve["noise_scale"] == 1 else f", noise x{curve['noise_scale']:g}") + ")"
        + f", {curve['episodes_per_task']} episodes per task, "
        f"seed {curve['seed']}, {curve['device']} ({curve['backend']}); success and milestones in % of "
        f"episodes (docs/evaluate.md)\n\n{table}\n")
    print(table)
    print(f"wrote {out / 'learning_curve.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
