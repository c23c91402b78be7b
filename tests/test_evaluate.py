"""The evaluator: statistics on CPU; the scripted demonstrators through it on a GPU."""

import math
import pathlib

import pytest

from driftjax import evaluate
from tests.benchmark_scripts import load_benchmark

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_wilson_interval_matches_closed_forms():
    lo, hi = evaluate.wilson_interval(0, 50)
    z2 = 1.959964**2
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(z2 / (50 + z2), rel=1e-6)  # all failures
    lo, hi = evaluate.wilson_interval(50, 50)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(50 / (50 + z2), rel=1e-6)  # all successes
    lo, hi = evaluate.wilson_interval(25, 50)
    half = 1.959964 * math.sqrt(0.25 / 50 + z2 / (4 * 2500)) / (1 + z2 / 50)
    assert (lo + hi) / 2 == pytest.approx(0.5) and hi - lo == pytest.approx(2 * half)
    assert evaluate.wilson_interval(0, 0) == (0.0, 1.0)


def test_report_table_has_tasks_suites_and_overall():
    marks = {"moved": 4, "raised": 2, "other_raised": 1, "first_goal": 3}
    suite = {"suite": "s", "successes": 3, "episodes": 4, "rate": 0.75, "ci95": [0.3, 0.95], **marks,
             "tasks": [{"instruction": "do it", "rate": 0.75, "successes": 3, "episodes": 4, "ci95": [0.3, 0.95],
                        **marks}]}
    table = evaluate.format_table([suite, dict(suite, suite="t")])
    assert "do it" in table and "75.0% (3/4)" in table and "**overall**" in table
    assert table.splitlines()[0].endswith("| moved | raised | other raised | first goal |")
    assert all(line.endswith("| 100% | 50% | 25% | 75% |") for line in table.splitlines()[2:])
    old = {k: v for k, v in suite.items() if k not in marks}  # a report from before the milestones
    assert evaluate.format_table([old]).splitlines()[-1].endswith("| — | — | — | — |")
    older = {k: v for k, v in suite.items() if k != "first_goal"}  # ... or before the first stage
    assert evaluate.format_table([older, older]).splitlines()[-1].endswith("| 100% | 50% | 25% | — |")


def test_an_episode_is_over_at_its_first_success_or_at_the_end_of_its_budget():
    """`latch`: nothing an episode does after it succeeded, or after its budget, counts."""
    import jax.numpy as jnp
    import numpy as np

    budgets = np.array([5, 5, 2])
    assert evaluate.OUTCOMES == ("success", "moved", "raised", "other_raised", "first_goal")
    steps = [  # what holds after each step (in OUTCOMES' order), per episode
        [[1, 1, 0, 0, 1], [0, 1, 0, 0, 0], [0, 0, 0, 0, 0]],  # episode 0 succeeds at step 0
        [[0, 1, 1, 1, 0], [0, 1, 1, 1, 1], [0, 0, 0, 1, 0]],  # ... so its later milestones are ignored
        [[1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]],  # step 2 is past episode 2's budget of 2
    ]
    expected = [[1, 1, 0, 0, 1], [1, 1, 1, 1, 1], [0, 0, 0, 1, 0]]
    for xp in (np, jnp):
        reached = xp.zeros((3, len(evaluate.OUTCOMES)), bool)
        for t, now in enumerate(steps):
            reached = evaluate.latch(reached, xp.asarray(now, bool), t, xp.asarray(budgets))
        np.testing.assert_array_equal(np.asarray(reached), np.asarray(expected, bool))


def test_the_first_goal_of_a_two_goal_task_counts_alone():
    """`first_goal` holds when a long task's first predicate does, whatever its second does;
    success needs both."""
    import jax.numpy as jnp

    from driftjax.envs import make_suite, tasks

    suite = make_suite("long", image_size=32)
    task = [t.name for t in suite.tasks].index("red_on_plate_blue_in_basket")
    assert suite.tasks[task].goals == ((tasks.ON, "red_cube", "plate"), (tasks.IN, "blue_cube", "basket"))
    idx = suite.entity_names.index
    red, blue, plate, basket = idx("red_cube"), idx("blue_cube"), idx("plate"), idx("basket")
    hh = suite.half_height
    start = jnp.asarray(suite.nominal[task])
    red_on_plate = start.at[red].set(start[plate] + jnp.asarray([0.0, 0.0, hh[plate] + hh[red]]))
    blue_in_basket = start.at[blue].set(start[basket] + jnp.asarray([0.0, 0.0, hh[blue]]))
    both = red_on_plate.at[blue].set(blue_in_basket[blue])

    def outcome(pos):
        out = dict(zip(evaluate.OUTCOMES, (bool(v) for v in evaluate.outcomes_from_pos(suite, pos, start, task))))
        return out["success"], out["first_goal"]

    assert outcome(start) == (False, False)
    assert outcome(red_on_plate) == (False, True)  # the first stage done
    assert outcome(blue_in_basket) == (False, False)  # the second goal alone is not the first stage
    assert outcome(both) == (True, True)


