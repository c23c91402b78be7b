"""Batched MJX evaluation: ``python -m driftjax.evaluate --checkpoint RUN_DIR [--suite all]``.

Every (task, initial state) pair of a suite runs in one jitted ``lax.scan`` over control
steps, vmapped over environments: the policy samples a chunk every ``replan_steps`` steps
(rendering both cameras, building the prompt with the discretized state, one model call)
and executes it in between, entirely on device. Success is latched at the first step where
the task's goal predicates hold within its step budget (LIBERO's rule). Environments are
processed in fixed-size chunks sized to the device's memory, with a progress bar.

The scripted demonstrators plug into the same code (``--expert``), which proves the
evaluator itself: they must score >= 95%.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import pathlib
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

SUITES = ("spatial", "object", "goal", "long")


# --------------------------------------------------------------------------------------
# Policies: init(task_ids, states, keys) -> pstate; act(pstate, states, task_ids, keys, t)
# -> (actions (N, R, 7), pstate), called every R = replan_steps control steps. ``keys`` are
# per-environment raw key data (N, 2): an episode never depends on its chunk-mates.


@dataclasses.dataclass(frozen=True)
class RolloutPolicy:
    """A policy as the rollout sees it.

    ``act(params, pstate, states, task_ids, keys, t) -> (chunk (N, R, 7), pstate)`` and
    ``chunk_from_obs(params, obs, task_ids, keys, t) -> (N, R, 7)`` (for the C backend) take
    ``params`` as an argument rather than closing over it: closed-over arrays would be baked
    into every compiled program as constants (slow to compile, one program per checkpoint),
    while an argument lets checkpoints of one architecture share compiled rollouts.
    """

    replan_steps: int
    init: Callable
    act: Callable
    name: str
    chunk_from_obs: Callable | None = None
    params: Any = None  # the pytree passed to act / chunk_from_obs (None for expert / random)


def expert_policy(suite) -> RolloutPolicy:
    """The scripted demonstrator (privileged state), one action per step."""
    from driftjax.envs import expert  # noqa: PLC0415

    def init(task_ids, states, keys):
        keys = jax.random.wrap_key_data(keys)
        return jax.vmap(lambda k, t, s: expert.expert_init(suite, k, t, s))(keys, task_ids, states)

    def act(params, es, states, task_ids, keys, t):
        del params, task_ids, keys, t
        actions, es = jax.vmap(lambda e, s: expert.expert_act(suite, e, s))(es, states)
        return actions[:, None], es

    return RolloutPolicy(replan_steps=1, init=init, act=act, name="scripted expert")


def random_policy(replan_steps: int = 5) -> RolloutPolicy:
    """Uniform random actions in [-1, 1] (the floor a trained policy must clearly beat)."""

    def chunk_from_obs(params, obs, task_ids, keys, t):
        del params, obs
        draw = lambda k: jax.random.uniform(jax.random.fold_in(jax.random.wrap_key_data(k), t), (replan_steps, 7),
                                            minval=-1.0, maxval=1.0)
        return jax.vmap(draw)(keys)

    def act(params, pstate, states, task_ids, keys, t):
        return chunk_from_obs(params, None, task_ids, keys, t), pstate

    return RolloutPolicy(replan_steps=replan_steps, init=lambda task_ids, states, keys: (), act=act,
                         name="random actions", chunk_from_obs=jax.jit(chunk_from_obs))


def vla_policy(policy, suite, *, replan_steps: int, num_steps: int | None = None,
               noise_scale: float = 1.0) -> RolloutPolicy:
    """A trained `LoadedPolicy` seeing what a robot would: two cameras, state, instruction.

    ``noise_scale`` multiplies the Gaussian noise the sampler starts from (a temperature:
    1 samples the learned distribution, 0 makes the policy deterministic).
    """
    from driftjax import inputs  # noqa: PLC0415
    from driftjax.data import normalize, unnormalize  # noqa: PLC0415 (the loader's own transforms)
    from driftjax.models import Observation, sample_actions  # noqa: PLC0415

    cfg = policy.model_config
    if suite.image_size != (cfg.image_size, cfg.image_size):
        raise ValueError(f"suite renders {suite.image_size} but the model takes {cfg.image_size}px images")
    if policy.config.get("data", {}).get("tokenizer", "byte") != "byte":
        raise ValueError("on-device evaluation builds prompts with the byte tokenizer only")
    if replan_steps > cfg.action_horizon:
        raise ValueError(f"replan_steps={replan_steps} exceeds the action horizon {cfg.action_horizon}")
    if not noise_scale >= 0:  # also rejects NaN
        raise ValueError(f"noise_scale must be >= 0, got {noise_scale}")
    cameras = policy.cameras
    for cam in cameras:
        if cam not in ("image", "wrist_image"):
            raise ValueError(f"checkpoint camera {cam!r} is not one of the tabletop suite's")
    heads, head_lens = inputs.prompt_heads([t.instruction for t in suite.tasks], max_len=cfg.max_token_len)
    heads, head_lens = jnp.asarray(heads), jnp.asarray(head_lens)
    stats_s, stats_a = policy.norm_stats["state"], policy.norm_stats["actions"]
    steps = policy.num_steps_or_default(num_steps)
    method = policy.method

    def init(task_ids, states, keys):
        return ()

    def act(params, pstate, states, task_ids, keys, t):
        obs = jax.vmap(suite.observe)(states)
        return chunk_from_obs(params, obs, task_ids, keys, t), pstate

    def chunk_from_obs(params, obs, task_ids, keys, t):
        """{"image", "wrist_image": (N, S, S, 3) uint8, "state": (N, 8)} -> (N, R, 7) actions."""
        images = jnp.stack([obs[c] for c in cameras], axis=1)  # (N, C, S, S, 3) uint8
        n = images.shape[0]
        pad = cfg.num_cameras - images.shape[1]
        image_mask = jnp.concatenate([jnp.ones((n, images.shape[1]), bool), jnp.zeros((n, pad), bool)], 1)
        images = images.astype(jnp.float32) / 127.5 - 1.0
        if pad:
            images = jnp.concatenate([images, jnp.zeros((n, pad, *images.shape[2:]), jnp.float32)], 1)
        state = normalize(obs["state"], stats_s)
        tokens, token_mask = jax.vmap(
            lambda tid, s: inputs.device_prompt_tokens(heads[tid], head_lens[tid], s, max_len=cfg.max_token_len)
        )(task_ids, state)
        model_obs = Observation(images=images, image_mask=image_mask, tokens=tokens, token_mask=token_mask)
        noise = jax.vmap(
            lambda k: jax.random.normal(jax.random.fold_in(jax.random.wrap_key_data(k), t), (cfg.action_horizon, cfg.action_dim))
        )(keys) * noise_scale
        chunk = sample_actions(params, cfg, model_obs, None, method=method, num_steps=steps, noise=noise)
        actions = unnormalize(chunk, stats_a)
        return jnp.clip(actions[:, :replan_steps, :7], -1.0, 1.0)

    temperature = "" if noise_scale == 1 else f", noise x{noise_scale:g}"
    return RolloutPolicy(replan_steps=replan_steps, init=init, act=act, name=f"{method} ({steps} steps{temperature})",
                         chunk_from_obs=jax.jit(chunk_from_obs), params=policy.params)


# --------------------------------------------------------------------------------------
# The rollout.


MILESTONES = ("moved", "raised", "other_raised")  # Suite.milestones_from_pos, in its order
# The task's first goal predicate held. A long task asks for two goals at once, so this is its
# first stage done; a one-goal task scores it exactly when it succeeds.
STAGES = ("first_goal",)
OUTCOMES = ("success", *MILESTONES, *STAGES)  # per episode, latched until it succeeds or its budget ends
COUNTS = (*MILESTONES, *STAGES)  # what reports count per task and suite besides the successes


def latch(reached, now, t, budgets):
    """The outcomes reached so far (N, len(OUTCOMES)) bool after control step ``t``.

    ``now``: (N, len(OUTCOMES)) bool, what holds after step t; ``budgets``: (N,) the
    episodes' step budgets. An episode is over once it has succeeded (LIBERO ends an
    episode at success) or its budget is spent, so nothing after that counts: a policy
    that finishes its task and then lifts another object does not score ``other_raised``.
    Both backends use this rule (the C one steps until every episode is over, MJX to the
    longest budget), so they agree. Works on numpy and jax arrays alike.
    """
    live = (t < budgets) & ~reached[:, 0]
    return reached | (now & live[:, None])


def outcomes_from_pos(suite, pos, start_pos, task_id):
    """(len(OUTCOMES),) bool in ``OUTCOMES``' order from (E, 3) entity positions now and at
    the episode's start; both backends latch this vector over the episode."""
    goals = suite.predicates_from_pos(pos, task_id)  # (2,): unused goal slots hold True
    return jnp.concatenate([jnp.all(goals)[None], suite.milestones_from_pos(pos, start_pos, task_id), goals[:1]])


