"""The paper grid's definitions: its cells (one training run per seed), the rows a cell's
checkpoint yields, the budgets every cell shares, and the results file the grid appends to.

Imported by benchmarks/paper_table.py (which trains and evaluates the cells) and
benchmarks/grid_tables.py (which tabulates the results); see paper_table.py's docstring.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

DATA_SEED = 0  # the demo dataset is the same for every seed, as LIBERO's is
SEEDS = (42, 43, 44)
SUITES = ("spatial", "object", "goal", "long")

# --------------------------------------------------------------------------------------
# The grid.


@dataclasses.dataclass(frozen=True)
class Row:
    """One line of a results table: a cell's checkpoint evaluated at one NFE."""

    name: str
    label: str
    nfe: int
    latency_key: str  # the method's entry in benchmarks/latency.py's JSON
    num_steps: int | None = None  # passed to the evaluator (flow only)


@dataclasses.dataclass(frozen=True)
class Cell:
    """One training run of the grid (per seed) and the rows its checkpoint yields."""

    overrides: dict
    rows: tuple[Row, ...]
    parent: str | None = None  # a cell whose checkpoint this one starts from (same seed)
    trains: bool = True  # False: nothing to train (the random-action floor)


def _drift_row(name, label):
    return (Row(name, label, 1, "drift"),)


CELLS: dict[str, Cell] = {
    "random": Cell({}, (Row("random", "random actions (floor)", 0, "none"),), trains=False),
    "flow": Cell(
        {"method": "flow"},
        (Row("flow-10", "pi0.5 (flow matching, 10 steps)", 10, "flow10", 10),
         Row("flow-1", "pi0.5-1step (flow, 1 step)", 1, "flow1", 1)),
    ),
    "drift-pdtd": Cell({"method": "drift", "drift.geometry": "pdtd"}, _drift_row("drift-pdtd", "DriftingVLA (PDTD)")),
    "drift-chunk": Cell({"method": "drift", "drift.geometry": "chunk"}, _drift_row("drift-chunk", "chunk-wise drifting")),
    "drift-step": Cell({"method": "drift", "drift.geometry": "step"}, _drift_row("drift-step", "step-wise drifting")),
    "meanflow": Cell({"method": "meanflow"}, (Row("meanflow", "MeanFlow (1 step)", 1, "meanflow1", 1),)),
    "snapflow": Cell({"method": "snapflow"}, (Row("snapflow", "SnapFlow (1 step)", 1, "snapflow1", 1),)),
    "post-fresh": Cell(
        {"method": "drift", "drift.geometry": "pdtd", "init.expert": "fresh"},
        _drift_row("post-fresh", "DriftingVLA from flow: fresh expert, joint update"), parent="flow"),
    "warm-start": Cell(
        {"method": "drift", "drift.geometry": "pdtd", "init.expert": "keep"},
        _drift_row("warm-start", "Warm-start: flow expert kept"), parent="flow"),
    "expert-only": Cell(
        {"method": "drift", "drift.geometry": "pdtd", "init.expert": "fresh", "train.freeze_backbone": True},
        _drift_row("expert-only", "Expert-only: fresh expert, backbone frozen"), parent="flow"),
}

# Paper Table I (methods, all from the same budget) and Table III (post-training ablation).
# The paper's DriftingVLA is post-trained from a trained flow policy (Sec. IV-A), so Table I
# has that row too, beside PDTD trained from scratch as every other method is.
MAIN_ROWS = ("random", "flow-10", "flow-1", "meanflow", "snapflow", "drift-step", "drift-chunk", "drift-pdtd",
             "post-fresh")
ABLATION_ROWS = ("flow-1", "post-fresh", "warm-start", "expert-only")

# A budget: overrides of configs/tabletop.py shared by every cell, and the evaluation size.
# (Every cell saves one checkpoint, at its last step: `cell_config` sets that.)
_CPU_GRID_OVERRIDES = {
    "model.preset": "tiny", "model.image_size": 32, "model.dtype": "float32",
    "drift.num_siblings": 4,
    "data.generate_suites": "all", "data.generate_episodes_per_task": 4,
    "train.steps": 1000, "train.batch_size": 16, "train.lr": 1e-3, "train.warmup_steps": 50,
    "train.end_lr_ratio": 0.05, "train.ema_decay": 0.99, "train.log_every": 50,
}
_GPU_OVERRIDES = {
    "model.preset": "small", "model.image_size": 64, "model.dtype": "bfloat16",
    "drift.num_siblings": 8,
    "data.generate_suites": "all", "data.generate_episodes_per_task": 20,
    "train.steps": 2000, "train.batch_size": 64, "train.lr": 3e-4, "train.warmup_steps": 100,
    "train.end_lr_ratio": 0.05, "train.ema_decay": 0.995, "train.log_every": 100,
}
# The longer GPU budgets differ from `gpu` in warmup, EMA and logging, and from each other
# only in their step count.
_GPU_LONG_OVERRIDES = {**_GPU_OVERRIDES, "train.warmup_steps": 300, "train.ema_decay": 0.999,
                       "train.log_every": 250}
