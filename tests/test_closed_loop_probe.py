"""benchmarks/closed_loop_probe.py: its statistics (probe_statistics.py) on hand-made actions,
its rollout against the evaluator's on the same episodes, and its tables (probe_tables.py)."""

import json
import pathlib

import numpy as np
import pytest

from driftjax import evaluate
from tests.benchmark_scripts import load_benchmark

probe = load_benchmark("closed_loop_probe")
probe_stats = load_benchmark("probe_statistics")
probe_tables = load_benchmark("probe_tables")


def _episodes(suite, seed: int, keep):
    """`evaluate.episode_table` of one episode per task, cut to the episodes ``keep``:
    (task_ids, flat init states, keys), as the probe's rollout takes them."""
    task_ids, flat, keys = evaluate.episode_table(suite, 1, seed=seed)
    keep = np.asarray(keep)
    return task_ids[keep], {k: v[keep] for k, v in flat.items()}, keys[keep]


def test_jumps_split_at_chunk_boundaries_and_skip_finished_steps():
    # Two episodes, R = 3: actions constant within each chunk, so every jump is a boundary's.
    chunks = np.array([[0.0, 0.3, -0.3], [0.1, 0.1, 0.5]])  # (N, chunks) translation value per chunk
    actions = np.zeros((2, 9, 7))
    actions[..., :3] = np.repeat(chunks, 3, axis=1)[..., None]
    actions[..., 3:6] = 0.2 * np.arange(9)[None, :, None]  # rotation ramps by 0.2 every step
    live = np.ones((2, 9), bool)
    live[1, 6:] = False  # episode 1 ended after step 5: its jump into step 6 does not count
    stats = probe_stats.jump_statistics(actions, live, replan_steps=3)
    # boundaries at steps 3 and 6: |0.3-0|, |-0.3-0.3| for episode 0; |0.1-0.1| for episode 1
    assert stats["boundary"]["translation"] == pytest.approx((0.3 + 0.6 + 0.0) / 3)
    assert stats["within"]["translation"] == pytest.approx(0.0)
    assert stats["ratio"]["translation"] is None  # nothing to divide by
    assert stats["within"]["rotation"] == pytest.approx(0.2) and stats["ratio"]["rotation"] == pytest.approx(1.0)
    assert stats["gripper_switches_per_episode"] == 0.0


def test_gripper_switches_count_crossings_of_the_band_only():
    grip = np.array([[-1.0, 0.2, -0.3, 1.0, 0.4, 0.9, -0.8, 0.3],   # open, closed, open: 2
                     [0.0, 0.4, -0.4, 0.45, -0.2, 0.0, 0.1, 0.2],  # never leaves the band: 0
                     [1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0]])  # 7, but only 4 live steps: 3
    live = np.ones_like(grip, bool)
    live[2, 4:] = False
    assert probe_stats.gripper_switches(grip, live).tolist() == [2, 0, 3]


def test_gripper_crossings_mark_each_close_and_open_at_its_step():
    grip = np.array([[-1.0, 0.2, 1.0, 0.9, -0.8, 1.0], [1.0, 0.0, 1.0, -1.0, -1.0, 1.0]])
    live = np.ones_like(grip, bool)
    live[1, 5] = False  # the close at episode 1's last step came after it ended
    assert probe_stats.gripper_crossings(grip, live).tolist() == [[0, 0, 1, 0, -1, 1], [0, 0, 0, -1, 0, 0]]


def test_contact_statistics_split_closes_and_the_approach_by_distance_and_the_first_raise():
    # Episode 0 reaches (1 cm), closes there at step 2, raises after step 3, closes again far
    # away at step 5; episode 1 never comes within 3 cm and closes at 4 cm; episode 2 ends early.
    grip = np.array([[-1.0, 0.0, 1.0, 1.0, -1.0, 1.0],
                     [-1.0, -1.0, 0.2, 1.0, 1.0, 1.0],
                     [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0]])
    distance = np.array([[0.2, 0.04, 0.01, 0.01, 0.3, 0.3],
                         [0.2, 0.1, 0.04, 0.04, 0.1, 0.1],
                         [0.2, 0.2, 0.2, 0.2, 0.2, 0.2]])
    live = np.ones_like(grip, bool)
    live[2, 2:] = False  # only its first close (step 1, 20 cm away) counts
    stats = probe_stats.contact_statistics(grip, live, distance, min_target=distance.min(axis=1),
                                     first_raised=np.array([3, -1, -1]))
    assert stats["reached"] == 1 and stats["raised_of_reached"] == 1.0
    assert stats["closes_per_episode"] == pytest.approx(4 / 3)  # steps 2 and 5, step 3, step 1
    assert stats["closes_at_object"] == pytest.approx(1 / 4)  # only episode 0's step 2
    # approach (<= 5 cm, before the raise): episode 0 steps 1 and 2 (step 3 is after the raise
    # at 3 steps run); episode 1 steps 2 and 3 (never raised)
    assert stats["approach_steps"] == pytest.approx(4 / 3)
    assert stats["approach_command"] == pytest.approx({"open": 0.0, "between": 0.5, "closed": 0.5})
    none = probe_stats.contact_statistics(grip[:1, :2] * 0 - 1, live[:1, :2], distance[:1, :2] + 1, np.array([1.0]),
                                    np.array([-1]))
    assert none["raised_of_reached"] is None and none["closes_at_object"] is None and none["approach_command"] is None