def make_rollout(suite, rpolicy: RolloutPolicy, *, record_frames: bool = False, num_steps: int | None = None):
    """jitted (params, task_ids (N,), inits, keys (N, 2)) -> outcomes [, frames (T, N, S, S, 3)].

    ``outcomes``: ``OUTCOMES`` -> (N,) bool, each true if it held at any step before the
    episode was over (``latch``; the milestones: ``Suite.milestones_from_pos``). ``params`` is
    ``rpolicy.params``. ``num_steps`` (default: the longest step budget of the suite)
    shortens the episodes, for tests."""
    budgets = jnp.asarray([t.max_steps for t in suite.tasks], jnp.int32)
    horizon = int(num_steps or max(t.max_steps for t in suite.tasks))
    replan = rpolicy.replan_steps

    def rollout(params, task_ids, inits, keys):
        states = jax.vmap(suite.reset)(task_ids, inits)
        start_pos = jax.vmap(suite.entity_pos)(states)
        pstate = rpolicy.init(task_ids, states, keys)
        n = task_ids.shape[0]
        chunk = jnp.zeros((n, replan, 7), jnp.float32)
        def body(carry, t):
            states, pstate, chunk, reached = carry

            def replan_fn(operand):
                st, ps = operand
                return rpolicy.act(params, ps, st, task_ids, keys, t)

            chunk, pstate = jax.lax.cond(t % replan == 0, replan_fn, lambda op: (chunk, op[1]), (states, pstate))
            states = jax.vmap(suite.step)(states, chunk[:, t % replan])
            now = jax.vmap(functools.partial(outcomes_from_pos, suite))(
                jax.vmap(suite.entity_pos)(states), start_pos, task_ids)
            reached = latch(reached, now, t, budgets[task_ids])
            frame = jax.vmap(suite.render_cameras)(states)[:, 0] if record_frames else None
            return (states, pstate, chunk, reached), frame

        init_carry = (states, pstate, chunk, jnp.zeros((n, len(OUTCOMES)), bool))
        (_, _, _, reached), frames = jax.lax.scan(body, init_carry, jnp.arange(horizon))
        outcomes = {k: reached[:, i] for i, k in enumerate(OUTCOMES)}
        return (outcomes, frames) if record_frames else outcomes

    return jax.jit(rollout)


