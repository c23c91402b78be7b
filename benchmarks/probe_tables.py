"""The closed-loop probe's tables: Markdown from its JSON reports (`closed_loop_probe.py --table`).

Each table pools the reports of one policy (its seeds) into a row: `table` the outcomes and
the jumps, `contact_table` what happens at the named object, `swap_table` the instruction
swap, `handoff_table` a led run against its lead on the same episodes. `policy_name` names a
report's policy the way every table and the probe's printout do.
"""

from __future__ import annotations

import numpy as np

from driftjax import evaluate
from driftjax.envs import tasks
from chunk_diagnostics import method_name  # benchmarks/chunk_diagnostics.py, one name per method
from cpu_study import two_proportion_z  # benchmarks/cpu_study.py, the study's z-tests
from probe_statistics import APPROACH_M, GRASP_M, SWAP_BIN_LABELS

# Closed fingertips resting on a cube hold the end effector 3.1-3.2 cm from its centre (the
# demonstrator with its fingers held closed never gets within GRASP_M): within REST_M an
# approach has arrived whatever the fingers do, so a policy that closes on the way in is not
# counted as one that never got there (`contact_table`).
REST_M = 0.035


def policy_name(report: dict) -> str:
    """"flow-10", "drift-pdtd", "expert (demonstrator 2)", ...: the method, with the flow steps
    or drifting geometry (the scripted demonstrators with their version); "flow-10, demos of
    demonstrator 2" for a policy that learned from demos of a version after 1 (every result
    before session 31 learned from version 1's, and their rows stay as they were named);
    "drift-pdtd after 1 flow-10 chunk" for a report whose first chunks came from a lead;
    ", fingers held open" (or closed) for one whose gripper was held (`--hold-gripper`), "...
    until within 3 cm" where it was released that close to the named object."""
    held = f", fingers held {report['gripper_held']}" if report.get("gripper_held") else ""
    if report.get("gripper_release"):
        held += f" until within {100 * report['gripper_release']['within_m']:g} cm"
    if report["method"] == "expert":
        # reports from before the version was recorded (session 30) are all version 1's
        return f"expert (demonstrator {report.get('demonstrator', 1)}){held}"
    name = method_name(report)
    if report.get("demonstrator") not in (None, 1):
        name += f", demos of demonstrator {report['demonstrator']}"
    lead = report.get("lead")
    if lead:
        name += f" after {lead['chunks']} {lead['policy']} chunk{'s' if lead['chunks'] > 1 else ''}"
    return name + held


def _mean_std(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "—"
    sd = f" ± {np.std(values, ddof=1):.2f}" if len(values) > 1 else ""
    return f"{np.mean(values):.2f}{sd}"


def _row_order(item):
    """Sort key of a ``((name, R, noise, suite), reports)`` table row: a policy alone, then
    led by another for more and more chunks."""
    (_, r, noise, suite), group = item
    lead = group[0].get("lead")
    return (policy_name({**group[0], "lead": None}), lead["policy"] if lead else "", lead["chunks"] if lead else 0,
            r, noise, suite)


def _policy_rows(reports: list[dict], keep) -> list[tuple[tuple, list[dict]]]:
    """The reports that ``keep`` accepts, grouped by (policy name, R, noise, suite) in
    `_row_order`: a table's rows, each pooling its policy's reports (seeds)."""
    rows: dict[tuple, list[dict]] = {}
    for r in reports:
        if keep(r):
            rows.setdefault((policy_name(r), r["replan_steps"], r["noise"], r["suite"]), []).append(r)
    return sorted(rows.items(), key=_row_order)


def _head(columns: list[str]) -> list[str]:
    """A Markdown table's header row and its rule."""
    return ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]


