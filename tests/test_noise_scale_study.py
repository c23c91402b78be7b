"""benchmarks/noise_scale_study.py: it tabulates the evaluator's reports beside the CPU study's curves."""

import json

import pytest

from tests.benchmark_scripts import load_benchmark

ns = load_benchmark("noise_scale_study")


def _overall(successes, moved):
    return {"successes": successes, "episodes": 100, "rate": successes / 100, "moved": moved, "raised": 1,
            "other_raised": 0}


def _report(scale, successes, moved, *, suite="goal", seed=42, policy="flow (10 steps)"):
    return {"noise_scale": scale, "episodes_per_task": 10, "seed": seed, "suites": [{"suite": suite}],
            "policy": policy, "overall": _overall(successes, moved)}


def test_it_sums_seeds_per_scale_and_compares_with_scale_one(tmp_path):
    curves, reports = tmp_path / "curves", tmp_path / "reports"
    curves.mkdir(), reports.mkdir()
    for seed, hits in ((42, 1), (43, 3)):
        point = {"step": 16000, "overall": _overall(hits, 20)}
        (curves / f"curve_flow10_s{seed}.json").write_text(json.dumps({"points": [point]}))
        (reports / ns.report_name("goal", "flow-10", 0.0, seed)).write_text(json.dumps(_report(0.0, 10 * hits, 50)))
    table, labels = ns.read("goal", reports, curves)
    assert table["flow-10"][1.0][43]["successes"] == 3 and table["flow-10"][0.0][43]["successes"] == 30
    assert table["flow-10"][0.5] == {} and table["flow-1"][0.0] == {}
    text = ns.markdown(table, labels)
    row = next(line for line in text.splitlines() if line.startswith("| pi0.5 flow, 10 steps"))
    assert "4 / 40 / 2 / 0 (2 seeds)" in row and "40 / 100 / 2 / 0 (2 seeds)" in row
    z_success = ns.cpu_study.two_proportion_z(40, 200, 4, 200)
    assert f"{z_success:+.1f}" in row.split("|")[-2]


def test_a_report_of_other_episodes_or_another_scale_is_refused():
    ns.report_counts(_report(0.5, 1, 2), suite="goal", scale=0.5, source="r")
    for bad in (_report(0.0, 1, 2), _report(0.5, 1, 2, seed=0), _report(0.5, 1, 2, suite="spatial")):
        with pytest.raises(ValueError, match="expected"):
            ns.report_counts(bad, suite="goal", scale=0.5, source="r")


@pytest.mark.parametrize("suite", ["object", "long"])
def test_a_suite_without_a_study_reads_every_scale_from_the_reports(tmp_path, suite):
    """object and long have no 16,000-step curve files: their scale-1 counts are reports too."""
    for scale, hits in ((1.0, 2), (0.0, 7)):
        for seed in (42, 43):
            report = _report(scale, hits, 30, suite=suite, policy="flow (1 steps)")
            (tmp_path / ns.report_name(suite, "flow-1", scale, seed)).write_text(json.dumps(report))
    table, labels = ns.read(suite, tmp_path)
    assert table["flow-1"][1.0][43]["successes"] == 2 and table["flow-1"][0.0][42]["successes"] == 7
    assert table["flow-10"] == {1.0: {}, 0.5: {}, 0.0: {}}
    row = next(line for line in ns.markdown(table, labels).splitlines() if line.startswith("| pi0.5 flow, 1 step |"))
    assert "4 / 60 / 2 / 0 (2 seeds)" in row and "14 / 60 / 2 / 0 (2 seeds)" in row


def test_the_first_stage_is_tabulated_only_where_every_report_counts_it(tmp_path):
    """`first_goal` (counted since session 25) is summed per scale; a cell with an older
    report that lacks it shows —, and reports without it anywhere print no such table."""
    def write(scale, seed, first_goal=None):
        report = _report(scale, 0, 30, suite="long", policy="flow (1 steps)")  # evaluation seed 42
        if first_goal is not None:
            report["overall"]["first_goal"] = first_goal
        (tmp_path / ns.report_name("long", "flow-1", scale, seed)).write_text(json.dumps(report))

    write(1.0, 42), write(1.0, 43)
    assert ns.first_goal_markdown(*ns.read("long", tmp_path)) is None
    write(1.0, 42, 2), write(1.0, 43, 5), write(0.0, 42, 4), write(0.0, 43)
    text = ns.first_goal_markdown(*ns.read("long", tmp_path))
    row = next(line for line in text.splitlines() if line.startswith("| pi0.5 flow, 1 step |"))
    assert row.split(" | ")[1:] == ["7 of 200 (2 seeds)", "—", "— |"]


def test_a_flow_report_at_other_steps_is_refused():
    assert ns.flow_steps("flow-5") == 5 and ns.flow_steps("flow-1") == 1 and ns.flow_steps("drift-pdtd") is None
    assert ns.label("flow-3") == "pi0.5 flow, 3 steps" and ns.label("flow-1") == "pi0.5 flow, 1 step"
    ns.report_counts(_report(0.0, 1, 2, policy="flow (5 steps, noise x0)"), suite="goal", scale=0.0, source="r",
                     policy="flow-5")
    with pytest.raises(ValueError, match="not flow at 5 steps"):
        ns.report_counts(_report(0.0, 1, 2, policy="flow (10 steps, noise x0)"), suite="goal", scale=0.0,
                         source="r", policy="flow-5")


def test_every_shipped_report_is_one_the_study_tabulates():
    """Each evaluator report in docs/results/noise_scale names a suite, policy, scale and seed
    the study reads (a report added without its policy in SUITES would be silently left out),
    and every suite's table reads without error. The learning curves kept beside them
    (`curve_*`) are not the study's."""
    reports = [p for p in ns.DEFAULT_DIR.glob("*.json") if not p.name.startswith("curve_")]
    assert reports
    for path in reports:
        suite, policy = path.name.split("_")[:2]
        assert suite in ns.SUITES and policy in ns.SUITES[suite][1], path.name
        assert any(path.name == ns.report_name(suite, policy, scale, seed)
                   for scale in ns.SCALES for seed in ns.SEEDS), path.name
    for suite in ns.SUITES:
        table, _ = ns.read(suite)
        assert all(table[key][1.0] for key in table), suite  # every row has its scale-1 counts
