"""Helpers shared by the objectives: valid-coordinate masks, backbone freezing, batch checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.models import policy
from driftjax.models.config import ModelConfig


def check_batch(config: ModelConfig, batch: dict):
    """Validates the training batch dict {"obs", "actions", "dim_mask", "step_mask"}."""
    for k in ("obs", "actions"):
        if k not in batch:
            raise KeyError(f"batch needs {k!r}; got keys {sorted(batch)}")
    a = batch["actions"]
    b = batch["obs"].batch_size
    want = (b, config.action_horizon, config.action_dim)
    if tuple(a.shape) != want:
        raise ValueError(f"batch['actions'] has shape {tuple(a.shape)}, expected {want} (B, H, A padded)")
    for k, shape in (("dim_mask", (b, config.action_dim)), ("step_mask", (b, config.action_horizon))):
        m = batch.get(k)
        if m is not None and tuple(m.shape) != shape:
            raise ValueError(f"batch[{k!r}] has shape {tuple(m.shape)}, expected {shape}")


def coord_mask(batch: dict, shape) -> jax.Array:
    """(B, H, A) float32 mask of valid coordinates: valid dim AND valid step."""
    b, h, a = shape
    dim_mask = batch.get("dim_mask")
    step_mask = batch.get("step_mask")
    dm = jnp.ones((b, a), bool) if dim_mask is None else dim_mask.astype(bool)
    sm = jnp.ones((b, h), bool) if step_mask is None else step_mask.astype(bool)
    return (dm[:, None, :] & sm[:, :, None]).astype(jnp.float32)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x over mask (same shape); 0 when the mask is empty."""
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def per_sample_sum(x: jax.Array, mask: jax.Array) -> jax.Array:
    """(B, ...) -> (B,) masked sum over all but the batch axis."""
    return jnp.sum((x * mask).reshape(x.shape[0], -1), axis=-1)


def freeze_backbone(params: dict) -> dict:
    """stop_gradient on every backbone leaf: its gradient becomes exactly zero (the paper's
    Expert-only ablation). Pair with an optimizer mask so weight decay leaves it alone too."""
    return jax.tree_util.tree_map_with_path(
        lambda p, x: jax.lax.stop_gradient(x) if policy.is_backbone_path(p) else x, params
    )


def scalar_metrics(metrics: dict) -> dict:
    """Keeps scalar entries (the trainer logs scalars)."""
    return {k: v for k, v in metrics.items() if jnp.ndim(v) == 0}