def test_the_approach_without_pushes_leaves_out_the_tasks_begun_by_a_push():
    def task(name, steps, closed):
        command = None if steps == 0 else {"open": 1 - closed, "between": 0.0, "closed": closed}
        return {"task": name, "contact": {"approach_steps": steps, "approach_command": command}}

    report = {"suite": "goal", "per_task": [task("push_blue_cube_to_zone", 10.0, 1.0), task("put_red_cube_on_plate", 30.0, 0.2),
                                            task("stack_red_on_green", 10.0, 0.6), task("put_red_cube_in_basket", 0.0, 0.0)]}
    assert probe_tables.approach_closed_without_pushes(report) == pytest.approx((30 * 0.2 + 10 * 0.6) / 40)
    # long's push begins a two-stage task; its other tasks count
    long = {"suite": "long", "per_task": [task("push_blue_to_zone_red_on_plate", 5.0, 1.0), task("x", 5.0, 0.0)]}
    assert probe_tables.approach_closed_without_pushes(long) == 0.0
    assert probe_tables.approach_closed_without_pushes({"suite": "goal", "per_task": [{"task": "x"}]}) is None  # older report
    only_push = {"suite": "goal", "per_task": [task("push_blue_cube_to_zone", 10.0, 1.0)]}
    assert probe_tables.approach_closed_without_pushes(only_push) is None


def test_reach_statistics_count_closest_approaches():
    near = np.array([0.01, 0.04, 0.2, 0.03])
    other = np.array([0.05, 0.02, np.inf, 0.03])  # episode 1 came closer to another object; a tie is not closer
    stats = probe_stats.reach_statistics(near, other)
    assert stats["median_m"] == pytest.approx(0.035)
    assert stats["within"] == {"0.03": 0.5, "0.05": 0.75}
    assert stats["closer_to_other"] == 0.25
    assert stats["closest_m"] == near.tolist()  # per episode, for splitting other outcomes by reach


