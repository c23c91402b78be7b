"""Training: ``python -m driftjax.train --config tabletop.py [--config.key=value ...] [--resume]``.

Reads top to bottom: resolve the config, build the mesh, the data, the model and the
optimizer, restore or initialize the state, then run one jitted, sharded train step per
batch with logging and checkpoints. The same code runs on 1 CPU, 1 GPU, many GPUs or many
hosts (see `driftjax.sharding`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import os
import pathlib
import sys
import tempfile
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from driftjax import checkpoint as ckpt_lib
from driftjax import configlib, inputs, models, objectives, sharding
from driftjax.compile_cache import CacheWrites, enable_compilation_cache, persistent_cache_hits
from driftjax.data import DataLoader, LeRobotDataset, NormStats, save_norm_stats
from driftjax.data.lerobot import source_of


class TrainingError(RuntimeError):
    """The run cannot start or continue (bad config, non-finite loss, ...)."""


# --------------------------------------------------------------------------------------
# Config resolution.


def has_gpu() -> bool:
    return any(d.platform == "gpu" for d in jax.devices())


def model_config_from(config: ml_collections.ConfigDict) -> models.ModelConfig:
    """The `ModelConfig` a training config asks for (``auto``: small on GPU, tiny on CPU)."""
    preset = config.model.preset
    if preset == "auto":
        preset = "small" if has_gpu() else "tiny"
    overrides: dict[str, Any] = {"action_horizon": config.model.action_horizon}
    if config.model.dtype:
        overrides["dtype"] = config.model.dtype
    if config.model.max_token_len:
        overrides["max_token_len"] = config.model.max_token_len
    if config.model.image_size:
        overrides["image_size"] = config.model.image_size
    # .get: config files written before the field existed lack it.
    overrides["time_embedding"] = config.model.get("time_embedding", "") or (
        "smooth" if config.method == "meanflow" else "pi05")
    return models.get_preset(preset, **overrides)


def check_same_model(run_dir, saved_model_config: dict, model_config: models.ModelConfig) -> None:
    """Refuses to resume a run whose resolved model is not the one it was trained with. The
    config's structural keys are compared separately (`checkpoint.check_compatible`); this
    compares what they resolve to, which can differ for the same command line: the config's
    ``model.time_embedding = ""`` resolves per method, runs written before that field existed
    were trained with pi05's, and a preset's sizes could change between versions."""
    diffs = models.model_differences(saved_model_config, model_config)
    if diffs:
        # Only time_embedding resolves per method, so only it has a flag that restores it.
        hint = (f"; pass --config.model.time_embedding={diffs['time_embedding'][0]} to resume it"
                if "time_embedding" in diffs else "")
        raise TrainingError(f"{run_dir} was trained with another model than this run's (checkpoint, run): {diffs}{hint}")


def run_dir_from(config: ml_collections.ConfigDict) -> pathlib.Path:
    if config.run_dir:
        return pathlib.Path(config.run_dir)
    tag = f"{config.name}-{config.method}"
    if config.method == "drift":
        tag += f"-{config.drift.geometry}"
    return pathlib.Path("runs") / f"{tag}-s{config.seed}"


def validate(config: ml_collections.ConfigDict) -> None:
    if config.method not in models.METHODS:
        raise TrainingError(f"method must be one of {models.METHODS}, got {config.method!r}")
    if config.drift.geometry not in ("pdtd", "chunk", "step"):
        raise TrainingError(f"drift.geometry must be pdtd | chunk | step, got {config.drift.geometry!r}")
    if config.init.expert not in ("fresh", "keep"):
        raise TrainingError(f"init.expert must be fresh | keep, got {config.init.expert!r}")
    if config.model.get("time_embedding", "") not in ("", *models.TIME_EMBEDDINGS):
        raise TrainingError(f"model.time_embedding must be '' | {' | '.join(models.TIME_EMBEDDINGS)}, "
                            f"got {config.model.time_embedding!r}")
    if not config.data.path and not config.data.generate:
        raise TrainingError("data.path is empty: give a LeRobot dataset directory (or set data.generate)")
    if config.train.steps < 1 or config.train.batch_size < 1:
        raise TrainingError("train.steps and train.batch_size must be positive")


# --------------------------------------------------------------------------------------
# Optimizer and train step.


def learning_rate_schedule(config) -> optax.Schedule:
    t = config.train
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=t.lr,
        warmup_steps=min(t.warmup_steps, max(t.steps - 1, 0)),
        decay_steps=t.steps,
        end_value=t.lr * t.end_lr_ratio,
    )


def make_optimizer(config, params_shape) -> optax.GradientTransformation:
    """AdamW with warmup + cosine decay and global-norm clipping; with
    ``train.freeze_backbone`` the backbone's updates are exactly zero (Expert-only)."""
    t = config.train
    tx = optax.chain(
        optax.clip_by_global_norm(t.grad_clip),
        optax.adamw(learning_rate_schedule(config), b1=t.b1, b2=t.b2, weight_decay=t.weight_decay),
    )
    if t.freeze_backbone:
        labels = jax.tree.map(lambda b: "frozen" if b else "train", models.backbone_mask(params_shape))
        tx = optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)
    return tx


