"""benchmarks/paper_table.py: grid cells, aggregation over seeds, and one real CPU run."""

import dataclasses
import json
import os
import pathlib
import re
import shutil
import statistics
import subprocess
import sys
import tarfile

import pytest

from driftjax.train import GENERATION_COMPILED
from tests.benchmark_scripts import load_benchmark

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "paper_table.py"
# Scripts under benchmarks/ import driftjax from this checkout, installed or not.
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}

pt = load_benchmark("paper_table")


def _record(row, seed, rates, budget="gpu", cell=None, **extra):
    suites = {s: {"rate": r, "successes": round(10 * r), "episodes": 10} for s, r in zip(pt.SUITES, rates)}
    overall = sum(rates) / len(rates)
    return {"budget": budget, "cell": cell or row, "row": row, "seed": seed, "nfe": 1, "device": "cpu",
            "suites": suites, "overall": {"rate": overall, "episodes": 40, "raised": round(40 * overall)}, **extra}


@pytest.mark.parametrize("cell", list(pt.CELLS))
def test_every_cell_builds_a_valid_config(cell, tmp_path):
    """Every (budget, cell) override names a real config key with the right type, and the
    post-training cells start from the flow run of the same seed."""
    from driftjax.train import validate

    for budget in pt.BUDGETS:
        config = pt.cell_config(budget, cell, 43, tmp_path)
        validate(config)
        assert config.seed == 43
        assert config.run_dir == str(tmp_path / f"{budget}-{cell}-s43")
        assert config.data.path == str(pt.data_dir(tmp_path, budget))  # one dataset for all seeds
        assert config.train.steps == pt.BUDGETS[budget]["overrides"]["train.steps"]
        assert config.model.preset == pt.BUDGETS[budget]["overrides"]["model.preset"]
        parent = pt.CELLS[cell].parent
        assert config.init["from"] == (str(tmp_path / f"{budget}-{parent}-s43") if parent else "")
    c = pt.cell_config("gpu", cell, 42, tmp_path)
    expected = {
        "flow": ("flow", "fresh", False), "meanflow": ("meanflow", "fresh", False),
        "snapflow": ("snapflow", "fresh", False), "warm-start": ("drift", "keep", False),
        "expert-only": ("drift", "fresh", True),
    }.get(cell, ("drift", "fresh", False))
    assert (c.method, c.init.expert, c.train.freeze_backbone) == expected
    if cell.startswith("drift-"):
        assert c.drift.geometry == cell.split("-")[1]


def test_budgets_that_differ_only_in_training_share_their_dataset(tmp_path):
    assert pt.data_dir(tmp_path, "gpu") == pt.data_dir(tmp_path, "gpu-pilot") == pt.data_dir(tmp_path, "gpu-8k")
    assert pt.data_dir(tmp_path, "gpu") != pt.data_dir(tmp_path, "cpu-grid")  # other px and demos
    assert pt.data_dir(tmp_path, "cpu-grid") != pt.data_dir(tmp_path, "cpu")  # other suites
    assert len({pt.data_dir(tmp_path, b) for b in pt.BUDGETS}) == len(pt.BUDGETS) - 2  # the three gpu budgets share one


def test_unknown_cell_is_an_error():
    with pytest.raises(SystemExit, match="unknown cells"):
        pt.cell_names("flow,drift-pdtdd")


def test_aggregate_mean_and_sample_std_over_seeds():
    records = [
        _record("drift-pdtd", 42, [0.5, 0.6, 0.7, 0.2]),
        _record("drift-pdtd", 43, [0.7, 0.6, 0.5, 0.4]),
        _record("drift-pdtd", 43, [0.0, 0.0, 0.0, 0.0], repeat=True),  # a retrained parent: ignored
        _record("drift-pdtd", 44, [1.0, 1.0, 1.0, 1.0], budget="cpu"),  # another budget: ignored
        _record("flow-10", 42, [0.3, 0.3, 0.3, 0.3]),
    ]
    agg = pt.aggregate(records, "gpu")
    assert sorted(agg["drift-pdtd"]["seeds"]) == [42, 43]
    assert agg["drift-pdtd"]["spatial"] == [0.5, 0.7]
    want = [statistics.fmean([0.5, 0.6, 0.7, 0.2]), statistics.fmean([0.7, 0.6, 0.5, 0.4])]
    assert agg["drift-pdtd"]["overall"] == pytest.approx(want)
    assert pt.fmt_pct(agg["drift-pdtd"]["spatial"]) == f"60.0 ± {100 * statistics.stdev([0.5, 0.7]):.1f}"
    assert pt.fmt_pct(agg["flow-10"]["goal"]) == "30.0"  # one seed: no std
    table = pt.markdown_table(agg, pt.MAIN_ROWS, None)
    lines = table.splitlines()
    assert len(lines) == 2 + len(pt.MAIN_ROWS)
    pdtd = next(line for line in lines if line.startswith("| DriftingVLA (PDTD)"))
    assert "60.0 ± 14.1" in pdtd and "42,43" in pdtd
    # the raised column: overall share of episodes that raised the task's object, per seed
    assert agg["drift-pdtd"]["raised"] == pytest.approx([20 / 40, 22 / 40])
    assert f"| {pt.fmt_pct([0.5, 0.55])} | 42,43 |" in pdtd
    del records[1]["overall"]["raised"]  # a seed recorded before the milestone existed
    assert "| — | 42,43 |" in pt.markdown_table(pt.aggregate(records, "gpu"), pt.MAIN_ROWS, None)
    assert "none yet" in next(line for line in lines if line.startswith("| MeanFlow"))