def test_the_probe_rolls_out_what_the_evaluator_does(tiny_run, tmp_path):
    """Fresh noise, replanning every 5 steps: the same outcomes as `evaluate.rollout_c` on the
    same episodes (the probe executes the first 5 actions of the whole chunk the evaluator
    would cut to 5), every executed action in [-1, 1]; persistent noise changes the actions."""
    from driftjax.envs import cpu_sim, make_suite
    from driftjax.runtime import load_policy

    policy = load_policy(tiny_run)
    suite = make_suite("spatial", image_size=policy.model_config.image_size)
    task_ids, flat, keys = _episodes(suite, 3, [0, 4, 7])  # three tasks keep the test short
    expected, _ = evaluate.rollout_c(suite, evaluate.vla_policy(policy, suite, replan_steps=5), task_ids, flat, keys)
    whole = evaluate.vla_policy(policy, suite, replan_steps=policy.model_config.action_horizon)
    rec = probe.probe_rollout(suite, whole, task_ids, flat, keys, replan_steps=5, swap_instruction=True)
    outcomes, actions, live, disagreement, near, other = rec[:6]
    for k in evaluate.OUTCOMES:
        np.testing.assert_array_equal(outcomes[k], expected[k], err_msg=k)
    assert np.abs(actions).max() <= 1.0 and live[:, 0].all()
    for i, k in enumerate(evaluate.OUTCOMES):  # an outcome has a first step exactly when it was reached
        np.testing.assert_array_equal(rec.first_step[:, i] > 0, outcomes[k], err_msg=k)
    finished = rec.first_step[:, 0] > 0  # a success ends the episode: its first step is the episode's length
    np.testing.assert_array_equal(rec.first_step[finished, 0], live[finished].sum(axis=1))
    assert np.all((rec.first_step <= live.sum(axis=1)[:, None]) | (rec.first_step < 0))
    assert disagreement.shape[1] == 7 and len(disagreement) == live[:, 5::5].sum()
    # closest approaches: to the named object (the red cube of these tasks), never further than
    # where the episode started, and to the other red cube of the scene
    start = cpu_sim.CBatch(suite, task_ids, flat).privileged()
    dist0 = np.linalg.norm(start["pos"] - start["eef"][:, None], axis=-1)
    target = suite.goals[task_ids, 0, 1]
    assert np.all(near <= dist0[np.arange(3), target] + 0.05) and np.all(near > 0) and np.all(np.isfinite(other))
    # the swap samples every replan of the live episodes with another task's instruction, and
    # leaves what runs alone (the outcomes above are the evaluator's)
    assert [t for t, _ in rec.swap] == list(range(0, actions.shape[1], 5))
    assert sum(len(rows) for _, rows in rec.swap) == live[:, ::5].sum() and all(r.shape[1] == 7 for _, r in rec.swap)
    stats = probe_stats.swap_statistics(rec.swap)
    assert stats["0-1"]["chunks"] == 3 and stats["0-1"]["translation"] > 0
    persistent = probe.probe_rollout(suite, whole, task_ids, flat, keys, replan_steps=5,
                                     persistent_noise=True).actions
    steps = min(actions.shape[1], persistent.shape[1])
    np.testing.assert_array_equal(persistent[:, :5], actions[:, :5])  # the first chunk's noise is the same
    assert not np.allclose(persistent[:, 5:steps], actions[:, 5:steps])
    with pytest.raises(ValueError, match="within 1..10"):
        probe.probe_rollout(suite, whole, task_ids, flat, keys, replan_steps=11)

    # The script writes the report it prints.
    assert probe.main(["--checkpoint", str(tiny_run), "--suite", "spatial", "--episodes-per-task", "1",
                       "--replan-steps", "10", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "closed_loop_r10_fresh_seed42.json").read_text())
    assert report["episodes"] == 10 and report["replan_steps"] == 10 and report["replans_compared"] == 0
    assert report["replan_disagreement"]["translation"] is None  # R = H: no overlap to compare
    assert set(report["jumps"]["boundary"]) == set(probe_stats.GROUPS)

    # the demos it learned from record no demonstrator (synthetic data): the bare method name
    assert report["demonstrator"] is None and probe_tables.policy_name(report) == probe_tables.method_name(report)

    # --table pools the reports under a folder into one row per (policy, R, noise); a policy
    # that learned from another demonstrator's demos gets a row of its own
    later = {**report, "demonstrator": 2}
    (tmp_path / "later").mkdir()
    (tmp_path / "later" / "closed_loop_r10_fresh_seed42.json").write_text(json.dumps(later))
    assert probe.main(["--table", str(tmp_path)]) == 0
    assert f"| {probe_tables.policy_name(report)}, demos of demonstrator 2 | spatial | 10 | fresh | 1 |" in (
        tmp_path / "closed_loop.md").read_text()
    main_table, contact_table = (tmp_path / "closed_loop.md").read_text().split("\n\nAt the named object:\n\n")
    start = f"| {probe_tables.policy_name(report)} | spatial | 10 | fresh | 1 |"
    row = [line for line in main_table.splitlines() if line.startswith(start)]
    o = report["outcomes"]
    assert len(row) == 1 and f"{o['successes']} / {o['moved']} / {o['raised']} / {o['other_raised']} of 10" in row[0]
    row = [line for line in contact_table.splitlines() if line.startswith(start)]
    c = report["contact"]
    raised = "—" if not c["reached"] else f"{round(c['raised_of_reached'] * c['reached'])} ({c['raised_of_reached']:.2f})"
    moved = np.asarray(report["first_step"]["moved"]) > 0
    closest = np.asarray(report["reach"]["closest_m"])
    not_reached, resting = int((moved & (closest > probe_stats.GRASP_M)).sum()), int((closest <= probe_tables.REST_M).sum())
    assert len(row) == 1 and row[0].startswith(f"{start} {c['reached']} of 10 | {resting} | {raised} | {not_reached} |")
    assert f"| {c['closes_per_episode']:.2f} |" in row[0]
    with pytest.raises(SystemExit):
        probe.main(["--table", str(tmp_path / "empty")])