# --------------------------------------------------------------------------------------
# Statistics and reports.


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def default_chunk_size(num_envs: int, model_config=None) -> int:
    """Environments per compiled rollout: all of them on a big GPU, fewer on small memory."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return min(num_envs, 64)
    try:
        limit = device.memory_stats()["bytes_limit"]
    except Exception:  # noqa: BLE001 - not every backend reports memory
        limit = 16 << 30
    per_env = 64 << 20  # physics + renders, generous
    if model_config is not None:
        tokens = model_config.prefix_len + model_config.action_horizon
        per_env += 24 * tokens * max(model_config.width, model_config.vit_width) * model_config.depth
    return int(max(1, min(num_envs, 2 ** int(math.log2(max(1, 0.5 * limit / per_env))))))


def evaluate_suite(suite, rpolicy: RolloutPolicy, *, episodes_per_task: int, seed: int, chunk_size: int,
                   progress=None, compiled=None) -> dict:
    """Runs every (task, initial state) pair; returns per-task successes and timing.

    ``compiled``: the suite's rollout compiled ahead of time (``compile_rollouts``), if any.
    """
    from driftjax.compile_cache import call_compiled  # noqa: PLC0415

    task_ids, flat, keys = episode_table(suite, episodes_per_task, seed)
    rollout = make_rollout(suite, rpolicy)
    outcomes = {k: np.zeros(len(task_ids), bool) for k in OUTCOMES}
    start = time.perf_counter()
    for lo in range(0, len(task_ids), chunk_size):
        hi = min(lo + chunk_size, len(task_ids))
        out = call_compiled(compiled, rollout, rpolicy.params, *_chunk_args(task_ids, flat, keys, lo, chunk_size))
        for k in OUTCOMES:
            outcomes[k][lo:hi] = np.asarray(out[k])[: hi - lo]
        if progress is not None:
            progress.update(hi - lo)
    return summarize(suite, task_ids, outcomes, time.perf_counter() - start)


def _chunk_args(task_ids, flat, keys, lo: int, chunk_size: int):
    """The rollout's arguments for environments lo .. lo + chunk_size (wrapping around, so
    the last chunk is padded to the same shapes and no second program is compiled)."""
    idx = np.arange(lo, lo + chunk_size) % len(task_ids)
    return jnp.asarray(task_ids[idx]), jax.tree.map(lambda x: jnp.asarray(x[idx]), flat), jnp.asarray(keys[idx])


def compile_rollouts(suites_and_policies, *, episodes_per_task: int, seed: int, chunk_sizes) -> list:
    """Every suite's rollout compiled side by side (one thread each), for ``evaluate_suite``:
    the suites' compiles overlap instead of running one after another."""
    from driftjax.compile_cache import compile_in_parallel  # noqa: PLC0415

    jobs = []
    for (suite, rpolicy), chunk in zip(suites_and_policies, chunk_sizes):
        task_ids, flat, keys = episode_table(suite, episodes_per_task, seed)
        jobs.append((make_rollout(suite, rpolicy), (rpolicy.params, *_chunk_args(task_ids, flat, keys, 0, chunk))))
    return compile_in_parallel(jobs)


def episode_table(suite, episodes_per_task: int, seed: int):
    """Every (task, fixed initial state) pair: task_ids (N,), initial states, keys (N, 2)."""
    num_tasks = len(suite.tasks)
    inits = suite.all_init_states()
    if episodes_per_task > inits["arm_qpos"].shape[1]:
        raise ValueError(f"episodes_per_task={episodes_per_task} exceeds the {inits['arm_qpos'].shape[1]} fixed initial states")
    task_ids = np.repeat(np.arange(num_tasks, dtype=np.int32), episodes_per_task)
    flat = {k: v[:, :episodes_per_task].reshape(num_tasks * episodes_per_task, *v.shape[2:]) for k, v in inits.items()}
    keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed), len(task_ids))))
    return task_ids, flat, keys