def test_records_of_another_demonstrators_demos_are_neither_done_nor_mixed_into_a_table():
    old = _record("flow-10", 42, [0.1] * 4, cell="flow")  # no "demonstrator": recorded before it was
    new = _record("flow-10", 43, [0.3] * 4, cell="flow", demonstrator=2)
    records = [old, new, _record("flow-10", 42, [0.5] * 4, cell="flow", demonstrator=2)]
    assert pt.record_demonstrator(old) == 1 and pt.record_demonstrator(new) == 2
    assert pt.done_cells(records, "gpu", 2) == {("flow", 42), ("flow", 43)}
    assert pt.done_cells(records[:2], "gpu", 2) == {("flow", 43)}  # seed 42's only record is version 1's
    assert pt.done_cells(records, "gpu", 1) == {("flow", 42)}
    assert pt.aggregate(records, "gpu", 2)["flow-10"]["overall"] == pytest.approx([0.3, 0.5])
    assert pt.aggregate(records, "gpu", 1)["flow-10"]["overall"] == pytest.approx([0.1])
    assert pt.aggregate(records, "gpu")["flow-10"]["overall"] == pytest.approx([0.1, 0.3])  # all: first per seed


def test_the_demo_dataset_is_named_by_its_demonstrator(tmp_path):
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    assert pt.data_dir(tmp_path, "gpu").name.endswith(f"demos-d{DEMONSTRATOR_VERSION}")


def test_latency_column_reads_benchmarks_latency_json():
    latency = {"runs": [{"drift": {"total": {"median_ms": 1.234}}, "flow10": {"total": {"median_ms": 9.5}}}]}
    assert pt.latency_ms(latency, "drift") == "1.23"
    assert pt.latency_ms(latency, "flow10") == "9.50"
    assert pt.latency_ms(latency, "snapflow1") == "—"
    assert pt.latency_ms(None, "drift") == "—"


def test_latest_step_ignores_unfinished_checkpoints(tmp_path):
    run = tmp_path / "run"
    assert pt.latest_step(run) is None
    (run / "checkpoints" / "5").mkdir(parents=True)
    (run / "checkpoints" / "20.orbax-checkpoint-tmp-123").mkdir()  # a save in progress
    assert pt.latest_step(run) == 5
    assert not pt.is_trained(run, "cpu")  # the cpu budget trains 20 steps
    (run / "checkpoints" / "20").mkdir()
    assert pt.latest_step(run) == 20 and pt.is_trained(run, "cpu")


@pytest.mark.parametrize("saved, expect_train, expect_resume", [(None, True, False), (10, True, True),
                                                                 (20, False, None)])
def test_cell_trains_fresh_resumes_or_only_evaluates(saved, expect_train, expect_resume, tmp_path, monkeypatch):
    """A cell cut at the deadline is picked up where it stopped: no checkpoint trains from
    scratch, an intermediate one resumes, the final one goes straight to evaluation."""
    import driftjax.evaluate
    import driftjax.train

    runs = tmp_path / "runs"
    rd = pt.run_dir(runs, "cpu", "drift-pdtd", 42)
    if saved is not None:
        (rd / "checkpoints" / str(saved)).mkdir(parents=True)
        (rd / "metrics.jsonl").write_text(json.dumps({"step": saved, "loss": 1.5}) + "\n")
    calls = []
    monkeypatch.setattr(driftjax.train, "train",
                        lambda config, resume=False: calls.append(resume) or {"metrics": {"loss": 0.5}})
    report = {"overall": {"rate": 0.0}, "suites": [{"suite": "spatial", "rate": 0.0, "successes": 0, "episodes": 10}]}
    monkeypatch.setattr(driftjax.evaluate, "evaluate_run", lambda *a, **k: report)
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    monkeypatch.setattr(pt, "demonstrator_of", lambda run: DEMONSTRATOR_VERSION)  # no dataset here
    out = tmp_path / "cell.json"
    pt.child_cell("cpu", "drift-pdtd", 42, runs, out)
    record, = json.loads(out.read_text())
    assert calls == ([expect_resume] if expect_train else [])
    assert record["resumed_from_step"] == saved
    assert record["final_metrics"] == ({"loss": 0.5} if expect_train else {"step": 20, "loss": 1.5})
    assert record["demonstrator"] == DEMONSTRATOR_VERSION
    if saved is not None:  # a checkpoint trained on another demonstrator's demos is never continued
        monkeypatch.setattr(pt, "demonstrator_of", lambda run: DEMONSTRATOR_VERSION - 1)
        with pytest.raises(SystemExit, match="trained on demonstrator"):
            pt.child_cell("cpu", "drift-pdtd", 42, runs, out)


