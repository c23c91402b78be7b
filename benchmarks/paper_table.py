"""The paper's comparisons (Tables I and III) on the MJX tabletop suites, every baseline.

Trains and evaluates any subset of the grid

    methods  drift-pdtd, drift-chunk, drift-step, flow (evaluated at 10 and 1 steps),
             meanflow, snapflow,
             post-fresh, warm-start, expert-only (post-trained from the flow run)
    seeds    42, 43, 44

under one fixed budget (a named set of config overrides: preset, image size, steps, batch,
siblings, data, evaluation episodes; `BUDGETS`), and appends each finished cell's results
to a JSONL file, so the grid fills up across several GPU sessions. Each trained row's record
carries benchmarks/chunk_diagnostics.py's report on the cell's final checkpoint (per action
channel: amplitude, mode coverage, the instruction's effect). `table` then assembles the
Markdown tables (per suite and overall, mean ± sample std over seeds, NFE and latency
columns; the paper's claims tested on the pooled episodes, with z scores; the diagnostics'
per-channel figures per method) into docs/results.md and draws the bar chart. The cells,
rows, budgets and the results file are defined in benchmarks/grid_cells.py, the tables in
benchmarks/grid_tables.py; this script runs the cells, schedules them and is the CLI.

The post-training cells follow the paper (Sec. IV-A, V-D): the `flow` run of the same seed
plays the flow-pretrained pi0.5, then
  * post-fresh: fresh action expert, backbone and expert trained jointly (DriftingVLA's
    recipe; the ablation table's reference row),
  * warm-start: the flow expert kept and trained with the drifting objective,
  * expert-only: fresh expert, backbone frozen.
Every cell trains for the budget's steps, so a post-trained cell has seen twice the steps
of a from-scratch one; the tables say so. A post-trained cell needs its parent's final
checkpoint on this machine: when the parent's rows are recorded already (on another
machine), the grid trains the parent again first, for training only (`--evaluate-parents`:
evaluated too, its rows recorded as repeats that the tables ignore).

    # GPU: the grid's budget; finished cells are skipped, so repeat it to continue the grid
    # (benchmarks/gpu_session.sh runs a device session of it detached, with flow's extras)
    python benchmarks/paper_table.py run --budget gpu-pilot --seeds 42,43 --cells all --jobs 3 \\
        --results docs/results/paper_grid.jsonl
    # with a time limit: stop starting cells that cannot finish, cut the running cell furthest
    # from done when the running cells together would end past it, kill what runs past it
    # (cells cut resume from their last checkpoint on the same machine)
    python benchmarks/paper_table.py run --budget gpu-pilot --seeds 42 --cells flow --deadline-s 540 ...
    # from another shell: cut one cell of that running grid (say, to let the other finish in
    # the time left); its checkpoints stay, the next run resumes it
    python benchmarks/paper_table.py cut --budget gpu-pilot --cells drift-chunk --seeds 42
    # CPU smoke test of the whole pipeline (tiny model: numbers mean nothing)
    python benchmarks/paper_table.py run --budget cpu --cells flow,drift-pdtd --seeds 42 \\
        --results /tmp/grid.jsonl --runs-dir /tmp/grid
    # tables + chart
    python benchmarks/paper_table.py table --results docs/results/paper_grid.jsonl --budget gpu-pilot \\
        --latency docs/results/latency_methods_small64_h100.json --out docs/results.md

Data: one demo dataset per data setting (generated once, seed 0, shared by every cell,
seed and budget with the same suites, pixels and demo count); only the training/evaluation
seed varies. docs/results.md has the budgets' story and the commands for the GPU grid.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import time


# The grid's definitions and tables live in modules of their own; their names are re-exported
# here, so that this script stays the grid's one entry point (and its tests' one module).
from grid_cells import (  # noqa: F401
    ABLATION_ROWS, BUDGETS, CELLS, DATA_SEED, DIAGNOSTICS, MAIN_ROWS, SEEDS, SUITES, Cell, Row, append_results,
    budget_suites, cell_names, done_cells, read_results, record_demonstrator)
from grid_tables import (  # noqa: F401
    BEGIN, DIAGNOSTIC_FIGURES, END, MILESTONE_COUNTS, aggregate, bar_chart, claims_table,
    diagnostics_tables, episode_counts, fmt_pct, latency_ms, make_tables, markdown_table, mean_std, rows_by_name)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def demonstrator_of(run: pathlib.Path) -> int:
    """The demonstrator version of the demos a run trained on (`driftjax.train.run_demonstrator`:
    its checkpoints' record, else its dataset's); 1 where neither records one (older runs)."""
    from driftjax.train import run_demonstrator

    return int(run_demonstrator(run) or 1)


# --------------------------------------------------------------------------------------
# One cell (runs in its own process: a crash or OOM costs that cell only).


def cell_config(budget: str, cell: str, seed: int, runs_dir: pathlib.Path, keep_every: int = 0):
    from driftjax import configlib

    config = configlib.load_config_file("tabletop")
    for key, value in {**BUDGETS[budget]["overrides"], **CELLS[cell].overrides}.items():
        configlib.apply_override(config, key, value if isinstance(value, str) else repr(value))
    config.seed = seed
    config.data.path = str(data_dir(runs_dir, budget))
    config.data.generate = False  # generated once by the parent, before any cell starts
    config.run_dir = str(run_dir(runs_dir, budget, cell, seed))
    # One checkpoint kept; saved every `save_every` steps so that a cell cut at the deadline
    # resumes there on the next run on the same machine (a fresh machine starts over).
    config.train.save_every = BUDGETS[budget].get("save_every", config.train.steps)
    config.train.keep_last = 1
    config.train.keep_every = keep_every  # extra checkpoints for a learning curve; training is unchanged
    config.train.progress = False
    config.eval.enabled = False
    parent = CELLS[cell].parent
    if parent:
        config.init["from"] = str(run_dir(runs_dir, budget, parent, seed))
    return config


def data_dir(runs_dir: pathlib.Path, budget: str) -> pathlib.Path:
    """The demo dataset's directory: named by what it holds (the demonstrator's version
    too), so budgets that differ only in training share one dataset (generating it is
    minutes on a fresh GPU machine) and another demonstrator's never passes for today's."""
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    o = BUDGETS[budget]["overrides"]
    suites = o["data.generate_suites"].replace(",", "+")
    return runs_dir / (f"data-{suites}-{o['model.image_size']}px-{o['data.generate_episodes_per_task']}demos"
                       f"-d{DEMONSTRATOR_VERSION}")


def run_dir(runs_dir: pathlib.Path, budget: str, cell: str, seed: int) -> pathlib.Path:
    return runs_dir / f"{budget}-{cell}-s{seed}"


def latest_step(path: pathlib.Path) -> int | None:
    """The newest finished checkpoint's step in a run directory (orbax's in-progress
    directories carry a suffix, so only all-digit names count), or None."""
    ckpts = path / "checkpoints"
    steps = [int(p.name) for p in ckpts.iterdir() if p.name.isdigit()] if ckpts.is_dir() else []
    return max(steps, default=None)


def is_trained(path: pathlib.Path, budget: str) -> bool:
    """Whether the run holds its budget's final checkpoint (what a child cell starts from)."""
    return latest_step(path) == BUDGETS[budget]["overrides"]["train.steps"]