def test_the_expert_reference_scores_what_the_evaluator_scores_and_reaches_its_object():
    from driftjax.envs import make_suite

    suite = make_suite("goal", image_size=32)
    task_ids, flat, keys = _episodes(suite, 5, [0, 3, 7])  # a place on the plate, a stack and a push
    expected, _ = evaluate.rollout_c(suite, None, task_ids, flat, keys, expert=True)
    rec = probe.probe_rollout(suite, None, task_ids, flat, keys, replan_steps=1)
    outcomes, actions, live, disagreement, near, other = rec[:6]
    for k in evaluate.OUTCOMES:
        np.testing.assert_array_equal(outcomes[k], expected[k], err_msg=k)
    assert outcomes["success"].all() and len(disagreement) == 0
    # every episode ends at its success; what success needs (the named cube moved) came first
    np.testing.assert_array_equal(rec.first_step[:, 0], live.sum(axis=1))
    moved = evaluate.OUTCOMES.index("moved")
    assert np.all((0 < rec.first_step[:, moved]) & (rec.first_step[:, moved] <= rec.first_step[:, 0]))
    assert np.all(near < 0.03) and np.all(near < other)
    # the demonstrator closes once, at its cube, to place it, and raises it; the push keeps
    # its fingers closed from the first step (no crossing) and slides its cube, never raised
    contact = probe_stats.contact_statistics(actions[..., 6], live, rec.target_distance, near,
                                       rec.first_step[:, evaluate.OUTCOMES.index("raised")])
    assert contact["reached"] == 3 and contact["closes_at_object"] == 1.0
    assert contact["closes_per_episode"] == pytest.approx(2 / 3) and contact["raised_of_reached"] == pytest.approx(2 / 3)
    # distances at command time: the start's first, the closest of them one step behind the
    # closest approach after a step (so never closer than it, and within a step of it)
    assert rec.target_distance.shape == live.shape and np.all(rec.target_distance[:, 0] > 0.1)
    closest = np.where(live, rec.target_distance, np.inf).min(axis=1)
    assert np.all(closest >= near - 1e-9) and np.all(closest < near + 0.005)
    # the report names the demonstrator's version (older reports lack it: version 1's)
    from driftjax.envs.expert import DEMONSTRATOR_VERSION

    report = probe.closed_loop_probe(None, suite_name="goal", episodes_per_task=1, replan_steps=1)
    assert report["demonstrator"] == DEMONSTRATOR_VERSION and report["outcomes"]["successes"] == 10
    assert probe_tables.policy_name(report) == f"expert (demonstrator {DEMONSTRATOR_VERSION})"
    assert probe_tables.policy_name({k: v for k, v in report.items() if k != "demonstrator"}) == "expert (demonstrator 1)"
    # per task too: the push approaches its cube with closed fingers only, a place opens first;
    # the tasks' figures pool to the report's (one episode each)
    tasks = {t["task"]: t["contact"] for t in report["per_task"]}
    assert tasks["push_blue_cube_to_zone"]["approach_command"]["closed"] == 1.0
    assert tasks["put_red_cube_on_plate"]["approach_command"]["open"] > 0.2
    assert sum(c["reached"] for c in tasks.values()) == report["contact"]["reached"]
    assert np.mean([c["approach_steps"] for c in tasks.values()]) == pytest.approx(report["contact"]["approach_steps"])
    with pytest.raises(ValueError, match="within 1..1"):
        probe.probe_rollout(suite, None, task_ids, flat, keys, replan_steps=5)
    with pytest.raises(ValueError, match="replan_steps 1"):
        probe.closed_loop_probe(None, replan_steps=5)
    with pytest.raises(ValueError, match="read no instruction"):
        probe.probe_rollout(suite, None, task_ids, flat, keys, replan_steps=1, swap_instruction=True)


def test_the_demonstrations_reference_never_jumps_across_episodes(tmp_path):
    from driftjax.data.lerobot import LeRobotDataset
    from driftjax.data.synthetic import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "data", lengths=(6, 9, 4))
    actions = LeRobotDataset(root, keys=["actions"]).numeric("actions").astype(np.float64)
    episodes = np.split(actions, [6, 15])
    jumps = np.concatenate([np.abs(np.diff(e, axis=0)) for e in episodes])  # 5 + 8 + 3 rows, none across
    ref = probe_stats.demonstration_reference(root)
    assert ref["episodes"] == 3
    assert ref["jumps"]["within"]["translation"] == pytest.approx(jumps[:, :3].mean())
    assert ref["jumps"]["within"]["gripper"] == pytest.approx(jumps[:, 6].mean())
    switches = [probe_stats.gripper_switches(e[None, :, 6], np.ones((1, len(e)), bool))[0] for e in episodes]
    assert ref["jumps"]["gripper_switches_per_episode"] == pytest.approx(np.mean(switches))


SHIPPED = pathlib.Path(__file__).resolve().parents[1] / "docs" / "results" / "closed_loop_goal"