def table(reports: list[dict]) -> str:
    """Markdown, one row per (policy, R, noise): outcomes summed over the reports (seeds),
    the probe's figures (translation channels; the gripper's switches; reach, where measured)
    as mean ± sample std over them. A scripted expert acts every step: all its jumps are
    boundaries'. Reports with the instruction swap are `swap_table`'s (their episodes are
    the same as without it)."""
    head = ["policy", "suite", "R", "noise", "runs", "success / moved / raised / other raised",
            "jump within chunks (transl.)", "jump at boundaries (transl.)", "replan disagreement (transl.)",
            "gripper switches / episode", "reached ≤ 3 cm", "closer to another object"]
    lines = _head(head)

    for (name, r, noise, suite), group in _policy_rows(reports, lambda report: "instruction_swap" not in report):
        counts = [sum(g["outcomes"][k] for g in group) for k in ("successes", *evaluate.COUNTS[:3])]
        episodes = sum(g["episodes"] for g in group)
        cells = [
            _mean_std(g["jumps"]["within"]["translation"] for g in group),
            _mean_std(g["jumps"]["boundary"]["translation"] for g in group),
            _mean_std(g["replan_disagreement"]["translation"] for g in group),
            _mean_std(g["jumps"]["gripper_switches_per_episode"] for g in group),
            _mean_std(g["reach"]["within"]["0.03"] if "reach" in g else None for g in group),
            _mean_std(g["reach"]["closer_to_other"] if "reach" in g else None for g in group),
        ]
        lines.append(f"| {name} | {suite} | {r} | {noise} | {len(group)} | {' / '.join(map(str, counts))} of {episodes} "
                     f"| {' | '.join(cells)} |")
    return "\n".join(lines)


def swap_table(reports: list[dict]) -> str:
    """Markdown, one row per policy of the reports with the instruction swap: mean |chunk -
    swapped chunk| on the translation channels per episode-time bin, mean ± sample std over
    the reports (seeds), and the later bins relative to the first chunk's."""
    rows: dict[tuple, list[dict]] = {}
    for r in reports:
        if "instruction_swap" in r:
            rows.setdefault((policy_name(r), r["suite"], r["replan_steps"], r["noise"]), []).append(r)
    bins = SWAP_BIN_LABELS
    head = ["policy", "suite", "R", "noise", "runs", *(f"steps {b}" for b in bins), *(f"{b} / first" for b in bins[1:])]
    lines = _head(head)
    for (name, suite, r, noise), group in sorted(rows.items()):
        value = lambda g, b: g["instruction_swap"][b]["translation"]  # noqa: E731
        cells = [_mean_std(value(g, b) for g in group) for b in bins]
        cells += [_mean_std(value(g, b) / value(g, bins[0]) if value(g, b) is not None and value(g, bins[0]) else None
                            for g in group) for b in bins[1:]]
        lines.append(f"| {name} | {suite} | {r} | {noise} | {len(group)} | {' | '.join(cells)} |")
    return "\n".join(lines)


