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
the scripted demonstrators: how close closed fingers can get at all), with ``--release-within
METRES`` held only until the end effector first comes that close to the named object, the
policy's own gripper commands after (does a policy that closes on the way in grasp when its
fingers arrive open?).

    python benchmarks/closed_loop_probe.py --checkpoint RUN --suite goal --episodes-per-task 10 \
        --seed 42 [--replan-steps 5] [--noise fresh|persistent] [--swap-instruction] [--num-steps K] \
        [--lead RUN2 --lead-chunks K] [--hold-gripper open|closed [--release-within M]] --out OUT

Writes ``OUT/closed_loop_r<R>_<noise>[_swap][_lead<K>][_held-<open|closed>[-until<CM>cm]]_seed<S>.json``
and prints a summary. The name says how a policy was probed, not which one, so OUT is one
policy's folder: a report of another policy there is refused before the probe runs. The
references: ``--expert --replan-steps 1`` probes the scripted demonstrators on the same
episodes, ``--demos DATASET`` measures a dataset's demonstrations (jumps and gripper switches).
``--table DIR`` tabulates every probe report under DIR (seeds pooled), with, for led runs, the
handoff table: each report records the control step at which every outcome first held, so a led
run and its lead's own run on the same episodes, identical up to the handoff, are compared on
what each moves after it. Only the C backend: the probe records every executed action, which
the MJX rollout keeps on the device.

This file runs the rollouts and writes the reports; the figures are computed by
``probe_statistics.py`` and the tables by ``probe_tables.py``.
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
from driftjax.envs import cpu_sim, make_suite
from driftjax.envs.expert import DEMONSTRATOR_VERSION
from driftjax.runtime import load_policy
from driftjax.train import TrainingError, run_demonstrator
from outdir import output_dir  # benchmarks/outdir.py: a script's own folder is on sys.path
from probe_statistics import (GRASP_M, GROUPS, contact_statistics, demonstration_reference, group_means,
                              jump_statistics, reach_statistics, swap_statistics)
from probe_tables import policy_name, report_tables

NOISE_MODES = ("fresh", "persistent")
# `--hold-gripper`: the executed gripper command (the action's last channel, [-1, 1]) it forces
HELD_GRIPPER = {"open": -1.0, "closed": 1.0}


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
    released: np.ndarray  # (N,) int, the step from which a held gripper was the policy's again; -1: never