def make_train_step(loss_fn, tx, schedule, ema_decay: float):
    """(state, batch) -> (state, metrics); the per-step key is fold_in(rng, step)."""

    def train_step(state, batch):
        key = jax.random.fold_in(state["rng"], state["step"])
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"], batch, key)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, state["ema_params"], params)
        metrics = dict(metrics)
        metrics["loss"] = loss
        metrics["grad_norm"] = optax.tree_utils.tree_norm(grads)
        metrics["lr"] = schedule(state["step"])
        new_state = {
            "step": state["step"] + 1,
            "rng": state["rng"],
            "params": params,
            "ema_params": ema,
            "opt_state": opt_state,
        }
        return new_state, metrics

    return train_step


def scalar_metrics(metrics: dict) -> dict[str, float]:
    """Host floats of the scalar metrics (per-group arrays are summarised elsewhere)."""
    return {k: float(v) for k, v in metrics.items() if np.ndim(v) == 0}


# --------------------------------------------------------------------------------------
# Parameters from another checkpoint.


def is_driftjax_run(source: str) -> bool:
    """Whether ``init.from`` names a driftjax run directory (else: nothing, or openpi params)."""
    return bool(source) and (pathlib.Path(source) / "checkpoints").is_dir()


def initial_params(config, model_config, key, mesh, param_sh):
    """Fresh params, or params taken from ``init.from`` (a driftjax run or openpi params)."""
    init = jax.jit(lambda k: models.init_params(model_config, k, method=config.method), out_shardings=param_sh)
    source = config.init["from"]
    if not source:
        return init(key)
    if is_driftjax_run(source):
        params = load_run_params(pathlib.Path(source), model_config, mesh)
    else:
        try:
            from driftjax.models import pretrained  # openpi / PaliGemma checkpoints
        except ImportError as err:
            raise TrainingError(f"init.from={source} is not a driftjax run directory") from err
        params = pretrained.load_openpi_params(source, model_config, backbone_only=config.init.expert == "fresh")
    k_expert, k_convert = jax.random.split(jax.random.fold_in(key, 1))
    if config.init.expert == "fresh":
        params = models.reinit_action_expert(params, model_config, k_expert, method=config.method)
    else:
        params = models.convert_params(params, model_config, k_convert, method=config.method)
    return jax.device_put(params, param_sh)


def load_run_params(run_dir: pathlib.Path, model_config, mesh):
    """EMA params of a driftjax run's latest checkpoint, checked against ``model_config``."""
    meta = ckpt_lib.load_run_meta(run_dir)
    diffs = models.model_differences(meta["model_config"], model_config)
    if diffs:
        raise TrainingError(f"init.from={run_dir}: model differs from this run's (checkpoint, run): {diffs}")
    source_method = meta["config"]["method"]
    shapes = jax.eval_shape(lambda k: models.init_params(model_config, k, method=source_method), jax.random.key(0))
    abstract = {"params": shapes, "ema_params": shapes}
    abstract = jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
        abstract,
        sharding.tree_shardings(abstract, mesh),
    )
    checkpointer = ckpt_lib.Checkpointer(run_dir)
    try:
        restored = checkpointer.restore_params(abstract)
    finally:
        checkpointer.close()
    return restored["ema_params"]


