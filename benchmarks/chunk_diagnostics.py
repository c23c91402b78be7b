"""What a trained policy's action chunks look like against the demonstrations, per channel.

For a checkpoint and its training data, draws a batch of conditions (frames with their
demonstrated chunks), generates G chunks per condition over the prefix encoded once, and
reports per action channel (normalized units, valid steps only):

  * ``unconditional``: mean |demo - batch mean of demos|, what a policy that ignores the
    observation scores at best with a single prediction;
  * ``sibling_mean_error``: mean |mean over G of the chunks - demo|: is the policy's
    average conditioned on what it sees?
  * ``nearest_sibling``: mean over conditions of min over G of mean_h |chunk - demo|, and
    ``nearest_other_demo``: the same with G demos of *other* conditions in place of the
    chunks. A nearest sibling well below the nearest other demo means the generated set
    covers the demonstrated mode; equal means the chunks are no better than demos drawn
    at random; ``nearest_sibling_chunk`` and ``nearest_other_demo_chunk`` (one number each):
    the same over the whole chunk, min over G of the mean over channels, never below the
    channels' mean of the per-channel figure; a large excess means each channel's nearest
    sibling is another chunk (a generator that mixes modes coupled across channels);
  * ``sibling_spread``: std over G (averaged): how diverse the siblings are;
  * ``amplitude_ratio``: mean |chunk - batch mean of demos| over ``unconditional``: 1 when
    the chunks swing about the average action as far as the demonstrations do, below 1
    when they are damped towards it (a policy that acts more timidly than its data);
  * ``pdtd_energy``: the PDTD drift energy of the channel at each temperature (mean F^2
    before normalization; zero when generated and demonstrated chunks agree in law);
  * the field's geometry, on the first G_train siblings (the run's G; 8 for other
    methods): ``pdtd_demo_distance_ratio``, the mean sibling-to-demo over the mean
    sibling-to-sibling distance in the channel's group, and ``pdtd_demo_weight``, the
    demo's softmax weight among a sibling's references at each temperature; the same for
    the single chunk-wise group (``chunk_demo_*``) for comparison. A large ratio and a
    weight near zero mean the siblings form a tight cluster that sees mostly itself;
  * where the objective's gradient goes, on the same siblings: ``pdtd_ruler``, each
    channel's ruler, and ``pdtd_grad_share`` (``chunk_grad_share`` for the chunk-wise
    field), each channel's share of the squared gradient the loss sends to the chunks.
    PDTD's loss is taken in x / eta_d, so its share is close to 1 / ruler^2 normalized:
    the tightest channels pull hardest (docs/drifting.md, "Where the gradient goes").

``instruction_swap`` asks whether the policy reads its instruction: each condition is given
the instruction of another condition with a different one (same images, state and noise),
and on those conditions it reports per channel ``shift``, mean |sibling mean with the
swapped instruction - sibling mean with the true one| (normalized units), ``effect``, the
shift over ``unconditional`` (0: the instruction is ignored), and the sibling-mean error
against the demo with the true (``error_true``) and the swapped instruction
(``error_swapped``). It is null when every condition of the batch has the same instruction.
Ratios to ``unconditional`` (``effect``, ``amplitude_ratio``) are null on a channel in which
the batch's demonstrations do not vary (the gripper on the episodes' first frames).

``--frames START:STOP`` draws the conditions only from frames whose index in their episode
lies in [START, STOP) (``0:1``: the episodes' first frames, where a rollout's first chunk is
planned; ``150:``: late frames), so the offline statistics can be set beside the closed-loop
probe's, which bins by episode time (``closed_loop_probe.py``). Without it the conditions
are a random batch of all frames.

For flow checkpoints also ``flow_time_profile``: the flow loss on the same batch at fixed
times t (``mse``), and again with the network fed t = 1 whatever the true t
(``mse_fed_t1``). Equal columns mean the velocity ignores its time input, which makes K
Euler steps shrink the noise towards the conditional mean by only (1 - 1/K)^K instead of
removing it, while one step (t = 1, where the network is trained most) is unaffected.

    python benchmarks/chunk_diagnostics.py --checkpoint RUN [--data DATASET] [--batch 64] [--siblings 16]
        [--num-steps K] [--dtype float32|bfloat16] [--frames START:STOP]

Prints a table and writes ``<RUN>/diagnostics/chunk_diagnostics.json`` (or ``--out``).
``--table DIR`` instead pools every report under DIR into ``DIR/chunk_diagnostics.md``: one
row per policy and frame window, the translation channels' instruction swap and errors as
mean ± sample std over the reports (seeds).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

CHANNELS = ("dx", "dy", "dz", "dax", "day", "daz", "grip")


def _valid_mean(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B, H, D) -> (D,) float64: the mean over the valid steps (``valid`` (B, H) bool); padded entries may hold NaN."""
    w = valid[..., None]
    return np.where(w, x, 0.0).astype(np.float64).sum(axis=(0, 1)) / np.maximum(w.sum(axis=(0, 1)), 1.0)