def evaluate_suite_c(suite, rpolicy: RolloutPolicy | None, *, episodes_per_task: int, seed: int,
                     expert: bool = False, progress=None) -> dict:
    """The same evaluation on MuJoCo C physics (for CPUs, where MJX is impractically slow).

    The policy sees the same observations (JAX ray-cast cameras of the C state, the same
    8-d state) and the same per-environment noise keys; physics is MuJoCo C, which matches
    MJX up to collision details (see driftjax/envs/cpu_sim.py).
    """
    task_ids, flat, keys = episode_table(suite, episodes_per_task, seed)
    start = time.perf_counter()
    outcomes, _ = rollout_c(suite, rpolicy, task_ids, flat, keys, expert=expert)
    if progress is not None:
        progress.update(len(task_ids))
    return summarize(suite, task_ids, outcomes, time.perf_counter() - start)


def rollout_c(suite, rpolicy: RolloutPolicy | None, task_ids: np.ndarray, flat: dict, keys: np.ndarray, *,
              expert: bool = False, record_frames: bool = False):
    """Episodes (N,) on MuJoCo C physics until all succeed or the longest budget ends.

    Returns the outcomes (``OUTCOMES`` -> (N,) bool, as ``make_rollout``'s) and,
    with ``record_frames``, agent-view frames (T, N, S, S, 3) uint8 (else None).
    """
    from driftjax.envs import cpu_sim  # noqa: PLC0415

    sim = cpu_sim.CBatch(suite, task_ids, flat)
    budgets = np.asarray([suite.tasks[t].max_steps for t in task_ids])
    tids = jnp.asarray(task_ids, jnp.int32)
    start_pos = jnp.asarray(sim.privileged()["pos"])
    outcomes_now = jax.jit(jax.vmap(functools.partial(outcomes_from_pos, suite)))  # one call per control step
    render = cpu_sim.make_renderer(suite) if (record_frames or not expert) else None
    if expert:
        es, act = cpu_sim.expert_controller(suite, jax.random.wrap_key_data(jnp.asarray(keys)), task_ids)
        replan = 1
    else:
        proprio = cpu_sim.proprio_fn()
        replan = rpolicy.replan_steps
    reached = np.zeros((len(task_ids), len(OUTCOMES)), bool)
    frames = []
    chunk = None
    for t in range(int(budgets.max())):
        imgs = render(sim) if (record_frames or (not expert and t % replan == 0)) else None
        if record_frames:
            frames.append(np.asarray(imgs[:, 0]))
        if t % replan == 0:
            if expert:
                a, es = act(es, sim.privileged())
                chunk = np.asarray(a)[:, None]
            else:
                obs = {"image": imgs[:, 0], "wrist_image": imgs[:, 1], "state": proprio(sim)}
                chunk = np.asarray(rpolicy.chunk_from_obs(rpolicy.params, obs, jnp.asarray(task_ids),
                                                          jnp.asarray(keys), t))
        sim.step(chunk[:, t % replan])
        now = np.asarray(outcomes_now(jnp.asarray(sim.privileged()["pos"]), start_pos, tids))
        reached = latch(reached, now, t, budgets)
        if reached[:, 0].all():
            break
    outcomes = dict(zip(OUTCOMES, reached.T))
    return outcomes, (np.stack(frames) if record_frames else None)


def summarize(suite, task_ids, outcomes: dict, seconds: float) -> dict:
    """Per-task and per-suite success rates with Wilson intervals, and per milestone and
    stage (``COUNTS``) the number of episodes that reached it."""
    successes = outcomes["success"]
    per_task = []
    for t, info in enumerate(suite.tasks):
        mine = task_ids == t
        s = successes[mine]
        lo_ci, hi_ci = wilson_interval(int(s.sum()), len(s))
        per_task.append({"task": info.name, "instruction": info.instruction, "successes": int(s.sum()),
                         "episodes": len(s), "rate": float(s.mean()), "ci95": [lo_ci, hi_ci],
                         **{k: int(outcomes[k][mine].sum()) for k in COUNTS}})
    total = int(successes.sum())
    lo_ci, hi_ci = wilson_interval(total, len(successes))
    return {"suite": suite.name, "tasks": per_task, "successes": total, "episodes": len(successes),
            "rate": total / len(successes), "ci95": [lo_ci, hi_ci],
            **{k: int(outcomes[k].sum()) for k in COUNTS}, "seconds": seconds,
            "episodes_per_s": len(successes) / max(seconds, 1e-9)}


def _pct(count, n) -> str:
    return "—" if count is None else f"{100 * count / n:.0f}%"