@pytest.mark.gpu
@pytest.mark.parametrize("name", evaluate.SUITES)
def test_scripted_expert_scores_95_percent_through_the_evaluator(name):
    from driftjax.envs import make_suite

    suite = make_suite(name, image_size=64)
    result = evaluate.evaluate_suite(suite, evaluate.expert_policy(suite), episodes_per_task=10, seed=0,
                                     chunk_size=100)
    assert result["rate"] >= 0.95, result["tasks"]
    # the milestones on the MJX path (the GPU evaluator's): the demonstrator lifts no object
    # that its task does not name, and in a pick-and-place suite a success moved and raised
    for task in result["tasks"]:
        assert task["other_raised"] == 0, task
        assert task["first_goal"] >= task["successes"], task  # a success holds its first goal too
        if name == "spatial":
            assert task["moved"] >= task["successes"] and task["raised"] >= task["successes"], task


def test_scripted_expert_through_the_evaluator_on_cpu(tmp_path):
    """The evaluator itself is right: the demonstrators succeed through it (MuJoCo C physics
    on the CPU; 3 fixed initial states per task of the spatial suite)."""
    report = evaluate.evaluate_run(None, suites="spatial", episodes_per_task=3, expert=True, backend="c",
                                   out_dir=tmp_path, videos=1)
    assert report["overall"]["rate"] >= 0.9, report["suites"][0]["tasks"]
    # every spatial task is pick-and-place: an episode that succeeds moved and raised its cube
    for task in report["suites"][0]["tasks"]:
        assert task["moved"] >= task["successes"] and task["raised"] >= task["successes"], task
        assert task["other_raised"] == 0, task  # the demonstrator never grabs the other cube
        assert task["first_goal"] == task["successes"], task  # one goal: its first stage is success
    assert (tmp_path / "results_seed0.json").is_file() and (tmp_path / "results_seed0.md").is_file()
    # --videos on the C backend: the episode's GIF, named by outcome and instruction.
    from PIL import Image

    (video,) = report["suites"][0]["videos"]
    instruction = report["suites"][0]["tasks"][0]["instruction"]
    assert video.endswith(f"spatial_00_success_{instruction.replace(' ', '_')}.gif")
    with Image.open(video) as gif:
        assert gif.n_frames > 10 and gif.size[0] >= 128


def test_a_trained_policy_evaluates_end_to_end_on_cpu(tiny_run, tmp_path):
    """The trained policy runs through `python -m driftjax.evaluate`; the report is written
    and the evaluation is deterministic."""
    import json
    import subprocess
    import sys

    reports = []
    for out in ("a", "b"):
        result = subprocess.run([sys.executable, "-m", "driftjax.evaluate", "--checkpoint", str(tiny_run), "--suite",
                                 "spatial", "--episodes-per-task", "1", "--out", str(tmp_path / out)],
                                capture_output=True, text=True, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "overall" in result.stdout
        reports.append(json.loads((tmp_path / out / "results_seed0.json").read_text()))
    assert reports[0]["suites"][0]["episodes"] == 10 and reports[0]["step"] == 200
    assert [t["successes"] for t in reports[0]["suites"][0]["tasks"]] == [t["successes"] for t in reports[1]["suites"][0]["tasks"]]


def test_learning_curve_evaluates_every_checkpoint_like_the_evaluator(tiny_run, tmp_path, monkeypatch):
    """benchmarks/learning_curve.py: one point per kept checkpoint, each rolled out with that
    step's params (the rollouts are built once, only the params change) and scoring what
    `evaluate_run` reports for that step on the same episodes; a missing step is an error
    that lists the real ones."""

    import jax
    import numpy as np

    from driftjax.runtime import load_policy

    lc = load_benchmark("learning_curve")

    def checksum(params):
        return float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(params)))

    seen, real = [], evaluate.evaluate_suite_c
    monkeypatch.setattr(evaluate, "evaluate_suite_c", lambda suite, rp, **k: seen.append(checksum(rp.params)) or real(suite, rp, **k))
    curve = lc.learning_curve(tiny_run, suites="spatial", episodes_per_task=1, seed=3)
    assert [p["step"] for p in curve["points"]] == [100, 200]
    policies = {step: load_policy(tiny_run, step=step) for step in (100, 200)}
    assert curve["num_steps"] == policies[100].default_num_steps()  # the steps used, not None
    assert seen == pytest.approx([checksum(policies[100].params), checksum(policies[200].params)])
    assert seen[0] != pytest.approx(seen[1])  # the two checkpoints really differ
    monkeypatch.setattr(evaluate, "evaluate_suite_c", real)
    for point in curve["points"]:
        report = evaluate.evaluate_run(tiny_run, policy=policies[point["step"]], suites="spatial",
                                       episodes_per_task=1, seed=3, out_dir=tmp_path / str(point["step"]))
        for key in ("successes", *evaluate.COUNTS):
            assert point["suites"]["spatial"][key] == report["suites"][0][key], key
        assert report["num_steps"] == curve["num_steps"]
        assert point["overall"]["episodes"] == 10
    assert "| 100 |" in lc.markdown(curve) and "| 200 |" in lc.markdown(curve)
    with pytest.raises(SystemExit, match=r"no checkpoint at steps \[150\]; it has \[100, 200\]"):
        lc.checkpoint_steps(tiny_run, "100,150")