def last_metrics(path: pathlib.Path) -> dict:
    """The last line of a run's metrics.jsonl ({} if none)."""
    lines = (path / "metrics.jsonl").read_text().splitlines() if (path / "metrics.jsonl").is_file() else []
    return json.loads(lines[-1]) if lines else {}


def child_data(budget: str, runs_dir: pathlib.Path) -> None:
    """Generates the budget's demo dataset (once; a no-op when present)."""
    from driftjax.compile_cache import enable_compilation_cache
    from driftjax.train import prepare_data

    enable_compilation_cache()
    config = cell_config(budget, "flow", DATA_SEED, runs_dir)
    config.data.generate = True
    prepare_data(config, config.model.image_size)


def cell_diagnostics(run: pathlib.Path, budget: str, num_steps: int | None) -> dict | None:
    """benchmarks/chunk_diagnostics.py's report on a trained cell's final checkpoint, sampled
    as its row is (``num_steps``; None: the method's own): per action channel the chunks'
    amplitude against the demos', their spread, their nearest distance to the demo, the
    instruction's effect and the drifting field's geometry, the evidence the analysis
    compares methods by. None, with the error printed, if the diagnosis fails: it never
    costs a cell its evaluation."""
    from chunk_diagnostics import diagnose  # benchmarks/ is on sys.path, as for any script here

    size = BUDGETS[budget].get("diagnostics", DIAGNOSTICS)
    t0 = time.time()
    try:
        report = diagnose(run, None, size["batch"], size["siblings"], seed=0, num_steps=num_steps)
    except Exception as e:  # noqa: BLE001 - printed, and the cell is recorded without it
        print(f"chunk diagnostics of {run} failed ({type(e).__name__}: {e}); recording the cell without them",
              flush=True)
        return None
    report["seconds"] = round(time.time() - t0, 1)
    return report


def row_evaluation(budget: str, config, row: Row, seed: int) -> dict:
    """The evaluator's arguments for a cell's row (episodes, suites, sampler steps), shared
    by the cell's evaluation and by the compile that warms it (`child_warm_eval`)."""
    return {"suites": budget_suites(budget), "episodes_per_task": BUDGETS[budget]["episodes_per_task"],
            "replan_steps": config.eval.replan_steps, "num_steps": row.num_steps, "seed": seed}


def child_precompile(budget: str, cell: str, seed: int, runs_dir: pathlib.Path) -> None:
    """Compiles a cell's train step into the persistent cache from shapes alone (no data
    needed), so the cell, started later on this machine, skips that compile."""
    from driftjax.train import precompile

    seconds = precompile(cell_config(budget, cell, seed, runs_dir))
    print(f"compiled {cell}'s train step in {seconds:.0f} s", flush=True)


NOTHING_TO_COMPILE = 3  # `child_warm_eval`'s exit status where evaluations do not run on MJX


def programs_dir(run: pathlib.Path) -> pathlib.Path:
    """Where a cell's evaluation rollouts exported ahead are kept (`child_warm_eval`)."""
    return run / "programs"