def format_table(results: list[dict]) -> str:
    """Markdown: success per task and suite (and overall), with the milestones' and the
    first stage's rates (— where a report predates them)."""
    head = ["suite", "task", "success", "95% CI", *(k.replace("_", " ") for k in COUNTS)]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    marks = lambda r, n: " | ".join(_pct(r.get(k), n) for k in COUNTS)  # noqa: E731
    for r in results:
        for t in r["tasks"]:
            lines.append(f"| {r['suite']} | {t['instruction']} | {100 * t['rate']:.1f}% ({t['successes']}/{t['episodes']}) "
                         f"| {100 * t['ci95'][0]:.1f}–{100 * t['ci95'][1]:.1f} | {marks(t, t['episodes'])} |")
        lines.append(f"| **{r['suite']}** | **all tasks** | **{100 * r['rate']:.1f}%** | "
                     f"{100 * r['ci95'][0]:.1f}–{100 * r['ci95'][1]:.1f} | {marks(r, r['episodes'])} |")
    if len(results) > 1:
        s, n = sum(r["successes"] for r in results), sum(r["episodes"] for r in results)
        lo, hi = wilson_interval(s, n)
        total = {k: sum(r[k] for r in results) for k in COUNTS if all(k in r for r in results)}
        lines.append(f"| **overall** | | **{100 * s / n:.1f}%** | {100 * lo:.1f}–{100 * hi:.1f} | {marks(total, n)} |")
    return "\n".join(lines)


def write_videos(suite, rpolicy: RolloutPolicy, out_dir: pathlib.Path, count: int, seed: int,
                 backend: str = "mjx", expert: bool = False) -> list[str]:
    """The first ``count`` episodes (task 0.. in order) as GIFs of the agent-view camera,
    named by suite, index, outcome and instruction. ``backend``: "mjx" or "c" physics."""
    from PIL import Image  # noqa: PLC0415

    num_tasks = len(suite.tasks)
    inits = suite.all_init_states()
    task_ids = np.arange(count, dtype=np.int32) % num_tasks
    ep = np.arange(count) // num_tasks
    flat = {k: v[task_ids, ep] for k, v in inits.items()}
    keys = np.asarray(jax.random.key_data(jax.random.split(jax.random.key(seed + 7919), count)))
    if backend == "c":
        outcomes, frames = rollout_c(suite, rpolicy, task_ids, flat, keys, expert=expert, record_frames=True)
    else:
        outcomes, frames = make_rollout(suite, rpolicy, record_frames=True)(
            rpolicy.params, jnp.asarray(task_ids), jax.tree.map(jnp.asarray, flat), jnp.asarray(keys))
    frames, success = np.asarray(frames), np.asarray(outcomes["success"])
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    scale = max(2, 256 // frames.shape[2])  # small renders are upscaled so a person can see them
    for i in range(count):
        text = suite.tasks[task_ids[i]].instruction.replace(" ", "_")
        path = out_dir / f"{suite.name}_{i:02d}_{'success' if success[i] else 'fail'}_{text}.gif"
        imgs = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
                for f in frames[::2, i]]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=100, loop=0)
        paths.append(str(path))
    return paths


def default_backend() -> str:
    """The physics `evaluate_run` uses unless told: MuJoCo C ("c") on a CPU, where MJX is
    impractically slow, else "mjx"."""
    return "c" if jax.devices()[0].platform == "cpu" else "mjx"


def suite_names(suites) -> tuple[str, ...]:
    """"all" (or None) or a comma-separated list -> suite names, checked against ``SUITES``."""
    names = SUITES if suites in ("all", None) else tuple(s.strip() for s in str(suites).split(","))
    for n in names:
        if n not in SUITES:
            raise ValueError(f"unknown suite {n!r}; choose from {SUITES} or 'all'")
    return names


def suite_rollouts(policy, names, *, image_size: int, expert: bool, random_actions: bool, replan_steps: int,
                   num_steps: int | None, noise_scale: float, episodes_per_task: int, chunk_size: int | None) -> list:
    """(name, suite, rollout policy, environments per compiled rollout) per suite name: what
    `evaluate_run` evaluates and `compile_evaluation` compiles. ``policy``: a `LoadedPolicy`,
    or None for the expert or random actions."""
    from driftjax.envs import make_suite  # noqa: PLC0415

    built = []
    for name in names:
        suite = make_suite(name, image_size=image_size)
        if expert:
            rpolicy = expert_policy(suite)
        elif random_actions:
            rpolicy = random_policy(replan_steps)
        else:
            rpolicy = vla_policy(policy, suite, replan_steps=replan_steps, num_steps=num_steps,
                                 noise_scale=noise_scale)
        chunk = chunk_size or default_chunk_size(len(suite.tasks) * episodes_per_task,
                                                 None if policy is None else policy.model_config)
        built.append((name, suite, rpolicy, chunk))
    return built


def _policy_suites(policy, suites, *, episodes_per_task: int, replan_steps: int, num_steps, noise_scale,
                   chunk_size) -> list:
    """`suite_rollouts` for a trained policy at its own image size."""
    return suite_rollouts(policy, suite_names(suites), image_size=policy.model_config.image_size, expert=False,
                          random_actions=False, replan_steps=replan_steps, num_steps=num_steps,
                          noise_scale=noise_scale, episodes_per_task=episodes_per_task, chunk_size=chunk_size)