def test_the_shipped_table_is_the_shipped_reports_and_the_evaluators_episodes():
    """docs/results/closed_loop_goal: closed_loop.md is what --table makes of the reports
    beside it, and each replan-5 fresh-noise report of a drifting run (with the instruction
    swap or without, but without a lead) scores what that run's learning curve (`docs/results/cpu_16k_goal/`)
    scored at the same step on the same episodes."""
    reports = {p: json.loads(p.read_text()) for p in sorted(SHIPPED.rglob("closed_loop_*.json"))
               if p.name != "closed_loop_demos.json"}
    assert reports
    assert (SHIPPED / "closed_loop.md").read_text() == probe_tables.report_tables(list(reports.values())) + "\n"
    # one set of episodes for every run and intervention (the curves' episodes), so rows pair up
    assert {(r["seed"], r["episodes_per_task"], r["suite"]) for r in reports.values()} == {(42, 10, "goal")}
    checked = set()
    for path, r in reports.items():
        if r["method"] != "drift" or (r["replan_steps"], r["noise"]) != (5, "fresh") or r.get("lead"):
            continue  # a run led by another checkpoint is not what its curve evaluated
        curve = SHIPPED.parent / "cpu_16k_goal" / f"curve_drift_{r['geometry']}_g8_s{r['run'][-2:]}.json"
        point = next(p for p in json.loads(curve.read_text())["points"] if p["step"] == r["step"])
        goal = point["suites"]["goal"]
        assert [r["outcomes"][k] for k in ("successes", "moved", "raised", "other_raised")] == \
            [goal[k] for k in ("successes", "moved", "raised", "other_raised")], path
        checked.add((r["geometry"], r["run"]))
    assert len(checked) == 9  # three geometries x three seeds


def test_a_lead_plans_the_first_chunks_and_the_probed_policy_the_rest(tiny_run, tmp_path):
    """Led by itself the policy rolls out as without a lead; led by another checkpoint for
    every chunk it rolls out as that checkpoint; led for one chunk, its first R actions are
    the lead's and the rest its own."""
    from driftjax.envs import make_suite
    from driftjax.runtime import load_policy

    policy, earlier = load_policy(tiny_run), load_policy(tiny_run, step=100)
    suite = make_suite("spatial", image_size=policy.model_config.image_size)
    task_ids, flat, keys = _episodes(suite, 5, [1, 6])
    horizon = policy.model_config.action_horizon
    own, other = (evaluate.vla_policy(p, suite, replan_steps=horizon) for p in (policy, earlier))
    rollout = lambda p, **kw: probe.probe_rollout(suite, p, task_ids, flat, keys, replan_steps=5, **kw)  # noqa: E731
    alone, other_alone = rollout(own).actions, rollout(other).actions
    assert not np.allclose(alone[:, :5], other_alone[:, :5])  # two checkpoints that act differently
    np.testing.assert_array_equal(rollout(own, lead=own, lead_chunks=1).actions, alone)
    led_throughout = rollout(own, lead=other, lead_chunks=10_000).actions
    np.testing.assert_array_equal(led_throughout, other_alone)
    led_once = rollout(own, lead=other, lead_chunks=1).actions
    np.testing.assert_array_equal(led_once[:, :5], other_alone[:, :5])
    assert not np.allclose(led_once[:, 5:10], other_alone[:, 5:10])  # then its own chunks, from where the lead left it
    with pytest.raises(ValueError, match="lead"):
        rollout(own, lead=other, lead_chunks=1, swap_instruction=True)

    assert probe.main(["--checkpoint", str(tiny_run), "--lead", str(tiny_run), "--lead-chunks", "2", "--suite", "spatial",
                       "--episodes-per-task", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "closed_loop_r5_fresh_lead2_seed42.json").read_text())
    assert report["lead"] == {"run": str(tiny_run), "policy": probe_tables.policy_name({**report, "lead": None}), "chunks": 2}
    assert probe_tables.policy_name(report).endswith(f"after 2 {report['lead']['policy']} chunks")
    with pytest.raises(SystemExit):
        probe.main(["--checkpoint", str(tiny_run), "--lead", str(tiny_run), "--lead-chunks", "0", "--out", str(tmp_path)])


def test_a_probe_never_overwrites_another_policys_report(tiny_run, tmp_path):
    """Report names say how a policy was probed, not which: a second policy probed into the
    same folder is refused before it runs, instead of replacing the first one's report."""
    report = tmp_path / "closed_loop_r5_fresh_seed42.json"
    report.write_text(json.dumps({"benchmark": "closed_loop_probe", "run": str(tmp_path / "another-run")}))
    with pytest.raises(SystemExit):
        probe.main(["--checkpoint", str(tiny_run), "--suite", "spatial", "--episodes-per-task", "1",
                    "--out", str(tmp_path)])
    assert json.loads(report.read_text())["run"] == str(tmp_path / "another-run")
    report.write_text('{"benchmark": "closed_loop_probe", "run": ')  # cut short: nor a file it cannot read
    with pytest.raises(SystemExit):
        probe.main(["--checkpoint", str(tiny_run), "--suite", "spatial", "--episodes-per-task", "1",
                    "--out", str(tmp_path)])
    assert report.read_text().endswith('"run": ')
    acting_every_step = tmp_path / "closed_loop_r1_fresh_seed42.json"
    acting_every_step.write_text(json.dumps({"benchmark": "closed_loop_probe", "run": str(tiny_run)}))
    with pytest.raises(SystemExit):  # nor the demonstrator's over a policy's
        probe.main(["--expert", "--replan-steps", "1", "--out", str(tmp_path)])
    report.write_text(json.dumps({"benchmark": "closed_loop_probe", "run": str(tiny_run)}))
    assert probe.main(["--checkpoint", str(tiny_run), "--suite", "spatial", "--episodes-per-task", "1",
                       "--out", str(tmp_path)]) == 0  # its own report it replaces
    assert json.loads(report.read_text())["outcomes"]["successes"] >= 0