def parent_data_warning(parent_meta: dict, data_path, norm_stats: NormStats) -> str | None:
    """Why post-training from the run whose checkpoint metadata is ``parent_meta`` may be
    wrong (a phrase that follows the run's name), or None.

    A driftjax run's weights were fitted to inputs and targets scaled by its own norm stats
    (kept in its checkpoint). A child run that normalizes with other stats (other
    demonstrations; the generated demo path's default ends in ``-s{seed}``, so a child with
    another seed makes new ones) feeds those weights differently scaled states and actions,
    and nothing else would say so. Compares every feature's q01/q99 (the quantile scaling's
    two ends).
    """
    theirs = NormStats.from_json(parent_meta["norm_stats"])
    gaps = {}
    for name in sorted(set(theirs.features) | set(norm_stats.features)):
        if name not in theirs or name not in norm_stats or theirs[name].dim != norm_stats[name].dim:
            gaps[name] = float("inf")
            continue
        a, b = theirs[name], norm_stats[name]
        gaps[name] = float(max(np.max(np.abs(a.q01 - b.q01)), np.max(np.abs(a.q99 - b.q99))))
    if max(gaps.values(), default=0.0) <= 1e-6:
        return None
    try:
        parent_config = ml_collections.ConfigDict(parent_meta["config"])
        # data.path first: a parent's config may name no model.image_size when it names a path
        parent_data = parent_config.data.path or default_demo_path(parent_config, parent_config.model.image_size)
    except (KeyError, AttributeError):
        parent_data = ""
    worst = ", ".join(f"{k} {v:.3g}" for k, v in gaps.items() if v > 1e-6)
    hint = f" To post-train on the parent's demonstrations pass --config.data.path={parent_data}." if parent_data else ""
    return (f"was normalized with other stats than this run's data {data_path} "
            f"(largest q01/q99 gap: {worst}), so its weights will see rescaled states and actions.{hint}")


# --------------------------------------------------------------------------------------
# Logging.