def test_learning_curve_markdown_shows_every_count_an_old_curve_has():
    """The table has a column per evaluator count (first goal included); a curve written
    before a count existed renders without that column rather than raising."""
    lc = load_benchmark("learning_curve")

    def point(step, **counts):
        overall = {"successes": 1, "episodes": 10, "rate": 0.1, "ci95": [0.0, 0.4], **counts}
        return {"step": step, "suites": {"spatial": {"rate": 0.1}}, "overall": overall}

    new = {k: 2 for k in evaluate.COUNTS}
    table = lc.markdown({"points": [point(100, **new), point(200, **new)]})
    assert table.splitlines()[0].endswith("| " + " | ".join(k.replace("_", " ") for k in evaluate.COUNTS) + " |")
    assert "first goal" in table.splitlines()[0] and table.splitlines()[2].endswith("| 20 |")
    old = {k: 3 for k in evaluate.MILESTONES}
    table = lc.markdown({"points": [point(100, **old), point(200, **new)]})
    assert "first goal" not in table and table.splitlines()[2].endswith("| 30 |")


def _no_success_suite_result() -> dict:
    """What `evaluate_suite_c` returns for ten failed spatial episodes, for tests that only
    check what is passed to or around the rollouts."""
    return {"suite": "spatial", "successes": 0, "episodes": 10, "rate": 0.0, "ci95": [0.0, 0.3], "tasks": [],
            "seconds": 1.0, "episodes_per_s": 10.0, **dict.fromkeys(evaluate.COUNTS, 0)}


def test_learning_curve_passes_its_noise_scale_to_the_policy(tiny_run, monkeypatch):
    lc = load_benchmark("learning_curve")
    scales, real = [], evaluate.vla_policy
    monkeypatch.setattr(evaluate, "vla_policy", lambda *a, **k: scales.append(k["noise_scale"]) or real(*a, **k))
    monkeypatch.setattr(evaluate, "evaluate_suite_c", lambda suite, rp, **k: _no_success_suite_result())
    curve = lc.learning_curve(tiny_run, steps="200", suites="spatial", episodes_per_task=1, noise_scale=0.0)
    assert scales == [0.0] and curve["noise_scale"] == 0.0


def test_learning_curve_rejects_a_bad_out_before_evaluating(tmp_path, monkeypatch):
    """A file-like or file-occupied ``--out`` fails at once, not after minutes of rollouts
    (it used to make a directory named ``curve.json``, or fail only when writing)."""
    lc = load_benchmark("learning_curve")
    monkeypatch.setattr(lc, "learning_curve", lambda *a, **k: pytest.fail("evaluated despite a bad --out"))
    with pytest.raises(SystemExit, match="names a folder"):
        lc.main(["--checkpoint", "run", "--out", str(tmp_path / "curve.json")])
    assert not (tmp_path / "curve.json").exists()
    (tmp_path / "taken").write_text("")
    with pytest.raises(SystemExit, match="exists and is not a folder"):
        lc.main(["--checkpoint", "run", "--out", str(tmp_path / "taken")])