def child_warm_eval(budget: str, cell: str, seed: int, runs_dir: pathlib.Path) -> None:
    """Exports a training cell's evaluation rollouts (every row's) from its newest
    checkpoint into `programs_dir` and compiles them into the persistent cache: the
    programs take the params as an argument, so the final checkpoint's evaluation, later in
    the cell's own process, loads them without tracing and finds their compile there. Where
    they cannot be exported, they are compiled the ordinary way (the evaluation then traces
    them and finds that compile)."""
    from driftjax import evaluate
    from driftjax.compile_cache import enable_compilation_cache
    from driftjax.runtime import load_policy

    if evaluate.default_backend() != "mjx":
        print("evaluations run on MuJoCo C here, not MJX: nothing to compile ahead", flush=True)
        raise SystemExit(NOTHING_TO_COMPILE)
    enable_compilation_cache()
    config = cell_config(budget, cell, seed, runs_dir)
    policy = load_policy(config.run_dir)
    for row in CELLS[cell].rows:
        t0 = time.time()
        kwargs = row_evaluation(budget, config, row, seed)
        try:
            n = evaluate.export_evaluation(policy, programs_dir(pathlib.Path(config.run_dir)), **kwargs)
            how = "exported and compiled"
        except Exception as e:  # noqa: BLE001 - an optimization: the cell then traces its rollouts
            print(f"exporting {row.name}'s rollouts failed ({type(e).__name__}: {e}); compiling them only", flush=True)
            n, how = evaluate.compile_evaluation(policy, **kwargs), "compiled"
        print(f"{how} {row.name}'s {n} suite rollouts (from step {policy.step}) in {time.time() - t0:.0f} s",
              flush=True)


def child_cell(budget: str, cell: str, seed: int, runs_dir: pathlib.Path, out_json: pathlib.Path,
               videos: int = 0, keep_every: int = 0, train_only: bool = False) -> None:
    """Trains one cell, evaluates its rows (``videos`` GIFs per suite of the first row, in
    ``<run_dir>/eval/videos``), writes their records to ``out_json``. ``train_only``: a
    parent trained again for its post-training cells, whose rows are recorded already:
    train it (or find it trained) and write no records."""
    import jax

    from driftjax import evaluate
    from driftjax.compile_cache import enable_compilation_cache
    from driftjax.envs.expert import DEMONSTRATOR_VERSION
    from driftjax.train import train

    enable_compilation_cache()
    config = cell_config(budget, cell, seed, runs_dir, keep_every)
    rd = pathlib.Path(config.run_dir)
    resumed_from = latest_step(rd) if CELLS[cell].trains else None
    if resumed_from is not None and (found := demonstrator_of(rd)) != DEMONSTRATOR_VERSION:
        raise SystemExit(f"{rd} was trained on demonstrator {found}'s demos, not today's "
                         f"{DEMONSTRATOR_VERSION}: delete it (or pass another --runs-dir) to train the cell afresh")
    t0 = time.time()
    if not CELLS[cell].trains:
        metrics = {}
    elif is_trained(rd, budget):  # trained by a run that was cut while evaluating
        print(f"{rd} is trained already (step {latest_step(rd)})" + ("" if train_only else ": evaluating only"),
              flush=True)
        metrics = last_metrics(rd)
    else:  # fresh, or resumed from the checkpoint of a run cut at the deadline
        metrics = train(config, resume=resumed_from is not None).get("metrics") or last_metrics(rd)
    train_s = time.time() - t0
    if train_only:
        print(f"trained only, in {train_s:.0f} s: {cell} s{seed}'s rows are recorded already, so it is not "
              "evaluated again", flush=True)
        out_json.write_text("[]")
        return
    # whose demos it learned from (a random policy learns from none: today's)
    demonstrator = demonstrator_of(rd) if CELLS[cell].trains else DEMONSTRATOR_VERSION
    records = []
    for row in CELLS[cell].rows:
        t1 = time.time()
        report = evaluate.evaluate_run(
            config.run_dir if CELLS[cell].trains else None, **row_evaluation(budget, config, row, seed),
            use_ema=True, videos=videos if row is CELLS[cell].rows[0] else 0,
            random_actions=not CELLS[cell].trains, out_dir=pathlib.Path(config.run_dir) / "eval",
            programs=programs_dir(rd) if CELLS[cell].trains else None,
        )
        eval_s = time.time() - t1
        diagnostics = cell_diagnostics(rd, budget, row.num_steps) if CELLS[cell].trains else None
        records.append({
            "budget": budget, "cell": cell, "row": row.name, "seed": seed, "nfe": row.nfe,
            "device": jax.devices()[0].device_kind,
            "demonstrator": demonstrator,
            "train_steps": int(config.train.steps) if CELLS[cell].trains else 0,
            "train_seconds": round(train_s, 1), "eval_seconds": round(eval_s, 1),
            "resumed_from_step": resumed_from,  # train_seconds covers only the steps after it
            "final_metrics": metrics,
            "overall": report["overall"],
            "suites": {s["suite"]: {k: s[k] for k in ("successes", "episodes", "rate", "ci95", *evaluate.COUNTS, "tasks")
                                    if k in s}
                       for s in report["suites"]},
            "budget_overrides": BUDGETS[budget]["overrides"], "cell_overrides": CELLS[cell].overrides,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "videos": [v for s in report["suites"] for v in s.get("videos", [])],
            "chunk_diagnostics": diagnostics,
        })
    out_json.write_text(json.dumps(records))


