"""Objectives (issue 3 item 3): formulas, masks, sampling conventions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax import models as M
from driftjax.objectives import flow as flow_obj
from driftjax.objectives import make_loss, meanflow as mf_obj
from tests.test_models import CFG, make_batch


@pytest.fixture(scope="module")
def setup():
    params = M.init_params(CFG, jax.random.key(0), method="flow")
    batch = make_batch(CFG, jax.random.key(1))
    return params, batch


def _perturb_invalid(batch):
    """Changes the demo only where dim_mask / step_mask say invalid."""
    valid = batch["dim_mask"][:, None, :] & batch["step_mask"][:, :, None]
    return {**batch, "actions": jnp.where(valid, batch["actions"], 5.0)}


def test_invalid_demo_coordinates_do_not_matter_to_drifting(setup):
    # (For the flow family the demo is also the network's input x_t, so only the loss terms
    # are masked there; see test_flow_loss_is_masked_mse_of_velocity.)
    params, batch = setup
    key = jax.random.key(2)
    fns = {g: make_loss("drift", CFG, geometry=g, num_siblings=4) for g in ("pdtd", "chunk", "step")}
    variants = [batch, _perturb_invalid(batch), {**batch, "actions": batch["actions"].at[0, 0, 0].add(1.0)}]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *variants)

    @jax.jit
    def run(p, stacked):
        # One trace per geometry: the three batch variants are vmapped through one loss.
        return {g: jax.vmap(lambda b: f(p, b, key))(stacked) for g, f in fns.items()}

    out = run(params, stacked)
    for g, (losses, metrics) in out.items():
        l1, l2, l3 = (float(x) for x in losses)
        assert np.isfinite(l1) and "ruler" in metrics, g
        np.testing.assert_allclose(l1, l2, rtol=1e-6, err_msg=g)
        assert abs(l3 - l1) > 1e-7, g  # while a valid coordinate does matter
    assert float(out["chunk"][0][0]) != float(out["step"][0][0])



def test_flow_loss_is_masked_mse_of_velocity(setup):
    params, batch = setup
    key = jax.random.key(3)
    a = batch["actions"]
    noise, t = flow_obj.sample_noise_and_time(key, a)
    assert float(jnp.min(t)) >= 0.001 and float(jnp.max(t)) <= 1.0

    @jax.jit
    def run(params, batch):
        loss, _ = make_loss("flow", CFG)(params, batch, key)
        cache = M.encode_prefix(params, CFG, batch["obs"])
        return loss, M.velocity(params, CFG, cache, t[:, None, None] * noise + (1 - t[:, None, None]) * a, t)

    loss, v = run(params, batch)
    m = np.asarray(batch["dim_mask"][:, None, :] & batch["step_mask"][:, :, None], np.float64)
    want = np.sum(np.square(np.asarray(v - (noise - a), np.float64)) * m) / m.sum()
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)


def test_meanflow_times_and_jvp_direction(setup):
    t, r = mf_obj.sample_times(jax.random.key(4), 8)
    assert bool(jnp.all(t >= r)) and int(jnp.sum(t == r)) == 6  # r = t on 75% of the batch
    params, batch = setup
    p = M.convert_params(params, CFG, jax.random.key(5), method="meanflow")
    # Give the interval MLP a non-zero output so du/dt sees both time inputs.
    p["interval_mlp_out"] = {k: v + 0.1 for k, v in p["interval_mlp_out"].items()}
    z = jax.random.normal(jax.random.key(6), batch["actions"].shape)
    v = jax.random.normal(jax.random.key(7), z.shape)
    tt, rr = jnp.array([0.8, 0.6]), jnp.array([0.3, 0.6])
    eps = 1e-3

    @jax.jit
    def run(p, batch):
        cache = M.encode_prefix(p, CFG, batch["obs"])
        u_fn = lambda z, t, r: M.velocity(p, CFG, cache, z, t, method="meanflow", second=t - r)  # noqa: E731
        _, dudt = jax.jvp(u_fn, (z, tt, rr), (v, jnp.ones(2), jnp.zeros(2)))
        fd = (u_fn(z + eps * v, tt + eps, rr) - u_fn(z - eps * v, tt - eps, rr)) / (2 * eps)
        loss, metrics = make_loss("meanflow", CFG)(p, batch, jax.random.key(8))
        return dudt, fd, loss

    dudt, fd, loss = run(p, batch)
    np.testing.assert_allclose(np.asarray(dudt), np.asarray(fd), atol=2e-2, rtol=2e-2)
    assert np.isfinite(float(loss)) and float(loss) < 1.0 + 1e-5  # adaptive weight: l / (l + 0.01) < 1 per sample


def test_make_loss_rejects_bad_options():
    with pytest.raises(ValueError, match="geometry"):
        make_loss("drift", CFG, geometry="diag")
    with pytest.raises(ValueError, match="method"):
        make_loss("ddim", CFG)
    with pytest.raises(ValueError, match="siblings"):
        make_loss("drift", CFG, num_siblings=1)