def test_the_report_records_the_samplers_steps(tiny_run, tmp_path, monkeypatch, capsys):
    """A report says at how many integration steps (NFE) it sampled, and its file name too;
    a drifting head, which generates in one pass, is reported at 1 whatever was asked."""
    import dataclasses
    import json

    from driftjax.runtime import load_policy

    monkeypatch.setattr(evaluate, "evaluate_suite_c", lambda suite, rp, **k: _no_success_suite_result())
    drift = load_policy(tiny_run)
    assert drift.method == "drift"
    as_flow = dataclasses.replace(drift, method="flow")  # never rolled out: only its name and steps are read
    for policy, asked, taken in ((as_flow, 3, 3), (as_flow, None, 10), (drift, 3, 1)):
        out = tmp_path / f"{policy.method}{asked}"
        report = evaluate.evaluate_run(tiny_run, policy=policy, suites="spatial", episodes_per_task=1, num_steps=asked,
                                       backend="c", out_dir=out)
        assert report["num_steps"] == taken and f"({taken} steps" in report["policy"], report["policy"]
        name = "results_seed0" + (f"_nfe{taken}" if asked else "") + ".json"
        assert json.loads((out / name).read_text())["num_steps"] == taken
    assert "--num-steps 3 ignored: drift heads generate in one pass" in capsys.readouterr().out


def test_random_actions_score_near_zero_through_the_evaluator(tmp_path):
    """The floor a trained policy must beat: uniform random actions rarely meet a goal (and
    a predicate that is always true would show up here)."""
    report = evaluate.evaluate_run(None, suites="spatial", episodes_per_task=2, random_actions=True, backend="c",
                                   out_dir=tmp_path)
    assert report["policy"] == "random actions" and report["overall"]["episodes"] == 20
    assert report["num_steps"] is None  # nothing is sampled
    assert report["overall"]["rate"] <= 0.1, report["suites"][0]["tasks"]
    assert report["overall"]["raised"] <= 2, report["suites"][0]["tasks"]  # random actions grasp nothing
    with pytest.raises(ValueError, match="exclusive"):
        evaluate.evaluate_run(None, expert=True, random_actions=True)


def test_mjx_rollout_runs_on_cpu_with_params_as_an_argument():
    """The MJX rollout (the GPU path) on a few CPU steps: compiled ahead of time for one
    chunk of environments and called through `call_compiled`, it agrees with the jit call;
    the policy's params travel as an argument, so the program holds no weights."""
    import dataclasses

    import jax
    import numpy as np

    from driftjax.compile_cache import call_compiled, compile_in_parallel
    from driftjax.envs import make_suite

    suite = make_suite("spatial", image_size=32)
    rpolicy = evaluate.random_policy(replan_steps=2)
    rpolicy = dataclasses.replace(rpolicy, params={"w": jax.numpy.ones((3,))})  # travels, unused
    task_ids, flat, keys = evaluate.episode_table(suite, 1, seed=0)
    args = (rpolicy.params, *evaluate._chunk_args(task_ids, flat, keys, 0, 4))
    rollout = evaluate.make_rollout(suite, rpolicy, num_steps=4)
    (compiled,) = compile_in_parallel([(rollout, args)])
    assert compiled is not None
    out = call_compiled(compiled, rollout, *args)
    assert set(out) == set(evaluate.OUTCOMES)
    for key, value in out.items():
        value = np.asarray(value)
        assert value.shape == (4,) and value.dtype == bool and not value.any(), key  # 4 random steps reach nothing
        np.testing.assert_array_equal(value, np.asarray(rollout(*args)[key]))


def test_eval_throughput_benchmark_smoke(tmp_path):
    """benchmarks/eval_throughput.py --quick: random weights through the whole evaluator."""
    import json
    import pathlib
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "eval_throughput.py"), "--quick", "--out",
                          str(tmp_path)], cwd=root, capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads((tmp_path / "eval_throughput.json").read_text())
    assert result["episodes"] == 10 and result["suites"] == ["spatial"] and result["preset"] == "tiny"
    assert 0 < result["rollout_s"] <= result["evaluate_wall_s"]
    assert (tmp_path / "results_seed0.json").is_file()


