"""Pretrained weights from disk: openpi pi0.5 checkpoints and PaliGemma ``.npz`` files.

Two sources, one entry point (:func:`load_openpi_params`, dispatching on the file type):

* an openpi params checkpoint: the orbax PyTree directory openpi releases and writes at
  ``<checkpoint>/params`` (item ``{"params": pure_dict}``; training-style checkpoints carry
  nnx's ``/value`` suffix on every leaf), e.g. ``gs://openpi-assets/checkpoints/pi05_base/params``
  copied locally;
* a PaliGemma checkpoint in big_vision's ``.npz`` layout (``params/img/...``,
  ``params/llm/...``), e.g. ``paligemma-3b-pt-224.npz``: the backbone only.

Every leaf is mapped and checked by ``interop`` (names, shapes, float dtype); anything that
does not match raises ``interop.MappingError`` naming each leaf. :func:`save_openpi_params`
writes driftjax params back in openpi's layout. Nothing here downloads: paths are local.
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from typing import Iterable, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from driftjax.models import interop
from driftjax.models.config import ModelConfig
from driftjax.models.interop import params_from_openpi

_NPZ_SUFFIXES = (".npz",)


def _params_dir(path: pathlib.Path) -> pathlib.Path:
    """``<checkpoint>`` or ``<checkpoint>/params`` -> the orbax directory holding params."""
    if (path / "params").is_dir() and not (path / "_METADATA").exists():
        return path / "params"
    return path


def _local(path) -> pathlib.Path:
    text = os.fspath(path)
    if "://" in text:
        raise ValueError(
            f"{text}: driftjax reads local paths only (nothing is downloaded); copy it first, e.g. "
            f"`gsutil -m cp -r {text} /ckpt/` (see docs/pretrained.md)"
        )
    return pathlib.Path(text).expanduser().resolve()


def is_paligemma_file(path) -> bool:
    """True for a big_vision ``.npz`` (a zip of ``.npy`` arrays) rather than an orbax directory."""
    path = pathlib.Path(path)
    return path.is_file() and (path.suffix in _NPZ_SUFFIXES or zipfile.is_zipfile(path))


# ---------------------------------------------------------------------------------------------
# openpi (orbax).


def restore_openpi_tree(path) -> dict:
    """The raw nested dict of numpy arrays stored in an openpi params checkpoint (as stored:
    wrapper, ``/value`` suffixes and dtypes untouched)."""
    import orbax.checkpoint as ocp  # noqa: PLC0415 (heavy import, only needed here)

    path = _params_dir(_local(path))
    if not path.is_dir():
        raise FileNotFoundError(f"no openpi checkpoint at {path} (expected an orbax directory, e.g. <ckpt>/params)")
    if not (path / "_METADATA").exists():
        raise FileNotFoundError(
            f"{path} is not an orbax PyTree checkpoint (no _METADATA); pass <ckpt> or <ckpt>/params of an "
            "openpi checkpoint, a driftjax run directory, or a PaliGemma .npz"
        )
    with ocp.PyTreeCheckpointer() as ckptr:
        meta = ckptr.metadata(path)
        item = getattr(meta, "item_metadata", meta)
        item = getattr(item, "tree", item)
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
        return ckptr.restore(path, ocp.args.PyTreeRestore(item=item, restore_args=restore_args))


def save_openpi_params(
    params: Mapping,
    path,
    config: Optional[ModelConfig] = None,
    *,
    method: str = "flow",
    extras: str = "keep",
    overwrite: bool = False,
) -> pathlib.Path:
    """Writes driftjax params as an openpi params checkpoint: an orbax PyTree at ``path``
    (conventionally ``<checkpoint>/params``) holding ``{"params": pure_dict}`` of float32
    numpy arrays with openpi's names, readable by openpi's ``restore_params`` and by
    :func:`load_openpi_params`. ``config``/``method``/``extras`` as in
    ``interop.params_to_openpi``. Returns the directory written."""
    import orbax.checkpoint as ocp  # noqa: PLC0415

    path = _local(path)
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    tree = interop.params_to_openpi(params, config, method=method, extras=extras, nested=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(path, args=ocp.args.PyTreeSave({"params": tree}), force=overwrite)
    return path


# ---------------------------------------------------------------------------------------------
# PaliGemma (big_vision npz).


def _recover_dtype(a: np.ndarray) -> np.ndarray:
    # np.save writes bfloat16 as 2-byte void ("|V2"): big_vision's *.bf16.npz files.
    if a.dtype.kind == "V" and a.dtype.itemsize == 2:
        return a.view(jnp.bfloat16)
    return a


def read_paligemma_npz(path) -> dict:
    """{key: numpy array} of a big_vision ``.npz`` (keys as stored, e.g. ``params/img/...``)."""
    path = _local(path)
    if not path.is_file():
        raise FileNotFoundError(f"no PaliGemma checkpoint at {path} (expected a big_vision .npz file)")
    with np.load(path, allow_pickle=False) as z:
        return {k: _recover_dtype(z[k]) for k in z.files}


def load_paligemma_params(path, config: ModelConfig, *, ignore: Iterable[str] = ()) -> dict:
    """PaliGemma ``.npz`` -> driftjax backbone params (``PaliGemma/img``, ``PaliGemma/llm``
    without the ``_1`` expert; float32). Follow with ``reinit_action_expert`` for a full tree.
    ``ignore``: fnmatch patterns of npz keys (without ``params/``) to skip explicitly."""
    return interop.params_from_paligemma(read_paligemma_npz(path), config, ignore=ignore)


# ---------------------------------------------------------------------------------------------
# Entry point.


def load_openpi_params(path, config: ModelConfig, *, backbone_only: bool = False, method: str = "flow",
                       ignore: Iterable[str] = ()) -> dict:
    """Pretrained weights on local disk -> driftjax params (float32 numpy leaves).

    Args:
      path: an openpi checkpoint (``<checkpoint>`` or ``<checkpoint>/params``, orbax; released
        or training-style) or a PaliGemma ``.npz`` file (dispatched on the file type).
      config: the matching ModelConfig (``get_preset("pi05")``); every leaf's name and shape
        is checked against ``interop.leaf_table(config)``.
      backbone_only: keep only the backbone (``vision`` + ``llm``): DriftingVLA's recipe,
        ``reinit_action_expert`` then adds a fresh expert, projections and time MLPs. Must be
        True for a PaliGemma file, which has no expert.
      method: expected head extras when loading everything from a driftjax export (see
        ``interop.params_from_openpi``); openpi checkpoints are ``flow``.
      ignore: fnmatch patterns of checkpoint leaf paths to skip explicitly.

    Raises:
      interop.MappingError: on any missing, unexpected, mis-shaped or non-float leaf.
      FileNotFoundError / ValueError: on a missing path, a URL, or a PaliGemma file with
        ``backbone_only=False``.
    """
    local = _local(path)
    if local.suffix in _NPZ_SUFFIXES and not local.exists():
        raise FileNotFoundError(f"no PaliGemma checkpoint at {local}")
    if is_paligemma_file(local):
        if not backbone_only:
            raise ValueError(
                f"{local} is a PaliGemma checkpoint: it holds the backbone only, no action expert; load it "
                "with backbone_only=True (train: --config.init.expert=fresh)"
            )
        return load_paligemma_params(local, config, ignore=ignore)
    return params_from_openpi(restore_openpi_tree(local), config, backbone_only=backbone_only, method=method,
                              ignore=ignore)


load_pretrained = load_openpi_params  # the same dispatcher under a source-neutral name
