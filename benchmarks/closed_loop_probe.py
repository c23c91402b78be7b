"""What a chunked policy does in closed loop that offline diagnostics cannot see (MuJoCo C physics).

The offline chunk diagnostics (`chunk_diagnostics.py`) score one chunk at a time against the
demonstrations. A chunked policy is executed differently: every R control steps it samples a
fresh chunk from fresh noise and drops the rest of the old one. This probe rolls a checkpoint
out as `driftjax.evaluate` does (same episodes, same noise keys, same outcomes) and measures
what only the closed loop shows:

* **jumps**: the mean |a_t - a_{t-1}| of the executed actions, at chunk boundaries (the first
  step of a new chunk) and within chunks, per channel group; their ratio is how much the
  policy jerks when it replans;
* **replan disagreement**: the mean |new chunk[k] - old chunk[k + R]| over the steps both
  chunks planned, at each replan: how far the new plan departs from the one it replaces;
* **reach**: the closest the end effector came to the task's named object (entity ``a`` of
  its first goal, the one ``moved`` scores) and to any other movable object of the scene,
  per episode: tells a policy that never gets to the object from one that gets there and
  fails to take it, or goes for the wrong one;
* **gripper switches**: how often per episode the executed gripper command crosses from
  open (below -0.5) to closed (above +0.5) or back; wavering inside the band does not count;
* **contact**: of the episodes that brought the end effector within 3 cm of the named
  object, how many raised it; where the gripper was commanded closed (the fraction of
  open-to-closed crossings issued within 3 cm of the object: a grasp, not a clutch at air);
  and how undecided the command was on the approach (open / between / closed, over the
  steps within 5 cm of the object before it was first raised): tells a policy that arrives
  and fails to close from one that closes in the wrong place or half-closes; pooled over the
  suite and, in each ``per_task`` entry, for that task alone (a push approaches with closed
  fingers by design, so read a suite's approach command with its push task apart);
* **instruction swap** (``--swap-instruction``): each chunk sampled again from the same
  frames, state and noise with another task's instruction, and how far it lies from the
  executed one, by episode time (the first chunk, drawn where the demonstrations start, and
  later ones, in states of the policy's making).

Four interventions test what those numbers suggest: ``--replan-steps`` (execute more or
less of each chunk), ``--noise persistent`` (every replan of an episode starts from the same
noise, so a one-step generator keeps its sampled mode instead of drawing a new one),
``--lead RUN --lead-chunks K`` (the first K chunks of every episode come from another
checkpoint, e.g. flow-10's, with the same noise; the probed policy plans every later one: is
a policy's gap in its first decisions, or in what it does after them?), and ``--hold-gripper
open|closed`` (every executed gripper command replaced by fully open or fully closed, the
arm's commands left as planned: does a policy that fails to reach the object fail because
its fingers are closed on the way in, or because its arm goes elsewhere? With ``closed`` on
the scripted demonstrators: how close closed fingers can get at all).

    python benchmarks/closed_loop_probe.py --checkpoint RUN --suite goal --episodes-per-task 10 \
        --seed 42 [--replan-steps 5] [--noise fresh|persistent] [--swap-instruction] [--num-steps K] \
        [--lead RUN2 --lead-chunks K] [--hold-gripper open|closed] --out OUT

Writes ``OUT/closed_loop_r<R>_<noise>[_swap][_lead<K>][_held-<open|closed>]_seed<S>.json`` and prints a summary. The
references: ``--expert --replan-steps 1`` probes the scripted demonstrators on the same
episodes, ``--demos DATASET`` measures a dataset's demonstrations (jumps and gripper
switches). ``--table DIR`` tabulates every probe report under DIR (seeds pooled), with, for
led runs, the handoff table: each report records the control step at which every outcome
first held, so a led run and its lead's own run on the same episodes, identical up to the
handoff, are compared on what each moves after it. Only the C backend: the probe records
every executed action, which the MJX rollout keeps on the device.
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import re
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from driftjax import evaluate
from driftjax.compile_cache import enable_compilation_cache
from driftjax.envs import cpu_sim, make_suite, tasks
from driftjax.envs.expert import DEMONSTRATOR_VERSION
from driftjax.runtime import load_policy
from driftjax.train import TrainingError, run_demonstrator
from chunk_diagnostics import method_name  # benchmarks/chunk_diagnostics.py, one name per method
from cpu_study import two_proportion_z  # benchmarks/cpu_study.py, the study's z-tests
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path

# Channel groups of the 7-d action: end-effector translation, rotation, gripper.
GROUPS = {"translation": slice(0, 3), "rotation": slice(3, 6), "gripper": slice(6, 7)}
NOISE_MODES = ("fresh", "persistent")
# `--hold-gripper`: the executed gripper command (the action's last channel, [-1, 1]) it forces
HELD_GRIPPER = {"open": -1.0, "closed": 1.0}


def _group_means(values: np.ndarray, weights: np.ndarray) -> dict[str, float | None]:
    """values (M, 7), weights (M,) -> per group the weighted mean of |values| (None if no weight)."""
    total = float(weights.sum())
    out = {}
    for name, sl in GROUPS.items():
        out[name] = None if total == 0 else float((np.abs(values[:, sl]).mean(axis=1) * weights).sum() / total)
    return out


GRIP_BAND = 0.5  # |command| beyond which the gripper counts as commanded open (< 0) or closed (> 0)


def gripper_crossings(grip: np.ndarray, live: np.ndarray) -> np.ndarray:
    """(N, T) gripper commands in [-1, 1], (N, T) live mask -> (N, T) int8: +1 at each live step
    whose command crosses from open (< -GRIP_BAND) to closed (> +GRIP_BAND), -1 back, 0
    otherwise (a hysteresis: noise around one side, or wavering inside the band, never counts;
    the first command outside the band sets the side and is no crossing)."""
    n, t = grip.shape
    side = np.zeros(n, np.int8)  # 0 until the first command outside the band
    events = np.zeros((n, t), np.int8)
    for i in range(t):
        now = np.where(grip[:, i] > GRIP_BAND, 1, np.where(grip[:, i] < -GRIP_BAND, -1, 0)).astype(np.int8)
        now = np.where(live[:, i], now, 0)
        events[:, i] = np.where((now != 0) & (side != 0) & (now != side), now, 0)
        side = np.where(now != 0, now, side)
    return events


def gripper_switches(grip: np.ndarray, live: np.ndarray) -> np.ndarray:
    """(N, T) gripper commands, (N, T) live mask -> (N,) int: `gripper_crossings` either way."""
    return (gripper_crossings(grip, live) != 0).sum(axis=1)


def jump_statistics(actions: np.ndarray, live: np.ndarray, replan_steps: int) -> dict:
    """Executed-action jumps at chunk boundaries and within chunks.

    Args:
      actions: (N, T, 7) executed actions (episode n's step t).
      live: (N, T) bool, the steps each episode was still running (a jump counts when both
        of its steps were).
      replan_steps: R; a new chunk starts at every step t with t % R == 0.
    Returns:
      {"within", "boundary", "ratio"}: each per group of ``GROUPS``; "ratio" is
      boundary / within (None where either is missing or within is 0), and
      "gripper_switches_per_episode": `gripper_switches` over the live steps, mean per episode.
    """
    actions, live = np.asarray(actions, np.float64), np.asarray(live, bool)
    n, t = live.shape
    diffs = (actions[:, 1:] - actions[:, :-1]).reshape(-1, actions.shape[-1])  # jump into step 1..T-1
    both = (live[:, 1:] & live[:, :-1]).reshape(-1)
    boundary = np.broadcast_to(np.arange(1, t) % replan_steps == 0, (n, t - 1)).reshape(-1)
    within = _group_means(diffs, (both & ~boundary).astype(np.float64))
    at_boundary = _group_means(diffs, (both & boundary).astype(np.float64))
    ratio = {k: (None if at_boundary[k] is None or not within[k] else at_boundary[k] / within[k]) for k in GROUPS}
    switches = gripper_switches(actions[..., 6], live)
    return {"within": within, "boundary": at_boundary, "ratio": ratio,
            "gripper_switches_per_episode": float(switches.mean()) if n else 0.0}


def demonstration_reference(root) -> dict:
    """The same figures for a LeRobot dataset's demonstrations (actions under ``"actions"``):
    every step-to-step jump counts as "within" (a demonstrator has no chunks), and the
    gripper switches per episode; what a policy that moves like its demos would show."""
    from driftjax.data.lerobot import LeRobotDataset  # noqa: PLC0415

    ds = LeRobotDataset(root, keys=["actions"])
    actions = ds.numeric("actions")
    diffs, switches = [], []
    for ep in ds.episodes:
        a = np.asarray(actions[ep.start: ep.start + ep.length], np.float64)
        diffs.append(a[1:, :7] - a[:-1, :7])
        switches.append(gripper_switches(a[None, :, 6], np.ones((1, len(a)), bool))[0])
    diffs = np.concatenate(diffs)
    return {"benchmark": "closed_loop_probe", "demonstrations": str(root), "episodes": ds.num_episodes,
            "jumps": {"within": _group_means(diffs, np.ones(len(diffs))),
                      "gripper_switches_per_episode": float(np.mean(switches))}}


REACH_M = (0.03, 0.05)  # closest-approach thresholds reported, metres (a cube is 4 cm across)
GRASP_M, APPROACH_M = REACH_M  # a close within GRASP_M is at the object; APPROACH_M bounds the approach
# Closed fingertips resting on a cube hold the end effector 3.1-3.2 cm from its centre (the
# demonstrator with its fingers held closed never gets within GRASP_M): within REST_M an
# approach has arrived whatever the fingers do, so a policy that closes on the way in is not
# counted as one that never got there (`contact_table`).
REST_M = 0.035


def reach_statistics(min_target: np.ndarray, min_other: np.ndarray) -> dict:
    """Per-episode closest approaches (N,) in metres (``min_other`` inf where the scene has
    no other movable object) -> median to the named object, the fraction of episodes within
    each of ``REACH_M`` of it, the fraction that came closer to another object than to it,
    and "closest_m": each episode's closest approach to it, so other outcomes can be split by
    it (`contact_table`'s moved without reaching)."""
    min_target, min_other = np.asarray(min_target, np.float64), np.asarray(min_other, np.float64)
    return {"median_m": float(np.median(min_target)),
            "within": {f"{r:g}": float((min_target <= r).mean()) for r in REACH_M},
            "closer_to_other": float((min_other < min_target).mean()),
            "closest_m": min_target.tolist()}


def contact_statistics(grip: np.ndarray, live: np.ndarray, distance: np.ndarray, min_target: np.ndarray,
                       first_raised: np.ndarray) -> dict:
    """What happens at the named object (see the module doc's **contact**).

    Args:
      grip: (N, T) executed gripper commands in [-1, 1].
      live: (N, T) bool, the steps each episode was still running.
      distance: (N, T) end effector to the named object when each step's command was
        issued, metres.
      min_target: (N,) closest approach while live (`reach_statistics`'), metres.
      first_raised: (N,) control steps run when the named object was first raised, -1 never
        (`ProbeRollout.first_step`'s ``raised`` column).
    Returns:
      {"reached": episodes within GRASP_M, "raised_of_reached": the fraction of those that
      raised it (None if none reached), "closes_per_episode", "closes_at_object": the fraction
      of open-to-closed crossings issued within GRASP_M (None if none), "approach_steps": live
      steps within APPROACH_M before the first raise, per episode, "approach_command": of
      those steps the fractions commanded {"open", "between", "closed"} (None if none)}.
    """
    grip, live, distance = np.asarray(grip, np.float64), np.asarray(live, bool), np.asarray(distance, np.float64)
    n, t = live.shape
    reached = np.asarray(min_target) <= GRASP_M
    raised = np.asarray(first_raised) > 0
    closes = gripper_crossings(grip, live) > 0
    before_raise = np.where(raised[:, None], np.arange(t)[None] < np.asarray(first_raised)[:, None], True)
    approach = live & before_raise & (distance <= APPROACH_M)
    sides = {"open": grip < -GRIP_BAND, "between": np.abs(grip) <= GRIP_BAND, "closed": grip > GRIP_BAND}
    return {"reached": int(reached.sum()),
            "raised_of_reached": float((raised & reached).sum() / reached.sum()) if reached.any() else None,
            "closes_per_episode": float(closes.sum() / n) if n else 0.0,
            "closes_at_object": float((closes & (distance <= GRASP_M)).sum() / closes.sum()) if closes.any() else None,
            "approach_steps": float(approach.sum() / n) if n else 0.0,
            "approach_command": ({k: float((v & approach).sum() / approach.sum()) for k, v in sides.items()}
                                 if approach.any() else None)}


# Episode-time bins (control steps) of the closed-loop instruction swap: the first chunk, drawn
# in a state like the demonstrations' first, and later ones, in states of the policy's making.
SWAP_BINS = ((0, 1), (1, 50), (50, 150), (150, 10**9))
SWAP_BIN_LABELS = tuple(f"{lo}-{hi}" if hi < 10**9 else f"{lo}-" for lo, hi in SWAP_BINS)  # report keys


class ProbeRollout(NamedTuple):
    """What `probe_rollout` records (N episodes, T steps, M compared replans)."""

    outcomes: dict  # evaluate.OUTCOMES -> (N,) bool, as the evaluator's
    actions: np.ndarray  # (N, T, 7) executed
    live: np.ndarray  # (N, T) bool, steps each episode was still running
    disagreement: np.ndarray  # (M, 7) |new - old chunk| over their overlap, per live replan after the first
    min_target: np.ndarray  # (N,) closest approach to the named object while live, metres
    min_other: np.ndarray  # (N,) ... to any other movable object (inf if none)
    target_distance: np.ndarray  # (N, T) end effector to the named object when each step's command was issued, metres
    swap: list  # (t, (L, 7) |chunk - chunk with another task's instruction|) per replan, live envs only
    first_step: np.ndarray  # (N, len(OUTCOMES)) int, control steps run when each outcome first held; -1: never


def probe_rollout(suite, rpolicy: evaluate.RolloutPolicy | None, task_ids: np.ndarray, flat: dict,
                  keys: np.ndarray, *, replan_steps: int, persistent_noise: bool = False,
                  swap_instruction: bool = False, lead: evaluate.RolloutPolicy | None = None,
                  lead_chunks: int = 0, hold_gripper: str | None = None) -> ProbeRollout:
    """Episodes (N,) on MuJoCo C as `evaluate.rollout_c`, recording what they execute.

    ``rpolicy`` must return whole chunks (built with ``replan_steps`` = the action horizon H);
    the first ``replan_steps`` actions of each are executed. With ``persistent_noise`` every
    replan of an episode draws the noise of its first one. With ``swap_instruction`` every
    replan also samples, from the same observation and noise, the chunk for another task's
    instruction (tasks in turn, never the episode's own) and records how far it lies from the
    executed one, averaged over the chunk; the episode still runs on its own chunks.
    ``rpolicy`` None: the scripted demonstrators (privileged state, one action per step,
    ``replan_steps`` 1), the reference. With ``lead`` (a policy of the same action horizon)
    the first ``lead_chunks`` replans of every episode take its chunk instead, from the same
    observation and noise. With ``hold_gripper`` ("open" or "closed") every executed gripper
    command is replaced by `HELD_GRIPPER`'s (recorded as executed); the arm's are the planner's.
    """
    if hold_gripper is not None and hold_gripper not in HELD_GRIPPER:
        raise ValueError(f"hold_gripper must be None or one of {tuple(HELD_GRIPPER)}, got {hold_gripper!r}")
    horizon = 1 if rpolicy is None else rpolicy.replan_steps
    if not 1 <= replan_steps <= horizon:
        raise ValueError(f"replan_steps={replan_steps} must be within 1..{horizon} (the action horizon)")
    if swap_instruction and rpolicy is None:
        raise ValueError("swap_instruction needs a trained policy: the scripted demonstrators read no instruction")
    if lead is not None and (rpolicy is None or lead.replan_steps != horizon or lead_chunks < 1 or swap_instruction):
        raise ValueError("a lead needs a trained policy to follow it, the same action horizon, lead_chunks >= 1 "
                         "and no instruction swap")
    sim = cpu_sim.CBatch(suite, task_ids, flat)
    budgets = np.asarray([suite.tasks[t].max_steps for t in task_ids])
    tids = jnp.asarray(task_ids, jnp.int32)
    start_pos = jnp.asarray(sim.privileged()["pos"])
    outcomes_now = jax.jit(jax.vmap(functools.partial(evaluate.outcomes_from_pos, suite)))
    if rpolicy is None:
        es, expert_act = cpu_sim.expert_controller(suite, jax.random.wrap_key_data(jnp.asarray(keys)), task_ids)
    else:
        render, proprio = cpu_sim.make_renderer(suite), cpu_sim.proprio_fn()
    n, steps = len(task_ids), int(budgets.max())
    reached = np.zeros((n, len(evaluate.OUTCOMES)), bool)
    actions, live = np.zeros((n, steps, 7), np.float32), np.zeros((n, steps), bool)
    device_keys = jnp.asarray(keys)
    disagreement, swap, chunk = [], [], None
    target = suite.goals[task_ids, 0, 1]  # (N,) the object `moved` scores
    others = suite.active[task_ids] & suite.movable[None]  # (N, E) movable objects in the scene ...
    others[np.arange(n), target] = False  # ... but the named one
    min_target, min_other = np.full(n, np.inf), np.full(n, np.inf)
    target_distance = np.zeros((n, steps))
    priv = sim.privileged()
    first_step = np.full((n, len(evaluate.OUTCOMES)), -1)
    for t in range(steps):
        live[:, t] = (t < budgets) & ~reached[:, 0]
        target_distance[:, t] = np.linalg.norm(priv["pos"][np.arange(n), target] - priv["eef"], axis=-1)
        if rpolicy is None:
            a, es = expert_act(es, priv)  # the state now, read after the last step
            chunk = np.asarray(a)[:, None]
        elif t % replan_steps == 0:
            imgs = render(sim)
            obs = {"image": imgs[:, 0], "wrist_image": imgs[:, 1], "state": proprio(sim)}
            noise_t = 0 if persistent_noise else t
            planner = lead if lead is not None and t // replan_steps < lead_chunks else rpolicy
            new = np.asarray(planner.chunk_from_obs(planner.params, obs, tids, device_keys, noise_t))
            if swap_instruction and live[:, t].any():
                partner = (tids + 1 + (t // replan_steps) % (len(suite.tasks) - 1)) % len(suite.tasks)
                swapped = np.asarray(rpolicy.chunk_from_obs(rpolicy.params, obs, partner, device_keys, noise_t))
                swap.append((t, np.abs(new - swapped).mean(axis=1)[live[:, t]]))
            if chunk is not None and replan_steps < horizon and live[:, t].any():
                overlap = np.abs(new[:, : horizon - replan_steps] - chunk[:, replan_steps:]).mean(axis=1)
                disagreement.append(overlap[live[:, t]])
            chunk = new
        actions[:, t] = chunk[:, t % replan_steps]
        if hold_gripper is not None:
            actions[:, t, 6] = HELD_GRIPPER[hold_gripper]
        sim.step(actions[:, t])
        priv = sim.privileged()
        dist = np.linalg.norm(priv["pos"] - priv["eef"][:, None], axis=-1)  # (N, E)
        min_target = np.where(live[:, t], np.minimum(min_target, dist[np.arange(n), target]), min_target)
        min_other = np.where(live[:, t], np.minimum(min_other, np.where(others, dist, np.inf).min(axis=1)), min_other)
        now = np.asarray(outcomes_now(jnp.asarray(priv["pos"]), start_pos, tids))
        reached = evaluate.latch(reached, now, t, budgets)
        first_step = np.where(reached & (first_step < 0), t + 1, first_step)
        if reached[:, 0].all():
            actions, live, target_distance = actions[:, : t + 1], live[:, : t + 1], target_distance[:, : t + 1]
            break
    rows = np.concatenate(disagreement) if disagreement else np.zeros((0, 7), np.float32)
    return ProbeRollout(dict(zip(evaluate.OUTCOMES, reached.T)), actions, live, rows, min_target, min_other,
                        target_distance, swap, first_step)


def swap_statistics(swap: list) -> dict:
    """`ProbeRollout.swap` -> per ``SWAP_BINS`` bin ("t0-t1"): per group the mean
    |chunk - swapped chunk| (action units: the [-1, 1] commands) and the number of chunks compared."""
    out = {}
    for (lo, hi), label in zip(SWAP_BINS, SWAP_BIN_LABELS):
        rows = [r for t, r in swap if lo <= t < hi]
        rows = np.concatenate(rows) if rows else np.zeros((0, 7))
        out[label] = {"chunks": int(len(rows)), **_group_means(rows, np.ones(len(rows)))}
    return out


def closed_loop_probe(run_dir, *, suite_name: str = "goal", episodes_per_task: int = 10, seed: int = 42,
                      replan_steps: int = 5, noise: str = "fresh", num_steps: int | None = None,
                      noise_scale: float = 1.0, use_ema: bool = True, swap_instruction: bool = False,
                      lead_dir=None, lead_chunks: int = 1, hold_gripper: str | None = None) -> dict:
    """Rolls ``run_dir``'s policy out on one suite and returns the probe's report (see module
    doc); ``run_dir`` None: the scripted demonstrators (``replan_steps`` must be 1). With
    ``lead_dir`` the first ``lead_chunks`` chunks of every episode come from that checkpoint
    (its own sampling steps, noise scale 1). With ``hold_gripper`` ("open" or "closed") the
    fingers are held so throughout (`probe_rollout`); the report records it as "gripper_held"."""
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {NOISE_MODES}, got {noise!r}")
    if run_dir is None:
        if (replan_steps, noise, num_steps, noise_scale) != (1, "fresh", None, 1.0):
            raise ValueError("the scripted demonstrators act every step without noise: replan_steps 1, nothing else")
        policy, rpolicy, horizon = None, None, 1
        suite = make_suite(suite_name, image_size=64)  # nothing looks at the cameras
    else:
        policy = load_policy(run_dir, use_ema=use_ema)
        suite = make_suite(suite_name, image_size=policy.model_config.image_size)
        horizon = policy.model_config.action_horizon
        rpolicy = evaluate.vla_policy(policy, suite, replan_steps=horizon, num_steps=num_steps,
                                      noise_scale=noise_scale)
    lead_policy = lead_rpolicy = None
    if lead_dir is not None:
        if policy is None:
            raise ValueError("a lead needs a trained policy to follow it, not the scripted demonstrators")
        lead_policy = load_policy(lead_dir, use_ema=use_ema)
        mine, theirs = policy.model_config, lead_policy.model_config
        if (theirs.image_size, theirs.action_horizon) != (mine.image_size, mine.action_horizon):
            raise ValueError(f"lead {lead_dir}: image size {theirs.image_size} and action horizon "
                             f"{theirs.action_horizon} must match the probed policy's "
                             f"({mine.image_size}, {mine.action_horizon})")
        lead_rpolicy = evaluate.vla_policy(lead_policy, suite, replan_steps=horizon)
    task_ids, flat, keys = evaluate.episode_table(suite, episodes_per_task, seed)
    start = time.perf_counter()
    rec = probe_rollout(suite, rpolicy, task_ids, flat, keys, replan_steps=replan_steps,
                        persistent_noise=noise == "persistent", swap_instruction=swap_instruction,
                        lead=lead_rpolicy, lead_chunks=lead_chunks if lead_rpolicy is not None else 0,
                        hold_gripper=hold_gripper)
    seconds = time.perf_counter() - start
    summary = evaluate.summarize(suite, task_ids, rec.outcomes, seconds)
    # (grip, live, distance, min_target, first raised), one row per episode: pooled, and per task
    contact_inputs = (np.asarray(rec.actions[..., 6]), np.asarray(rec.live), np.asarray(rec.target_distance),
                      np.asarray(rec.min_target), np.asarray(rec.first_step[:, evaluate.OUTCOMES.index("raised")]))
    return {
        "benchmark": "closed_loop_probe", "run": None if policy is None else str(run_dir),
        "step": None if policy is None else policy.step,
        **({"method": "expert", "geometry": None, "num_steps": None, "demonstrator": DEMONSTRATOR_VERSION}
           if policy is None else {**_identity(policy, num_steps), "demonstrator": _learned_from(run_dir)}),
        "noise_scale": noise_scale,
        "use_ema": use_ema,
        "device": jax.devices()[0].device_kind, "backend": "c", "suite": suite_name, "seed": seed,
        "episodes_per_task": episodes_per_task, "replan_steps": replan_steps, "action_horizon": horizon,
        "noise": noise, "episodes": len(task_ids),
        **({"lead": {"run": str(lead_dir), "policy": policy_name(_identity(lead_policy)), "chunks": lead_chunks}}
           if lead_policy is not None else {}),
        **({"gripper_held": hold_gripper} if hold_gripper is not None else {}),
        "outcomes": {"successes": summary["successes"], **{k: summary[k] for k in evaluate.COUNTS}},
        "per_task": [{**{k: t[k] for k in ("task", "successes", *evaluate.COUNTS)},
                      "contact": contact_statistics(*(x[task_ids == i] for x in contact_inputs))}
                     for i, t in enumerate(summary["tasks"])],
        "jumps": jump_statistics(rec.actions, rec.live, replan_steps),
        "replan_disagreement": _group_means(rec.disagreement, np.ones(len(rec.disagreement))),
        "replans_compared": int(len(rec.disagreement)),
        "reach": reach_statistics(rec.min_target, rec.min_other),
        "contact": contact_statistics(*contact_inputs),
        **({"instruction_swap": swap_statistics(rec.swap)} if swap_instruction else {}),
        "live_steps_per_episode": float(rec.live.sum(axis=1).mean()),
        # per outcome, per episode (the evaluator's order): control steps run when it first held, -1 never
        "first_step": {k: rec.first_step[:, i].tolist() for i, k in enumerate(evaluate.OUTCOMES)},
        "seconds": seconds,
    }


_NUMBER_LIST = re.compile(r"\[\n\s+((?:-?[\d.eE+-]+,\n\s+)*-?[\d.eE+-]+)\n\s*\]")


def report_json(report: dict) -> str:
    """``report`` as indented JSON with each list of numbers on one line: the per-episode
    lists (closest approaches, first steps) would otherwise take a line per episode."""
    text = json.dumps(report, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + re.sub(r",\n\s+", ", ", m.group(1)) + "]", text)


def _learned_from(run_dir) -> int | None:
    """The demonstrator version of the demos a run trained on; None where nothing records it
    (a dataset made elsewhere, or gone with a run older than the checkpoints' record)."""
    try:
        return run_demonstrator(run_dir)
    except TrainingError:
        return None


def _identity(policy, num_steps: int | None = None) -> dict:
    """The fields of a report that `policy_name` reads, for a loaded policy sampled with
    ``num_steps`` (None: its own)."""
    return {"method": policy.method,
            "geometry": policy.config["drift"]["geometry"] if policy.method == "drift" else None,
            "num_steps": policy.num_steps_or_default(num_steps)}


def _fmt(x) -> str:
    return "—" if x is None else f"{x:.3f}"


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def policy_name(report: dict) -> str:
    """"flow-10", "drift-pdtd", "expert (demonstrator 2)", ...: the method, with the flow steps
    or drifting geometry (the scripted demonstrators with their version); "flow-10, demos of
    demonstrator 2" for a policy that learned from demos of a version after 1 (every result
    before session 31 learned from version 1's, and their rows stay as they were named);
    "drift-pdtd after 1 flow-10 chunk" for a report whose first chunks came from a lead;
    ", fingers held open" (or closed) for one whose gripper was held (`--hold-gripper`)."""
    held = f", fingers held {report['gripper_held']}" if report.get("gripper_held") else ""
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


def table(reports: list[dict]) -> str:
    """Markdown, one row per (policy, R, noise): outcomes summed over the reports (seeds),
    the probe's figures (translation channels; the gripper's switches; reach, where measured)
    as mean ± sample std over them. A scripted expert acts every step: all its jumps are
    boundaries'. Reports with the instruction swap are `swap_table`'s (their episodes are
    the same as without it)."""
    rows: dict[tuple, list[dict]] = {}
    for r in reports:
        if "instruction_swap" in r:
            continue
        rows.setdefault((policy_name(r), r["replan_steps"], r["noise"], r["suite"]), []).append(r)
    head = ["policy", "suite", "R", "noise", "runs", "success / moved / raised / other raised",
            "jump within chunks (transl.)", "jump at boundaries (transl.)", "replan disagreement (transl.)",
            "gripper switches / episode", "reached ≤ 3 cm", "closer to another object"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    for (name, r, noise, suite), group in sorted(rows.items(), key=_row_order):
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
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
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
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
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
    rows: dict[tuple, list[dict]] = {}
    for r in reports:
        if "contact" in r and "instruction_swap" not in r:
            rows.setdefault((policy_name(r), r["replan_steps"], r["noise"], r["suite"]), []).append(r)
    head = ["policy", "suite", "R", "noise", "runs", f"reached ≤ {GRASP_M * 100:g} cm",
            f"within {REST_M * 100:g} cm (closed fingertips on it)", "raised of reached",
            "moved, not reached", "closes / episode", f"closes within {GRASP_M * 100:g} cm", f"approach steps (≤ {APPROACH_M * 100:g} cm, "
            "before the raise) / episode", "approach command open / between / closed"]
    # reports probed since session 32 carry contact per task: then the approach without pushes too
    per_task = any(approach_closed_without_pushes(g) is not None for group in rows.values() for g in group)
    head += ["approach closed, tasks not begun by a push"] if per_task else []
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    for (name, r, noise, suite), group in sorted(rows.items(), key=_row_order):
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


def report_tables(reports: list[dict]) -> str:
    """What ``--table`` writes: `table`, then `contact_table` if any report has the contact
    figures, `swap_table` if any has the swap and `handoff_table` if any has a lead."""
    text = table(reports)
    if any("contact" in r for r in reports):
        text += "\n\nAt the named object:\n\n" + contact_table(reports)
    if any("instruction_swap" in r for r in reports):
        text += "\n\nInstruction swap in closed loop:\n\n" + swap_table(reports)
    if any(r.get("lead") for r in reports):
        text += "\n\nAfter the handoff from a lead, against the lead on its own from the same states:\n\n" + \
            handoff_table(reports)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", help="a run directory written by driftjax.train")
    ap.add_argument("--expert", action="store_true",
                    help="probe the scripted demonstrators instead (the reference; needs --replan-steps 1)")
    ap.add_argument("--demos", metavar="DATASET",
                    help="instead of probing: the demonstrations' figures (to OUT/closed_loop_demos.json)")
    ap.add_argument("--table", metavar="DIR",
                    help="instead of probing: tabulate every closed_loop_*.json under DIR (to DIR/closed_loop.md)")
    ap.add_argument("--suite", default="goal", choices=evaluate.SUITES)
    ap.add_argument("--episodes-per-task", type=int, default=10)
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--replan-steps", type=int, default=5)
    ap.add_argument("--noise", choices=NOISE_MODES, default="fresh",
                    help="fresh: new noise at every replan (as driftjax.evaluate); persistent: each episode's first noise")
    ap.add_argument("--num-steps", type=int, default=None, help="flow integration steps (default: the method's)")
    ap.add_argument("--noise-scale", type=float, default=1.0)
    ap.add_argument("--swap-instruction", action="store_true",
                    help="also sample each chunk with another task's instruction and record how far it moves")
    ap.add_argument("--lead", metavar="RUN",
                    help="another checkpoint that plans the first --lead-chunks chunks of every episode")
    ap.add_argument("--lead-chunks", type=int, default=1)
    ap.add_argument("--hold-gripper", choices=tuple(HELD_GRIPPER),
                    help="replace every executed gripper command by fully open or closed (the arm's stay the plan's)")
    ap.add_argument("--no-ema", action="store_true")
    ap.add_argument("--out", help="folder for closed_loop_r<R>_<noise>_seed<S>.json")
    args = ap.parse_args(argv)
    if args.table:
        paths = [p for p in sorted(pathlib.Path(args.table).rglob("closed_loop_*.json")) if p.name != "closed_loop_demos.json"]
        if not paths:
            ap.error(f"--table {args.table}: no closed_loop_*.json reports under it")
        text = report_tables([json.loads(p.read_text()) for p in paths])
        (pathlib.Path(args.table) / "closed_loop.md").write_text(text + "\n")
        print(text)
        return 0
    if args.demos:
        if not args.out:
            ap.error("--demos needs --out")
        ref = demonstration_reference(args.demos)
        path = output_dir(args.out, "closed_loop_demos.json") / "closed_loop_demos.json"
        path.write_text(json.dumps(ref, indent=2))
        w = ref["jumps"]["within"]
        print(f"{ref['episodes']} demonstrations: step-to-step jump translation {_fmt(w['translation'])}, rotation "
              f"{_fmt(w['rotation'])}, gripper {_fmt(w['gripper'])}; gripper switches per episode "
              f"{ref['jumps']['gripper_switches_per_episode']:.2f}; wrote {path}")
        return 0
    if not ((args.checkpoint or args.expert) and args.out) or (args.checkpoint and args.expert):
        ap.error("--checkpoint or --expert, and --out, are required (or --demos DATASET, or --table DIR)")
    if args.expert and args.replan_steps != 1:
        ap.error("--expert acts every step: pass --replan-steps 1")
    if args.expert and args.swap_instruction:
        ap.error("--swap-instruction needs a checkpoint: the scripted demonstrators read no instruction")
    if args.lead and (args.expert or args.swap_instruction):
        ap.error("--lead needs --checkpoint (the policy that follows it) and no --swap-instruction")
    if args.lead_chunks < 1:
        ap.error(f"--lead-chunks must be >= 1, got {args.lead_chunks}")
    if args.replan_steps < 1:
        ap.error(f"--replan-steps must be >= 1, got {args.replan_steps}")
    if not args.noise_scale >= 0:
        ap.error(f"--noise-scale must be >= 0, got {args.noise_scale}")
    out = output_dir(args.out, "closed_loop_*.json")
    enable_compilation_cache()
    report = closed_loop_probe(None if args.expert else args.checkpoint, suite_name=args.suite,
                               episodes_per_task=args.episodes_per_task, seed=args.seed,
                               replan_steps=args.replan_steps, noise=args.noise, num_steps=args.num_steps,
                               noise_scale=args.noise_scale, use_ema=not args.no_ema,
                               swap_instruction=args.swap_instruction, lead_dir=args.lead,
                               lead_chunks=args.lead_chunks, hold_gripper=args.hold_gripper)
    swap = "_swap" if args.swap_instruction else ""
    lead = f"_lead{args.lead_chunks}" if args.lead else ""
    held = f"_held-{args.hold_gripper}" if args.hold_gripper else ""
    path = out / f"closed_loop_r{args.replan_steps}_{args.noise}{swap}{lead}{held}_seed{args.seed}.json"
    path.write_text(report_json(report))
    o, j = report["outcomes"], report["jumps"]
    print(f"{policy_name(report)}, {args.suite}, R = {args.replan_steps}, {args.noise} noise: "
          f"{o['successes']}/{report['episodes']} success, {o['moved']} moved, {o['raised']} raised")
    for g in GROUPS:
        print(f"  {g:11s} jump within {_fmt(j['within'][g])}  at boundary {_fmt(j['boundary'][g])}  "
              f"ratio {_fmt(j['ratio'][g])}  replan disagreement {_fmt(report['replan_disagreement'][g])}")
    reach = report["reach"]
    print(f"  gripper switches per episode {j['gripper_switches_per_episode']:.1f}; named object reached within "
          f"3 cm in {100 * reach['within']['0.03']:.0f}% of episodes (median closest {100 * reach['median_m']:.1f} cm), "
          f"another object approached closer in {100 * reach['closer_to_other']:.0f}%")
    c = report["contact"]
    print(f"  of the {c['reached']} episodes that reached it, {_pct(c['raised_of_reached'])} raised it; "
          f"{c['closes_per_episode']:.1f} closes per episode, {_pct(c['closes_at_object'])} of them within "
          f"{GRASP_M * 100:g} cm of it; wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