def ratio_to_spread(values: np.ndarray, spread: np.ndarray) -> list[float | None]:
    """values / spread per channel, None where the demonstrations do not vary (spread ~ 0: undefined)."""
    return [float(v / u) if u > 1e-9 else None for v, u in zip(np.asarray(values), np.asarray(spread))]


def chunk_statistics(generated: np.ndarray, demo: np.ndarray, step_mask: np.ndarray, dims: int,
                     rng: np.random.Generator) -> dict[str, list[float]]:
    """Per-channel statistics of generated (B, G, H, D) against demo (B, H, D) chunks.

    Only the first ``dims`` channels and the valid steps (``step_mask`` (B, H)) count. The
    "other demos" of condition i are G demos of conditions j != i drawn with ``rng``.
    """
    b, g = generated.shape[:2]
    valid = step_mask.astype(bool)
    # Padded steps may hold anything (even NaN): zero them before any arithmetic.
    gen = np.where(valid[:, None, :, None], generated[..., :dims], 0.0)
    dem = np.where(valid[:, :, None], demo[..., :dims], 0.0)
    masked_mean = lambda x: _valid_mean(x, valid)  # noqa: E731

    batch_mean = masked_mean(dem)
    unconditional = masked_mean(np.abs(dem - batch_mean))
    sibling_mean_error = masked_mean(np.abs(gen.mean(axis=1) - dem))
    sibling_spread = masked_mean(gen.std(axis=1))  # padded steps are 0 for every sibling
    amplitude = masked_mean(np.abs(gen - batch_mean).mean(axis=1))
    steps = np.maximum(step_mask.sum(axis=1), 1)[:, None]  # (B, 1)

    def per_traj_error(cands):  # (B, G, H, D) -> (B, G, D): mean over valid h of |cand - demo|
        return (np.abs(cands - dem[:, None]) * valid[:, None, :, None]).sum(axis=2) / steps[:, None]

    others = np.stack([rng.choice(np.delete(np.arange(b), i), size=g, replace=g > b - 1) for i in range(b)])
    sibling_error, other_error = per_traj_error(gen), per_traj_error(dem[others])  # (B, G, D) each
    nearest_sibling = sibling_error.min(axis=1).mean(axis=0)
    nearest_other = other_error.min(axis=1).mean(axis=0)
    # The whole chunk at once: the nearest sibling over the mean of all channels' errors. It is
    # never below the channels' mean of ``nearest_sibling``; the excess is how far the per-channel
    # nearest siblings are different chunks (modes coupled across channels, mixed by the generator).
    nearest_sibling_chunk = float(sibling_error.mean(axis=2).min(axis=1).mean())
    nearest_other_chunk = float(other_error.mean(axis=2).min(axis=1).mean())
    return {
        "unconditional": unconditional.tolist(),
        "sibling_mean_error": sibling_mean_error.tolist(),
        "nearest_sibling": nearest_sibling.tolist(),
        "nearest_other_demo": nearest_other.tolist(),
        "nearest_sibling_chunk": nearest_sibling_chunk,
        "nearest_other_demo_chunk": nearest_other_chunk,
        "sibling_spread": sibling_spread.tolist(),
        "amplitude_ratio": ratio_to_spread(amplitude, unconditional),
    }


def instruction_partners(prompts: list[str], rng: np.random.Generator) -> np.ndarray:
    """For each of B prompts, the index of a random condition with a different prompt, or -1 if none. (B,) int."""
    prompts = np.asarray(prompts, dtype=object)
    partners = np.full(len(prompts), -1)
    for i, prompt in enumerate(prompts):
        others = np.flatnonzero(prompts != prompt)
        if others.size:
            partners[i] = rng.choice(others)
    return partners