@pytest.fixture(scope="module")
def finger_rollouts(tiny_run):
    """The tiny policy on two spatial episodes: ``run(**probe_rollout kwargs)`` and its free
    and fingers-held-open rollouts, shared by the tests of the finger interventions."""
    from driftjax.envs import make_suite
    from driftjax.runtime import load_policy

    policy = load_policy(tiny_run)
    suite = make_suite("spatial", image_size=policy.model_config.image_size)
    task_ids, flat, keys = _episodes(suite, 5, [0, 1])
    own = evaluate.vla_policy(policy, suite, replan_steps=policy.model_config.action_horizon)

    def run(**kw):
        return probe.probe_rollout(suite, own, task_ids, flat, keys, replan_steps=5, **kw)

    return run, run(), run(hold_gripper="open")


def test_held_fingers_replace_the_executed_gripper_command_and_nothing_else(finger_rollouts, tmp_path):
    """`--hold-gripper`: the executed gripper channel is the held command at every step while
    the arm's commands are still the policy's (its first chunk, planned before the fingers
    differ, is the same); the demonstrator with closed fingers cannot bring the end effector
    within GRASP_M of a cube (the fingertips rest on it), so it grasps nothing."""
    run, free, held = finger_rollouts
    free, held = free.actions, held.actions
    assert np.all(held[..., 6] == -1.0) and not np.all(free[..., 6] == -1.0)
    np.testing.assert_array_equal(held[:, :5, :6], free[:, :5, :6])
    with pytest.raises(ValueError, match="hold_gripper"):
        run(hold_gripper="shut")

    assert probe.main(["--expert", "--replan-steps", "1", "--hold-gripper", "closed", "--suite", "goal",
                       "--episodes-per-task", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "closed_loop_r1_fresh_held-closed_seed42.json").read_text())
    assert report["gripper_held"] == "closed" and probe_tables.policy_name(report).endswith(", fingers held closed")
    # one episode per task, in task order; a push approaches from behind and may come closer
    grasps = [i for i, t in enumerate(report["per_task"]) if not t["task"].startswith("push")]
    assert report["outcomes"]["raised"] == 0 and len(grasps) == 9
    assert min(report["reach"]["closest_m"][i] for i in grasps) > probe_stats.GRASP_M
    assert sum(report["per_task"][i]["contact"]["reached"] for i in grasps) == 0
    # a held report is never a lead's own run in the handoff table
    assert len(probe_tables.handoff_table([report, {**report, "lead": {"run": None, "policy": "x", "chunks": 1}}])
               .splitlines()) == 2


def test_a_released_hold_gives_the_fingers_back_at_the_named_object(finger_rollouts, tmp_path):
    """`--release-within`: fingers held until the end effector first comes that close to the
    named object, the planner's commands from then on. A release from any distance is the
    free run, one that never comes is the held run; the demonstrator held closed until 3.5 cm
    opens there and grasps as it does on its own (held closed throughout it grasps nothing)."""
    run, free, held = finger_rollouts
    at_once, never = run(hold_gripper="open", release_within=100.0), run(hold_gripper="open", release_within=1e-9)
    np.testing.assert_array_equal(at_once.actions, free.actions)
    np.testing.assert_array_equal(never.actions, held.actions)
    assert at_once.released.tolist() == [0, 0] and never.released.tolist() == [-1, -1]
    with pytest.raises(ValueError, match="release_within"):
        run(release_within=0.03)  # nothing held

    assert probe.main(["--expert", "--replan-steps", "1", "--hold-gripper", "closed", "--release-within", "0.035",
                       "--suite", "goal", "--episodes-per-task", "1", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "closed_loop_r1_fresh_held-closed-until3.5cm_seed42.json").read_text())
    assert probe_tables.policy_name(report).endswith(", fingers held closed until within 3.5 cm")
    grasps = [i for i, t in enumerate(report["per_task"]) if not t["task"].startswith("push")]
    assert all(report["per_task"][i]["raised"] == 1 for i in grasps) and report["outcomes"]["successes"] == 10
    steps, closest = np.asarray(report["gripper_release"]["step"]), np.asarray(report["reach"]["closest_m"])
    assert np.all(steps[grasps] > 0) and np.all(closest[grasps] < probe_stats.GRASP_M)
    with pytest.raises(SystemExit):
        probe.main(["--expert", "--replan-steps", "1", "--release-within", "0.03", "--out", str(tmp_path)])


