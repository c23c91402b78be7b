"""Minimal openpi <-> driftjax parameter-name mapping.

driftjax's params tree *is* openpi's pi0.5 tree (same names, same layouts, layer axis first),
so the mapping is structural: flatten/unflatten on '/', strip the ``/value`` suffix of raw
nnx states and an outer ``{"params": ...}`` wrapper, check every leaf's shape. Reading orbax
checkpoints from disk lives in the checkpoint/pretrained loader, which calls this.
"""

from __future__ import annotations

from typing import Mapping, Optional

import jax
import numpy as np

from driftjax.models.config import ModelConfig


def flatten(tree: Mapping, sep: str = "/") -> dict:
    """Nested dict -> {'a/b/c': leaf}."""
    out = {}

    def rec(t, prefix):
        for k, v in t.items():
            key = f"{prefix}{sep}{k}" if prefix else str(k)
            if isinstance(v, Mapping):
                rec(v, key)
            else:
                out[key] = v

    rec(tree, "")
    return out


def unflatten(flat: Mapping, sep: str = "/") -> dict:
    """{'a/b/c': leaf} -> nested dict."""
    out: dict = {}
    for key, v in flat.items():
        parts = key.split(sep)
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


def params_from_openpi(
    tree: Mapping, config: Optional[ModelConfig] = None, *, dtype=np.float32, backbone_only: bool = False
) -> dict:
    """openpi pi0.5 params (nested or '/'-flat, optionally ``{"params": ...}``-wrapped and
    with nnx ``/value`` suffixes) -> driftjax params (flow/drift tree).

    With ``config`` every leaf is checked against ``init_params(config, method="flow")``
    shapes; missing, unexpected or mis-shaped leaves raise a ValueError listing them.
    ``backbone_only`` keeps (and checks) only the backbone leaves, e.g. for a PaliGemma
    checkpoint or before ``reinit_action_expert``.
    """
    from driftjax.models.policy import init_params, is_backbone_path  # noqa: PLC0415 (import cycle)

    if "params" in tree and len(tree) == 1:
        tree = tree["params"]
    flat = flatten(tree) if any(isinstance(v, Mapping) for v in tree.values()) else dict(tree)
    clean = {}
    for k, v in flat.items():
        k = k[: -len("/value")] if k.endswith("/value") else k
        if backbone_only and not is_backbone_path(k):
            continue
        clean[k] = np.asarray(v, dtype) if dtype is not None else v
    if config is not None:
        want = flatten(jax.eval_shape(lambda k: init_params(config, k, method="flow"), jax.random.key(0)))
        if backbone_only:
            want = {k: v for k, v in want.items() if is_backbone_path(k)}
        missing = sorted(set(want) - set(clean))
        extra = sorted(set(clean) - set(want))
        bad = sorted(f"{k}: got {tuple(np.shape(clean[k]))}, want {tuple(want[k].shape)}"
                     for k in set(want) & set(clean) if tuple(np.shape(clean[k])) != tuple(want[k].shape))
        if missing or extra or bad:
            raise ValueError(
                f"openpi params do not match config {config.name!r}: missing={missing[:8]} "
                f"unexpected={extra[:8]} shape_mismatch={bad[:8]}"
            )
    return unflatten(clean)


def params_to_openpi(params: Mapping) -> dict:
    """driftjax params -> openpi's flat '/'-joined pure dict (numpy float32)."""
    return {k: np.asarray(v, np.float32) for k, v in flatten(params).items()}