def probe_rollout(suite, rpolicy: evaluate.RolloutPolicy | None, task_ids: np.ndarray, flat: dict,
                  keys: np.ndarray, *, replan_steps: int, persistent_noise: bool = False,
                  swap_instruction: bool = False, lead: evaluate.RolloutPolicy | None = None,
                  lead_chunks: int = 0, hold_gripper: str | None = None,
                  release_within: float | None = None) -> ProbeRollout:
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
    With ``release_within`` (metres) too, an episode's fingers are held only until its end
    effector is first within that distance of the named object when a command is issued; from
    that step on the planner's gripper commands are executed (can a policy that closes too
    early grasp when its fingers arrive open?).
    """
    if hold_gripper is not None and hold_gripper not in HELD_GRIPPER:
        raise ValueError(f"hold_gripper must be None or one of {tuple(HELD_GRIPPER)}, got {hold_gripper!r}")
    if release_within is not None and (hold_gripper is None or not release_within > 0):
        raise ValueError(f"release_within needs hold_gripper and a distance > 0 (metres), got {release_within!r}")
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
    released = np.full(n, -1)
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
        if release_within is not None:
            released = np.where((released < 0) & live[:, t] & (target_distance[:, t] <= release_within), t, released)
        if hold_gripper is not None:
            actions[released < 0, t, 6] = HELD_GRIPPER[hold_gripper]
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
                        target_distance, swap, first_step, released)


def closed_loop_probe(run_dir, *, suite_name: str = "goal", episodes_per_task: int = 10, seed: int = 42,
                      replan_steps: int = 5, noise: str = "fresh", num_steps: int | None = None,
                      noise_scale: float = 1.0, use_ema: bool = True, swap_instruction: bool = False,
                      lead_dir=None, lead_chunks: int = 1, hold_gripper: str | None = None,
                      release_within: float | None = None) -> dict:
    """Rolls ``run_dir``'s policy out on one suite and returns the probe's report (see module
    doc); ``run_dir`` None: the scripted demonstrators (``replan_steps`` must be 1). With
    ``lead_dir`` the first ``lead_chunks`` chunks of every episode come from that checkpoint
    (its own sampling steps, noise scale 1). With ``hold_gripper`` ("open" or "closed") the
    fingers are held so throughout (`probe_rollout`), or with ``release_within`` (metres) until
    the end effector first comes that close to the named object; the report records them as
    "gripper_held" and "gripper_release" (the distance, and the step of each episode's
    release, -1 never)."""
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
                        hold_gripper=hold_gripper, release_within=release_within)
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
        **({"gripper_release": {"within_m": release_within, "step": rec.released.tolist()}}
           if release_within is not None else {}),
        "outcomes": {"successes": summary["successes"], **{k: summary[k] for k in evaluate.COUNTS}},
        "per_task": [{**{k: t[k] for k in ("task", "successes", *evaluate.COUNTS)},
                      "contact": contact_statistics(*(x[task_ids == i] for x in contact_inputs))}
                     for i, t in enumerate(summary["tasks"])],
        "jumps": jump_statistics(rec.actions, rec.live, replan_steps),
        "replan_disagreement": group_means(rec.disagreement, np.ones(len(rec.disagreement))),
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


def _report_owner(path: pathlib.Path):
    """The resolved run directory whose report ``path`` holds (None: the demonstrator's),
    False when there is no file there, "" when the file is not a readable probe report."""
    if not path.is_file():
        return False
    try:
        run = json.loads(path.read_text())["run"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    return None if run is None else str(pathlib.Path(run).resolve())


def _report_owner_of(args) -> str | None:
    return None if args.expert else str(pathlib.Path(args.checkpoint).resolve())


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
    ap.add_argument("--release-within", type=float, metavar="METRES",
                    help="with --hold-gripper: hold only until the end effector first comes this close to the "
                         "named object, then execute the policy's gripper commands")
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
    if args.release_within is not None and not (args.hold_gripper and args.release_within > 0):
        ap.error(f"--release-within needs --hold-gripper and a distance > 0 (metres), got {args.release_within}")
    out = output_dir(args.out, "closed_loop_*.json")
    swap = "_swap" if args.swap_instruction else ""
    lead = f"_lead{args.lead_chunks}" if args.lead else ""
    held = f"_held-{args.hold_gripper}" if args.hold_gripper else ""
    held += f"-until{100 * args.release_within:g}cm" if args.release_within else ""
    path = out / f"closed_loop_r{args.replan_steps}_{args.noise}{swap}{lead}{held}_seed{args.seed}.json"
    # The file name says how a policy was probed, not which policy: one folder per policy.
    if (other := _report_owner(path)) is not False and other != _report_owner_of(args):
        whose = "not a readable probe report" if other == "" else f"the report of {other or 'the demonstrator'}"
        ap.error(f"--out {args.out}: {path.name} there is {whose}; give each policy its own --out folder")
    enable_compilation_cache()
    report = closed_loop_probe(None if args.expert else args.checkpoint, suite_name=args.suite,
                               episodes_per_task=args.episodes_per_task, seed=args.seed,
                               replan_steps=args.replan_steps, noise=args.noise, num_steps=args.num_steps,
                               noise_scale=args.noise_scale, use_ema=not args.no_ema,
                               swap_instruction=args.swap_instruction, lead_dir=args.lead,
                               lead_chunks=args.lead_chunks, hold_gripper=args.hold_gripper,
                               release_within=args.release_within)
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