def test_cpu_grid_runs_end_to_end_and_resumes(tmp_path):
    """A real run: demo data, the flow cell, a warm-start post-trained from it, their
    evaluations appended to the results file; a second run skips what is done; the table
    lands between its markers in the docs file with a chart."""
    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    cmd = [sys.executable, str(SCRIPT), "run", "--budget", "cpu", "--cells", "flow,warm-start", "--seeds", "42",
           "--results", str(results), "--runs-dir", str(runs), "--jobs", "2"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=ENV)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    records = [json.loads(line) for line in results.read_text().splitlines()]
    assert sorted(r["row"] for r in records) == ["flow-1", "flow-10", "warm-start"]
    from driftjax.data.lerobot import read_info, source_of
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    assert source_of(read_info(pt.data_dir(runs, "cpu")))["demonstrator"] == DEMONSTRATOR_VERSION
    for r in records:
        assert r["demonstrator"] == DEMONSTRATOR_VERSION and pt.demonstrator_of(runs / f"cpu-{r['cell']}-s42") == r["demonstrator"]
        assert r["budget"] == "cpu" and r["seed"] == 42 and r["train_steps"] == 20
        assert set(r["suites"]) == {"spatial"} and r["suites"]["spatial"]["episodes"] == 10
        assert 0.0 <= r["overall"]["rate"] <= 1.0
    assert {r["nfe"] for r in records if r["cell"] == "flow"} == {1, 10}
    for r in records:  # each row's chunks diagnosed as the row samples them, at the budget's size
        d = r["chunk_diagnostics"]
        assert (d["batch"], d["siblings"], d["step"]) == (4, 2, 20) and d["channels"][-1] == "grip"
        assert d["num_steps"] == r["nfe"] and len(d["amplitude_ratio"]) == 7 and d["seconds"] > 0
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=ENV)
    assert again.returncode == 0 and "0 to run" in again.stdout
    assert len(results.read_text().splitlines()) == 3

    doc = tmp_path / "results.md"
    doc.write_text(f"# Results\n\nintro stays\n\n{pt.BEGIN}\nold\n{pt.END}\n\nanalysis stays\n")
    chart = tmp_path / "chart.png"
    tab = subprocess.run([sys.executable, str(SCRIPT), "table", "--results", str(results), "--budget", "cpu",
                          "--out", str(doc), "--chart", str(chart)], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env=ENV)
    assert tab.returncode == 0, tab.stderr[-3000:]
    text = doc.read_text()
    assert "intro stays" in text and "analysis stays" in text and "\nold\n" not in text
    assert "pi0.5 (flow matching, 10 steps)" in text and "Warm-start" in text
    assert f"demonstrator of version {DEMONSTRATOR_VERSION} (driftjax/envs/expert.py)." in text
    assert "](chart.png)" in text and chart.stat().st_size > 1000
    assert "### What the chunks look like" in text and "4 training frames × 2 chunks" in text

    # benchmarks/chunk_diagnostics.py on the trained flow checkpoint (its own training data).
    diag = tmp_path / "diag.json"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "chunk_diagnostics.py"), "--checkpoint",
                          str(runs / "cpu-flow-s42"), "--batch", "8", "--siblings", "4", "--out", str(diag)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env=ENV)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(diag.read_text())
    assert result["method"] == "flow" and result["channels"][-1] == "grip" and len(result["pdtd_energy"]) == 7
    assert all(v >= 0 for key in ("nearest_sibling", "sibling_spread", "unconditional") for v in result[key])
    assert result["field_siblings"] == 4 and len(result["pdtd_demo_distance_ratio"]) == 7
    assert len(result["chunk_demo_distance_ratio"]) == 1 and all(r > 0 for r in result["pdtd_demo_distance_ratio"])
    assert all(0 <= w <= 1 for ws in result["pdtd_demo_weight"] + result["chunk_demo_weight"] for w in ws)
    assert "one chunk-wise group" in out.stdout
    profile = result["flow_time_profile"]
    assert len(profile["mse"]) == len(profile["t"]) == len(profile["mse_fed_t1"]) and "flow MSE, fed t = 1" in out.stdout
    assert profile["mse"][-1] == pytest.approx(profile["mse_fed_t1"][-1]) and all(v > 0 for v in profile["mse"])

    # a run's demonstrator is its checkpoints' record, so it holds once the dataset is gone
    shutil.rmtree(pt.data_dir(runs, "cpu"))
    assert [pt.demonstrator_of(runs / f"cpu-{c}-s42") for c in ("flow", "warm-start")] == [DEMONSTRATOR_VERSION] * 2


