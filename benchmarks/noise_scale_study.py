"""The 16,000-step CPU runs sampled at lower temperatures: counts per policy and noise scale.

Every sampler starts from Gaussian noise; `python -m driftjax.evaluate --noise-scale S`
multiplies it by S (docs/evaluate.md). At S = 1 the spatial and goal policies are the CPU
study's own evaluations (`benchmarks/cpu_study.py --study spatial16k | goal16k`: their
learning-curve files at step 16,000, and at step 4000 for the post-training rows, which
start from the 16,000-step flow runs). Everything else is the evaluator's reports on the
same episodes (10 per task, evaluation seed 42), kept in ``docs/results/noise_scale/`` as
``<suite>_<policy>_noise<S>_s<training seed>.json``, made with

    python -m driftjax.evaluate --checkpoint RUN --suite SUITE --episodes-per-task 10 --seed 42 \\
        --noise-scale S [--num-steps K] --out DIR

(sessions 22 to 27; the checkpoints are those the 16,000-step studies' files name, and on
object and long the flow runs of sessions 23 and 25, evaluated at every scale; goal's PDTD
runs are session 26's, its chunk-wise and step-wise runs session 27's). `flow-K` rows
are the flow run sampled at K Euler steps. This script prints, per suite, every policy's
success / moved / raised / other raised summed over the training seeds at each scale, and the z
of success and moved against its own scale 1 (two-proportion, episodes treated as independent,
as in `cpu_study.py`), and where the reports count it (since session 25), how often the task's
first goal held (`first_goal`: a long task's first stage). Nothing is recomputed: it only
tabulates.

    PYTHONPATH=. python benchmarks/noise_scale_study.py [--suite spatial|object|goal|long] [--dir D]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import cpu_study  # noqa: E402  (the study whose scale-1 counts these extend)
from driftjax import evaluate  # noqa: E402

DEFAULT_DIR = cpu_study.ROOT / "docs" / "results" / "noise_scale"
SCALES = (1.0, 0.5, 0.0)
SEEDS = (42, 43, 44)  # the training seeds of every 16,000-step run
# suite -> (the 16,000-step study of cpu_study that holds its scale-1 counts, or None where
# there is none and the reports hold scale 1 too; the policies tabulated, in order). flow-K
# is the flow run sampled at K Euler steps: 10 and 1 are the studies' own rows, 5, 3 and 2
# (session 23) ask how the sampled and the deterministic policy move between them.
SUITES = {
    "spatial": ("spatial16k", ("flow-10", "flow-5", "flow-3", "flow-2", "flow-1", "meanflow-smooth", "snapflow",
                               "drift-pdtd", "drift-chunk", "drift-step", "post-fresh", "warm-start", "expert-only")),
    "object": (None, ("flow-10", "flow-5", "flow-3", "flow-2", "flow-1")),
    "long": (None, ("flow-10", "flow-5", "flow-3", "flow-2", "flow-1")),
    "goal": ("goal16k", ("flow-10", "flow-5", "flow-3", "flow-2", "flow-1", "meanflow-smooth", "drift-pdtd",
                         "drift-chunk", "drift-step")),
}
EPISODES_PER_TASK, EVAL_SEED = 10, 42  # the CPU study's evaluation, which every report must repeat


def report_name(suite: str, policy: str, scale: float, seed: int) -> str:
    return f"{suite}_{policy}_noise{scale:g}_s{seed}.json"


def flow_steps(policy: str) -> int | None:
    """K of a `flow-K` key (the flow run sampled at K Euler steps); None for other policies."""
    head, _, k = policy.partition("-")
    return int(k) if head == "flow" and k.isdigit() else None


def label(policy: str) -> str:
    known = {p.key: p.label for p in cpu_study.POLICIES}
    if policy in known:
        return known[policy]
    return f"pi0.5 flow, {flow_steps(policy)} steps"


def report_counts(report: dict, *, suite: str, scale: float, source: str, policy: str | None = None) -> dict[str, int]:
    """The overall counts of one evaluator report, after checking it is the episodes, scale
    and (for a `flow-K` policy) the number of sampling steps it is named for."""
    found = (report.get("noise_scale"), report.get("episodes_per_task"), report.get("seed"),
             [s["suite"] for s in report.get("suites", [])])
    if found != (scale, EPISODES_PER_TASK, EVAL_SEED, [suite]):
        raise ValueError(f"{source}: noise_scale, episodes_per_task, seed, suites = {found}; expected "
                         f"{(scale, EPISODES_PER_TASK, EVAL_SEED, [suite])}")
    k = flow_steps(policy or "")
    # the policy's name carries its steps in every report; `num_steps` only since session 23
    if k is not None and not str(report.get("policy", "")).startswith(f"flow ({k} steps"):
        raise ValueError(f"{source}: policy {report.get('policy')!r} is not flow at {k} steps")
    overall = report["overall"]
    counts = {"episodes": overall["episodes"], **{m: overall[m] for m in cpu_study.MILESTONES}}
    # the stages (a long task's first goal), counted since session 25 (docs/evaluate.md)
    counts.update({stage: overall[stage] for stage in evaluate.STAGES if stage in overall})
    return counts


def read(suite: str, folder: pathlib.Path = DEFAULT_DIR, curve_folder: pathlib.Path | None = None):
    """policy key -> scale -> seed -> counts, and policy key -> label. Scale 1 comes from
    the study's curve files where the study holds the policy, everything else from `folder`."""
    study_name, keys = SUITES[suite]
    at_one, seeds = {}, {key: SEEDS for key in keys}
    if study_name is not None:
        default_curves, policies = cpu_study.STUDIES[study_name]
        policies = [p for p in policies if p.key in keys]
        at_one = cpu_study.read_study(curve_folder or default_curves, policies)
        seeds.update({p.key: tuple(p.files) for p in policies})
    table = {}
    for key in keys:
        table[key] = {}
        for scale in SCALES:
            if scale == 1.0 and key in at_one:
                table[key][scale] = at_one[key]
                continue
            per_seed = {}
            for seed in seeds[key]:
                path = folder / report_name(suite, key, scale, seed)
                if path.is_file():
                    per_seed[seed] = report_counts(json.loads(path.read_text()), suite=suite, scale=scale,
                                                   source=str(path), policy=key)
            table[key][scale] = per_seed
    return table, {key: label(key) for key in keys}