def test_the_release_table_counts_what_the_released_episodes_raised():
    def report(step, raised, success):
        return {"method": "flow", "geometry": None, "num_steps": 10, "demonstrator": 2, "suite": "goal",
                "replan_steps": 5, "noise": "fresh", "episodes": len(step), "gripper_held": "open",
                "gripper_release": {"within_m": 0.03, "step": step},
                "first_step": {"raised": raised, "success": success}}

    # released: episodes 0, 2 of the first report and 1 of the second; episode 1 of the first
    # raised without a release and does not count
    lines = probe_tables.release_table([report([5, -1, 0], [9, 3, -1], [20, -1, -1]),
                                        report([-1, 7], [-1, 12], [-1, -1])]).splitlines()
    assert lines[2] == ("| flow-10, demos of demonstrator 2, fingers held open until within 3 cm | goal | 5 | fresh | 2 "
                        "| 3 of 5 | 2 (0.67) | 1 (0.33) |")
    assert len(lines) == 3 and probe_tables.release_table([{**report([0], [1], [1]), "gripper_release": None}]) \
        .count("\n") == 1  # a report held throughout has no row


def test_a_report_is_written_with_its_number_lists_on_one_line():
    report = {"reach": {"closest_m": [0.031, 1e-05, -2.5, 7]}, "first_step": {"moved": [-1, 12, 3]},
              "per_task": [{"task": "a", "contact": {"approach_command": None}}], "name": "x"}
    text = probe.report_json(report)
    assert json.loads(text) == report
    assert '"closest_m": [0.031, 1e-05, -2.5, 7]' in text and '"moved": [-1, 12, 3]' in text
    # only the number lists fold (4 + 1 and 3 + 1 line breaks), the list of tasks keeps its lines
    assert text.count("\n") == json.dumps(report, indent=2).count("\n") - 9


def _handoff_report(run, moved_steps, lead=None):
    outcomes = {k: [-1] * len(moved_steps) for k in evaluate.OUTCOMES}
    outcomes["moved"] = list(moved_steps)
    return {"run": run, "seed": 42, "replan_steps": 5, "noise": "fresh", "episodes": len(moved_steps),
            "method": "drift", "geometry": "chunk", "num_steps": 1, "first_step": outcomes, "lead": lead}


def test_the_handoff_table_counts_what_each_policy_moves_after_the_handoff_from_the_same_states():
    flow = {**_handoff_report("flow", [3, 12, -1, 40, 9, -1]), "method": "flow", "geometry": None, "num_steps": 10}
    lead = {"run": "flow", "policy": "flow-10", "chunks": 2}  # handoff at step 10
    led = _handoff_report("chunk", [3, -1, 30, -1, 9, -1], lead)  # the same episodes up to step 10
    lines = probe_tables.handoff_table([flow, led]).splitlines()
    assert len(lines) == 3
    cells = lines[2].strip("| ").split(" | ")
    # moved by step 10 in both: episodes 0 and 4; of the other four, flow-10 moved 2 (12, 40), the follower 1 (30)
    assert cells[:9] == ["drift-chunk", "flow-10", "2", "10", "1", "2", "4", "2 (0.50)", "1 (0.25)"]
    assert float(cells[9]) < 0
    differs = _handoff_report("chunk", [-1, -1, 30, -1, 9, -1], lead)  # episode 0 not moved by step 10: other episodes
    with pytest.raises(ValueError, match="not the same episodes"):
        probe_tables.handoff_table([flow, differs])
    other_seed = {**led, "seed": 7}  # no run of the lead on these episodes: no row
    assert len(probe_tables.handoff_table([flow, other_seed]).splitlines()) == 2