def instruction_swap_statistics(generated: np.ndarray, swapped: np.ndarray, demo: np.ndarray,
                                step_mask: np.ndarray, dims: int, unconditional) -> dict[str, list[float]]:
    """How the sibling mean moves when the instruction is swapped, per channel.

    Args:
      generated, swapped: (B, G, H, D) chunks with the true and with another condition's
        instruction (same noise); demo: (B, H, D); step_mask: (B, H) valid steps, of the
        conditions that were swapped only; unconditional: (dims,), as `chunk_statistics`.
    """
    masked_mean = lambda x: _valid_mean(x, step_mask.astype(bool))  # noqa: E731
    true_mean, swapped_mean = generated[..., :dims].mean(axis=1), swapped[..., :dims].mean(axis=1)
    shift = masked_mean(np.abs(swapped_mean - true_mean))
    return {
        "conditions": int(generated.shape[0]),
        "effect": ratio_to_spread(shift, unconditional),
        "shift": shift.tolist(),
        "error_true": masked_mean(np.abs(true_mean - demo[..., :dims])).tolist(),
        "error_swapped": masked_mean(np.abs(swapped_mean - demo[..., :dims])).tolist(),
    }


FLOW_TIMES = (0.1, 0.3, 0.5, 0.7, 0.9, 1.0)


def parse_frames(text: str) -> tuple[int, int | None]:
    """"START:STOP" (STOP may be empty: to the episode's end) -> (start, stop); ValueError if malformed."""
    start, sep, stop = text.partition(":")
    try:
        window = (int(start), int(stop) if stop else None)
    except ValueError:
        window = None
    if not sep or window is None or window[0] < 0 or (window[1] is not None and window[1] <= window[0]):
        raise ValueError(f"frames {text!r}: expected START:STOP with 0 <= START < STOP (e.g. 0:1 or 150:)")
    return window


class FrameWindowError(ValueError):
    """The frame window holds fewer frames than the conditions asked for."""


def rows_in_frames(frame_index: np.ndarray, window: tuple[int, int | None], batch: int,
                   rng: np.random.Generator) -> np.ndarray:
    """`batch` distinct dataset rows whose frame index (N,) lies in [start, stop), in random order. (batch,) int."""
    start, stop = window
    candidates = np.flatnonzero((frame_index >= start) & (frame_index < (np.inf if stop is None else stop)))
    if candidates.size < batch:
        end = "end" if stop is None else stop
        raise FrameWindowError(f"only {candidates.size} frames have a frame index in [{start}, {end}); ask for at "
                               "most that many conditions (--batch) or widen --frames")
    return rng.choice(candidates, size=batch, replace=False)


def flow_time_profile(params, cfg, obs, actions: jax.Array, coord_mask: jax.Array, key: jax.Array,
                      times=FLOW_TIMES) -> dict[str, list[float]]:
    """Flow loss of a flow network at fixed times, with its true time input and with t = 1.

    Args:
      obs: Observation of B conditions; actions: (B, H, A) normalized demo chunks;
        coord_mask: (B, H, A) valid coordinates.
    Returns:
      {"t": times, "mse": [...], "mse_fed_t1": [...]}, one value per time (normalized
      units squared), on one noise draw shared by every time.
    """
    from driftjax import models
    from driftjax.objectives import common, flow

    noise = jax.random.normal(key, actions.shape)
    target = noise - actions

    @jax.jit
    def losses(params, obs, ts):  # ts (T,) -> (T, 2); the prefix is encoded once for every t
        cache = models.encode_prefix(params, cfg, obs)

        def at(t):
            tb = jnp.full(actions.shape[:1], t, jnp.float32)
            x_t = flow.interpolate(noise, actions, tb)
            mse = lambda fed: common.masked_mean(  # noqa: E731
                jnp.square(models.velocity(params, cfg, cache, x_t, fed) - target), coord_mask)
            return jnp.stack([mse(tb), mse(jnp.ones_like(tb))])

        return jax.vmap(at)(ts)

    pairs = np.asarray(losses(params, obs, jnp.asarray(times, jnp.float32)), np.float64)
    return {"t": list(times), "mse": pairs[:, 0].tolist(), "mse_fed_t1": pairs[:, 1].tolist()}