class MetricsLog:
    """JSONL + TensorBoard event files in the run directory (process 0 only)."""

    def __init__(self, run_dir: pathlib.Path, enabled: bool):
        self.enabled = enabled
        if not enabled:
            return
        self.jsonl = open(run_dir / "metrics.jsonl", "a")
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tensorboard"))
        except ImportError:  # optional: JSONL is always written
            self.tb = None

    def write(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.jsonl.write(json.dumps({"step": step, **values}) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.jsonl.close()
            if self.tb is not None:
                self.tb.close()


# --------------------------------------------------------------------------------------
# The run.


class _SharedWriter:
    """One LeRobot writer for several suites: the generator's close() is deferred."""

    def __init__(self, writer):
        self.writer = writer

    def add_episode(self, frames, task):
        return self.writer.add_episode(frames, task)

    def close(self):
        pass


def default_demo_path(config, image_size: int) -> str:
    """Where generated tabletop demos are cached: one directory per (suites, size, count)."""
    suites = config.data.generate_suites.replace(",", "+")
    return f"data/tabletop-{suites}-{image_size}px-{config.data.generate_episodes_per_task}demos-s{config.seed}"


def demo_path(config, image_size: int) -> pathlib.Path:
    """The dataset a run reads: ``data.path``, or the generated demos' default cache."""
    return pathlib.Path(config.data.path or default_demo_path(config, image_size))


def prepare_data(config, image_size: int):
    """Generates the MJX tabletop demonstrations into ``data.path`` if asked and absent.

    All requested suites go into one dataset, written to a temporary directory of this
    process's own and renamed when complete, so an interrupted generation never leaves a half
    dataset behind, and two runs generating the same default dataset at once (two trainings
    started side by side) never write into each other's files: the first to finish publishes
    it, the other discards its copy and uses that one. Only a run killed outright leaves its
    ``<name>.partial-<pid>-*`` directory behind; nothing reads it, and it is safe to delete.
    """
    path = demo_path(config, image_size)
    if (path / "meta" / "info.json").is_file() and config.data.generate:
        warn_if_other_demonstrator(path)
    if (path / "meta" / "info.json").is_file() or not config.data.generate:
        return path
    import shutil  # noqa: PLC0415

    from driftjax.envs import tabletop  # noqa: PLC0415 (heavy: MJX)

    suites = tabletop.SUITE_NAMES if config.data.generate_suites == "all" else tuple(config.data.generate_suites.split(","))
    backend = "mjx" if has_gpu() else "c"
    print(f"dataset {path} not found: generating {config.data.generate_episodes_per_task} demos per task "
          f"of {suites} ({backend} physics, {image_size}px) ...", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f"{path.name}.partial-{os.getpid()}-", dir=path.parent))
    try:
        _generate_demos(config, tmp, suites, image_size, backend)
        try:
            tmp.rename(path)
        except OSError:  # another run published the same dataset first
            if not (path / "meta" / "info.json").is_file():
                raise
            print(f"dataset {path} was published by another run meanwhile: using it", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def dataset_source(path) -> dict | None:
    """The source record a dataset keeps (meta/info.json's "driftjax_source": its generator
    and scripted demonstrator version), None if it keeps none (made elsewhere, or before the
    record)."""
    from driftjax.data.lerobot import read_info  # noqa: PLC0415

    return source_of(read_info(path))


def dataset_demonstrator(path) -> int | None:
    """The scripted demonstrator version a dataset records, None if it records none."""
    return (dataset_source(path) or {}).get("demonstrator")


def run_demonstrator(run_dir) -> int | None:
    """The scripted demonstrator version of the demos a run trained on: from its latest
    checkpoint's metadata (``"data_source"``, kept since session 31, so it holds after the
    dataset is gone), else from the dataset its config.json names; None where neither says."""
    run_dir = pathlib.Path(run_dir)
    try:
        meta = ckpt_lib.load_run_meta(run_dir)
    except ckpt_lib.CheckpointError:  # no checkpoint yet (or none readable): ask the dataset
        meta = {}
    if "data_source" in meta:
        return (meta["data_source"] or {}).get("demonstrator")
    if not (run_dir / "config.json").is_file():  # not a driftjax run directory (an export, ...)
        return None
    config = ml_collections.ConfigDict(json.loads((run_dir / "config.json").read_text()))
    path = demo_path(config, config.model.image_size)
    if not (path / "meta" / "info.json").is_file():
        raise TrainingError(f"{run_dir} trained on {path}, which is gone, and its checkpoints do not "
                            "record the demos' source (runs before session 31)")
    return dataset_demonstrator(path)


def warn_if_other_demonstrator(path: pathlib.Path) -> str | None:
    """Says so (and returns the warning) when the dataset at ``path``, which a run asked to
    generate there, holds another demonstrator's demos than today's: one that records an
    older version, or none (written before datasets recorded it). The run goes on with it
    (it may be meant: reproducing an older result); deleting it regenerates."""
    from driftjax.envs.expert import DEMONSTRATOR_VERSION  # noqa: PLC0415 (heavy: MJX)

    found = dataset_demonstrator(path)
    if found == DEMONSTRATOR_VERSION:
        return None
    what = f"demonstrator {found}" if found is not None else "no demonstrator version (older than version 2)"
    message = (f"warning: the dataset {path} records {what}, not today's {DEMONSTRATOR_VERSION} "
               f"(driftjax/envs/expert.py says what changed); training on it as it is. Delete it to "
               f"regenerate, or point data.path elsewhere.")
    print(message, flush=True)
    return message


# What `_generate_demos` prints once the MJX rollouts of all its suites are compiled (the
# rest of the generation then runs on the accelerator): benchmarks/paper_table.py holds its
# own compiles back until then, so they do not share the CPU with these.
GENERATION_COMPILED = "compiled the generation rollouts"
# How `_generate_demos` names each generation rollout's persistent-cache key and its parts
# ("<suite>'s generation cache key <digest>: computation 9f0d3452, ..."), which
# benchmarks/carried_programs.py reads to say why a carried program did or did not load.
KEY_LINE = "generation cache key"


def _generate_demos(config, root: pathlib.Path, suites: tuple, image_size: int, backend: str) -> None:
    """Writes the scripted demonstrations of ``suites`` into one LeRobot dataset at ``root``.

    With MJX and several suites, their rollouts compile side by side on the host, and each
    suite is generated as soon as its own rollout is compiled, while the later suites' still
    compile: the accelerator no longer waits for the slowest compile. The suites are
    generated and written in their given order, with the same programs, as before.
    """
    from driftjax.data import LeRobotWriter  # noqa: PLC0415
    from driftjax.envs import generate, tabletop  # noqa: PLC0415 (heavy: MJX)

    writer = LeRobotWriter(root, fps=tabletop.CONTROL_HZ, features=generate.features((image_size, image_size)), robot_type="panda",
                           source=generate.source())
    shared = _SharedWriter(writer)
    compiling = {}
    if backend == "mjx" and len(suites) > 1:
        print(f"compiling the generation rollouts of {len(suites)} suites side by side; each suite is generated "
              f"once its own is compiled ...", flush=True)
        t0 = time.perf_counter()
        writes = CacheWrites()
        keys = {}
        compiling = generate.start_compiling_generation(suites, image_size, cache_keys=keys)

        def report_compiled(name):  # when each is ready, against its generation's start
            written = writes.claim()  # the file its compile wrote: what gpu_session.sh carries
            where = f"cache entry {' '.join(written)}" if written else "nothing new in the persistent cache"
            print(f"\n{name}'s generation rollout compiled at {time.perf_counter() - t0:.0f} s ({where})", flush=True)
            for key in keys.get(name, []):  # what made it: set against another machine's (carried_programs.py)
                print(f"{name}'s {KEY_LINE} {key.digest}: {key.describe()}", flush=True)

        for name, future in compiling.items():
            future.add_done_callback(lambda _, name=name: report_compiled(name))

        def report_when_all_compiled():
            concurrent.futures.wait(list(compiling.values()))
            print(f"\n{GENERATION_COMPILED} of {len(suites)} suites side by side in {time.perf_counter() - t0:.0f} s",
                  flush=True)

        threading.Thread(target=report_when_all_compiled, daemon=True).start()
    for name in suites:
        compiled = compiling[name].result() if name in compiling else None
        generate.generate_suite(name, config.data.generate_episodes_per_task, str(root), image_size=image_size,
                                seed=config.seed, writer_factory=lambda _: shared, backend=backend,
                                compiled_rollout=compiled)
    writer.close()


@dataclasses.dataclass
class TrainingParts:
    """What a run needs to start: the abstract state, its shardings, init and step."""

    abstract_state: dict  # ShapeDtypeStructs with shardings
    state_shardings: dict
    init_state: Any  # () -> state, placed on the mesh
    step_fn: Any  # jitted (state, batch) -> (state, metrics)
    all_finite: Any  # jitted params -> bool


def build_training(config, model_config, mesh) -> TrainingParts:
    """Abstract state, shardings, initializer and the jitted sharded train step of a config.

    The state is ``{"step", "rng" (raw key data), "params", "ema_params", "opt_state"}``.
    """
    key = jax.random.key(config.seed)
    k_params, k_rng = jax.random.split(key)
    shapes = jax.eval_shape(lambda k: models.init_params(model_config, k, method=config.method), k_params)
    tx = make_optimizer(config, shapes)
    schedule = learning_rate_schedule(config)
    abstract_state = {
        "step": jax.ShapeDtypeStruct((), jnp.int32),
        "rng": jax.eval_shape(lambda: jax.random.key_data(k_rng)),
        "params": shapes,
        "ema_params": shapes,
        "opt_state": jax.eval_shape(tx.init, shapes),
    }
    state_sh = sharding.tree_shardings(abstract_state, mesh, config.train.min_shard_size)
    abstract_state = jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), abstract_state, state_sh
    )

    def init_state():
        params = initial_params(config, model_config, k_params, mesh, state_sh["params"])
        state = {
            "step": jnp.zeros((), jnp.int32),
            # A fresh buffer: the step donates its state, which must never free k_rng itself.
            "rng": jnp.copy(jax.random.key_data(k_rng)),
            "params": params,
            "ema_params": jax.tree.map(jnp.copy, params),
            "opt_state": jax.jit(tx.init, out_shardings=state_sh["opt_state"])(params),
        }
        return jax.device_put(state, state_sh)

    loss_fn = objectives.make_loss(
        config.method,
        model_config,
        geometry=config.drift.geometry,
        num_siblings=config.drift.num_siblings,
        temperatures=tuple(config.drift.temperatures),
        equalize_gradient=config.drift.equalize_gradient,
        freeze_backbone=config.train.freeze_backbone,
    )
    train_step = make_train_step(loss_fn, tx, schedule, config.train.ema_decay)

    def step_with_raw_rng(state, batch):
        state = dict(state, rng=jax.random.wrap_key_data(state["rng"]))
        new_state, metrics = train_step(state, batch)
        return dict(new_state, rng=jax.random.key_data(new_state["rng"])), metrics

    step_fn = jax.jit(
        step_with_raw_rng,
        in_shardings=(state_sh, sharding.batch_sharding(mesh)),
        out_shardings=(state_sh, sharding.replicated(mesh)),
        donate_argnums=(0,),
    )
    all_finite = jax.jit(
        lambda p: jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(p)]))
    )
    return TrainingParts(abstract_state, state_sh, init_state, step_fn, all_finite)


