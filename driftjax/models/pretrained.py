"""Loading openpi pi0.5 checkpoints (orbax, openpi's released layout) into driftjax params.

openpi stores ``<checkpoint>/params/`` as an orbax PyTree checkpoint of
``{"params": pure_dict}`` whose tree is exactly driftjax's (see docs/model.md), so loading is
a restore to numpy followed by ``interop.params_from_openpi`` (wrapper stripping and a full
shape check against the config). Nothing is downloaded: pass a local directory.
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np

from driftjax.models.config import ModelConfig
from driftjax.models.interop import params_from_openpi


def _params_dir(path: pathlib.Path) -> pathlib.Path:
    if (path / "params").is_dir() and not (path / "_METADATA").exists():
        return path / "params"
    return path


def restore_openpi_tree(path) -> dict:
    """The raw nested dict of numpy arrays stored in an openpi params checkpoint."""
    import orbax.checkpoint as ocp  # noqa: PLC0415 (heavy import, only needed here)

    path = _params_dir(pathlib.Path(path).expanduser().resolve())
    if not path.is_dir():
        raise FileNotFoundError(f"no openpi checkpoint at {path} (expected an orbax directory, e.g. <ckpt>/params)")
    with ocp.PyTreeCheckpointer() as ckptr:
        meta = ckptr.metadata(path)
        item = getattr(meta, "item_metadata", meta)
        item = getattr(item, "tree", item)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
        return ckptr.restore(path, ocp.args.PyTreeRestore(item=item, restore_args=restore_args))


def load_openpi_params(path, config: ModelConfig, *, backbone_only: bool = False) -> dict:
    """openpi pi0.5 checkpoint directory -> driftjax params (float32 numpy leaves).

    Args:
      path: ``<checkpoint>`` or ``<checkpoint>/params`` (local).
      config: the matching ModelConfig (e.g. ``get_preset("pi05")``); every leaf's shape is
        checked against it.
      backbone_only: keep only the backbone (VLM) leaves, for DriftingVLA's recipe
        (``reinit_action_expert`` then adds a fresh expert).
    """
    return params_from_openpi(restore_openpi_tree(path), config, backbone_only=backbone_only)