def test_the_random_floor_alone_generates_no_demos(tmp_path):
    """A random policy learns nothing, so a run of the `random` cell alone skips the demo
    dataset (about 4 minutes of a device session) and still records its row."""
    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    out = subprocess.run([sys.executable, str(SCRIPT), "run", "--budget", "cpu", "--cells", "random", "--seeds", "42",
                          "--results", str(results), "--runs-dir", str(runs)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, env=ENV)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "demo dataset" not in out.stdout and not pt.data_dir(runs, "cpu").exists()
    (record,) = [json.loads(line) for line in results.read_text().splitlines()]
    assert (record["row"], record["train_steps"], record["overall"]["episodes"]) == ("random", 0, 10)


def test_a_gpu_session_watch_packs_the_budget_its_session_was_started_with(tmp_path):
    """Session 35's later watch calls left BUDGET unset and packed the default budget's
    files, not the running session's: a watch now reads the budget the session wrote."""
    script = ROOT / "benchmarks" / "gpu_session.sh"

    def watched_budget(log, **env):
        out = subprocess.run(["bash", str(script), "watch", "0"], capture_output=True, text=True, check=True,
                             env={**{k: v for k, v in os.environ.items() if k not in ("BUDGET", "OUT")}, "LOG": str(log), **env})
        return out.stdout.splitlines()[0]

    started = tmp_path / "started"
    started.mkdir()
    (started / "budget").write_text("gpu-8k\n")
    assert watched_budget(started) == f"watch: budget gpu-8k, log {started}"
    assert watched_budget(started, BUDGET="gpu") == f"watch: budget gpu, log {started}"  # an explicit one wins
    assert watched_budget(tmp_path / "never-started") == f"watch: budget gpu-pilot, log {tmp_path / 'never-started'}"


def test_a_cut_request_stops_one_cell_and_the_grid_goes_on(tmp_path, monkeypatch, capsys):
    """Session 36 killed a cell by a pattern of its name and killed the grid with it (its
    command line names every cell), losing the other cell's record: `paper_table.py cut`
    asks the grid instead. A running cell is killed, a waiting one is not started, the
    rest run and are recorded, and a request left over from an earlier run is ignored."""
    import time

    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    spawned = []

    def fake_spawn(args_list, log, env):
        opts = dict(zip(args_list[1::2], args_list[2::2]))  # args_list[0] is "_cell"
        seed = int(opts["--seed"])
        spawned.append(seed)
        if seed == 42:  # asked to cut while it runs, and seed 43 while it waits
            assert pt.main(["cut", "--budget", "cpu", "--cells", "random", "--seeds", "42,43",
                            "--runs-dir", str(runs)]) == 0
            return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        record = _record("random", seed, [0.0] * 4, budget="cpu", cell="random")
        pathlib.Path(opts["--out-json"]).write_text(json.dumps([record]))
        return subprocess.Popen([sys.executable, "-c", "pass"])

    monkeypatch.setattr(pt, "_spawn", fake_spawn)
    stale = pt.cut_request(runs.resolve(), "cpu", "random", 44)
    stale.parent.mkdir(parents=True)
    stale.write_text("left by an earlier run\n")
    t0 = time.time()
    rc = pt.main(["run", "--budget", "cpu", "--cells", "random", "--seeds", "42,43,44", "--results", str(results),
                  "--runs-dir", str(runs), "--jobs", "1"])
    out = capsys.readouterr().out
    assert rc == 1 and time.time() - t0 < 60, out  # the 120-s cell was killed, not waited for
    assert spawned == [42, 44]
    assert "cut random s42 as asked" in out and "not starting random s43: cut as asked" in out
    assert [json.loads(line)["seed"] for line in results.read_text().splitlines()] == [44]
    assert not stale.exists()


def test_the_plan_line_counts_a_retrained_parent_apart_from_the_cells_wanted():
    """Asked for post-training cells whose flow parent is not on this machine, the grid trains
    the parent again: the opening line once said "-1 already in" for that."""
    line = pt.plan_line("cpu", wanted=4, already=0, to_run=5, jobs=2, results_path="g.jsonl")
    assert line == ("paper grid, budget 'cpu': 4 cells wanted, 0 already in g.jsonl, 5 to run (1 of them a parent "
                    "trained again for its post-training cells, trained only), 2 at a time")
    evaluated = pt.plan_line("cpu", wanted=4, already=0, to_run=5, jobs=2, results_path="g.jsonl",
                             parents_evaluated=True)
    assert "(1 of them a parent trained again for its post-training cells), 2 at a time" in evaluated
    assert "parent" not in pt.plan_line("cpu", wanted=4, already=1, to_run=3, jobs=1, results_path="g.jsonl")


def _grid_with_a_recorded_parent(tmp_path, monkeypatch, *flags):
    """Runs the grid for seed 42's `warm-start` with its `flow` parent recorded already (on
    another machine: no checkpoint here), on faked processes: flow saves step 10, then its
    final step 20; warm-start records one row. Returns (rc, the `_cell` processes' argument
    lists, the cells whose evaluation compiled ahead, the results file's records)."""
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    recorded = [_record(row, 42, [0.1] * 4, budget="cpu", cell="flow", demonstrator=DEMONSTRATOR_VERSION)
                for row in ("flow-10", "flow-1")]
    pt.append_results(results, recorded)
    monkeypatch.setattr(pt, "data_dir", lambda *a: tmp_path / "no-data")
    monkeypatch.setattr(pt, "demonstrator_of", lambda run: DEMONSTRATOR_VERSION)
    cells, warm_evals = [], []

    def fake_spawn(args_list, log, env):
        kind, opts = args_list[0], dict(zip(args_list[1::2], args_list[2::2]))
        log.parent.mkdir(parents=True, exist_ok=True)
        if kind in ("_data", "_precompile"):
            return subprocess.Popen([sys.executable, "-c", "pass"])
        if kind == "_warm_eval":
            warm_evals.append(opts["--cell"])
            return subprocess.Popen([sys.executable, "-c", "pass"])
        cells.append(args_list)
        ckpts = pt.run_dir(runs.resolve(), "cpu", opts["--cell"], 42) / "checkpoints"
        rows = ("flow-10", "flow-1") if opts["--cell"] == "flow" else ("warm-start",)
        records = [] if "--train-only" in args_list else [
            _record(row, 42, [0.2] * 4, budget="cpu", cell=opts["--cell"], demonstrator=DEMONSTRATOR_VERSION)
            for row in rows]
        script = (f"import pathlib, time; c = pathlib.Path({str(ckpts)!r}); (c / '10').mkdir(parents=True); "
                  f"time.sleep(3); (c / '20').mkdir(); pathlib.Path({opts['--out-json']!r}).write_text({json.dumps(records)!r})")
        return subprocess.Popen([sys.executable, "-c", script])

    monkeypatch.setattr(pt, "_spawn", fake_spawn)
    rc = pt.main(["run", "--budget", "cpu", "--cells", "warm-start", "--seeds", "42", "--results", str(results),
                  "--runs-dir", str(runs), "--jobs", "2", *flags])
    return rc, cells, warm_evals, [json.loads(line) for line in results.read_text().splitlines()]


def test_a_parent_trained_again_for_its_post_training_cells_is_not_evaluated_again(tmp_path, monkeypatch, capsys):
    """A post-training cell needs its flow parent's checkpoint on the machine, so a session
    trains the parent again; its rows are recorded already, and evaluating them again would
    spend ~300 s of the session's card on records the tables ignore. By default the parent
    only trains (no evaluation compiled ahead for it either); `--evaluate-parents` restores
    the repeat records."""
    rc, cells, warm_evals, records = _grid_with_a_recorded_parent(tmp_path, monkeypatch)
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "(1 of them a parent trained again for its post-training cells, trained only)" in out
    assert [("--train-only" in a, a[a.index("--cell") + 1]) for a in cells] == [(True, "flow"), (False, "warm-start")]
    assert re.search(r"trained flow s42 in \d+ s for its post-training cells \(not evaluated", out), out
    assert "finished 1 cell (and trained 1 parent only), 0 failed or cut" in out
    assert "flow" not in warm_evals  # the warm-start's evaluation may compile ahead; the parent's never
    assert [(r["row"], r.get("repeat", False)) for r in records] == [("flow-10", False), ("flow-1", False),
                                                                     ("warm-start", False)]


def test_evaluate_parents_records_the_retrained_parent_as_a_repeat(tmp_path, monkeypatch, capsys):
    rc, cells, _, records = _grid_with_a_recorded_parent(tmp_path, monkeypatch, "--evaluate-parents")
    out = capsys.readouterr().out
    assert rc == 0 and "trained only" not in out, out
    assert not any("--train-only" in a for a in cells)
    assert sorted((r["row"], r.get("repeat", False)) for r in records) == sorted(
        [("flow-10", False), ("flow-1", False), ("flow-10", True), ("flow-1", True), ("warm-start", False)])


def test_a_train_only_cell_trains_and_writes_no_records(tmp_path, monkeypatch, capsys):
    import driftjax.evaluate
    import driftjax.train

    calls = []
    monkeypatch.setattr(driftjax.train, "train", lambda config, resume=False: calls.append(resume) or {"metrics": {}})
    monkeypatch.setattr(driftjax.evaluate, "evaluate_run", lambda *a, **k: pytest.fail("a train-only cell evaluated"))
    out = tmp_path / "cell.json"
    pt.child_cell("cpu", "flow", 42, tmp_path / "runs", out, train_only=True)
    assert calls == [False] and json.loads(out.read_text()) == []
    assert "trained only, in" in capsys.readouterr().out


def test_a_gpu_session_cut_names_its_cells_and_seeds_and_a_deadline_its_seconds(tmp_path):
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh"), "cut", "drift-chunk"],
                         capture_output=True, text=True, env={**os.environ, "LOG": str(tmp_path)})
    assert out.returncode == 2 and "usage: gpu_session.sh cut CELLS SEEDS" in out.stderr
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh"), "deadline"],
                         capture_output=True, text=True, env={**os.environ, "LOG": str(tmp_path)})
    assert out.returncode == 2 and "usage: gpu_session.sh deadline SECONDS_FROM_NOW" in out.stderr