def diagnose(run_dir: pathlib.Path, data: pathlib.Path | None, batch: int, siblings: int, seed: int,
             num_steps: int | None = None, dtype: str | None = None,
             frames: tuple[int, int | None] | None = None) -> dict:
    from driftjax import inputs, models
    from driftjax.data import DataLoader, LeRobotDataset
    from driftjax.drifting import pdtd_loss
    from driftjax.objectives import common
    from driftjax.runtime import load_policy

    policy = load_policy(run_dir, dtype=dtype)
    cfg = policy.model_config
    if data is None:  # the run's own training data ("" means the generated tabletop default)
        import ml_collections

        from driftjax.train import demo_path

        data = demo_path(ml_collections.ConfigDict(policy.config), cfg.image_size)
    loader = DataLoader(LeRobotDataset(data), batch_size=batch, horizon=cfg.action_horizon, seed=seed,
                        image_size=cfg.image_size, norm_stats=policy.norm_stats, prefetch=0)
    try:
        if frames is None:
            raw = next(iter(loader))
        else:
            raw = loader.make_batch(rows_in_frames(loader.dataset.frame_index, frames, batch,
                                                   np.random.default_rng(seed)))
    finally:
        loader.close()
    mb = inputs.model_batch(raw, cfg, policy.tokenizer)
    steps = policy.num_steps_or_default(num_steps)

    @jax.jit
    def generate(params, obs, key):
        cache = models.encode_prefix(params, cfg, obs)
        noise = jax.random.normal(key, (siblings, obs.batch_size, cfg.action_horizon, cfg.action_dim))
        sample = lambda n: models.sample_from_cache(params, cfg, cache, n, method=policy.method, num_steps=steps)
        return jnp.swapaxes(jax.vmap(sample)(noise), 0, 1)  # (B, G, H, A)

    generated = np.asarray(generate(policy.params, mb["obs"], jax.random.key(seed)))
    demo, step_mask, dim_mask = np.asarray(mb["actions"]), np.asarray(mb["step_mask"]), np.asarray(mb["dim_mask"])
    dims = int(dim_mask[0].sum())
    stats = chunk_statistics(generated, demo, step_mask, dims, np.random.default_rng(seed))
    partners = instruction_partners(list(raw["prompt"]), np.random.default_rng(seed + 1))
    stats["instruction_swap"] = None
    if (partners >= 0).any():
        swapped_raw = dict(raw, prompt=[raw["prompt"][j] if j >= 0 else p for p, j in zip(raw["prompt"], partners)])
        swapped_obs = inputs.model_batch(swapped_raw, cfg, policy.tokenizer)["obs"]
        swapped = np.asarray(generate(policy.params, swapped_obs, jax.random.key(seed)))  # the same noise
        rows = partners >= 0
        stats["instruction_swap"] = instruction_swap_statistics(
            generated[rows], swapped[rows], demo[rows], step_mask[rows], dims, stats["unconditional"])
    field_inputs = (jnp.asarray(demo), jnp.asarray(dim_mask), jnp.asarray(step_mask))
    temperatures = tuple(policy.config["drift"]["temperatures"])
    _, metrics = pdtd_loss(jnp.asarray(generated), *field_inputs, geometry="pdtd", temperatures=temperatures)
    stats["pdtd_energy"] = np.asarray(metrics["drift_energy_per_group"])[:dims].tolist()  # (D, T)
    # The field's geometry as training sees it: the run's own number of siblings.
    train_siblings = int(policy.config["drift"]["num_siblings"]) if policy.method == "drift" else 8
    field_sibs = jnp.asarray(generated[:, :min(train_siblings, siblings)])
    for geometry in ("pdtd", "chunk"):
        def loss_of(sibs, geometry=geometry):
            return pdtd_loss(sibs, *field_inputs, geometry=geometry, temperatures=temperatures)

        grad, m = jax.grad(loss_of, has_aux=True)(field_sibs)
        keep = slice(0, dims) if geometry == "pdtd" else slice(None)
        stats[f"{geometry}_demo_distance_ratio"] = np.asarray(m["demo_distance_ratio_per_group"])[keep].tolist()
        stats[f"{geometry}_demo_weight"] = np.asarray(m["demo_weight_per_group"])[keep].tolist()
        # Where the objective's gradient on the chunks goes: each channel's share of its
        # squared norm. PDTD regresses x / eta_d, so a channel's raw gradient scales as
        # 1 / eta_d (eta_d = ruler_d / sqrt(H)): the channels with the smallest ruler pull
        # hardest on the shared generator.
        per_channel = np.asarray(jnp.sum(jnp.square(grad.astype(jnp.float32)), axis=(0, 1, 2)))[:dims]
        stats[f"{geometry}_grad_share"] = (per_channel / max(per_channel.sum(), 1e-30)).tolist()
        if geometry == "pdtd":
            stats["pdtd_ruler"] = np.asarray(m["ruler_per_group"])[:dims].tolist()
    stats["field_siblings"] = int(field_sibs.shape[1])
    if policy.method == "flow":
        mask = common.coord_mask(mb, mb["actions"].shape)
        stats["flow_time_profile"] = flow_time_profile(policy.params, cfg, mb["obs"], jnp.asarray(mb["actions"]),
                                                       mask, jax.random.fold_in(jax.random.key(seed), 1))
    return {"checkpoint": str(run_dir), "step": policy.step, "method": policy.method,
            "geometry": policy.config["drift"]["geometry"] if policy.method == "drift" else None,
            "num_steps": steps, "dtype": cfg.dtype, "batch": batch, "siblings": siblings, "data": str(data),
            "frames": None if frames is None else list(frames),
            "temperatures": list(policy.config["drift"]["temperatures"]),
            "channels": list(CHANNELS[:dims]), **stats}