# --------------------------------------------------------------------------------------
# The scheduler: runs cells as subprocesses, `jobs` at a time, parents before children.


@dataclasses.dataclass
class Job:
    cell: str
    seed: int
    proc: subprocess.Popen
    started: float
    out_json: pathlib.Path
    log: pathlib.Path
    evaluates: bool = True  # False: a parent trained again only for its post-training cells


def _child_env(jobs: int) -> dict:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    if jobs > 1 and "XLA_PYTHON_CLIENT_MEM_FRACTION" not in env:
        # Several trainings share one card: give each an equal slice of JAX's pool.
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.9 / jobs:.3f}"
    return env


def _spawn(args_list: list[str], log: pathlib.Path, env: dict) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen([sys.executable, __file__, *args_list], stdout=log.open("w"), stderr=subprocess.STDOUT,
                            env=env, cwd=ROOT)


def dataset_compiled(data_log: pathlib.Path) -> bool:
    """Whether the demo dataset's process says all its MJX generation rollouts are compiled
    (the generation left then runs on the card, the CPU free; since session 41 the first
    suites are generated while the last ones still compile).
    The grid holds the train steps' compiles back until then or until that process ends:
    session 39 ran two beside the dataset's own compile, which took 167 s instead of
    100-119, theirs 110 s instead of 54, and the dataset was ready 100 s later than before.
    (Where no such line comes, generating on MuJoCo C or one suite, they wait for the
    dataset.)"""
    from driftjax.train import GENERATION_COMPILED

    try:
        return GENERATION_COMPILED in data_log.read_text(errors="replace")
    except OSError:
        return False