def test_diagnostics_tables_average_each_channel_over_the_seeds_that_have_one(monkeypatch, capsys):
    def report(amplitude, effect):
        return {"channels": ["dx", "grip"], "amplitude_ratio": amplitude, "nearest_sibling": [0.1, 0.2],
                "nearest_other_demo": [0.2, 0.0], "instruction_swap": effect and {"effect": effect}}

    records = [_record("drift-pdtd", 42, [0.0] * 4, chunk_diagnostics=report([0.2, 1.0], [0.5, None])),
               _record("drift-pdtd", 43, [0.0] * 4, chunk_diagnostics=report([0.4, None], None)),
               _record("drift-pdtd", 44, [0.0] * 4),  # recorded before the grid diagnosed its cells
               _record("flow-10", 42, [0.0] * 4)]
    agg = pt.aggregate(records, "gpu")
    text = pt.diagnostics_tables(agg, pt.MAIN_ROWS)
    amplitude, nearest, effect = text.split("\n\n")[1::2]  # no report has the gradient share: left out
    assert "| DriftingVLA (PDTD) | 0.30 | 1.00 | 42,43 |" in amplitude and "flow" not in amplitude
    assert "| DriftingVLA (PDTD) | 0.50 | — | 42,43 |" in nearest  # a zero denominator is undefined
    assert "| DriftingVLA (PDTD) | 0.50 | — | 42 |" in effect  # seed 43's report has no effect
    assert pt.diagnostics_tables(pt.aggregate(records[3:], "gpu"), pt.MAIN_ROWS) == ""

    import chunk_diagnostics

    def broken(*args, **kwargs):
        raise RuntimeError("no dataset here")

    monkeypatch.setattr(chunk_diagnostics, "diagnose", broken)
    assert pt.cell_diagnostics(pathlib.Path("run"), "cpu", None) is None
    assert "chunk diagnostics of run failed (RuntimeError: no dataset here)" in capsys.readouterr().out


def test_training_progress_averages_the_newest_rates_after_the_compile(tmp_path):
    log = tmp_path / "cell.log"
    assert pt.training_progress(log) is None  # not written yet
    log.write_text("first step (compile included) in 85 s\nstep 250/16000 loss 7.0 lr 2.49e-04 2.47 steps/s\n")
    assert pt.training_progress(log) is None  # that rate includes the compile
    log.write_text(log.read_text() + "step 500/16000 loss 6.79 lr 3.00e-04 16.26 steps/s\neval: ...\n")
    assert pt.training_progress(log) == (500, 16000, 16.26)
    # session 38: two cells at 16.8 steps/s, one interval slowed by the step-2000 checkpoint;
    # the rate is the window's steps over its time, not the newest interval's
    rates = [16.8] * 6 + [14.9]
    log.write_text("".join(f"step {250 * (i + 2)}/16000 loss 6.9 lr 3e-04 {r} steps/s\n" for i, r in enumerate([2.47] + rates)))
    step, total, rate = pt.training_progress(log)
    assert (step, total) == (250 * 9, 16000) and rate == pytest.approx(7 / sum(1 / r for r in rates))
    assert 16.4 < rate < 16.6  # the newest interval alone said 14.9
    log.write_text(log.read_text() + "".join(f"step {2500 + 250 * i}/16000 loss 6.9 lr 3e-04 30.0 steps/s\n"
                                             for i in range(pt.RATE_WINDOW)))
    assert pt.training_progress(log)[2] == pytest.approx(30.0)  # only the newest intervals count


@pytest.mark.parametrize("progress, time_left, cuts", [
    # session 36 at step 7000 of two drifting cells, 16.9 steps/s each, with 936 s left:
    # 18,000 steps at 33.8/s + 170 s = 703 s fits (the cut made that day by hand was not needed)
    ([(9000, 16.9, 170), (9000, 16.9, 170)], 936, []),
    # with 500 s left (14,000 steps: 584 s) they do not: the cell furthest from done goes,
    # the other (5000 steps at the whole card's 33.8 steps/s, 148 s, + 170 s) ends in time
    ([(5000, 16.9, 170), (9000, 16.9, 170)], 500, [1]),
    ([(9000, 16.9, 170), (5000, 16.9, 170), (7000, 16.9, 170)], 350, [0, 2]),
    ([(9000, 16.9, 170), (5000, 16.9, 170), (7000, 16.9, 170)], 500, [0]),
    ([(0, 0.0, 170), (9000, 16.9, 170)], 100, [1]),  # a cell evaluating counts its evaluation only
    ([(5000, 16.9, 170), None], 10, []),  # a rate not known yet: no decision
    ([(90000, 16.9, 170)], 10, []),  # one cell is never cut for another: the deadline stops it
])
def test_cuts_for_deadline_keep_the_cells_nearest_to_done(progress, time_left, cuts):
    assert pt.cuts_for_deadline(progress, time_left) == cuts


