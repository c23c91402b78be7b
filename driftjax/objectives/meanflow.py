"""MeanFlow: a one-step head trained on the average velocity.

The network u(z, t, h = t - r) (flow time t, interval h through ``interval_mlp``) is
trained on z = t * noise + (1 - t) * actions with v = noise - actions. (r, t) are two
logit-normal(-0.4, 1.0) draws sorted so t >= r; r = t (plain flow matching) for a fixed
fraction (75%) of the batch. ``jax.jvp`` along (dz, dt, dr) = (v, 1, 0) gives u and
du/dt; the target is sg(v - (t - r) du/dt); the per-sample loss l = sum over valid coords of
(u - target)^2 is weighted by 1 / sg(l + 0.01). One-step sample: a = noise - u(noise, 1, h=1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.models import policy
from driftjax.models.config import ModelConfig
from driftjax.objectives import common


def sample_times(key, batch_size: int, *, mean=-0.4, std=1.0, fm_fraction=0.75):
    """(t, r), each (B,), t >= r; r = t on round(fm_fraction * B) random samples."""
    k1, k2 = jax.random.split(key)
    draws = jax.nn.sigmoid(mean + std * jax.random.normal(k1, (2, batch_size)))
    t, r = jnp.max(draws, axis=0), jnp.min(draws, axis=0)
    num_fm = int(round(fm_fraction * batch_size))
    is_fm = jax.random.permutation(k2, batch_size) < num_fm
    return t, jnp.where(is_fm, t, r)


def meanflow_loss(params: dict, config: ModelConfig, batch: dict, key: jax.Array, *, fm_fraction: float = 0.75):
    actions = batch["actions"].astype(jnp.float32)
    mask = common.coord_mask(batch, actions.shape)
    k_noise, k_time = jax.random.split(key)
    noise = jax.random.normal(k_noise, actions.shape)
    t, r = sample_times(k_time, actions.shape[0], fm_fraction=fm_fraction)
    te = t[:, None, None]
    z = te * noise + (1 - te) * actions
    v = noise - actions
    cache = policy.encode_prefix(params, config, batch["obs"])

    def u_fn(z, t, r):
        return policy.velocity(params, config, cache, z, t, method="meanflow", second=t - r)

    u, dudt = jax.jvp(u_fn, (z, t, r), (v, jnp.ones_like(t), jnp.zeros_like(r)))
    target = jax.lax.stop_gradient(v - (t - r)[:, None, None] * dudt)
    per_sample = common.per_sample_sum(jnp.square(u - target), mask)
    weight = 1.0 / jax.lax.stop_gradient(per_sample + 0.01)
    loss = jnp.mean(weight * per_sample)
    metrics = {
        "meanflow_loss": loss,
        "meanflow_mse": common.masked_mean(jnp.square(u - target), mask),
        "interval_mean": jnp.mean(t - r),
    }
    return loss, metrics