def test_noise_scale_zero_makes_the_policy_deterministic(tiny_run):
    """At noise scale 0 every key gives the same chunk; at 1 the keys matter; below 0 is an error."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from driftjax.envs import make_suite
    from driftjax.runtime import load_policy

    policy = load_policy(tiny_run)
    suite = make_suite("spatial", image_size=policy.model_config.image_size)
    rng = np.random.default_rng(0)
    obs = {cam: jnp.asarray(rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8)) for cam in ("image", "wrist_image")}
    obs["state"] = jnp.asarray(rng.normal(size=(2, 8)).astype(np.float32))
    task_ids = jnp.array([0, 1])

    def chunks(noise_scale, seed):
        keys = jax.random.key_data(jax.random.split(jax.random.key(seed), 2))
        rpolicy = evaluate.vla_policy(policy, suite, replan_steps=2, noise_scale=noise_scale)
        return np.asarray(rpolicy.chunk_from_obs(policy.params, obs, task_ids, keys, 0))

    assert chunks(0.0, 1).shape == (2, 2, 7)
    np.testing.assert_allclose(chunks(0.0, 1), chunks(0.0, 2), atol=1e-6)
    assert np.abs(chunks(1.0, 1) - chunks(1.0, 2)).max() > 1e-3
    with pytest.raises(ValueError, match="noise_scale"):
        evaluate.vla_policy(policy, suite, replan_steps=2, noise_scale=-0.5)
    with pytest.raises(ValueError, match="noise_scale"):
        evaluate.evaluate_run(None, expert=True, noise_scale=0.5)
    for argv in (["--expert", "--noise-scale", "0.5"], ["--checkpoint", str(tiny_run), "--noise-scale", "-1"]):
        with pytest.raises(SystemExit):
            evaluate.main(argv)


def test_an_evaluation_loads_the_rollouts_exported_from_an_earlier_checkpoint(tiny_run, tmp_path, monkeypatch, capsys):
    """The grid exports a cell's evaluation rollouts from its first checkpoint while it
    trains (`export_evaluation`); the final checkpoint's evaluation loads them instead of
    tracing them and reports what a traced evaluation reports; programs exported for other
    arguments (here another chunk size) are not taken for those. MJX on the CPU, on rollouts
    cut to 4 control steps to keep it short (the loaded program's bit-identity is
    tests/test_compile_cache.py's)."""
    import functools

    from driftjax.runtime import load_policy

    monkeypatch.setattr(evaluate, "make_rollout", functools.partial(evaluate.make_rollout, num_steps=4))
    kwargs = {"suites": "spatial", "episodes_per_task": 1, "replan_steps": 2, "seed": 3, "chunk_size": 4}
    programs = tmp_path / "programs"
    assert evaluate.export_evaluation(load_policy(tiny_run, step=100), programs, **kwargs) == 1
    assert len(list(programs.glob("rollout-spatial-*.jaxexport"))) == 1

    def run(name, **extra):
        report = evaluate.evaluate_run(tiny_run, backend="mjx", out_dir=tmp_path / name, **{**kwargs, **extra})
        return report, capsys.readouterr().out

    loaded, out_loaded = run("loaded", programs=programs)
    traced, out_traced = run("other-chunk", programs=programs, chunk_size=5)
    assert "compiled 1 suite rollouts side by side (1 exported ahead)" in out_loaded, out_loaded
    assert "compiled 1 suite rollouts side by side (0 exported ahead)" in out_traced, out_traced
    assert loaded["step"] == 200 and loaded["overall"] == traced["overall"]
    assert [t["successes"] for t in loaded["suites"][0]["tasks"]] == [t["successes"] for t in traced["suites"][0]["tasks"]]


def test_a_rollout_that_cannot_be_exported_is_compiled_the_ordinary_way(monkeypatch):
    """`export_evaluation` stands in for `compile_evaluation` in the grid: where jax.export
    refuses a rollout, that rollout is still compiled ahead (for the evaluation to trace and
    find in the cache), and no program file is written for it."""
    import dataclasses
    import pathlib
    import tempfile

    from driftjax import compile_cache

    compiled = []
    monkeypatch.setattr(compile_cache, "export_and_compile", lambda jobs: [None for _ in jobs])
    monkeypatch.setattr(evaluate, "compile_rollouts", lambda pairs, **kw: compiled.extend(s for s, _ in pairs) or [])
    fake = {"spatial": object(), "goal": object()}
    monkeypatch.setattr(evaluate, "suite_rollouts", lambda policy, names, **kw: [
        (n, fake[n], dataclasses.replace(evaluate.random_policy(), params={}), 4) for n in names])
    monkeypatch.setattr(evaluate, "_suite_programs",
                        lambda built, policy, d, **kw: [(None, (), pathlib.Path(d) / b[0]) for b in built])
    policy = type("P", (), {"model_config": type("C", (), {"image_size": 32})()})()
    with tempfile.TemporaryDirectory() as d:
        assert evaluate.export_evaluation(policy, d, suites="spatial,goal") == 0
        assert compiled == [fake["spatial"], fake["goal"]] and not list(pathlib.Path(d).iterdir())