def _two_training_cells(tmp_path, monkeypatch, when_both_run=lambda: None):
    """Fakes a grid's processes for cell "fake-train": seed 42 nearly done (9000 of 10,000
    steps, 4 s left), seed 43 barely started (1000, never ends); each trains at 100 steps/s.
    ``when_both_run`` is called as seed 43 starts."""
    monkeypatch.setitem(pt.CELLS, "fake-train", dataclasses.replace(pt.CELLS["random"], trains=True))
    monkeypatch.setattr(pt, "data_dir", lambda *a: tmp_path / "no-data")

    def fake_spawn(args_list, log, env):
        if args_list[0] == "_data":
            return subprocess.Popen([sys.executable, "-c", "pass"])
        opts = dict(zip(args_list[1::2], args_list[2::2]))
        seed = int(opts["--seed"])
        step = {42: 9000, 43: 1000}[seed]
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text(f"step {step - 250}/10000 loss 1 lr 1e-4 100.0 steps/s\nstep {step}/10000 loss 1 lr 1e-4 100.0 steps/s\n")
        if seed == 43:
            when_both_run()
            return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        record = _record("random", seed, [0.0] * 4, budget="cpu", cell="fake-train")
        script = f"import time, pathlib; time.sleep(4); pathlib.Path({opts['--out-json']!r}).write_text({json.dumps([record])!r})"
        return subprocess.Popen([sys.executable, "-c", script])

    monkeypatch.setattr(pt, "_spawn", fake_spawn)


def test_the_grid_cuts_the_cell_that_would_keep_the_other_past_the_deadline(tmp_path, monkeypatch, capsys):
    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    _two_training_cells(tmp_path, monkeypatch)
    # together: 10,000 steps at 200 steps/s + 1 s = 51 s > 30; seed 42's 1000 alone: 6 s
    rc = pt.main(["run", "--budget", "cpu", "--cells", "fake-train", "--seeds", "42,43", "--results", str(results),
                  "--runs-dir", str(runs), "--jobs", "2", "--deadline-s", "30", "--eval-estimate-s", "1",
                  "--no-compile-ahead"])
    out = capsys.readouterr().out
    assert rc == 1 and "cut fake-train s43 (9000 steps left)" in out and "cut fake-train s42" not in out, out
    assert [json.loads(line)["seed"] for line in results.read_text().splitlines()] == [42]


def test_a_deadline_request_moves_the_running_grids_deadline(tmp_path, monkeypatch, capsys):
    """A session's `DEADLINE` is set before its machine comes (session 39's start took 76 s
    of the ~265 allowed, and the deadline cut a cell both could have finished with):
    `paper_table.py deadline` sets it later, from the device time the first reply gave. A
    grid started without one takes it up and cuts by it; a request left by an earlier run
    is ignored."""
    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    stale = pt.deadline_request(runs.resolve(), "cpu")
    stale.parent.mkdir(parents=True)
    stale.write_text("1.0\n")  # long past: a grid that took it would kill every cell at once

    def deadline_comes():  # both running, as the session's second call finds them
        assert pt.main(["deadline", "--budget", "cpu", "--in-s", "30", "--runs-dir", str(runs)]) == 0

    _two_training_cells(tmp_path, monkeypatch, deadline_comes)
    rc = pt.main(["run", "--budget", "cpu", "--cells", "fake-train", "--seeds", "42,43", "--results", str(results),
                  "--runs-dir", str(runs), "--jobs", "2", "--eval-estimate-s", "1", "--no-compile-ahead"])
    out = capsys.readouterr().out
    moved = re.search(r"\[ *(\d+)s\] deadline moved as asked: (\d+) s from the start", out)
    # 30 s from the request, made between the start and the poll that took it up
    assert rc == 1 and moved and 29 <= int(moved[2]) <= 31 + int(moved[1]), out
    assert f"cut fake-train s43 (9000 steps left): the running cells would not all end before the deadline ({moved[2]} s)" in out
    assert "s42 at the deadline" not in out
    assert [json.loads(line)["seed"] for line in results.read_text().splitlines()] == [42]
    assert not pt.deadline_request(runs.resolve(), "cpu").exists()  # taken up


def test_read_deadline_gives_seconds_from_the_start_none_or_nothing(tmp_path):
    path = tmp_path / "cpu.deadline"
    assert pt.read_deadline(path, 100.0) is None  # no request
    path.write_text("")  # being written
    assert pt.read_deadline(path, 100.0) is None
    path.write_text("250.5\n")
    assert pt.read_deadline(path, 100.0) == 150.5
    path.write_text("0\n")
    assert pt.read_deadline(path, 100.0) == 0.0  # no deadline from now on
    with pytest.raises(SystemExit, match="--in-s must be >= 0"):
        pt.main(["deadline", "--budget", "cpu", "--in-s", "-5", "--runs-dir", str(tmp_path)])


def test_the_dataset_is_compiled_once_its_process_says_so(tmp_path):
    log = tmp_path / "data.log"
    assert not pt.dataset_compiled(log)  # its process has not written a line yet
    log.write_text("dataset x not found: generating ... (mjx physics, 64px) ...\ncompiling the generation rollouts of 4 "
                   "suites side by side; each suite is generated once its own is compiled ...\n")
    assert not pt.dataset_compiled(log)
    log.write_text(log.read_text() + "\nspatial's generation rollout compiled at 80 s\n")  # one suite's: not yet all
    assert not pt.dataset_compiled(log)
    log.write_text(log.read_text() + f"{GENERATION_COMPILED} of 4 suites side by side in 100 s\n")
    assert pt.dataset_compiled(log)