def compile_evaluation(policy, *, suites="all", episodes_per_task=50, replan_steps=5, num_steps=None, seed=0,
                       chunk_size=None, noise_scale=1.0, programs=None) -> int:
    """Compiles the MJX rollouts that `evaluate_run` would run for a trained policy with the
    same arguments, into the persistent compilation cache, without running an episode;
    returns how many compiled.

    The rollouts take the params as an argument, so any checkpoint of a run compiles the
    programs its final checkpoint's evaluation runs (`small` on four suites, an H100: 97 s
    from the cache instead of 135 s cold; loading a program still traces it, which is most
    of the rest, unless it was exported ahead: `export_evaluation`, which the grid uses).
    ``programs``: as for `evaluate_run` (loaded where found, the rest traced). The cache
    must be on (`driftjax.compile_cache.enable_compilation_cache`), else nothing is kept.
    ``policy``: a `LoadedPolicy`. ``seed`` only picks episodes' values, not the programs.
    """
    sampler = {"replan_steps": replan_steps, "num_steps": num_steps, "noise_scale": noise_scale}
    built = _policy_suites(policy, suites, episodes_per_task=episodes_per_task, chunk_size=chunk_size, **sampler)
    compiled, _ = _compile_suites(built, policy, programs, episodes_per_task=episodes_per_task, seed=seed, **sampler)
    return sum(c is not None for c in compiled)


def _suite_programs(built, policy, programs_dir, *, episodes_per_task: int, seed: int, replan_steps: int,
                    num_steps: int | None, noise_scale: float) -> list:
    """(rollout, its example arguments, where `export_evaluation` keeps its exported
    program) per built suite (`suite_rollouts`). The file is named by a key of all that
    shapes the program or is baked into it: the suite, the sampler's settings, the policy's
    configs and norm stats (its params are an argument), the arguments' shapes, jax and the
    source (`compile_cache.program_key`)."""
    from driftjax.compile_cache import program_key  # noqa: PLC0415

    out = []
    for name, suite, rpolicy, chunk in built:
        task_ids, flat, keys = episode_table(suite, episodes_per_task, seed)
        args = (rpolicy.params, *_chunk_args(task_ids, flat, keys, 0, chunk))
        key = program_key(
            suite=name, policy=rpolicy.name, chunk=chunk, replan_steps=replan_steps, num_steps=num_steps,
            noise_scale=noise_scale, model_config=repr(policy.model_config), config=policy.config,
            norm_stats=policy.norm_stats.to_json(), cameras=list(policy.cameras),
            num_cameras_trained=policy.num_cameras_trained,
            args=repr(jax.tree.map(lambda x: (tuple(x.shape), str(x.dtype)), args)))
        path = pathlib.Path(programs_dir) / f"rollout-{name}-{key}.jaxexport"
        out.append((make_rollout(suite, rpolicy), args, path))
    return out


def _compile_traced(built, indices: list[int], *, episodes_per_task: int, seed: int) -> list:
    """The rollouts of the built suites at ``indices`` traced and compiled side by side
    (`compile_rollouts`), in that order."""
    if not indices:
        return []
    return compile_rollouts([(built[i][1], built[i][2]) for i in indices], episodes_per_task=episodes_per_task,
                            seed=seed, chunk_sizes=[built[i][3] for i in indices])


def export_evaluation(policy, programs_dir, *, suites="all", episodes_per_task=50, replan_steps=5, num_steps=None,
                      seed=0, chunk_size=None, noise_scale=1.0) -> int:
    """Exports (jax.export) the MJX rollouts that `evaluate_run` with the same arguments and
    ``programs=programs_dir`` would run for a trained policy, writes them into
    ``programs_dir`` and compiles them as it will load them (into the persistent cache,
    when on); returns how many were exported. A rollout that cannot be exported is
    compiled the ordinary way instead (`compile_evaluation`), for the evaluation to trace.

    What `compile_evaluation` does, one step further: that evaluation then skips tracing
    its rollouts too (most of what is left of their cost once compiled; on a GPU 54-74 s of
    4 suites' ~95 s). Any checkpoint of a run exports its final checkpoint's programs (the
    params are an argument); a program is found again only under the same key
    (`_suite_programs`). ``policy``: a `LoadedPolicy`.
    """
    from driftjax.compile_cache import export_and_compile  # noqa: PLC0415

    sampler = {"replan_steps": replan_steps, "num_steps": num_steps, "noise_scale": noise_scale}
    built = _policy_suites(policy, suites, episodes_per_task=episodes_per_task, chunk_size=chunk_size, **sampler)
    programs = _suite_programs(built, policy, programs_dir, episodes_per_task=episodes_per_task, seed=seed, **sampler)
    serialized = export_and_compile([(rollout, args) for rollout, args, _ in programs])
    _compile_traced(built, [i for i, blob in enumerate(serialized) if blob is None],  # the ordinary way instead
                    episodes_per_task=episodes_per_task, seed=seed)
    pathlib.Path(programs_dir).mkdir(parents=True, exist_ok=True)
    for blob, (_, _, path) in zip(serialized, programs):
        if blob is not None:
            tmp = path.with_suffix(".partial")
            tmp.write_bytes(blob)
            tmp.rename(path)  # a reader never sees half a program
    return sum(blob is not None for blob in serialized)


