"""Does a policy's chunk amplitude decide its closed-loop score? Rescale and evaluate.

`benchmarks/chunk_diagnostics.py` reports ``amplitude_ratio`` per action channel: how far a
policy's chunks swing about the demonstrations' mean action, over how far the
demonstrations do (1: as wide, below 1: damped). This probe evaluates a checkpoint with
every generated chunk rescaled about the dataset's mean action, channel by channel,

    action'[c] = mean[c] + ratio[c] ** power * (action[c] - mean[c]),

``power = -1`` undoing the measured damping (or swelling), ``power = 1`` imposing one
policy's damping on another. Channels outside ``--channels`` keep factor 1. The episodes are
the evaluator's (same ``--seed``, ``--episodes-per-task``), so a report compares directly
with the policy's unscaled one; the rescaled actions are clipped to [-1, 1] like any other.

    PYTHONPATH=. python benchmarks/amplitude_probe.py --checkpoint RUN \\
        --diagnostics docs/results/cpu_16k_goal/diagnostics_drift_pdtd_g8_s42.json \\
        --channels dx,dy --power -1 --suite goal --episodes-per-task 10 --seed 42 --out OUT
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax.numpy as jnp
import numpy as np
from chunk_diagnostics import CHANNELS  # the channels its amplitude_ratio is listed by
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path


def channel_factors(amplitude_ratio, channels, power: float) -> np.ndarray:
    """(7,) per-channel factors: ``ratio ** power`` on the named channels, 1 elsewhere."""
    ratio = np.asarray(amplitude_ratio, np.float64)
    if ratio.shape != (len(CHANNELS),) or not np.all(ratio > 0):
        raise ValueError(f"amplitude_ratio must be {len(CHANNELS)} positive numbers, got {amplitude_ratio}")
    unknown = set(channels) - set(CHANNELS)
    if unknown:
        raise ValueError(f"unknown channels {sorted(unknown)}; choose from {CHANNELS}")
    return np.array([ratio[i] ** power if c in channels else 1.0 for i, c in enumerate(CHANNELS)], np.float32)


def rescaled_unnormalize(unnormalize, action_stats, factors: np.ndarray):
    """`unnormalize` that, for the action statistics only, rescales the first len(factors)
    channels of the raw actions about ``action_stats.mean``; any other feature passes through."""
    mean = np.asarray(action_stats.mean, np.float32)[: len(factors)]
    # A channel at factor 1 keeps its action bit for bit: closed-loop rollouts are chaotic
    # enough that the rounding of mean + 1 * (a - mean) alone changes a few episodes.
    keep = np.asarray(factors) == 1

    def wrapped(y, stats):
        raw = unnormalize(y, stats)
        if stats is not action_stats:
            return raw
        xp = jnp if isinstance(raw, jnp.ndarray) else np  # traced inside the jitted sampler
        head = raw[..., : len(factors)]
        head = xp.where(keep, head, mean + factors * (head - mean))
        return xp.concatenate([head, raw[..., len(factors):]], axis=-1)

    return wrapped


def probe(run_dir, factors: np.ndarray, out: pathlib.Path, **evaluate_kwargs) -> dict:
    """Evaluates ``run_dir`` with its chunks rescaled by ``factors`` (see `channel_factors`);
    ``evaluate_kwargs`` go to `driftjax.evaluate.evaluate_run`. Returns its report."""
    import driftjax.data  # noqa: PLC0415 (heavy: the evaluator and its physics)
    from driftjax import evaluate  # noqa: PLC0415
    from driftjax.runtime import load_policy  # noqa: PLC0415

    policy = load_policy(run_dir)
    real = driftjax.data.unnormalize
    # vla_policy imports unnormalize from driftjax.data when it builds the policy, so the
    # rescaling reaches the jitted sampler without touching the evaluator's code.
    driftjax.data.unnormalize = rescaled_unnormalize(real, policy.norm_stats["actions"], factors)
    try:
        return evaluate.evaluate_run(run_dir, policy=policy, out_dir=out, **evaluate_kwargs)
    finally:
        driftjax.data.unnormalize = real


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a run directory written by driftjax.train")
    ap.add_argument("--diagnostics", required=True, help="a chunk_diagnostics.py JSON with amplitude_ratio")
    ap.add_argument("--channels", default=",".join(CHANNELS), help="comma-separated channels to rescale")
    ap.add_argument("--power", type=float, default=-1.0, help="factor = amplitude_ratio ** power (-1 undoes it)")
    ap.add_argument("--suite", default="all")
    ap.add_argument("--episodes-per-task", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-steps", type=int, default=None)
    ap.add_argument("--backend", choices=("mjx", "c"), default=None)
    ap.add_argument("--out", required=True, help="output directory for the report and amplitude_probe.json")
    args = ap.parse_args(argv)
    out = output_dir(args.out, "amplitude_probe.json and the evaluator's report")
    ratio = json.loads(pathlib.Path(args.diagnostics).read_text())["amplitude_ratio"]
    factors = channel_factors(ratio, [c.strip() for c in args.channels.split(",") if c.strip()], args.power)
    print("channel factors: " + ", ".join(f"{c} {f:.2f}" for c, f in zip(CHANNELS, factors)), flush=True)
    report = probe(args.checkpoint, factors, out, suites=args.suite, episodes_per_task=args.episodes_per_task,
                   seed=args.seed, num_steps=args.num_steps, backend=args.backend)
    report["amplitude_probe"] = {"diagnostics": args.diagnostics, "power": args.power,
                                 "factors": dict(zip(CHANNELS, map(float, factors)))}
    path = out / "amplitude_probe.json"
    path.write_text(json.dumps(report, indent=1))
    from driftjax.evaluate import MILESTONES  # noqa: PLC0415 (loaded by probe already)

    o = report["overall"]
    print(f"{o['successes']} / " + " / ".join(str(o[k]) for k in MILESTONES)
          + f" of {o['episodes']}; wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