def markdown(table, labels) -> str:
    head = " | ".join(f"noise {s:g}" for s in SCALES)
    lines = [f"| policy | {head} | noise 0.5 vs 1 (z success, moved) | noise 0 vs 1 |",
             "| --- |" + " --- |" * (len(SCALES) + 2)]
    for key, by_scale in table.items():
        seeds = set(by_scale[1.0])
        cells, zs = [], []
        for scale in SCALES:
            shared = {s: c for s, c in by_scale[scale].items() if s in seeds}
            cells.append(cpu_study._fmt(cpu_study.total(shared)) + f" ({len(shared)} seeds)" if shared else "—")
        for scale in SCALES[1:]:
            shared = sorted(seeds & set(by_scale[scale]))
            if not shared:
                zs.append("—")
                continue
            a = cpu_study.total({s: by_scale[scale][s] for s in shared})
            b = cpu_study.total({s: by_scale[1.0][s] for s in shared})
            zs.append(", ".join(f"{cpu_study.two_proportion_z(a[m], a['episodes'], b[m], b['episodes']):+.1f}"
                                for m in ("successes", "moved")))
        lines.append(f"| {labels[key]} | " + " | ".join(cells + zs) + " |")
    return "\n".join(lines)


def first_goal_markdown(table, labels) -> str | None:
    """The first stage's count (``first_goal``) per policy and scale, summed over the seeds,
    where every report of a cell has it; None where no cell does. On a long task it says
    how often half the task was done, where success is still 0."""
    rows, any_cell = [], False
    for key, by_scale in table.items():
        cells = []
        for scale in SCALES:
            per_seed = by_scale[scale]
            if per_seed and all("first_goal" in c for c in per_seed.values()):
                any_cell = True
                cells.append(f"{sum(c['first_goal'] for c in per_seed.values())} of "
                             f"{sum(c['episodes'] for c in per_seed.values())} ({len(per_seed)} seeds)")
            else:
                cells.append("—")
        rows.append(f"| {labels[key]} | " + " | ".join(cells) + " |")
    if not any_cell:
        return None
    head = " | ".join(f"noise {s:g}" for s in SCALES)
    return "\n".join([f"| policy | {head} |", "| --- |" + " --- |" * len(SCALES), *rows])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", choices=sorted(SUITES), action="append", help="default: every suite")
    ap.add_argument("--dir", type=pathlib.Path, default=DEFAULT_DIR, help="the evaluator's reports")
    args = ap.parse_args(argv)
    if not args.dir.is_dir():
        ap.error(f"no such folder: {args.dir}")
    for suite in args.suite or sorted(SUITES):
        table, labels = read(suite, args.dir)
        print(f"\n{suite}, 16,000 steps, counts summed over training seeds (success / moved / raised / other raised)\n")
        print(markdown(table, labels))
        stage = first_goal_markdown(table, labels)
        if stage is not None:
            print(f"\n{suite}: episodes whose task's first goal held (the first stage of a two-goal task)\n")
            print(stage)
    return 0


if __name__ == "__main__":
    sys.exit(main())