def training_mesh(config):
    """The (data, fsdp) mesh over every device, checked against the global batch size."""
    mesh = sharding.make_mesh(config.train.fsdp)
    if config.train.batch_size % mesh.size:
        raise TrainingError(f"train.batch_size={config.train.batch_size} must divide over {mesh.size} devices")
    return mesh


def abstract_batch(model_config, batch_size: int, mesh, tokenizer=None) -> dict:
    """The train step's global batch as ShapeDtypeStructs (with its sharding), made the way
    `train` makes a real one (`inputs.model_batch` of a loader batch), so a step compiled
    for it is the very program `train` runs. Shapes: obs images (B, num_cameras, S, S, 3)
    float32, tokens (B, max_token_len); actions (B, H, action_dim); B = ``batch_size``."""
    b, h, s, cams, dim = (batch_size, model_config.action_horizon, model_config.image_size,
                          model_config.num_cameras, model_config.action_dim)
    loader_batch = {  # the loader's layout (docs/data.md); only shapes and dtypes matter
        "images": np.zeros((b, cams, s, s, 3), np.uint8), "image_mask": np.ones((b, cams), bool),
        "state": np.zeros((b, dim), np.float32), "state_mask": np.zeros((b, dim), bool),
        "actions": np.zeros((b, h, dim), np.float32), "dim_mask": np.ones((b, dim), bool),
        "step_mask": np.ones((b, h), bool), "prompt": [""] * b,
    }
    batch = inputs.model_batch(loader_batch, model_config, tokenizer)
    batch_sh = sharding.batch_sharding(mesh)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=batch_sh), batch)


