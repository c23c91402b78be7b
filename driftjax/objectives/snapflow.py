"""SnapFlow: flow matching plus a two-step-to-one-step shortcut through a target-time input.

The network F(x, t, s) reads the target time s through a zero-initialised
``target_time_mlp`` (so training starts as plain flow matching); s = t is the instantaneous
velocity. Loss = 0.5 * L_FM + 0.05 * L_shortcut with L_FM the flow-matching MSE at
F(x_t, t, s=t) and, from the same noise e:
  v1 = sg(F(e, 1, s=1)), x_half = e - 0.5 * v1, v_half = sg(F(x_half, 0.5, s=0.5)),
  L_shortcut = mean over valid coords of (F(e, 1, s=0) - (v1 + v_half) / 2)^2.
One-step sample: a = e - F(e, 1, s=0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from driftjax.models import policy
from driftjax.models.config import ModelConfig
from driftjax.objectives import common
from driftjax.objectives.flow import interpolate, sample_noise_and_time

FM_WEIGHT, SHORTCUT_WEIGHT = 0.5, 0.05


def snapflow_loss(params: dict, config: ModelConfig, batch: dict, key: jax.Array):
    actions = batch["actions"].astype(jnp.float32)
    b = actions.shape[0]
    mask = common.coord_mask(batch, actions.shape)
    noise, t = sample_noise_and_time(key, actions)
    cache = policy.encode_prefix(params, config, batch["obs"])

    def F(x, t, s):
        t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (b,))
        s = jnp.broadcast_to(jnp.asarray(s, jnp.float32), (b,))
        return policy.velocity(params, config, cache, x, t, method="snapflow", second=s)

    x_t = interpolate(noise, actions, t)
    l_fm = common.masked_mean(jnp.square(F(x_t, t, t) - (noise - actions)), mask)
    v1 = jax.lax.stop_gradient(F(noise, 1.0, 1.0))
    x_half = noise - 0.5 * v1
    v_half = jax.lax.stop_gradient(F(x_half, 0.5, 0.5))
    l_sc = common.masked_mean(jnp.square(F(noise, 1.0, 0.0) - 0.5 * (v1 + v_half)), mask)
    loss = FM_WEIGHT * l_fm + SHORTCUT_WEIGHT * l_sc
    return loss, {"snapflow_loss": loss, "flow_mse": l_fm, "shortcut_mse": l_sc}
