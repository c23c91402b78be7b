"""The CPU learning study's tables over training seeds, from its learning-curve files.

Each policy of the study (docs/cpu_studies.md, "CPU learning study") was trained once per seed
and evaluated on the same 100 episodes of its suite by `benchmarks/learning_curve.py`,
which wrote one JSON per run. There are four studies of every policy below: `spatial`
(sessions 4-8), `object` (sessions 9 and 10), `goal` (sessions 11 and 12) and `spatial16k`
(sessions 15-20: the spatial policies trained 16,000 steps and read there, the
post-training rows 4000 steps from those flow runs), and one of the policies the claims
compare (no distillation baselines): `long` (seeds 42 and 43 in session 13, seed 44 in
session 15), and one of flow, smooth MeanFlow and the three drifting geometries alone:
`goal16k` (sessions 20, 21, 26 and 27, 16,000 steps on goal); every policy has the three
training seeds 42, 43 and 44. MeanFlow has two
rows: with pi0.5's time embedding (every study's first runs, whose training diverged) and
with the smooth one (session 20 for the 8000-step studies, its default since session 19).
This script reads those files at one checkpoint step per policy and prints, per policy,
every seed's counts and their sum, then the paper's five claims as two-proportion z-tests
on the summed counts.
Nothing is recomputed: it only tabulates.

    PYTHONPATH=. python benchmarks/cpu_study.py                    # docs/results/cpu_learning_spatial
    PYTHONPATH=. python benchmarks/cpu_study.py --study object     # docs/results/cpu_learning_object
    PYTHONPATH=. python benchmarks/cpu_study.py --study goal       # docs/results/cpu_learning_goal
    PYTHONPATH=. python benchmarks/cpu_study.py --study long       # docs/results/cpu_learning_long
    PYTHONPATH=. python benchmarks/cpu_study.py --study spatial16k # docs/results/cpu_16k
    PYTHONPATH=. python benchmarks/cpu_study.py --study goal16k    # docs/results/cpu_16k_goal
    PYTHONPATH=. python benchmarks/cpu_study.py --dir D --out study.json

Counts are success / moved / raised / other raised (the evaluator's milestones: moved or
raised the named cube, raised another). The z values treat every episode as independent;
the seeds share their 100 initial states, so they overstate the evidence somewhat.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib

from driftjax import evaluate

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_DIR = ROOT / "docs" / "results" / "cpu_learning_spatial"
OBJECT_DIR = ROOT / "docs" / "results" / "cpu_learning_object"
GOAL_DIR = ROOT / "docs" / "results" / "cpu_learning_goal"
LONG_DIR = ROOT / "docs" / "results" / "cpu_learning_long"
SPATIAL_16K_DIR = ROOT / "docs" / "results" / "cpu_16k"
GOAL_16K_DIR = ROOT / "docs" / "results" / "cpu_16k_goal"
MILESTONES = ("successes", *evaluate.MILESTONES)  # the evaluator's counts, in its order


@dataclasses.dataclass(frozen=True)
class Policy:
    key: str
    label: str
    step: int  # the checkpoint compared: 8000 from scratch, 4000 of post-training
    files: dict[int, str]  # training seed -> learning-curve file in the study's folder


def _seeds(stem: str, suffixed_42: bool) -> dict[int, str]:
    """Every seed's curve file; seed 42's predates the seed suffix where not `suffixed_42`."""
    return {42: f"{stem}_s42.json" if suffixed_42 else f"{stem}.json", 43: f"{stem}_s43.json", 44: f"{stem}_s44.json"}


# key, label, checkpoint step compared, curve file stem
_POLICY_TABLE = (
    ("flow-10", "pi0.5 flow, 10 steps", 8000, "curve_flow10"),
    ("flow-1", "pi0.5 flow, 1 step", 8000, "curve_flow1"),
    ("meanflow", "MeanFlow, 1 step, pi0.5's time embedding", 8000, "curve_meanflow"),
    ("meanflow-smooth", "MeanFlow, 1 step, smooth time embedding", 8000, "curve_meanflow_smooth"),
    ("snapflow", "SnapFlow, 1 step", 8000, "curve_snapflow"),
    ("drift-pdtd", "DriftingVLA (PDTD), G = 8", 8000, "curve_drift_pdtd_g8"),
    ("drift-chunk", "chunk-wise drifting, G = 8", 8000, "curve_drift_chunk_g8"),
    ("drift-step", "step-wise drifting, G = 8", 8000, "curve_drift_step_g8"),
    ("post-fresh", "from flow: fresh expert, joint update, +4000", 4000, "curve_post_fresh_g8"),
    ("warm-start", "from flow: flow expert kept, +4000", 4000, "curve_warm_start_g8"),
    ("expert-only", "from flow: fresh expert, backbone frozen, +4000", 4000, "curve_expert_only_g8"),
)

# In the spatial study seed 42's files predate the seed suffix, except those of step-wise
# drifting and of MeanFlow with the smooth embedding (trained later); the object study's
# files always carry the seed.
POLICIES = tuple(Policy(k, label, step, _seeds(stem, suffixed_42=k in ("drift-step", "meanflow-smooth")))
                 for k, label, step, stem in _POLICY_TABLE)
OBJECT_POLICIES = tuple(Policy(k, label, step, _seeds(stem, suffixed_42=True))
                        for k, label, step, stem in _POLICY_TABLE)

# The goal-suite study holds the same policies, its files named like the object study's.
GOAL_POLICIES = OBJECT_POLICIES

# The long-suite study (sessions 13 and 15) leaves out the distillation baselines, which
# no claim compares.
LONG_POLICIES = tuple(p for p in OBJECT_POLICIES if p.key not in ("meanflow", "meanflow-smooth", "snapflow"))

# The 16,000-step study on spatial (sessions 15-20) trains every policy twice as long: the
# ones trained from scratch are read at their last checkpoint, the post-training rows (4000
# steps from the 16,000-step flow run of their seed) as before.
SPATIAL_16K_POLICIES = tuple(dataclasses.replace(p, step=16000) if p.step == 8000 else p
                             for p in OBJECT_POLICIES)

# The 16,000-step runs on goal ask two questions: does smooth MeanFlow, which moves the cube
# far less than flow on goal at 8000 steps, catch up with a longer budget (sessions 20 and
# 21)? And does PDTD gain from it on a second suite, where on spatial it gained nothing
# (session 26)? And does PDTD still trail the other drifting geometries there, as at 8000
# steps (claim 3; session 27)? So they hold MeanFlow, the drifting runs and the flow runs all
# are compared with (read at 10 and 1 steps).
GOAL_16K_POLICIES = tuple(p for p in SPATIAL_16K_POLICIES
                          if p.key in ("flow-10", "flow-1", "meanflow-smooth", "drift-pdtd", "drift-chunk",
                                       "drift-step"))

STUDIES = {
    "spatial": (DEFAULT_DIR, POLICIES),
    "object": (OBJECT_DIR, OBJECT_POLICIES),
    "goal": (GOAL_DIR, GOAL_POLICIES),
    "long": (LONG_DIR, LONG_POLICIES),
    "spatial16k": (SPATIAL_16K_DIR, SPATIAL_16K_POLICIES),
    "goal16k": (GOAL_16K_DIR, GOAL_16K_POLICIES),
}

# The paper's claims as (claim, policy expected better, policy expected worse).
CLAIMS = (
    ("1: one-step PDTD matches or beats flow-10", "drift-pdtd", "flow-10"),
    # The paper's DriftingVLA is post-trained from a trained flow policy (Sec. IV-A), so
    # claim 1 is also tested on that recipe, and against the one-step flow it starts from
    # (Table III (b): 98.32 against 94.02).
    ("1: post-trained from flow (the paper's recipe), PDTD matches or beats flow-10", "post-fresh", "flow-10"),
    ("1: post-training with PDTD beats one step of the flow it starts from", "post-fresh", "flow-1"),
    ("2: naive one-step flow loses to flow-10", "flow-10", "flow-1"),
    ("3: PDTD beats chunk-wise drifting", "drift-pdtd", "drift-chunk"),
    ("3: PDTD beats step-wise drifting", "drift-pdtd", "drift-step"),
    ("4: a fresh expert beats a warm-started one", "post-fresh", "warm-start"),
    ("5: a joint update beats a frozen backbone", "post-fresh", "expert-only"),
)


def counts_at(curve: dict, step: int, source: str = "curve") -> dict[str, int]:
    """The overall milestone counts of one learning-curve JSON at `step`, with `episodes`."""
    for point in curve["points"]:
        if point["step"] == step:
            overall = point["overall"]
            return {"episodes": overall["episodes"], **{m: overall[m] for m in MILESTONES}}
    have = [p["step"] for p in curve["points"]]
    raise ValueError(f"{source} has no checkpoint step {step} (it has {have})")


def read_study(folder: pathlib.Path, policies=POLICIES) -> dict[str, dict[int, dict[str, int]]]:
    """policy key -> seed -> counts, for every curve file present (absent seeds are left out)."""
    study = {}
    for policy in policies:
        study[policy.key] = {}
        for seed, name in policy.files.items():
            path = folder / name
            if path.is_file():
                study[policy.key][seed] = counts_at(json.loads(path.read_text()), policy.step, str(path))
    return study


def total(per_seed: dict[int, dict[str, int]]) -> dict[str, int]:
    keys = ("episodes", *MILESTONES)
    return {k: sum(c[k] for c in per_seed.values()) for k in keys}


def two_proportion_z(hits_a: int, n_a: int, hits_b: int, n_b: int) -> float:
    """z of (hits_a / n_a - hits_b / n_b) under the pooled null; 0 where both are 0 or all."""
    pooled = (hits_a + hits_b) / (n_a + n_b)
    var = pooled * (1 - pooled) * (1 / n_a + 1 / n_b)
    return 0.0 if var == 0 else (hits_a / n_a - hits_b / n_b) / math.sqrt(var)


def _fmt(c: dict[str, int]) -> str:
    return " / ".join(str(c[m]) for m in MILESTONES)


def markdown(study, policies=POLICIES) -> str:
    seeds = sorted({s for p in policies for s in p.files})
    lines = [
        "| policy | step | " + " | ".join(f"seed {s}" for s in seeds) + " | all seeds | episodes |",
        "| --- | ---: | " + " | ".join("---" for _ in seeds) + " | --- | ---: |",
    ]
    for p in policies:
        per_seed = study[p.key]
        if not per_seed:
            continue
        cells = [_fmt(per_seed[s]) if s in per_seed else "—" for s in seeds]
        t = total(per_seed)
        lines.append(f"| {p.label} | {p.step} | " + " | ".join(cells) + f" | **{_fmt(t)}** | {t['episodes']} |")
    lines += ["", "| claim | expected better | expected worse | success | moved | raised | seeds |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for claim, better, worse in CLAIMS:
        shared = sorted(set(study.get(better, {})) & set(study.get(worse, {})))
        if not shared:
            continue
        a = total({s: study[better][s] for s in shared})
        b = total({s: study[worse][s] for s in shared})
        cols = [f"{a[m]} vs {b[m]} (z = {two_proportion_z(a[m], a['episodes'], b[m], b['episodes']):+.1f})"
                for m in ("successes", "moved", "raised")]
        lines.append(f"| {claim} | {better} | {worse} | " + " | ".join(cols) + f" | {','.join(map(str, shared))} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", choices=sorted(STUDIES), default="spatial", help="which suite's study")
    parser.add_argument("--dir", type=pathlib.Path, help="the study's curve files (default: the shipped ones)")
    parser.add_argument("--out", type=pathlib.Path, help="also write the counts as JSON here")
    args = parser.parse_args(argv)
    default_dir, policies = STUDIES[args.study]
    folder = args.dir or default_dir
    if not folder.is_dir():
        raise SystemExit(f"no such folder: {folder}")
    study = read_study(folder, policies)
    print(markdown(study, policies))
    if args.out:
        args.out.write_text(json.dumps({k: {str(s): c for s, c in v.items()} for k, v in study.items()}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
