"""The evaluator: statistics on CPU; the scripted demonstrators through it on a GPU."""

import math

import pytest

from driftjax import evaluate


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
    suite = {"suite": "s", "successes": 3, "episodes": 4, "rate": 0.75, "ci95": [0.3, 0.95],
             "tasks": [{"instruction": "do it", "rate": 0.75, "successes": 3, "episodes": 4, "ci95": [0.3, 0.95]}]}
    table = evaluate.format_table([suite, dict(suite, suite="t")])
    assert "do it" in table and "75.0% (3/4)" in table and "**overall**" in table


@pytest.mark.gpu
@pytest.mark.parametrize("name", evaluate.SUITES)
def test_scripted_expert_scores_95_percent_through_the_evaluator(name):
    from driftjax.envs import make_suite

    suite = make_suite(name, image_size=64)
    result = evaluate.evaluate_suite(suite, evaluate.expert_policy(suite), episodes_per_task=10, seed=0,
                                     chunk_size=100)
    assert result["rate"] >= 0.95, result["tasks"]