def _cell(value: float | None) -> str:
    return "—" if value is None else f"{value:.3f}"


def format_table(result: dict) -> str:
    keys = ("unconditional", "sibling_mean_error", "nearest_sibling", "nearest_other_demo", "sibling_spread",
            "amplitude_ratio")
    lines = ["| channel | " + " | ".join(keys) + " | pdtd energy (per rho) | demo distance ratio | demo weight (per rho) "
             "| pdtd ruler | pdtd gradient share |",
             "|---" * (len(keys) + 6) + "|"]
    weights = lambda w: ", ".join(f"{v:.2g}" for v in w)  # noqa: E731
    unknown = [None] * len(result["channels"])  # reports from before session 36 lack these
    ruler, share = result.get("pdtd_ruler") or unknown, result.get("pdtd_grad_share") or unknown
    for d, name in enumerate(result["channels"]):
        energy = ", ".join(f"{e:.3g}" for e in result["pdtd_energy"][d])
        lines.append(f"| {name} | " + " | ".join(_cell(result[k][d]) for k in keys) + f" | {energy} | "
                     f"{result['pdtd_demo_distance_ratio'][d]:.2f} | {weights(result['pdtd_demo_weight'][d])} | "
                     f"{_cell(ruler[d])} | {_cell(share[d])} |")
    lines.append("| all (one chunk-wise group) |" + " |" * (len(keys) + 1) +
                 f" {result['chunk_demo_distance_ratio'][0]:.2f} | {weights(result['chunk_demo_weight'][0])} | | |")
    swap = result.get("instruction_swap")
    if swap:
        lines += ["", f"| instruction swapped ({swap['conditions']} conditions) | " + " | ".join(result["channels"]) + " |",
                  "|---" * (len(result["channels"]) + 1) + "|"]
        lines += [f"| {label} | " + " | ".join(_cell(v) for v in swap[key]) + " |"
                  for key, label in (("effect", "effect / unconditional"), ("shift", "sibling-mean shift"),
                                     ("error_true", "error, true instruction"),
                                     ("error_swapped", "error, swapped instruction"))]
    profile = result.get("flow_time_profile")
    if profile:
        lines += ["", "| flow time t | " + " | ".join(f"{t:g}" for t in profile["t"]) + " |",
                  "|---" * (len(profile["t"]) + 1) + "|",
                  "| flow MSE | " + " | ".join(f"{v:.3f}" for v in profile["mse"]) + " |",
                  "| flow MSE, fed t = 1 | " + " | ".join(f"{v:.3f}" for v in profile["mse_fed_t1"]) + " |"]
    return "\n".join(lines)


TRANSLATION = slice(0, 3)  # dx, dy, dz


def method_name(report: dict) -> str:
    """"drift-pdtd", "flow-10", "meanflow-1", ...: a report's method with its drifting geometry
    or its sampling steps (what a table's row is named by)."""
    if report["method"] == "drift":
        return f"drift-{report['geometry']}"
    return f"{report['method']}-{report['num_steps']}"


def _frames_label(frames) -> str:
    return "all" if frames is None else f"{frames[0]}:{'' if frames[1] is None else frames[1]}"


