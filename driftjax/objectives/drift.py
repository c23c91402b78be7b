"""DriftingVLA's objective: G one-pass sibling chunks per condition, scored by PDTD.

The prefix is encoded once per condition and shared by the G siblings (paper Eq. 21); the
drifting loss (``driftjax.drifting.pdtd_loss``, any geometry) builds detached targets, so
gradients reach the expert and the backbone through the generated chunks only.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from driftjax.drifting import DEFAULT_TEMPERATURES, pdtd_loss
from driftjax.models import policy
from driftjax.models.config import ModelConfig
from driftjax.objectives import common


def drift_loss(
    params: dict,
    config: ModelConfig,
    batch: dict,
    key: jax.Array,
    *,
    geometry: str = "pdtd",
    num_siblings: int = 8,
    temperatures: Sequence[float] = DEFAULT_TEMPERATURES,
    equalize_gradient: bool = False,
):
    actions = batch["actions"].astype(jnp.float32)
    b, h, a = actions.shape
    cache = policy.encode_prefix(params, config, batch["obs"])
    noise = jax.random.normal(key, (b, num_siblings, h, a))
    generated = policy.generate_siblings(params, config, cache, noise)
    loss, metrics = pdtd_loss(
        generated, actions, batch.get("dim_mask"), batch.get("step_mask"), geometry=geometry, temperatures=temperatures,
        equalize_gradient=equalize_gradient,
    )
    mask = common.coord_mask(batch, actions.shape)
    sq = jnp.square(jax.lax.stop_gradient(generated) - actions[:, None])
    metrics = common.scalar_metrics(metrics)
    # Diagnostics (no gradient): distance of siblings to the demo, spread among siblings.
    metrics["sibling_mse"] = common.masked_mean(sq, jnp.broadcast_to(mask[:, None], sq.shape))
    metrics["sibling_std"] = common.masked_mean(jnp.std(jax.lax.stop_gradient(generated), axis=1), mask)
    metrics["drift_loss"] = loss
    return loss, metrics