def handoff_table(reports: list[dict]) -> str:
    """Markdown, one row per (follower, lead, lead chunks K): the follower's run with the lead
    paired with the lead's own run on the same episodes (same seed, R and noise). Both run
    the same steps up to the handoff at step K·R, so the row counts, pooled over the pairs
    (seeds), the episodes that had not moved the named object by then, and of those how many
    the lead moved afterwards on its own and how many the follower did from the same states
    (z: two-proportion, follower against lead). Raises ValueError when a pair differs before
    the handoff (not the same episodes)."""
    alone = {(r["run"], r["seed"], r["replan_steps"], r["noise"]): r for r in reports
             if not (r.get("lead") or r.get("gripper_held")) and "first_step" in r and "instruction_swap" not in r}
    rows: dict[tuple, list] = {}
    for r in reports:
        lead = r.get("lead")
        pair = lead and alone.get((lead["run"], r["seed"], r["replan_steps"], r["noise"]))
        if not pair or "first_step" not in r or r.get("gripper_held"):
            continue
        handoff = lead["chunks"] * r["replan_steps"]
        led, own = np.asarray(r["first_step"]["moved"]), np.asarray(pair["first_step"]["moved"])
        early = (own > 0) & (own <= handoff)
        if not np.array_equal(early, (led > 0) & (led <= handoff)) or r["episodes"] != pair["episodes"]:
            raise ValueError(f"{r['run']} led by {lead['run']}: the two runs differ before the handoff at step "
                             f"{handoff}; they are not the same episodes")
        key = (policy_name({**r, "lead": None}), lead["policy"], lead["chunks"], r["replan_steps"], r["noise"])
        rows.setdefault(key, []).append((int(early.sum()), int((~early).sum()), int((own > handoff).sum()),
                                         int((led > handoff).sum())))
    head = ["follower", "lead", "lead chunks", "handoff step", "pairs", "moved by the handoff", "not yet moved",
            "moved after it: lead on its own", "moved after it: follower", "z"]
    lines = _head(head)
    for (follower, lead, k, r, noise), group in sorted(rows.items()):
        early, left, own_after, led_after = (sum(g[i] for g in group) for i in range(4))
        undefined = own_after + led_after in (0, 2 * left)  # both rates 0 or both 1: no z
        z = None if undefined else two_proportion_z(led_after, left, own_after, left)
        lines.append(f"| {follower} | {lead} | {k} | {k * r} | {len(group)} | {early} | {left} | "
                     f"{own_after} ({own_after / left:.2f}) | {led_after} ({led_after / left:.2f}) | "
                     f"{'—' if z is None else f'{z:+.1f}'} |")
    return "\n".join(lines)


def _reached_within(group: list[dict], metres: float) -> str:
    """The episodes of the reports whose closest approach to the named object was within
    ``metres``, summed ("—" unless every report has per-episode closest approaches)."""
    if not all("closest_m" in g["reach"] for g in group):
        return "—"
    return str(sum(int((np.asarray(g["reach"]["closest_m"]) <= metres).sum()) for g in group))


def _moved_not_reached(group: list[dict]) -> str:
    """The episodes of the reports that moved the named object but never came within GRASP_M
    of it, summed ("—" unless every report has per-episode closest approaches)."""
    if not all("closest_m" in g["reach"] and "first_step" in g for g in group):
        return "—"
    return str(sum(int(((np.asarray(g["first_step"]["moved"]) > 0) & (np.asarray(g["reach"]["closest_m"]) > GRASP_M)).sum())
                   for g in group))


def approach_closed_without_pushes(report: dict) -> float | None:
    """The closed share of the approach command (`contact_statistics`) over the report's
    tasks whose first goal is no push, weighted by their approach steps: a push approaches
    with closed fingers by design (docs/envs.md, "Scripted demonstrators"), so this is the
    share that says where a policy closes on the way to a grasp. None where the report has
    no per-task contact (probed before session 32) or no such approach step."""
    if not all("contact" in t for t in report["per_task"]):
        return None
    pushes = {t.name for t in tasks.suite_spec(report["suite"]).tasks if t.goals[0][0] == tasks.PUSH}
    kept = [t["contact"] for t in report["per_task"] if t["task"] not in pushes and t["contact"]["approach_command"]]
    steps = sum(c["approach_steps"] for c in kept)
    return sum(c["approach_steps"] * c["approach_command"]["closed"] for c in kept) / steps if steps else None


