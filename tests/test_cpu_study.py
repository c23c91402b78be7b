"""benchmarks/cpu_study.py: the CPU learning study's tables over seeds."""

import json
import math

import pytest

from tests.benchmark_scripts import load_benchmark

cs = load_benchmark("cpu_study")


def _curve(points):
    """A learning-curve JSON as benchmarks/learning_curve.py writes it, at the given
    {step: (successes, moved, raised, other_raised)}."""
    def overall(c):
        return dict(zip(cs.MILESTONES, c), episodes=100, rate=c[0] / 100)
    return {"benchmark": "learning_curve", "points": [
        {"step": step, "overall": overall(c), "suites": {"spatial": overall(c)}} for step, c in points.items()]}


def test_counts_are_read_at_the_policy_step_and_summed_over_present_seeds(tmp_path):
    a = cs.Policy("a", "policy a", 8000, {42: "a42.json", 43: "a43.json", 44: "a44.json"})
    b = cs.Policy("b", "policy b", 4000, {42: "b42.json", 43: "b43.json"})
    (tmp_path / "a42.json").write_text(json.dumps(_curve({4000: (9, 9, 9, 9), 8000: (1, 20, 5, 0)})))
    (tmp_path / "a43.json").write_text(json.dumps(_curve({8000: (2, 30, 6, 1)})))
    (tmp_path / "b42.json").write_text(json.dumps(_curve({4000: (0, 10, 1, 0)})))
    study = cs.read_study(tmp_path, (a, b))
    assert sorted(study["a"]) == [42, 43] and sorted(study["b"]) == [42]  # seed 44 absent: left out
    assert cs.total(study["a"]) == {"episodes": 200, "successes": 3, "moved": 50, "raised": 11, "other_raised": 1}
    table = cs.markdown(study, (a, b))
    assert "| policy a | 8000 | 1 / 20 / 5 / 0 | 2 / 30 / 6 / 1 | — | **3 / 50 / 11 / 1** | 200 |" in table


def test_a_missing_checkpoint_step_is_an_error_not_a_zero(tmp_path):
    (tmp_path / "a42.json").write_text(json.dumps(_curve({2000: (0, 1, 0, 0)})))
    policy = cs.Policy("a", "policy a", 8000, {42: "a42.json"})
    with pytest.raises(ValueError, match="no checkpoint step 8000"):
        cs.read_study(tmp_path, (policy,))


def test_two_proportion_z():
    # 30/100 vs 10/100: pooled 0.2, se = sqrt(0.2 * 0.8 * 0.02) = 0.0566, z = 0.2 / 0.0566.
    assert math.isclose(cs.two_proportion_z(30, 100, 10, 100), 0.2 / math.sqrt(0.0032), rel_tol=1e-12)
    assert cs.two_proportion_z(10, 100, 30, 100) < 0
    assert cs.two_proportion_z(0, 100, 0, 100) == 0.0


@pytest.mark.parametrize("name", sorted(cs.STUDIES))
def test_the_shipped_study_reads_whole(name):
    """Every policy of each shipped study (docs/results/cpu_learning_<suite>) has all three
    training seeds of 100 episodes at its step, so the tables in docs/cpu_studies.md can be rebuilt."""
    folder, policies = cs.STUDIES[name]
    study = cs.read_study(folder, policies)
    for policy in policies:
        assert sorted(study[policy.key]) == [42, 43, 44], policy.key
        assert all(c["episodes"] == 100 for c in study[policy.key].values()), policy.key


def test_the_object_study_names_its_seed_42_files_with_the_suffix():
    files = {p.key: p.files for p in cs.OBJECT_POLICIES}
    assert list(files) == [p.key for p in cs.POLICIES]
    assert files["flow-10"][42] == "curve_flow10_s42.json"
    assert files["drift-pdtd"][44] == "curve_drift_pdtd_g8_s44.json"
    assert files["drift-step"][42] == "curve_drift_step_g8_s42.json"
    assert files["meanflow"][42] == "curve_meanflow_s42.json"
    assert files["meanflow-smooth"][42] == "curve_meanflow_smooth_s42.json"
    # the spatial study's seed-42 MeanFlow file predates the suffix, the smooth one does not
    spatial = {p.key: p.files for p in cs.POLICIES}
    assert spatial["meanflow"][42] == "curve_meanflow.json"
    assert spatial["meanflow-smooth"][42] == "curve_meanflow_smooth_s42.json"


def test_the_goal_study_holds_every_policy_of_the_object_study():
    keys = [p.key for p in cs.GOAL_POLICIES]
    assert {k for _, better, worse in cs.CLAIMS for k in (better, worse)} <= set(keys)
    assert keys == [p.key for p in cs.OBJECT_POLICIES]
    assert dict((p.key, p.files) for p in cs.GOAL_POLICIES)["drift-step"][43] == "curve_drift_step_g8_s43.json"


def test_the_long_study_holds_three_seeds_of_every_policy_a_claim_compares():
    files = {p.key: p.files for p in cs.LONG_POLICIES}
    assert list(files) == [p.key for p in cs.OBJECT_POLICIES if p.key not in ("meanflow", "meanflow-smooth", "snapflow")]
    assert {k for _, better, worse in cs.CLAIMS for k in (better, worse)} <= set(files)
    assert all(sorted(f) == [42, 43, 44] for f in files.values())
    assert files["flow-1"][44] == "curve_flow1_s44.json"


def test_the_16k_study_reads_scratch_runs_at_16000_and_post_training_at_4000():
    steps = {p.key: p.step for p in cs.SPATIAL_16K_POLICIES}
    assert list(steps) == [p.key for p in cs.OBJECT_POLICIES]
    assert steps["meanflow-smooth"] == 16000
    assert steps["flow-10"] == steps["drift-pdtd"] == steps["drift-step"] == steps["meanflow"] == 16000
    assert steps["warm-start"] == steps["post-fresh"] == steps["expert-only"] == 4000
    files = {p.key: p.files for p in cs.SPATIAL_16K_POLICIES}
    assert files["drift-chunk"][42] == "curve_drift_chunk_g8_s42.json"
    assert files["snapflow"][43] == "curve_snapflow_s43.json"
    assert files["meanflow-smooth"][44] == "curve_meanflow_smooth_s44.json"


def test_the_goal_16k_study_reads_flow_meanflow_and_drifting_at_16000():
    steps = {p.key: p.step for p in cs.GOAL_16K_POLICIES}
    assert steps == {"flow-10": 16000, "flow-1": 16000, "meanflow-smooth": 16000, "drift-pdtd": 16000,
                     "drift-chunk": 16000, "drift-step": 16000}
    files = dict((p.key, p.files) for p in cs.GOAL_16K_POLICIES)
    assert files["drift-pdtd"][43] == "curve_drift_pdtd_g8_s43.json"
    assert files["drift-chunk"][44] == "curve_drift_chunk_g8_s44.json"
    assert files["drift-step"][42] == "curve_drift_step_g8_s42.json"