def test_the_grid_compiles_train_steps_and_evaluations_ahead(tmp_path, monkeypatch, capsys):
    """While the demo dataset is generated, after its own compile (session 39: the two
    slowed each other), the waiting cells' train steps compile in processes of their own
    (one per cell name, `--jobs` at a time); each training cell's
    evaluation compiles from its first checkpoint; a failed compile is reported and costs
    nothing else; once one says evaluations run on MuJoCo C, none is compiled again."""
    results, runs = tmp_path / "grid.jsonl", tmp_path / "runs"
    for name in ("fake-a", "fake-b"):
        monkeypatch.setitem(pt.CELLS, name, dataclasses.replace(pt.CELLS["random"], trains=True))
    monkeypatch.setattr(pt, "data_dir", lambda *a: tmp_path / "no-data")
    spawned, alive = [], []

    def fake_spawn(args_list, log, env):
        kind, opts = args_list[0], dict(zip(args_list[1::2], args_list[2::2]))
        log.parent.mkdir(parents=True, exist_ok=True)
        if kind == "_data":  # starts (1 s), compiles for 3 s, then generates for 6
            script = (f"import time; time.sleep(1); log = open({str(log)!r}, 'w', buffering=1)\n"
                      "log.write('compiling the generation rollouts of 4 suites side by side ...\\n'); time.sleep(3)\n"
                      f"log.write({GENERATION_COMPILED!r} + ' of 4 suites side by side in 3 s\\n'); time.sleep(6)")
            return subprocess.Popen([sys.executable, "-c", script])
        spawned.append((kind, opts["--cell"], int(opts["--seed"])))
        if kind == "_precompile":
            assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
            data_log = runs.resolve() / "logs" / "data-cpu.log"
            assert GENERATION_COMPILED in data_log.read_text(), "a train step compiled beside the dataset's compile"
            assert not any(p.poll() is None for p in alive), "more precompiles at once than --jobs"
            proc = subprocess.Popen([sys.executable, "-c", f"import time; time.sleep(1); raise SystemExit({int(opts['--cell'] == 'fake-b')})"])
            alive.append(proc)
            return proc
        if kind == "_warm_eval":
            warm_evals = sum(k == "_warm_eval" for k, _, _ in spawned)
            return subprocess.Popen([sys.executable, "-c", f"raise SystemExit({0 if warm_evals == 1 else pt.NOTHING_TO_COMPILE})"])
        (pt.run_dir(runs.resolve(), "cpu", opts["--cell"], int(opts["--seed"])) / "checkpoints" / "10").mkdir(parents=True)
        record = _record("random", int(opts["--seed"]), [0.0] * 4, budget="cpu", cell=opts["--cell"])
        script = f"import time, pathlib; time.sleep(3); pathlib.Path({opts['--out-json']!r}).write_text({json.dumps([record])!r})"
        return subprocess.Popen([sys.executable, "-c", script])

    monkeypatch.setattr(pt, "_spawn", fake_spawn)
    rc = pt.main(["run", "--budget", "cpu", "--cells", "fake-a,fake-b", "--seeds", "42,43", "--results", str(results),
                  "--runs-dir", str(runs), "--jobs", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out
    precompiles = [(c, s) for k, c, s in spawned if k == "_precompile"]
    assert precompiles == [("fake-a", 42), ("fake-b", 42)]  # both during the dataset's generation, one at a time
    assert spawned.index(("_precompile", "fake-b", 42)) < spawned.index(("_cell", "fake-a", 42))
    assert [(c, s) for k, c, s in spawned if k == "_warm_eval"] == [("fake-a", 42), ("fake-b", 42)]
    assert "compiled fake-a s42's train step ahead in" in out and "compiled fake-b s42's train step ahead FAILED" in out
    assert "compiled fake-a s42's evaluation ahead in" in out
    assert "evaluations run on MuJoCo C on this machine: none is compiled ahead" in out
    assert len(results.read_text().splitlines()) == 4  # every cell recorded


def test_a_gpu_session_watch_returns_once_a_cell_is_recorded(tmp_path):
    """Session 38's machine was taken back during a 540-s watch and the cell that finished
    in it never came back: a watch now returns as soon as a record is appended."""
    import threading
    import time

    log = tmp_path / "session"
    log.mkdir()
    (log / "paper_grid.jsonl").write_text('{"cell": "earlier"}\n')  # already there: not a new record
    env = {**{k: v for k, v in os.environ.items() if k not in ("BUDGET", "OUT")}, "LOG": str(log)}

    def append_later():
        time.sleep(3)
        with (log / "paper_grid.jsonl").open("a") as f:
            f.write('{"cell": "new"}\n')

    threading.Thread(target=append_later).start()
    t0 = time.time()
    subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh"), "watch", "300"], capture_output=True,
                   check=True, env=env, timeout=120)
    assert 3 <= time.time() - t0 < 60


def test_a_gpu_session_watch_packs_its_files_before_a_reader_can_stop_it(tmp_path):
    """Session 39 piped a watch through `head`: the script died at its first write after
    `head` had its lines, before packing, and the call brought nothing back. It packs first."""
    log, out = tmp_path / "session", tmp_path / "out"
    log.mkdir()
    out.mkdir()
    (log / "session.log").write_text("a progress line of the session\n" * 100_000)  # far more than a pipe holds
    env = {**{k: v for k, v in os.environ.items() if k not in ("BUDGET",)}, "LOG": str(log), "OUT": str(out)}
    script = ROOT / "benchmarks" / "gpu_session.sh"
    done = subprocess.run(["bash", "-c", f"bash {script} watch 0 | head -1"], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.stdout.startswith("watch: budget")
    with tarfile.open(out / "session.tgz") as tar:
        assert any(name.endswith("session/session.log") for name in tar.getnames())


def test_a_gpu_session_watch_reports_the_compilation_caches_size(tmp_path):
    """Whether a session's compiled programs could be carried to the next machine (64 MiB a
    call) is read from what a watch prints: the cache's entries, total and largest sizes."""
    cache = tmp_path / "cache"
    cache.mkdir()
    for name, size in (("small", 300), ("large", 5000)):
        (cache / name).write_bytes(b"x" * size)
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh"), "watch", "0"], capture_output=True,
                         text=True, check=True, env={**{k: v for k, v in os.environ.items() if k != "OUT"},
                                                     "LOG": str(tmp_path / "log"), "DRIFTJAX_JAX_CACHE": str(cache)})
    assert f"compilation cache {cache}: 2 entries," in out.stdout and "largest (bytes): 5000 300" in out.stdout


def test_a_gpu_session_with_cells_data_makes_the_dataset_alone_and_says_so(tmp_path):
    """`CELLS=data` is the sizing table's run for a machine with too little time for a cell:
    the demo dataset alone (here already present, so its process only checks it), no grid;
    a dataset that fails is said to, not passed over."""
    runs, log = tmp_path / "runs", tmp_path / "log"
    (pt.data_dir(runs, "cpu") / "meta").mkdir(parents=True)
    (pt.data_dir(runs, "cpu") / "meta" / "info.json").write_text('{"fps": 10, "features": {}}')

    def session(budget):
        env = {**{k: v for k, v in ENV.items() if k != "OUT"}, "LOG": str(log), "RUNS": str(runs), "BUDGET": budget,
               "CELLS": "data", "GPU_TESTS": "0", "CARRIED": str(tmp_path / "none")}
        shutil.rmtree(log, ignore_errors=True)
        subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh")], env=env, check=True, timeout=300,
                       capture_output=True)
        return [line.split("] ", 1)[1] for line in (log / "session.log").read_text().splitlines()]

    said = session("cpu")
    assert re.fullmatch(r"dataset done in \d+ s", said[1]) and said[2:] == ["all done"], said
    assert (log / "DONE").exists() and not (log / "grid.log").exists()
    said = session("no-such-budget")
    assert said[1:] == [f"dataset FAILED (see {runs}/logs/data-no-such-budget.log)", "all done"], said


