"""Training checkpoints with orbax: arrays, plus the JSON that makes a run resumable.

A checkpoint holds three items:

* ``params``: ``{"params", "ema_params"}`` - restorable alone, e.g. to initialise another
  run from this one (``init.from``) or to serve it;
* ``train_state``: ``{"step", "rng", "opt_state"}``;
* ``meta``: JSON - the resolved config, the data loader position, the normalization stats
  and the model preset, so inference and resumption need nothing but the run directory.

Retention: the newest ``keep_last`` checkpoints plus every step divisible by
``keep_every`` (orbax's ``max_to_keep`` / ``keep_period``). orbax writes each step to a
temporary directory and renames it when complete, so a run killed mid-save leaves the
previous checkpoint intact.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import orbax.checkpoint as ocp

# Config keys whose change makes a checkpoint incompatible with the run (shapes or meaning).
STRUCTURAL_KEYS = (
    "model.preset",
    "model.action_horizon",
    "model.max_token_len",
    "model.image_size",
    "method",
)
ITEMS = ("params", "train_state", "meta")
PARAM_KEYS = ("params", "ema_params")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupted or from an incompatible config."""


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


class Checkpointer:
    """Saves and restores a run's checkpoints under ``<run_dir>/checkpoints``."""

    def __init__(self, run_dir, *, keep_last: int = 3, keep_every: int | None = None):
        self.directory = pathlib.Path(run_dir).resolve() / "checkpoints"
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep_last, keep_period=keep_every, create=True
        )
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_names=ITEMS
        )

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state: dict, meta: dict) -> None:
        """Starts an (asynchronous) save of ``state`` and ``meta`` at ``step``."""
        params, rest = _split(state)
        self._manager.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(params),
                train_state=ocp.args.StandardSave(rest),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,
        )

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def read_meta(self, step: int | None = None) -> dict:
        step = self._resolve_step(step)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as err:  # orbax raises many types for a damaged directory
            raise CheckpointError(f"cannot read metadata of {self.directory}/{step}: {err}") from err
        return restored["meta"]

    def restore(self, abstract_state: dict, step: int | None = None) -> tuple[dict, dict]:
        """Restores ``(state, meta)``; ``abstract_state`` gives structure, dtypes and shardings.

        Raises:
          CheckpointError: no checkpoint, a damaged one, or a tree that does not match.
        """
        step = self._resolve_step(step)
        params, rest = _split(abstract_state)
        restored = self._restore(
            step,
            params=ocp.args.StandardRestore(params),
            train_state=ocp.args.StandardRestore(rest),
            meta=ocp.args.JsonRestore(),
        )
        return {**restored["params"], **restored["train_state"]}, restored["meta"]

    def restore_params(self, abstract_params: dict, step: int | None = None) -> dict:
        """Restores only ``{"params", "ema_params"}`` (shapes/shardings from the abstract tree)."""
        step = self._resolve_step(step)
        return self._restore(step, params=ocp.args.StandardRestore(abstract_params))["params"]

    def _restore(self, step: int, **items):
        try:
            return self._manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as err:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} cannot be restored into this run's state "
                f"(damaged, or written by a different model/optimizer config): "
                f"{type(err).__name__}: {err}"
            ) from err

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def _resolve_step(self, step: int | None) -> int:
        steps = self.all_steps()
        if step is None:
            if not steps:
                raise CheckpointError(f"no checkpoint in {self.directory}")
            return max(steps)
        if step not in steps:
            raise CheckpointError(f"no checkpoint at step {step} in {self.directory}; have {steps}")
        return step


def _split(state: dict) -> tuple[dict, dict]:
    params = {k: state[k] for k in PARAM_KEYS}
    rest = {k: v for k, v in state.items() if k not in PARAM_KEYS}
    return params, rest


def check_compatible(saved_config: dict, config: dict) -> None:
    """Raises CheckpointError if the structural parts of two configs differ."""
    saved, current = _flatten(saved_config), _flatten(config)
    diffs = [
        f"{key}: checkpoint {saved.get(key)!r} vs run {current.get(key)!r}"
        for key in sorted(set(saved) | set(current))
        if any(key == s or key.startswith(s + ".") for s in STRUCTURAL_KEYS)
        and saved.get(key) != current.get(key)
    ]
    if diffs:
        raise CheckpointError("checkpoint was written by a different config: " + "; ".join(diffs))


def load_run_meta(run_dir, step: int | None = None) -> dict:
    """The JSON metadata of a run's latest (or given) checkpoint, without restoring arrays."""
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "checkpoints").is_dir():
        raise CheckpointError(f"{run_dir} is not a driftjax run directory (no checkpoints/)")
    ckpt = Checkpointer(run_dir)
    try:
        return ckpt.read_meta(step)
    finally:
        ckpt.close()


def config_to_json(config) -> dict:
    """A ConfigDict (or dict) as plain JSON-compatible dict (tuples become lists)."""
    d = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    return json.loads(json.dumps(d, default=list))