def test_the_shipped_demonstrator_comparison_is_its_reports():
    """docs/results/closed_loop_goal_d2: each policy of training seeds 42 and 43 (and 44 where
    trained) on version-1 and on version-2 demos (same recipe), probed on the same 500
    episodes, and again with its fingers held open (the demonstrator: held closed and open);
    closed_loop.md is what --table makes of them (seeds pooled), each version and each hold
    keeps its own row, and every held run has its free twin (the same checkpoint)."""
    folder = SHIPPED.parent / "closed_loop_goal_d2"
    reports = [json.loads(p.read_text()) for p in sorted(folder.rglob("closed_loop_*.json"))]
    text = (folder / "closed_loop.md").read_text()
    assert text == probe_tables.report_tables(reports) + "\n"
    assert {(r["seed"], r["episodes_per_task"], r["suite"], r["replan_steps"], r["noise"]) for r in reports} == \
        {(42, 50, "goal", 5, "fresh"), (42, 50, "goal", 1, "fresh")}
    free = [r for r in reports if r["method"] != "expert" and not r.get("gripper_held")]
    by_name = {}
    for r in free:
        by_name.setdefault(probe_tables.method_name(r), []).append(r.get("demonstrator"))
    # every training seed of a method on both versions' demos: as many version-2 runs as version-1 ones, >= 2
    assert by_name and all(v.count(2) == v.count(None) >= 2 and len(v) == 2 * v.count(2) for v in by_name.values())
    runs = {}  # policy name -> (its method's number of training seeds, its runs)
    for r in free:
        runs.setdefault(probe_tables.policy_name(r), (by_name[probe_tables.method_name(r)].count(2), set()))[1].add(r["run"])
    assert len(runs) == 2 * len(by_name) and all(len(v) == seeds for seeds, v in runs.values())  # versions never pooled
    held = [r for r in reports if r.get("gripper_held")]
    free_runs = {r["run"] for r in free}
    assert {r["gripper_held"] for r in held if r["method"] != "expert"} == {"open"}
    assert all(r["run"] in free_runs for r in held if r["method"] != "expert")  # each beside its free twin
    expert = {r.get("gripper_held"): r for r in reports if r["method"] == "expert"}
    assert set(expert) == {None, "open", "closed"}
    # closed fingertips rest on a cube: none of the tasks that grasp first gets within GRASP_M (a push may)
    grasps = [t for t in expert["closed"]["per_task"] if not t["task"].startswith("push")]
    assert len(grasps) == 9 and sum(t["contact"]["reached"] for t in grasps) == 0
    assert expert[None]["contact"]["reached"] > 400 and expert["open"]["contact"]["reached"] > 400
    assert all(f"| {probe_tables.policy_name(r)} |" in text for r in held)  # held rows apart from the free ones
    assert all("contact" in t for r in reports for t in r["per_task"])  # the push task can be read apart
    assert "approach closed, tasks not begun by a push" in text and "within 3.5 cm" in text


@pytest.mark.parametrize("folder_name, with_expert", [("closed_loop_goal_release", True),
                                                      ("closed_loop_goal_release_s43", False)])
def test_the_shipped_release_probe_is_its_reports(folder_name, with_expert):
    """docs/results/closed_loop_goal_release (training seed 42, session 34) and its _s43 twin
    (training seed 43, session 35): the four goal policies on version-2 demos probed free and
    with their fingers held open until they come within 3 and within 1.5 cm of the named cube,
    on the same 500 episodes; beside seed 42's, the demonstrator held closed until 3.5 cm.
    closed_loop.md is what --table makes of them."""
    folder = SHIPPED.parent / folder_name
    reports = [json.loads(p.read_text()) for p in sorted(folder.rglob("closed_loop_*.json"))]
    assert (folder / "closed_loop.md").read_text() == probe_tables.report_tables(reports) + "\n"
    assert {(r["seed"], r["episodes_per_task"], r["suite"], r["noise"], r["demonstrator"]) for r in reports} == \
        {(42, 50, "goal", "fresh", 2)}
    runs = {}
    for r in reports:
        if r["method"] != "expert":
            release = r.get("gripper_release")
            assert r.get("gripper_held") == ("open" if release else None)
            runs.setdefault(r["run"], {})[release and release["within_m"]] = r
    assert {probe_tables.method_name(next(iter(v.values()))) for v in runs.values()} == \
        {"flow-10", "drift-pdtd", "drift-chunk", "drift-step"}
    for by_release in runs.values():
        assert set(by_release) == {None, 0.03, 0.015}
        near, nearer = by_release[0.03], by_release[0.015]
        # both runs are held open until the first 3 cm: the same arrivals, and every
        # episode released at 1.5 cm passed 3 cm first (released there in the other run)
        assert near["reach"]["within"]["0.03"] == nearer["reach"]["within"]["0.03"]
        at3, at15 = np.asarray(near["gripper_release"]["step"]), np.asarray(nearer["gripper_release"]["step"])
        assert np.all(at3[at15 >= 0] >= 0) and np.all(at3[at15 >= 0] <= at15[at15 >= 0])
    expert = [r for r in reports if r["method"] == "expert"]
    assert len(expert) == int(with_expert)
    if not with_expert:
        return
    assert expert[0]["gripper_held"] == "closed"
    assert expert[0]["gripper_release"]["within_m"] == 0.035
    assert expert[0]["outcomes"]["raised"] == 450 and expert[0]["outcomes"]["successes"] >= 495