def test_a_gpu_session_watch_shows_the_datasets_compiles_and_finished_suites(tmp_path):
    """The demo dataset's log is read from a watch's reply: its compile lines and each
    suite's finished progress bar, once each, without the bars' redraws or CUDA's noise."""
    logs = tmp_path / "runs" / "logs"
    logs.mkdir(parents=True)
    (logs / "data-gpu-pilot.log").write_text(
        "dataset d not found: generating 20 demos per task\n"
        "compiling the generation rollouts of 2 suites side by side; each suite is generated once its own is compiled ...\n"
        "W1223 cuda_timer.cc:88] Delay kernel timed out\n"
        "\nspatial's generation rollout compiled at 80 s\n"
        "spatial:  50%|#####     | 100/200 [00:10<00:10,  9.0it/s]\rspatial: 100%|##########| 200/200 [00:20<00:00,  9.0it/s]"
        "\rspatial: 100%|##########| 200/200 [00:20<00:00,  8.0it/s]\n"
        "\nobject's generation rollout compiled at 95 s\n\n"
        f"{GENERATION_COMPILED} of 2 suites side by side in 95 s\n"
        "object:  10%|#         | 20/200 [00:03<00:30,  6.0it/s]\robject: 100%|##########| 200/200 [00:50<00:00,  4.0it/s]\n")
    out = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_session.sh"), "watch", "0"], capture_output=True,
                         text=True, check=True,
                         env={**{k: v for k, v in os.environ.items() if k not in ("OUT", "BUDGET")},
                              "LOG": str(tmp_path / "log"), "RUNS": str(tmp_path / "runs")}).stdout
    shown = out.split(f"== {logs}/data-gpu-pilot.log\n", 1)[1].splitlines()
    assert shown[:7] == ["dataset d not found: generating 20 demos per task",
                         "compiling the generation rollouts of 2 suites side by side; each suite is generated once its "
                         "own is compiled ...",
                         "spatial's generation rollout compiled at 80 s",
                         "spatial: 100%|##########| 200/200 [00:20<00:00,  9.0it/s]",
                         "spatial: 100%|##########| 200/200 [00:20<00:00,  8.0it/s]",
                         "object's generation rollout compiled at 95 s",
                         f"{GENERATION_COMPILED} of 2 suites side by side in 95 s"]
    assert shown[7] == "object: 100%|##########| 200/200 [00:50<00:00,  4.0it/s]"
    assert "cuda_timer" not in out and "50%" not in out


def test_the_claims_table_pools_the_seeds_both_rows_have_and_gives_the_papers_sign():
    """Each claim is tested on the seeds both of its rows have, their episodes pooled, with
    z positive where the paper's row does better; a record that predates a milestone leaves
    that milestone's cell blank, not a count of zeros."""
    def rec(row, seed, successes, moved, raised=None):
        overall = {"rate": successes / 400, "episodes": 400, "successes": successes, "moved": moved}
        if raised is not None:
            overall["raised"] = raised
        return {"budget": "gpu", "cell": row, "row": row, "seed": seed, "nfe": 1, "device": "gpu", "suites": {},
                "overall": overall}

    records = [rec("drift-pdtd", 42, 6, 150, 41), rec("flow-10", 42, 13, 190, 35),
               rec("drift-pdtd", 43, 40, 200, 90),  # flow-10 has no seed 43: left out of claim 1
               rec("drift-step", 42, 41, 202), rec("drift-chunk", 42, 0, 60, 5)]
    table = pt.claims_table(pt.aggregate(records, "gpu"))
    rows = {line.split(" | ")[0].lstrip("| ") + line.split(" | ")[1]: line for line in table.splitlines()[2:]}
    claim1 = next(line for key, line in rows.items() if key.startswith("1:"))
    assert "| 42 | 6 : 13 of 400 (z = −1.6) | 150 : 190 of 400 (z = −2.9) | 41 : 35 of 400 (z = +0.7) | level |" in claim1
    chunk = next(line for key, line in rows.items() if "chunk-wise" in key)
    assert chunk.endswith("6 : 0 of 400 (z = +2.5) | 150 : 60 of 400 (z = +7.2) | 41 : 5 of 400 (z = +5.5) | holds |"), chunk
    step = next(line for key, line in rows.items() if "step-wise" in key)
    assert "6 : 41 of 400 (z = −5.3)" in step and step.endswith("| — | reversed |")  # drift-step lacks raised
    # flow-1's claim, and the four with post-fresh: none has both of its rows here
    assert sum("| none yet |" in line for line in rows.values()) == 5
