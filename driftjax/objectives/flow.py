"""pi0.5 flow matching.

x_t = t * noise + (1 - t) * actions with t ~ Beta(1.5, 1) * 0.999 + 0.001 (t = 1 is noise);
the network regresses the velocity target noise - actions; MSE over valid coordinates.
Noise and time are drawn exactly as openpi's ``compute_loss`` does from the same key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.models import policy
from driftjax.models.config import ModelConfig
from driftjax.objectives import common


def sample_noise_and_time(key: jax.Array, actions: jax.Array):
    """openpi's draws: split(key, 3) -> (unused, noise, time); noise (B, H, A), t (B,)."""
    _, noise_key, time_key = jax.random.split(key, 3)
    noise = jax.random.normal(noise_key, actions.shape)
    t = jax.random.beta(time_key, 1.5, 1.0, actions.shape[:1]) * 0.999 + 0.001
    return noise, t


def interpolate(noise, actions, t):
    """x_t = t * noise + (1 - t) * actions, t (B,)."""
    te = t[:, None, None]
    return te * noise + (1 - te) * actions


def flow_loss(params: dict, config: ModelConfig, batch: dict, key: jax.Array):
    actions = batch["actions"].astype(jnp.float32)
    mask = common.coord_mask(batch, actions.shape)
    noise, t = sample_noise_and_time(key, actions)
    x_t = interpolate(noise, actions, t)
    cache = policy.encode_prefix(params, config, batch["obs"])
    v = policy.velocity(params, config, cache, x_t, t)
    target = noise - actions
    loss = common.masked_mean(jnp.square(v - target), mask)
    return loss, {"flow_mse": loss, "t_mean": jnp.mean(t)}