BUDGETS: dict[str, dict] = {
    # One GPU: `small` at 64 px, 20 demos per task (800 demos over 40 tasks), 2000 steps.
    # The session-3 pilot (docs/results.md): PDTD scored 0.15% of 2000 episodes at this
    # budget, so it is too small to decide anything; kept for that record.
    "gpu": {"overrides": _GPU_OVERRIDES, "episodes_per_task": 10, "save_every": 500},
    # The grid's budget since session 35: 8x the `gpu` budget's steps. Piloted with its
    # checkpoints kept every 2000 steps and benchmarks/learning_curve.py (docs/results.md,
    # "GPU pilot of the grid's budget"; one H200, seed 42): flow-10 sampled 13 of 400 against
    # random's 0 (moved 190 against 11), level from 8000 steps on, and 139 of 400 at noise
    # scale 0. The name stays `gpu-pilot` because the grid's records carry it.
    "gpu-pilot": {
        "overrides": {**_GPU_LONG_OVERRIDES, "train.steps": 16_000},
        "episodes_per_task": 10, "save_every": 2000,
    },
    # The grid's first budget, half the steps: session 13 (one H100, seed 42, demonstrator
    # version 1) found flow-10 1 of 400 against random's 0, not clearly above the floor, so
    # the grid moved to `gpu-pilot`. Kept for that record.
    "gpu-8k": {
        "overrides": {**_GPU_LONG_OVERRIDES, "train.steps": 8000},
        "episodes_per_task": 10, "save_every": 2000,
    },
    # What a 2-core CPU fills in about half an hour per seed: `tiny` at 32 px, 4 demos per
    # task. Far too small to learn the tasks; it runs every cell end to end for real.
    "cpu-grid": {"overrides": _CPU_GRID_OVERRIDES, "episodes_per_task": 2, "diagnostics": {"batch": 16, "siblings": 8}},
    # CPU smoke budget for the tests (cpu-grid, shrunk): every code path in a minute.
    "cpu": {
        "overrides": {
            **_CPU_GRID_OVERRIDES,
            "data.generate_suites": "spatial", "data.generate_episodes_per_task": 2,
            "train.steps": 20, "train.batch_size": 8, "train.warmup_steps": 5,
            "train.end_lr_ratio": 0.1, "train.ema_decay": 0.9, "train.log_every": 10,
        },
        "episodes_per_task": 1,
        "suites": "spatial",
        "diagnostics": {"batch": 4, "siblings": 2},
    },
}


# The chunk diagnostics every trained cell records with its rows (conditions x chunks
# generated per condition): benchmarks/chunk_diagnostics.py's defaults, which session 36
# timed at 34 s with the compile on an H100 at `small`. A budget may set its own.
DIAGNOSTICS = {"batch": 64, "siblings": 16}


def budget_suites(budget: str) -> str:
    return BUDGETS[budget].get("suites", "all")


def cell_names(spec: str) -> list[str]:
    names = list(CELLS) if spec == "all" else [c.strip() for c in spec.split(",") if c.strip()]
    bad = [c for c in names if c not in CELLS]
    if bad:
        raise SystemExit(f"unknown cells {bad}; choose from {', '.join(CELLS)} or 'all'")
    return names


# --------------------------------------------------------------------------------------
# Results file: one JSON object per (budget, cell, seed, row), appended.


def read_results(path: pathlib.Path) -> list[dict]:
    if not path.is_file():
        return []
    records = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise SystemExit(f"{path}:{i}: not a JSON line ({err})") from err
    return records


def append_results(path: pathlib.Path, records: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def record_demonstrator(record: dict) -> int:
    """The scripted demonstrator version whose demos a record's run learned from; records
    from before it was recorded (session 30) all learned from version 1's."""
    return int(record.get("demonstrator", 1))


def done_cells(records: list[dict], budget: str, demonstrator: int) -> set[tuple[str, int]]:
    """The (cell, seed) pairs recorded for ``budget`` from ``demonstrator``'s demos."""
    return {(r["cell"], r["seed"]) for r in records
            if r["budget"] == budget and record_demonstrator(r) == demonstrator}