def swap_table(reports: list[dict]) -> str:
    """Markdown, one row per (policy, frame window) of chunk-diagnostics reports with an
    instruction swap: translation-channel means (normalized units) of the demos' spread about
    their batch mean, the sibling mean's error with the true and the swapped instruction, and
    the swap's shift of the sibling mean (absolute and over the spread), mean ± sample std
    over the reports."""
    rows: dict[tuple, list[dict]] = {}
    for r in reports:
        if r.get("instruction_swap"):
            rows.setdefault((method_name(r), _frames_label(r.get("frames"))), []).append(r)

    def cell(values):
        values = np.asarray(list(values), np.float64)
        sd = f" ± {values.std(ddof=1):.3f}" if len(values) > 1 else ""
        return f"{values.mean():.3f}{sd}"

    def channel_mean(values):  # None (undefined ratio) never occurs on the translations
        return float(np.mean(values[TRANSLATION]))

    head = ["policy", "frames", "runs", "conditions", "demo spread (unconditional)", "error, true instruction",
            "error, swapped", "swap shift", "swap shift / spread"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    def order(item):  # by policy, then "all" before the windows in their order of episode time
        (name, _), group = item
        frames = group[0].get("frames")
        return name, (-1, -1) if frames is None else (frames[0], np.inf if frames[1] is None else frames[1])

    for (name, label), group in sorted(rows.items(), key=order):
        swaps = [g["instruction_swap"] for g in group]
        cells = [cell(channel_mean(g["unconditional"]) for g in group),
                 cell(channel_mean(w["error_true"]) for w in swaps), cell(channel_mean(w["error_swapped"]) for w in swaps),
                 cell(channel_mean(w["shift"]) for w in swaps), cell(channel_mean(w["effect"]) for w in swaps)]
        lines.append(f"| {name} | {label} | {len(group)} | "
                     f"{sum(w['conditions'] for w in swaps)} | {' | '.join(cells)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", help="a driftjax run directory")
    ap.add_argument("--table", metavar="DIR",
                    help="instead of diagnosing: tabulate the instruction swap of every report under DIR")
    ap.add_argument("--data", default=None, help="dataset (default: the run's training data)")
    ap.add_argument("--batch", type=int, default=64, help="conditions")
    ap.add_argument("--siblings", type=int, default=16, help="chunks generated per condition")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-steps", type=int, default=None, help="sampling steps (default: the policy's own)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                    help="compute dtype (default: the run's own)")
    ap.add_argument("--frames", default=None, metavar="START:STOP",
                    help="draw the conditions from frames with index in [START, STOP) of their episode (default: all)")
    ap.add_argument("--out", default=None, help="output JSON (default RUN/diagnostics/chunk_diagnostics.json)")
    args = ap.parse_args(argv)
    if args.table:
        reports = [json.loads(p.read_text()) for p in sorted(pathlib.Path(args.table).rglob("*.json"))]
        reports = [r for r in reports if r.get("instruction_swap") and "sibling_mean_error" in r]
        older = [r for r in reports if "shift" not in r["instruction_swap"]]
        if older:  # written before the swap's absolute shift was recorded: rerun them to include them
            print(f"skipped {len(older)} report(s) without the swap's shift: " + ", ".join(r["checkpoint"] for r in older))
            reports = [r for r in reports if "shift" in r["instruction_swap"]]
        if not reports:
            ap.error(f"--table {args.table}: no chunk-diagnostics report with an instruction swap under it")
        text = swap_table(reports)
        (pathlib.Path(args.table) / "chunk_diagnostics.md").write_text(text + "\n")
        print(text)
        return 0
    if not args.checkpoint:
        ap.error("--checkpoint is required (or --table DIR)")
    try:
        frames = None if args.frames is None else parse_frames(args.frames)
    except ValueError as e:
        ap.error(str(e))
    if args.batch < 2 or args.siblings < 1:
        ap.error("--batch must be >= 2 and --siblings >= 1")
    if args.num_steps is not None and args.num_steps < 1:
        ap.error("--num-steps must be >= 1")
    from driftjax.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    run = pathlib.Path(args.checkpoint)
    out = pathlib.Path(args.out or run / "diagnostics" / "chunk_diagnostics.json")
    if out.is_dir():  # fail now, not after the diagnosis
        ap.error(f"--out {out}: is a directory; name the JSON file to write")
    try:
        result = diagnose(run, pathlib.Path(args.data) if args.data else None, args.batch, args.siblings, args.seed,
                          num_steps=args.num_steps, dtype=args.dtype, frames=frames)
    except FrameWindowError as e:
        ap.error(str(e))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    where = "" if frames is None else f", frames {args.frames}"
    print(f"{result['method']} {result['geometry'] or ''} step {result['step']}, {result['num_steps']} step(s), "
          f"{result['dtype']} ({args.batch} conditions x {args.siblings} siblings{where}, normalized units)")
    print(format_table(result))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