def contact_table(reports: list[dict]) -> str:
    """Markdown, one row per (policy, R, noise) of the reports with `contact_statistics`
    (no instruction swap): the episodes that reached the named object, those that came
    within REST_M of it (where the reports have per-episode closest approaches: closed
    fingers arrive there and no closer), of the reached the ones that raised it, and the episodes that moved it without reaching it (pushed or knocked
    from further than GRASP_M; where the report has per-episode closest approaches), summed
    over the reports (seeds); the rest as mean ± sample std over them, with, where reports
    carry contact per task, `approach_closed_without_pushes`."""
    rows = _policy_rows(reports, lambda report: "contact" in report and "instruction_swap" not in report)
    head = ["policy", "suite", "R", "noise", "runs", f"reached ≤ {GRASP_M * 100:g} cm",
            f"within {REST_M * 100:g} cm (closed fingertips on it)", "raised of reached",
            "moved, not reached", "closes / episode", f"closes within {GRASP_M * 100:g} cm", f"approach steps (≤ {APPROACH_M * 100:g} cm, "
            "before the raise) / episode", "approach command open / between / closed"]
    # reports probed since session 32 carry contact per task: then the approach without pushes too
    per_task = any(approach_closed_without_pushes(g) is not None for _, group in rows for g in group)
    head += ["approach closed, tasks not begun by a push"] if per_task else []
    lines = _head(head)

    for (name, r, noise, suite), group in rows:
        c = [g["contact"] for g in group]
        command = " / ".join(_mean_std(x["approach_command"][k] if x["approach_command"] else None for x in c)
                             for k in ("open", "between", "closed"))
        reached = sum(x["reached"] for x in c)
        raised = sum(round(x["raised_of_reached"] * x["reached"]) for x in c if x["reached"])
        cells = [f"{reached} of {sum(g['episodes'] for g in group)}", _reached_within(group, REST_M),
                 f"{raised} ({raised / reached:.2f})" if reached else "—", _moved_not_reached(group),
                 _mean_std(x["closes_per_episode"] for x in c),
                 _mean_std(x["closes_at_object"] for x in c), _mean_std(x["approach_steps"] for x in c), command]
        cells += [_mean_std(approach_closed_without_pushes(g) for g in group)] if per_task else []
        lines.append(f"| {name} | {suite} | {r} | {noise} | {len(group)} | {' | '.join(cells)} |")
    return "\n".join(lines)


def release_table(reports: list[dict]) -> str:
    """Markdown, one row per (policy, R, noise) of the reports whose held fingers were given
    back near the named object (`--release-within`): the episodes released (the end effector
    came that close), of those the ones that raised the named object and the successes,
    summed over the reports (seeds). Held open until the release, a policy that closes on the
    way in arrives with its fingers open: what it does then is its grasp."""
    lines = _head(["policy", "suite", "R", "noise", "runs", "released", "raised of released", "successes of released"])
    for (name, r, noise, suite), group in _policy_rows(
            reports, lambda report: report.get("gripper_release") and "instruction_swap" not in report):
        released = [np.asarray(g["gripper_release"]["step"]) >= 0 for g in group]
        count = sum(int(x.sum()) for x in released)
        raised = sum(int((x & (np.asarray(g["first_step"]["raised"]) > 0)).sum()) for x, g in zip(released, group))
        success = sum(int((x & (np.asarray(g["first_step"]["success"]) > 0)).sum()) for x, g in zip(released, group))
        share = lambda k: f"{k} ({k / count:.2f})" if count else "—"  # noqa: E731
        episodes = sum(g["episodes"] for g in group)
        lines.append(f"| {name} | {suite} | {r} | {noise} | {len(group)} | {count} of {episodes} "
                     f"| {share(raised)} | {share(success)} |")
    return "\n".join(lines)


def report_tables(reports: list[dict]) -> str:
    """What ``--table`` writes: `table`, then `contact_table` if any report has the contact
    figures, `release_table` if any had its fingers released near the object, `swap_table`
    if any has the swap and `handoff_table` if any has a lead."""
    text = table(reports)
    if any("contact" in r for r in reports):
        text += "\n\nAt the named object:\n\n" + contact_table(reports)
    if any(r.get("gripper_release") for r in reports):
        text += "\n\nFingers held until near the named object, then the policy's:\n\n" + release_table(reports)
    if any("instruction_swap" in r for r in reports):
        text += "\n\nInstruction swap in closed loop:\n\n" + swap_table(reports)
    if any(r.get("lead") for r in reports):
        text += "\n\nAfter the handoff from a lead, against the lead on its own from the same states:\n\n" + \
            handoff_table(reports)
    return text