def precompile(config: ml_collections.ConfigDict) -> float:
    """Compiles a config's train step from shapes alone, into the persistent compilation
    cache (turned on here if it is not), and returns the seconds it took.

    Needs no data and no checkpoint, so it can run beside the demo dataset's generation: a
    later `train(config)` on this machine then finds its step in the cache instead of
    compiling it (`small` at 64 px on an H100: 54 s cold, then a 3-s first step;
    benchmarks/compile_ahead.py). The program holds the step count (the learning-rate
    schedule), not the seed. Raises `TrainingError` for a config `train` would refuse.
    """
    enable_compilation_cache()
    validate(config)
    model_config = model_config_from(config)
    mesh = training_mesh(config)
    tokenizer = models.tokenizer.get_tokenizer(config.data.tokenizer, config.data.tokenizer_path or None)
    parts = build_training(config, model_config, mesh)
    t0 = time.perf_counter()
    parts.step_fn.lower(parts.abstract_state, abstract_batch(model_config, config.train.batch_size, mesh,
                                                             tokenizer)).compile()
    return time.perf_counter() - t0


def train(config: ml_collections.ConfigDict, *, resume: bool = False) -> dict:
    """Runs (or resumes) a training run; returns a summary dict (final step, metrics, run_dir)."""
    validate(config)
    sharding.maybe_initialize_distributed()
    is_main = jax.process_index() == 0
    run_dir = run_dir_from(config)
    checkpointer = ckpt_lib.Checkpointer(
        run_dir, keep_last=config.train.keep_last, keep_every=config.train.keep_every or None
    )
    latest = checkpointer.latest_step()
    if latest is not None and not resume:
        raise TrainingError(
            f"{run_dir} already holds checkpoints (latest step {latest}); pass --resume to continue "
            "it or set --config.run_dir to start a new run"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    model_config = model_config_from(config)
    config_json = ckpt_lib.config_to_json(config)
    mesh = training_mesh(config)

    meta = None
    if latest is not None:
        meta = checkpointer.read_meta(latest)
        ckpt_lib.check_compatible(meta["config"], config_json)
        check_same_model(run_dir, meta["model_config"], model_config)
    t_setup = time.perf_counter()
    data_path = prepare_data(config, model_config.image_size)
    dataset = LeRobotDataset(data_path)
    data_source = source_of(dataset.info)  # as read by the dataset: no second read of info.json
    norm_stats = NormStats.from_json(meta["norm_stats"]) if meta else None
    loader = DataLoader(
        dataset,
        batch_size=config.train.batch_size,
        horizon=model_config.action_horizon,
        seed=config.seed,
        image_size=model_config.image_size,
        norm_stats=norm_stats,
        feature_map=None if config.data.feature_map == "auto" else config.data.feature_map,
        prefetch=config.data.prefetch,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
    )
    norm_stats = loader.norm_stats
    parent = config.init["from"]
    if is_main and meta is None and is_driftjax_run(parent):
        if warning := parent_data_warning(ckpt_lib.load_run_meta(parent), data_path, norm_stats):
            print(f"warning: init.from={parent} {warning}", file=sys.stderr, flush=True)
    if meta:
        loader.load_state_dict(meta["data_position"])
    tokenizer = models.tokenizer.get_tokenizer(config.data.tokenizer, config.data.tokenizer_path or None)

    parts = build_training(config, model_config, mesh)
    step_fn = parts.step_fn
    if meta is not None:
        state, _ = checkpointer.restore(parts.abstract_state, latest)
        start_step = int(state["step"])
        print(f"resumed {run_dir} at step {start_step}", flush=True)
    else:
        state = parts.init_state()
        start_step = 0
        if is_main:
            (run_dir / "config.json").write_text(json.dumps(config_json, indent=2))
            save_norm_stats(norm_stats, run_dir / "norm_stats.json")
    if is_main:
        print(f"{data_path}: {dataset.num_episodes} episodes, {dataset.num_frames} frames; {model_config.name} "
              f"state ready in {time.perf_counter() - t_setup:.0f} s", flush=True)

    def save(step: int) -> None:
        meta_out = {
            "config": config_json,
            "step": step,
            "data_position": loader.state_dict(),
            "norm_stats": norm_stats.to_json(),
            "model_config": dataclasses.asdict(model_config),
            "method": config.method,
            "cameras": list(loader.feature_map.cameras),
            "num_cameras": loader.num_cameras,
            "data_source": data_source,  # which generator and demonstrator made the demos
        }
        checkpointer.save(step, state, meta_out)

    log = MetricsLog(run_dir, is_main)
    total = config.train.steps
    progress = None
    if is_main and config.train.progress:
        from tqdm import tqdm

        progress = tqdm(total=total, initial=start_step, desc=f"train {config.method}", dynamic_ncols=True)
    pending: list[tuple[int, Any]] = []  # (step, device loss) not yet checked for finiteness
    last_good = latest
    t_last, steps_since = time.perf_counter(), 0
    iterator = iter(loader)
    hits_before = persistent_cache_hits()  # the first step's program loaded, not compiled, if this grows
    summary: dict[str, Any] = {"run_dir": str(run_dir), "start_step": start_step}
    last_metrics: dict[str, float] = {}

    def check_finite() -> None:
        for s, loss in pending:
            if not math.isfinite(float(loss)):
                raise TrainingError(
                    f"non-finite loss {float(loss)} at step {s}; stopping. The last good checkpoint "
                    f"is step {last_good} in {checkpointer.directory}"
                )
        pending.clear()

    try:
        for step in range(start_step, total):
            batch = inputs.model_batch(next(iterator), model_config, tokenizer)
            batch = sharding.global_batch_from_local(batch, mesh)
            state, metrics = step_fn(state, batch)
            if step == start_step and is_main:
                jax.block_until_ready(metrics["loss"])  # once: the first step includes the compile
                cached = ", its program from the persistent cache" if persistent_cache_hits() > hits_before else ""
                print(f"first step (compile included) in {time.perf_counter() - t_last:.0f} s{cached}", flush=True)
            pending.append((step + 1, metrics["loss"]))
            steps_since += 1
            done = step + 1
            if done % config.train.log_every == 0 or done == total:
                check_finite()
                now = time.perf_counter()
                values = scalar_metrics(metrics)
                values["steps_per_s"] = steps_since / max(now - t_last, 1e-9)
                t_last, steps_since = now, 0
                log.write(done, values)
                last_metrics = values
                if progress is not None:
                    energy = next((v for k, v in values.items() if k.startswith("drift_energy")), None)
                    post = {"loss": f"{values['loss']:.4g}", "lr": f"{values['lr']:.2e}", "it/s": f"{values['steps_per_s']:.2f}"}
                    if energy is not None:
                        post["energy"] = f"{energy:.3g}"
                    progress.set_postfix(post, refresh=False)
                elif is_main:  # no bar (logs, batch jobs): one line per log interval instead
                    print(f"step {done}/{total} loss {values['loss']:.4g} lr {values['lr']:.2e} "
                          f"{values['steps_per_s']:.2f} steps/s", flush=True)
            if progress is not None:
                progress.update(1)
            if done % config.train.save_every == 0 or done == total:
                check_finite()
                if not bool(parts.all_finite(state["params"])):
                    raise TrainingError(
                        f"non-finite parameters after step {done}; stopping. The last good "
                        f"checkpoint is step {last_good} in {checkpointer.directory}"
                    )
                save(done)
                last_good = done
    finally:
        if progress is not None:
            progress.close()
        loader.close()
        checkpointer.close()
        log.close()
    summary.update({"final_step": total, "metrics": last_metrics})
    if config.eval.enabled and is_main:
        from driftjax import evaluate  # MJX evaluation (heavy import)

        summary["eval"] = evaluate.evaluate_run(
            run_dir,
            suites=config.eval.suites,
            episodes_per_task=config.eval.episodes_per_task,
            replan_steps=config.eval.replan_steps,
            num_steps=config.eval.num_steps if config.method == "flow" else None,
            use_ema=config.eval.use_ema,
            seed=config.seed,
        )
    return summary


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    enable_compilation_cache()
    try:
        config, rest = configlib.parse_config_args(argv)
    except configlib.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    resume = "--resume" in rest
    unknown = [a for a in rest if a != "--resume"]
    if unknown:
        print(f"error: unknown arguments {unknown} (use --config.<key>=<value> or --resume)", file=sys.stderr)
        return 2
    try:
        summary = train(config, resume=resume)
    except (TrainingError, ckpt_lib.CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in summary.items() if k != "eval"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