def _compile_suites(built, policy, programs, *, episodes_per_task: int, seed: int, replan_steps: int, num_steps,
                    noise_scale) -> tuple[list, int]:
    """Every built suite's rollout compiled ahead: loaded from ``programs`` (a directory of
    `export_evaluation`'s) where it holds the suite's, else traced and compiled; returns the
    executables and how many were loaded."""
    from driftjax.compile_cache import load_programs  # noqa: PLC0415

    compiled = [None] * len(built)
    if programs is not None and policy is not None:
        found = [(i, path.read_bytes(), args) for i, (_, args, path) in enumerate(_suite_programs(
            built, policy, programs, episodes_per_task=episodes_per_task, seed=seed, replan_steps=replan_steps,
            num_steps=num_steps, noise_scale=noise_scale)) if path.is_file()]
        for (i, _, _), executable in zip(found, load_programs([(blob, args) for _, blob, args in found])):
            compiled[i] = executable
    loaded = sum(c is not None for c in compiled)
    rest = [i for i, c in enumerate(compiled) if c is None]
    for i, executable in zip(rest, _compile_traced(built, rest, episodes_per_task=episodes_per_task, seed=seed)):
        compiled[i] = executable
    return compiled, loaded


def evaluate_run(run_dir, *, suites="all", episodes_per_task=50, replan_steps=5, num_steps=None,
                 use_ema=True, seed=0, videos=0, chunk_size=None, expert=False, out_dir=None,
                 backend=None, random_actions=False, policy=None, noise_scale=1.0, programs=None) -> dict:
    """Evaluates a checkpoint (or the scripted expert, or uniform random actions) on the
    tabletop suites and writes the report (JSON + Markdown) to ``out_dir`` (default
    ``<run_dir>/eval``). ``policy``: an already loaded `LoadedPolicy` instead of ``run_dir``.
    ``noise_scale``: the sampler's noise temperature (`vla_policy`); reports at another
    scale than 1 are named ``results_seed<S>[_nfe<K>]_noise<scale>``. ``programs``: a
    directory of rollouts exported ahead for these arguments (`export_evaluation`), loaded
    instead of traced where it holds them (MJX only)."""
    if expert and random_actions:
        raise ValueError("expert and random_actions are exclusive")
    if (expert or random_actions) and noise_scale != 1:
        raise ValueError("noise_scale applies to a trained policy, not to the expert or random actions")
    from tqdm import tqdm  # noqa: PLC0415

    backend = backend or default_backend()
    if backend not in ("mjx", "c"):
        raise ValueError(f"backend must be 'mjx' or 'c', got {backend!r}")
    names = suite_names(suites)
    if expert or random_actions:
        policy = None
    elif policy is None:
        from driftjax.runtime import load_policy  # noqa: PLC0415

        policy = load_policy(run_dir, use_ema=use_ema)
    # the sampler's integration steps (NFE), as the report and its file name give them
    steps = policy.num_steps_or_default(num_steps) if policy else None
    if policy is not None and (notice := policy.ignored_steps_notice(num_steps)):
        print(notice, flush=True)
    if policy is not None:
        image_size = policy.model_config.image_size
    else:
        image_size = 64  # cameras are rendered but not looked at
    default_out = "eval_expert" if expert else "eval_random" if random_actions else "eval"
    out_dir = pathlib.Path(out_dir or (pathlib.Path(run_dir) / "eval" if run_dir else default_out))
    built = suite_rollouts(policy, names, image_size=image_size, expert=expert, random_actions=random_actions,
                           replan_steps=replan_steps, num_steps=num_steps, noise_scale=noise_scale,
                           episodes_per_task=episodes_per_task, chunk_size=chunk_size)
    compiled = [None] * len(built)
    if backend == "mjx" and (len(built) > 1 or programs is not None):
        t0 = time.perf_counter()
        compiled, loaded = _compile_suites(built, policy, programs, episodes_per_task=episodes_per_task, seed=seed,
                                           replan_steps=replan_steps, num_steps=num_steps, noise_scale=noise_scale)
        exported = f" ({loaded} exported ahead)" if programs is not None else ""
        print(f"compiled {sum(c is not None for c in compiled)} suite rollouts side by side{exported} in "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    results = []
    total = len(names) * 10 * episodes_per_task
    with tqdm(total=total, desc="evaluate", unit="ep", dynamic_ncols=True) as bar:
        for (name, suite, rpolicy, chunk), executable in zip(built, compiled):
            if backend == "c":
                r = evaluate_suite_c(suite, rpolicy, episodes_per_task=episodes_per_task, seed=seed, expert=expert,
                                     progress=bar)
                r.update(policy=rpolicy.name, backend="mujoco-c")
            else:
                r = evaluate_suite(suite, rpolicy, episodes_per_task=episodes_per_task, seed=seed, chunk_size=chunk,
                                   progress=bar, compiled=executable)
                r.update(policy=rpolicy.name, chunk_size=chunk, backend="mjx")
            if videos:
                r["videos"] = write_videos(suite, rpolicy, out_dir / "videos", videos, seed, backend=backend,
                                           expert=expert)
            results.append(r)
            bar.write(f"{name}: {100 * r['rate']:.1f}% ({r['successes']}/{r['episodes']}), {r['episodes_per_s']:.1f} episodes/s")
    s, n = sum(r["successes"] for r in results), sum(r["episodes"] for r in results)
    report = {
        "checkpoint": str(run_dir) if run_dir else None,
        "step": policy.step if policy else None,
        "policy": results[0]["policy"],
        "device": jax.devices()[0].device_kind,
        "num_steps": steps,
        "seed": seed, "replan_steps": replan_steps, "noise_scale": noise_scale, "backend": backend, "episodes_per_task": episodes_per_task,
        "suites": results, "overall": {"successes": s, "episodes": n, "rate": s / n, "ci95": list(wilson_interval(s, n)),
                                       **{k: sum(r[k] for r in results) for k in COUNTS}},
        "seconds": sum(r["seconds"] for r in results),
    }
    report["episodes_per_s"] = n / max(report["seconds"], 1e-9)
    table = format_table(results)
    out_dir.mkdir(parents=True, exist_ok=True)
    nfe = f"_nfe{num_steps if steps is None else steps}" if num_steps else ""
    tag = f"seed{seed}{nfe}" + ("" if noise_scale == 1 else f"_noise{noise_scale:g}")
    (out_dir / f"results_{tag}.json").write_text(json.dumps(report, indent=2))
    (out_dir / f"results_{tag}.md").write_text(
        f"# Evaluation of {report['policy']}\n\ncheckpoint `{run_dir}` step {report['step']}, "
        f"{episodes_per_task} episodes per task, replan every {replan_steps} steps, seed {seed}, "
        f"{report['device']}, {report['seconds']:.1f} s ({report['episodes_per_s']:.1f} episodes/s)\n\n{table}\n")
    print(table)
    print(f"overall {100 * s / n:.1f}% over {n} episodes in {report['seconds']:.1f} s "
          f"({report['episodes_per_s']:.1f} episodes/s); wrote {out_dir}")
    return report


def main(argv=None) -> int:
    from driftjax.compile_cache import enable_compilation_cache  # noqa: PLC0415

    ap = argparse.ArgumentParser(description="Batched MJX evaluation of a driftjax checkpoint.")
    ap.add_argument("--checkpoint", help="a run directory written by driftjax.train")
    ap.add_argument("--expert", action="store_true", help="evaluate the scripted demonstrators instead")
    ap.add_argument("--random", action="store_true", help="evaluate uniform random actions instead (the floor)")
    ap.add_argument("--suite", default="all", help="all | spatial | object | goal | long (comma-separated)")
    ap.add_argument("--episodes-per-task", type=int, default=50)
    ap.add_argument("--replan-steps", type=int, default=5)
    ap.add_argument("--num-steps", type=int, default=None, help="flow integration steps (10: pi0.5, 1: pi0.5-1step)")
    ap.add_argument("--noise-scale", type=float, default=1.0,
                    help="scale of the sampler's starting noise, a temperature (1: the learned distribution, "
                         "0: deterministic)")
    ap.add_argument("--videos", type=int, default=0, help="episodes per suite to save as GIF")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk-size", type=int, default=None, help="environments per compiled rollout")
    ap.add_argument("--no-ema", action="store_true")
    ap.add_argument("--out", default=None, help="report directory (default RUN_DIR/eval)")
    ap.add_argument("--backend", choices=("mjx", "c"), default=None,
                    help="physics: mjx (default on GPU) or MuJoCo C (default on CPU)")
    args = ap.parse_args(argv)
    if args.expert and args.random:
        ap.error("--expert and --random are exclusive")
    if not (args.expert or args.random) and not args.checkpoint:
        ap.error("--checkpoint is required (or --expert / --random)")
    if not args.noise_scale >= 0:
        ap.error(f"--noise-scale must be >= 0, got {args.noise_scale}")
    if (args.expert or args.random) and args.noise_scale != 1:
        ap.error("--noise-scale applies to a checkpoint, not to --expert / --random")
    enable_compilation_cache()
    evaluate_run(args.checkpoint, suites=args.suite, episodes_per_task=args.episodes_per_task,
                 replan_steps=args.replan_steps, num_steps=args.num_steps, use_ema=not args.no_ema,
                 seed=args.seed, videos=args.videos, chunk_size=args.chunk_size, expert=args.expert, out_dir=args.out,
                 backend=args.backend, random_actions=args.random, noise_scale=args.noise_scale)
    return 0


if __name__ == "__main__":
    sys.exit(main())