class CompileAhead:
    """Compiles, each in a process of its own and into the persistent cache, what the cells
    would otherwise compile on the card's time (docs/results.md, "Running the GPU grid"):

    * the train steps of cells still waiting (`child_precompile`, from shapes alone, so
      during the demo dataset's generation too, once its own compile is done),
      ``slots`` at a time, one per cell name (the seed does not change the program);
    * the evaluation rollouts of each running cell (`child_warm_eval`), from its first
      checkpoint, while it trains on.

    Nothing waits on them: a cell that starts before its compile is done compiles for
    itself, and a compile that fails costs nothing but its log. They get the cells' memory
    fraction (the evaluation's chunk size follows it) but allocate as they go, beside the
    cells' preallocated pools.
    """

    def __init__(self, budget: str, runs_dir: pathlib.Path, env: dict, slots: int, t_start: float):
        self.budget, self.runs_dir, self.slots, self.t_start = budget, runs_dir, slots, t_start
        self.env = {**env, "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        self.procs: dict[tuple[str, str, int], tuple[subprocess.Popen, pathlib.Path, float]] = {}
        self.steps_started: set[str] = set()  # cell names: the seed does not change the program
        self.evals_started: set[tuple[str, int]] = set()  # (cell, seed)
        self.evaluations_on_mjx = True  # until a compile says they run on MuJoCo C (a CPU)

    def _say(self, what: str) -> None:
        print(f"[{time.time() - self.t_start:5.0f}s] {what}", flush=True)

    def _start(self, kind: str, cell: str, seed: int) -> None:
        log = self.runs_dir / "logs" / f"{self.budget}-{cell}-s{seed}-{kind}.log"
        proc = _spawn([f"_{kind.replace('-', '_')}", "--budget", self.budget, "--cell", cell, "--seed", str(seed),
                       "--runs-dir", str(self.runs_dir)], log, self.env)
        self.procs[(kind, cell, seed)] = (proc, log, time.time())

    def poll(self, waiting: list[tuple[str, int]], running: list[Job], hold_train_steps: bool = False) -> None:
        """Reaps finished compiles and starts the next: ``waiting`` cells in launch order,
        ``running`` the cells training or evaluating now; ``hold_train_steps``: start no
        train-step compile yet (the dataset's own compile may be running, `dataset_compiled`)."""
        for (kind, cell, seed), (proc, log, t0) in list(self.procs.items()):
            if (rc := proc.poll()) is not None:
                del self.procs[(kind, cell, seed)]
                if rc == NOTHING_TO_COMPILE and kind == "warm-eval":
                    self.evaluations_on_mjx = False
                    self._say("evaluations run on MuJoCo C on this machine: none is compiled ahead")
                    continue
                what = "train step" if kind == "precompile" else "evaluation"
                outcome = f"in {time.time() - t0:.0f} s" if rc == 0 else f"FAILED (rc {rc}; it compiles in the cell; {log})"
                self._say(f"compiled {cell} s{seed}'s {what} ahead {outcome}")
        busy = sum(kind == "precompile" for kind, _, _ in self.procs)
        for c, s in () if hold_train_steps else waiting:
            if busy >= self.slots:
                break
            if (c in self.steps_started or not CELLS[c].trains
                    or is_trained(run_dir(self.runs_dir, self.budget, c, s), self.budget)):
                continue
            self.steps_started.add(c)
            self._start("precompile", c, s)
            busy += 1
        for job in running if self.evaluations_on_mjx else ():
            rd = run_dir(self.runs_dir, self.budget, job.cell, job.seed)
            if ((job.cell, job.seed) in self.evals_started or not CELLS[job.cell].trains or not job.evaluates
                    or latest_step(rd) is None or is_trained(rd, self.budget)):
                continue
            self.evals_started.add((job.cell, job.seed))
            self._start("warm-eval", job.cell, job.seed)

    def cancel(self, cell: str, seed: int) -> None:
        """Stops a cut cell's evaluation compile (a train step's may serve another seed)."""
        if (entry := self.procs.pop(("warm-eval", cell, seed), None)) is not None:
            entry[0].kill()
            entry[0].wait()

    def close(self) -> None:
        for proc, _, _ in self.procs.values():
            proc.kill()
            proc.wait()
        self.procs.clear()


def cut_request(runs_dir: pathlib.Path, budget: str, cell: str, seed: int) -> pathlib.Path:
    """The file whose presence asks a running grid to cut one cell (``paper_table.py cut``):
    killed if it runs (its checkpoints stay, so a later run resumes it), not started if it
    waits. Killing the cell's process by a pattern would also match the scheduler, whose
    command line names every cell."""
    return runs_dir / "logs" / f"{budget}-{cell}-s{seed}.cut"


def request_cut(args) -> int:
    runs_dir = pathlib.Path(args.runs_dir).resolve()
    for s in (int(s) for s in args.seeds.split(",")):
        for c in cell_names(args.cells):
            path = cut_request(runs_dir, args.budget, c, s)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(f"cut asked for at {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
            print(f"asked the running grid to cut {c} s{s} ({path})", flush=True)
    return 0


def deadline_request(runs_dir: pathlib.Path, budget: str) -> pathlib.Path:
    """The file that moves a running grid's deadline (``paper_table.py deadline``): the new
    deadline as this machine's clock (seconds since the epoch), 0 for none. A grid's
    ``--deadline-s`` is set before its machine comes, from a start of unknown length
    (session 39's took 76 s, session 38's ~265); the session's first reply says how much
    device time is left, and this lets the next call say so to the grid."""
    return runs_dir / "logs" / f"{budget}.deadline"


def request_deadline(args) -> int:
    if args.in_s < 0:
        raise SystemExit(f"--in-s must be >= 0 (0: no deadline), got {args.in_s}")
    path = deadline_request(pathlib.Path(args.runs_dir).resolve(), args.budget)
    path.parent.mkdir(parents=True, exist_ok=True)
    at = time.time() + args.in_s if args.in_s else 0.0
    path.write_text(f"{at:.3f}\n")
    when = f"in {args.in_s:.0f} s, at {time.strftime('%H:%M:%S', time.localtime(at))}" if at else "none"
    print(f"asked the running grid to move its deadline: {when} ({path})", flush=True)
    return 0


def read_deadline(path: pathlib.Path, t_start: float) -> float | None:
    """A deadline request as seconds from ``t_start`` (0: none), None if there is none or
    it cannot be read (one being written is read on the next poll)."""
    try:
        at = float(path.read_text().strip())
    except (OSError, ValueError):
        return None
    return max(at - t_start, 1e-3) if at else 0.0


_STEP_LINE = re.compile(r"^step (\d+)/(\d+) .* ([0-9.]+) steps/s$", re.MULTILINE)


RATE_WINDOW = 8  # progress intervals averaged: 2000 steps at gpu-pilot, one checkpoint save among them


def training_progress(log: pathlib.Path) -> tuple[int, int, float] | None:
    """(step, total steps, steps/s) of a cell's training log (driftjax.train prints a line
    every `log_every` steps): the newest step, and the rate over the last ``RATE_WINDOW``
    intervals (their steps over their time, so a checkpoint's save is counted once in its
    window instead of being taken for the card's speed: session 38 cut a cell 4 s short of
    the deadline's margin on the one interval that held a save). None before the second
    line, since the first one's rate includes the train step's compile."""
    try:
        lines = _STEP_LINE.findall(log.read_text(errors="replace"))  # a cell's log is a few kB while it trains
    except OSError:
        return None
    if len(lines) < 2:
        return None
    step, total, _ = lines[-1]
    rates = [float(r) for _, _, r in lines[1:][-RATE_WINDOW:]]
    return int(step), int(total), len(rates) / sum(1 / max(r, 1e-9) for r in rates)


def cuts_for_deadline(progress: list[tuple[int, float, float] | None], time_left: float) -> list[int]:
    """Which of the running cells to cut so that the others end before a deadline.

    ``progress``: per running cell (remaining training steps, steps/s, seconds its
    evaluation still needs), None while its rate is not known yet. One training saturates
    the card (session 36: two drifting trainings ran at 16.9 steps/s each, one alone at
    34.7), so the card's throughput is the sum of the running rates, whichever cells are
    left to share it, and they end, at the latest, after all their remaining steps at that
    throughput plus the longest evaluation. While that is past ``time_left``, the cell
    furthest from done is cut (its steps are the most to save), until the rest fit or one
    is left (the deadline itself stops that one). Returns indices into ``progress``; none
    while any rate is unknown.
    """
    if len(progress) < 2 or any(p is None for p in progress):
        return []
    throughput = max(sum(p[1] for p in progress), 1e-9)
    left = sorted(range(len(progress)), key=lambda i: progress[i][0])  # nearest to done first
    cuts = []
    while len(left) > 1:
        steps = sum(progress[i][0] for i in left)
        if steps / throughput + max(progress[i][2] for i in left) <= time_left:
            break
        cuts.append(left.pop())
    return cuts


def _tail(path: pathlib.Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def plan_line(budget: str, wanted: int, already: int, to_run: int, jobs: int, results_path,
              parents_evaluated: bool = False) -> str:
    """The grid's opening line. ``to_run`` counts the parents it trains again for post-training
    cells whose parent checkpoint is not on this machine, so it can exceed ``wanted - already``;
    ``parents_evaluated``: whether those are evaluated again too (``--evaluate-parents``)."""
    parents = to_run - (wanted - already)
    how = "" if parents_evaluated else ", trained only"
    again = f" ({parents} of them a parent trained again for its post-training cells{how})" if parents else ""
    return (f"paper grid, budget {budget!r}: {wanted} cells wanted, {already} already in {results_path}, "
            f"{to_run} to run{again}, {jobs} at a time")


def run_grid(args) -> int:
    results_path = pathlib.Path(args.results)
    runs_dir = pathlib.Path(args.runs_dir).resolve()
    budget = args.budget
    seeds = [int(s) for s in args.seeds.split(",")]
    wanted = [(c, s) for s in seeds for c in cell_names(args.cells)]
    train_only = set()  # (cell, seed): parents trained again only for their post-training cells
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    done = done_cells(read_results(results_path), budget, DEMONSTRATOR_VERSION)
    todo = [(c, s) for c, s in wanted if (c, s) not in done]
    already = len(wanted) - len(todo)
    # A child cell needs its parent's checkpoint on this machine: retrain the parent if it
    # was recorded elsewhere, by default for training only (its rows are in the results; a
    # second evaluation would cost ~300 s of a session's card and count for nothing in the
    # tables), with --evaluate-parents as a repeat run (recorded, not tabulated).
    for c, s in list(todo):
        parent = CELLS[c].parent
        parent_dir = parent and run_dir(runs_dir, budget, parent, s)
        if parent and (parent, s) not in todo and not (is_trained(parent_dir, budget)
                                                       and demonstrator_of(parent_dir) == DEMONSTRATOR_VERSION):
            todo.insert(0, (parent, s))
            if not args.evaluate_parents:
                train_only.add((parent, s))
    # Parents first (others wait on them), then by seed, so a partial run completes seeds.
    todo.sort(key=lambda cs: (cs[1], CELLS[cs[0]].parent is not None))
    print(plan_line(budget, len(wanted), already, len(todo), args.jobs, results_path, args.evaluate_parents),
          flush=True)
    if not todo:
        return 0
    t_start = time.time()
    env = _child_env(args.jobs)

    ahead = CompileAhead(budget, runs_dir, env, args.jobs, t_start) if args.compile_ahead else None
    try:
        return _schedule(args, todo, done, seeds, results_path, runs_dir, env, t_start, ahead, train_only)
    finally:
        if ahead is not None:
            ahead.close()


def _schedule(args, todo, done, seeds, results_path, runs_dir, env, t_start, ahead, train_only) -> int:
    """`run_grid`'s loop: the demo dataset, then the cells, ``args.jobs`` at a time; the
    (cell, seed) pairs in ``train_only`` are trained and not evaluated."""
    budget = args.budget
    logs = runs_dir / "logs"
    for c, s in todo:  # a request left by an earlier run is not this run's (one made from here on is)
        cut_request(runs_dir, budget, c, s).unlink(missing_ok=True)
    moved = deadline_request(runs_dir, budget)
    moved.unlink(missing_ok=True)
    deadline_s = args.deadline_s  # seconds from t_start, 0: none; a request moves it

    def follow_deadline() -> None:
        nonlocal deadline_s
        if (asked := read_deadline(moved, t_start)) is not None:
            moved.unlink(missing_ok=True)
            deadline_s = asked
            said = f"{asked:.0f} s from the start" if asked else "none"
            print(f"[{time.time() - t_start:5.0f}s] deadline moved as asked: {said}", flush=True)
    if any(CELLS[c].trains for c, _ in todo):  # the random floor alone needs no demos (~4 min on a GPU)
        data_log = logs / f"data-{budget}.log"
        print(f"[{0:5.0f}s] demo dataset {data_dir(runs_dir, budget)} (log {data_log})", flush=True)
        proc = _spawn(["_data", "--budget", budget, "--runs-dir", str(runs_dir)], data_log, env)
        generation_compiled = False  # once its log says so, it is not read again
        while proc.poll() is None:
            follow_deadline()
            if ahead is not None:
                generation_compiled = generation_compiled or dataset_compiled(data_log)
                ahead.poll(todo, [], hold_train_steps=not generation_compiled)
            time.sleep(2)
        if proc.returncode != 0:
            print(f"dataset generation failed:\n{_tail(data_log)}", file=sys.stderr)
            return 1
        print(f"[{time.time() - t_start:5.0f}s] dataset ready", flush=True)

    running: list[Job] = []
    finished: set[tuple[str, int]] = set()
    failed: set[tuple[str, int]] = set()
    estimate = args.cell_estimate_s

    def stop(job: Job, what: str) -> None:
        """Kills a running cell, unrecorded; its checkpoints stay for the next run to resume."""
        job.proc.kill()
        job.proc.wait()
        if ahead is not None:
            ahead.cancel(job.cell, job.seed)
        running.remove(job)
        failed.add((job.cell, job.seed))
        print(f"[{time.time() - t_start:5.0f}s] {what} (not recorded; the next run on this machine resumes it from "
              "its last checkpoint)", flush=True)

    while todo or running:
        follow_deadline()
        elapsed = time.time() - t_start
        for job in list(running):
            rc = job.proc.poll()
            if rc is None and cut_request(runs_dir, budget, job.cell, job.seed).exists():
                stop(job, f"cut {job.cell} s{job.seed} as asked")
                continue
            if rc is None:
                if deadline_s and elapsed > deadline_s:
                    stop(job, f"killed {job.cell} s{job.seed} at the deadline")
                continue
            running.remove(job)
            took = time.time() - job.started
            if rc == 0 and job.out_json.is_file():
                finished.add((job.cell, job.seed))
                if not job.evaluates:  # shorter than a cell: it sets no estimate
                    print(f"[{elapsed:5.0f}s] trained {job.cell} s{job.seed} in {took:.0f} s for its post-training "
                          "cells (not evaluated: its rows are recorded already)", flush=True)
                    continue
                records = json.loads(job.out_json.read_text())
                if (job.cell, job.seed) in done:
                    for r in records:
                        r["repeat"] = True
                append_results(results_path, records)
                estimate = max(estimate, took)  # the slowest cell seen (or the given estimate)
                rates = ", ".join(f"{r['row']} {100 * r['overall']['rate']:.1f}%" for r in records)
                print(f"[{elapsed:5.0f}s] done {job.cell} s{job.seed} in {took:.0f} s: {rates}", flush=True)
            else:
                failed.add((job.cell, job.seed))
                print(f"[{elapsed:5.0f}s] FAILED {job.cell} s{job.seed} (rc {rc}); log {job.log}:\n{_tail(job.log)}",
                      flush=True)
        if deadline_s and len(running) > 1:  # cut what would keep the others from ending in time
            progress = []
            for job in running:
                tail = args.eval_estimate_s * len(CELLS[job.cell].rows) if job.evaluates else 0.0
                if not CELLS[job.cell].trains:  # the random floor only evaluates
                    progress.append((0, 0.0, tail))
                elif (p := training_progress(job.log)) is None:
                    progress.append(None)
                else:
                    step, total, rate = p
                    progress.append((total - step, rate, tail))
            for i, job in [(i, running[i]) for i in cuts_for_deadline(progress, deadline_s - elapsed)]:
                stop(job, f"cut {job.cell} s{job.seed} ({progress[i][0]} steps left): the running cells would not all "
                          f"end before the deadline ({deadline_s:.0f} s), the others go on")
        # Launch what is ready.
        for c, s in list(todo):
            if len(running) >= args.jobs:
                break
            if cut_request(runs_dir, budget, c, s).exists():
                todo.remove((c, s))
                failed.add((c, s))
                print(f"[{time.time() - t_start:5.0f}s] not starting {c} s{s}: cut as asked", flush=True)
                continue
            parent = CELLS[c].parent
            if parent:
                if (parent, s) in failed:
                    todo.remove((c, s))
                    failed.add((c, s))
                    print(f"skipping {c} s{s}: its parent {parent} failed", flush=True)
                    continue
                if not is_trained(run_dir(runs_dir, budget, parent, s), budget) or any(
                        (j.cell, j.seed) == (parent, s) for j in running):
                    continue
            if deadline_s and time.time() - t_start + estimate > deadline_s:
                print(f"[{time.time() - t_start:5.0f}s] not starting {c} s{s}: it would not finish before the "
                      f"deadline ({estimate:.0f} s per cell)", flush=True)
                todo.remove((c, s))
                continue
            todo.remove((c, s))
            rd = run_dir(runs_dir, budget, c, s)
            if rd.exists() and latest_step(rd) is None:  # cut before its first checkpoint: start clean
                shutil.rmtree(rd)
            out_json = logs / f"{budget}-{c}-s{s}.json"
            out_json.unlink(missing_ok=True)
            log = logs / f"{budget}-{c}-s{s}.log"
            videos = args.videos if c in args.video_cells.split(",") and s == seeds[0] else 0
            evaluates = (c, s) not in train_only
            job = Job(c, s, _spawn(["_cell", "--budget", budget, "--cell", c, "--seed", str(s), "--runs-dir",
                                    str(runs_dir), "--out-json", str(out_json), "--videos", str(videos),
                                    "--keep-every", str(args.keep_every), *([] if evaluates else ["--train-only"])],
                                   log, env),
                      time.time(), out_json, log, evaluates)
            running.append(job)
            how = "" if evaluates else " to train only"
            print(f"[{time.time() - t_start:5.0f}s] started {c} s{s}{how} (log {log})", flush=True)
        if ahead is not None:
            ahead.poll(todo, running)
        if todo and not running and all(
                CELLS[c].parent and not is_trained(run_dir(runs_dir, budget, CELLS[c].parent, s), budget) for c, s in todo):
            for c, s in todo:
                print(f"cannot run {c} s{s}: no checkpoint of its parent {CELLS[c].parent}", flush=True)
            break
        time.sleep(2)
    parents = len(finished & train_only)
    also = f" (and trained {parents} parent{'s' * (parents > 1)} only)" if parents else ""
    cells = len(finished) - parents
    print(f"[{time.time() - t_start:5.0f}s] finished {cells} cell{'s' * (cells != 1)}{also}, {len(failed)} failed or cut; "
          f"results in {results_path}", flush=True)
    return 0 if not failed else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and evaluate grid cells, appending to the results file")
    r.add_argument("--budget", default="gpu-pilot", choices=sorted(BUDGETS))
    r.add_argument("--cells", default="all", help=f"comma-separated, from {','.join(CELLS)}, or all")
    r.add_argument("--seeds", default="42,43")
    r.add_argument("--results", default="docs/results/paper_grid.jsonl")
    r.add_argument("--runs-dir", default="runs/paper")
    r.add_argument("--jobs", type=int, default=1, help="cells trained at once (they share the device)")
    r.add_argument("--deadline-s", type=float, default=0.0,
                   help="seconds from the start: do not start cells that would end after it, cut running cells "
                        "that would keep the others from ending before it, kill what runs past it")
    r.add_argument("--eval-estimate-s", type=float, default=170.0,
                   help="seconds a cell's row needs after training (evaluation and diagnostics: ~170 s on an H100 "
                        "at gpu-pilot), for the deadline's projection")
    r.add_argument("--videos", type=int, default=0, help="GIFs per suite for --video-cells (first seed only)")
    r.add_argument("--video-cells", default="drift-pdtd,flow", help="cells whose evaluation writes --videos")
    r.add_argument("--cell-estimate-s", type=float, default=0.0,
                   help="expected seconds per cell before one has finished (then the slowest seen)")
    r.add_argument("--no-compile-ahead", dest="compile_ahead", action="store_false",
                   help="do not compile the cells' train steps and evaluations ahead in processes of their own "
                        "(beside the dataset's generation and the trainings)")
    r.add_argument("--evaluate-parents", action="store_true",
                   help="evaluate a parent trained again for its post-training cells (whose rows are recorded "
                        "already) and record its rows as repeats; by default it is trained only")
    r.add_argument("--keep-every", type=int, default=0,
                   help="also keep every Nth step's checkpoint (for benchmarks/learning_curve.py; "
                        "~0.9 GB each at `small`)")
    t = sub.add_parser("table", help="assemble docs/results.md tables and the chart")
    t.add_argument("--results", default="docs/results/paper_grid.jsonl")
    t.add_argument("--budget", default="gpu-pilot", choices=sorted(BUDGETS))
    t.add_argument("--latency", default=None, help="latency.json from benchmarks/latency.py --methods ...")
    t.add_argument("--out", default="docs/results.md")
    t.add_argument("--chart", default="docs/images/paper_results.png", help="bar chart PNG path")
    t.add_argument("--demonstrator", type=int, default=None,
                   help="tabulate only runs that learned from this demonstrator version's demos "
                        "(default: the newest among the budget's records)")
    k = sub.add_parser("cut", help="ask the grid running with this budget and runs dir to cut cells (resumable)")
    k.add_argument("--budget", default="gpu-pilot", choices=sorted(BUDGETS))
    k.add_argument("--cells", required=True, help=f"comma-separated, from {','.join(CELLS)}, or all")
    k.add_argument("--seeds", required=True)
    k.add_argument("--runs-dir", default="runs/paper")
    m = sub.add_parser("deadline", help="move the deadline of the grid running with this budget and runs dir")
    m.add_argument("--budget", default="gpu-pilot", choices=sorted(BUDGETS))
    m.add_argument("--in-s", type=float, required=True, help="seconds from now (0: no deadline)")
    m.add_argument("--runs-dir", default="runs/paper")
    d = sub.add_parser("_data")
    d.add_argument("--budget", required=True)
    d.add_argument("--runs-dir", required=True)
    for name in ("_precompile", "_warm_eval"):
        w = sub.add_parser(name)
        w.add_argument("--budget", required=True)
        w.add_argument("--cell", required=True)
        w.add_argument("--seed", type=int, required=True)
        w.add_argument("--runs-dir", required=True)
    c = sub.add_parser("_cell")
    c.add_argument("--budget", required=True)
    c.add_argument("--cell", required=True)
    c.add_argument("--seed", type=int, required=True)
    c.add_argument("--runs-dir", required=True)
    c.add_argument("--out-json", required=True)
    c.add_argument("--videos", type=int, default=0)
    c.add_argument("--keep-every", type=int, default=0)
    c.add_argument("--train-only", action="store_true")
    args = ap.parse_args(argv)
    if args.command == "run":
        if args.jobs < 1:
            ap.error("--jobs must be >= 1")
        return run_grid(args)
    if args.command == "table":
        return make_tables(args)
    if args.command == "cut":
        return request_cut(args)
    if args.command == "deadline":
        return request_deadline(args)
    if args.command == "_data":
        child_data(args.budget, pathlib.Path(args.runs_dir))
        return 0
    if args.command in ("_precompile", "_warm_eval"):
        child = child_precompile if args.command == "_precompile" else child_warm_eval
        child(args.budget, args.cell, args.seed, pathlib.Path(args.runs_dir))
        return 0
    child_cell(args.budget, args.cell, args.seed, pathlib.Path(args.runs_dir), pathlib.Path(args.out_json),
               videos=args.videos, keep_every=args.keep_every, train_only=args.train_only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
