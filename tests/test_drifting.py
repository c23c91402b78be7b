"""pdtd_loss against an independent float64 reference, and the properties the paper relies on."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from driftjax import drifting
from driftjax.drifting import pdtd_loss
from tests.drifting_reference import reference_loss_and_grad

GEOMETRIES = drifting.GEOMETRIES
B, G, H, D = 3, 4, 5, 6


def _inputs(seed=0, batch=B, sibs=G, horizon=H, dims=D, scales=None):
    rng = np.random.default_rng(seed)
    scales = np.ones(dims) if scales is None else np.asarray(scales)
    gen = (rng.normal(size=(batch, sibs, horizon, dims)) * scales).astype(np.float32)
    demo = (rng.normal(size=(batch, horizon, dims)) * scales).astype(np.float32)
    return gen, demo


def _masks(seed=0, batch=B, horizon=H, dims=D):
    rng = np.random.default_rng(seed + 100)
    dim_mask = rng.random((batch, dims)) > 0.3
    dim_mask[:, 0] = True
    dim_mask[:, -1] = False  # a channel padded in every sample: an empty pdtd group
    step_mask = np.ones((batch, horizon), bool)
    step_mask[0, 3:] = False  # chunk running past the episode's end
    step_mask[1, 1:] = False
    return dim_mask, step_mask


@functools.partial(jax.jit, static_argnames=("geometry",))
def _loss_and_grad(gen, demo, dim_mask, step_mask, geometry):
    def f(g):
        return pdtd_loss(g, demo, dim_mask, step_mask, geometry=geometry)

    (loss, metrics), grad = jax.value_and_grad(f, has_aux=True)(gen)
    return loss, grad, metrics


def _assert_close(actual, expected, rtol=2e-5, name=""):
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    scale = np.max(np.abs(expected)) if expected.size else 1.0
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=rtol * scale, err_msg=name)


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("masked", [False, True])
def test_matches_float64_reference(geometry, masked):
    for seed in range(2):
        gen, demo = _inputs(seed, scales=np.geomspace(0.01, 10.0, D))
        dim_mask, step_mask = _masks(seed) if masked else (None, None)
        loss, grad, metrics = _loss_and_grad(gen, demo, dim_mask, step_mask, geometry)
        ref_loss, ref_grad, ref_rulers = reference_loss_and_grad(
            gen, demo, dim_mask, step_mask, geometry
        )
        _assert_close(loss, ref_loss, name=f"loss {geometry} masked={masked}")
        _assert_close(grad, ref_grad, name=f"grad {geometry} masked={masked}")
        valid = ~np.isnan(ref_rulers)
        _assert_close(metrics["ruler_per_group"][valid], ref_rulers[valid], name="rulers")
        assert np.all(np.asarray(metrics["ruler_per_group"])[~valid] == 0.0)


def test_reference_comparison_catches_a_wrong_field(monkeypatch):
    """The reference comparison has teeth: a field without the sibling softmax fails it."""

    def row_softmax_only(norm_dist, rho):
        sibs = norm_dist.shape[-2]
        w = jnp.sqrt(jnp.maximum(jax.nn.softmax(-norm_dist / rho, axis=-1), 1e-6))
        neg, pos = w[..., :sibs], w[..., sibs:]
        return jnp.concatenate([-neg * pos.sum(-1, keepdims=True), pos * neg.sum(-1, keepdims=True)], -1)

    gen, demo = _inputs(3)
    ref_loss, ref_grad, _ = reference_loss_and_grad(gen, demo)
    monkeypatch.setattr(drifting, "affinity_coefficients", row_softmax_only)
    grad = jax.grad(lambda g: pdtd_loss(g, demo)[0])(jnp.asarray(gen))
    with pytest.raises(AssertionError):
        _assert_close(grad, ref_grad)


def test_coefficients_balance_mass():
    rng = np.random.default_rng(0)
    norm_dist = jnp.asarray(rng.random((2, G, G + 1)) * 3, jnp.float32)
    norm_dist = norm_dist + 100.0 * jnp.eye(G, G + 1)
    for rho in drifting.DEFAULT_TEMPERATURES:
        coeff = np.asarray(drifting.affinity_coefficients(norm_dist, rho))
        np.testing.assert_allclose(coeff.sum(-1), 0.0, atol=1e-6)
        assert np.all(coeff[..., :G] <= 0) and np.all(coeff[..., G] >= 0)
        # Attraction mass equals repulsion mass (cross-side coupling).
        np.testing.assert_allclose(-coeff[..., :G].sum(-1), coeff[..., G], rtol=1e-5)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_translation_invariance(geometry):
    gen, demo = _inputs(1)
    shift = np.random.default_rng(7).normal(size=(B, 1, 1, D)).astype(np.float32) * 3
    loss, grad, _ = _loss_and_grad(gen, demo, None, None, geometry)
    loss_s, grad_s, _ = _loss_and_grad(gen + shift, demo + shift[:, 0], None, None, geometry)
    _assert_close(loss_s, loss, rtol=1e-4)
    _assert_close(grad_s, grad, rtol=1e-4)


def test_pdtd_channels_are_geometrically_independent():
    """Scaling one channel by 100x leaves every other channel's gradient unchanged under PDTD,
    and changes them under chunk-wise drifting (cross-channel geometric interference)."""
    gen, demo = _inputs(2)
    scaled_gen, scaled_demo = gen.copy(), demo.copy()
    scaled_gen[..., 2] *= 100.0
    scaled_demo[..., 2] *= 100.0
    others = [d for d in range(D) if d != 2]

    _, grad, _ = _loss_and_grad(gen, demo, None, None, "pdtd")
    _, grad_s, _ = _loss_and_grad(scaled_gen, scaled_demo, None, None, "pdtd")
    _assert_close(grad_s[..., others], grad[..., others], rtol=1e-5)

    _, grad_c, _ = _loss_and_grad(gen, demo, None, None, "chunk")
    _, grad_cs, _ = _loss_and_grad(scaled_gen, scaled_demo, None, None, "chunk")
    diff = np.abs(np.asarray(grad_cs[..., others]) - np.asarray(grad_c[..., others])).max()
    assert diff > 1e-2 * np.abs(np.asarray(grad_c[..., others])).max()


def test_a_pdtd_channel_scaled_by_c_gets_1_over_c_of_the_gradient():
    """The other side of that independence: PDTD regresses x / eta_d, with a field that does
    not depend on the channel's scale, so shrinking a channel's values (its siblings and its
    demo) by c leaves the loss as it is and multiplies that channel's gradient by 1 / c.
    A channel whose siblings have collapsed onto each other and the demo pulls on the
    shared generator harder the tighter it is (docs/drifting.md, "Where the gradient
    goes")."""
    gen, demo = _inputs(3)
    c = 0.1
    small_gen, small_demo = gen.copy(), demo.copy()
    small_gen[..., 1] *= c
    small_demo[..., 1] *= c
    loss, grad, _ = _loss_and_grad(gen, demo, None, None, "pdtd")
    loss_s, grad_s, _ = _loss_and_grad(small_gen, small_demo, None, None, "pdtd")
    _assert_close(loss_s, loss, rtol=1e-4)
    _assert_close(grad_s[..., 1], np.asarray(grad[..., 1]) / c, rtol=1e-4)
    _assert_close(grad_s[..., [0, 2, 3]], grad[..., [0, 2, 3]], rtol=1e-5)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_sibling_permutation_equivariance(geometry):
    gen, demo = _inputs(4)
    perm = np.array([2, 0, 3, 1])
    loss, grad, _ = _loss_and_grad(gen, demo, None, None, geometry)
    loss_p, grad_p, _ = _loss_and_grad(gen[:, perm], demo, None, None, geometry)
    _assert_close(loss_p, loss, rtol=1e-5)
    _assert_close(grad_p, np.asarray(grad)[:, perm], rtol=1e-5)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_padded_coordinates_take_no_part(geometry):
    gen, demo = _inputs(5)
    dim_mask, step_mask = _masks(5)
    mask = step_mask[:, :, None] & dim_mask[:, None, :]
    loss, grad, metrics = _loss_and_grad(gen, demo, dim_mask, step_mask, geometry)
    assert np.all(np.asarray(grad)[np.broadcast_to(~mask[:, None], grad.shape)] == 0.0)

    junk_gen, junk_demo = gen.copy(), demo.copy()
    junk_gen[np.broadcast_to(~mask[:, None], gen.shape)] = 1e6
    junk_demo[~mask] = np.nan
    loss_j, grad_j, metrics_j = _loss_and_grad(junk_gen, junk_demo, dim_mask, step_mask, geometry)
    np.testing.assert_array_equal(np.asarray(loss_j), np.asarray(loss))
    np.testing.assert_array_equal(np.asarray(grad_j), np.asarray(grad))
    for key in metrics:
        np.testing.assert_array_equal(np.asarray(metrics_j[key]), np.asarray(metrics[key]))


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_finite_on_degenerate_inputs(geometry):
    gen, demo = _inputs(6)
    identical = np.broadcast_to(gen[:, :1], gen.shape).copy()
    cases = {
        "identical siblings": (identical, demo, None, None),
        "identical to demo": (np.broadcast_to(demo[:, None], gen.shape).copy(), demo, None, None),
        "zeros": (np.zeros_like(gen), np.zeros_like(demo), None, None),
        "1e6-scaled": (gen * 1e6, demo * 1e6, None, None),
        "all masked": (gen, demo, np.zeros((B, D), bool), None),
        "all steps masked": (gen, demo, None, np.zeros((B, H), bool)),
    }
    for name, (g, d, dm, sm) in cases.items():
        loss, grad, metrics = _loss_and_grad(g, d, dm, sm, geometry)
        assert np.isfinite(loss), name
        assert np.all(np.isfinite(grad)), name
        assert all(np.all(np.isfinite(v)) for v in metrics.values()), name
        if name.startswith("all"):
            assert float(loss) == 0.0 and np.all(np.asarray(grad) == 0.0), name


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_jit_grad_and_eager_agree(geometry):
    gen, demo = _inputs(8)
    dim_mask, step_mask = _masks(8)
    eager_loss, eager_metrics = pdtd_loss(gen, demo, dim_mask, step_mask, geometry=geometry)
    eager_grad = jax.grad(lambda g: pdtd_loss(g, demo, dim_mask, step_mask, geometry=geometry)[0])(
        jnp.asarray(gen)
    )
    loss, grad, metrics = _loss_and_grad(gen, demo, dim_mask, step_mask, geometry)
    _assert_close(loss, eager_loss, rtol=1e-6)
    _assert_close(grad, eager_grad, rtol=1e-5)
    _assert_close(metrics["ruler"], eager_metrics["ruler"], rtol=1e-6)


def test_vmap_over_an_extra_axis():
    gens, demos = zip(*[_inputs(s) for s in range(3)])
    gens, demos = np.stack(gens), np.stack(demos)
    batched = jax.vmap(lambda g, d: pdtd_loss(g, d)[0])(gens, demos)
    for k in range(3):
        _assert_close(batched[k], pdtd_loss(gens[k], demos[k])[0], rtol=1e-5)


def test_bf16_inputs_compute_in_float32():
    gen, demo = _inputs(9)
    gen_bf, demo_bf = jnp.asarray(gen, jnp.bfloat16), jnp.asarray(demo, jnp.bfloat16)
    loss, grad, metrics = _loss_and_grad(gen_bf, demo_bf, None, None, "pdtd")
    assert loss.dtype == jnp.float32 and grad.dtype == jnp.bfloat16
    # Same as float32 on the bf16-rounded values.
    loss32, _, _ = _loss_and_grad(np.asarray(gen_bf, np.float32), np.asarray(demo_bf, np.float32),
                                  None, None, "pdtd")
    _assert_close(loss, loss32, rtol=1e-6)
    assert all(v.dtype == jnp.float32 for v in metrics.values())


def test_metrics_report_drift_energy_per_temperature():
    gen, demo = _inputs(10)
    _, metrics = pdtd_loss(gen, demo, temperatures=(0.05, 0.2))
    assert set(metrics) >= {"drift_energy/rho=0.05", "drift_energy/rho=0.2", "ruler"}
    assert metrics["drift_energy_per_group"].shape == (D, 2)
    # Energy falls as the generated siblings approach the demonstration.
    _, near = pdtd_loss(demo[:, None] + 0.01 * (gen - demo[:, None]), demo, temperatures=(0.05, 0.2))
    assert float(near["ruler"]) < float(metrics["ruler"])


def _demo_weight_and_ratio_float64(gen, demo, rho):
    """The chunk group's field geometry computed directly (float64, no masks)."""
    x = gen.reshape(gen.shape[0], gen.shape[1], -1).astype(np.float64)
    refs = np.concatenate([x, demo.reshape(demo.shape[0], 1, -1).astype(np.float64)], axis=1)
    dist = np.linalg.norm(x[:, :, None] - refs[:, None], axis=-1)  # (B, G, G+1)
    sibs = x.shape[1]
    norm = dist / dist.mean() + 100.0 * np.eye(sibs, sibs + 1)
    logits = -norm / rho
    share = np.exp(logits - logits.max(-1, keepdims=True))
    share /= share.sum(-1, keepdims=True)
    off = ~np.eye(sibs, dtype=bool)
    ratio = dist[:, :, sibs].mean() / dist[:, :, :sibs][:, off].mean()
    return share[:, :, sibs].mean(), ratio


def test_field_geometry_diagnostics():
    gen, demo = _inputs(11, sibs=8)
    _, metrics = pdtd_loss(gen, demo, geometry="chunk", temperatures=(0.05, 0.2))
    weight, ratio = _demo_weight_and_ratio_float64(gen, demo, 0.2)
    _assert_close(metrics["demo_weight/rho=0.2"], weight, rtol=1e-4)
    _assert_close(metrics["demo_distance_ratio"], ratio, rtol=1e-5)
    assert metrics["demo_weight_per_group"].shape == (1, 2)
    # Siblings scattered around their demo see it like any sibling; a tight cluster far
    # from it sees almost only itself, and its ratio is large.
    around = demo[:, None] + gen
    far = demo[:, None] + 5.0 + 0.05 * gen
    for geometry in GEOMETRIES:
        _, m_around = pdtd_loss(around, demo, geometry=geometry, temperatures=(0.2,))
        _, m_far = pdtd_loss(far, demo, geometry=geometry, temperatures=(0.2,))
        assert 0.3 < float(m_around["demo_distance_ratio"]) < 1.5, geometry
        assert float(m_far["demo_distance_ratio"]) > 20, geometry
        assert float(m_around["demo_weight/rho=0.2"]) > 0.02, geometry
        assert float(m_far["demo_weight/rho=0.2"]) < 1e-6, geometry
    # One sibling: no sibling distances, the ratio is reported as 0.
    _, single = pdtd_loss(gen[:, :1], demo, temperatures=(0.2,))
    assert float(single["demo_distance_ratio"]) == 0.0


def test_bad_arguments_raise():
    gen, demo = _inputs(0)
    with pytest.raises(ValueError, match="geometry"):
        pdtd_loss(gen, demo, geometry="channel")
    with pytest.raises(ValueError, match="demo"):
        pdtd_loss(gen, demo[:, :-1])
    with pytest.raises(ValueError, match="dim_mask"):
        pdtd_loss(gen, demo, np.ones((B, D + 1), bool))
    with pytest.raises(ValueError, match="step_mask"):
        pdtd_loss(gen, demo, None, np.ones((B + 1, H), bool))
    with pytest.raises(ValueError, match="temperatures"):
        pdtd_loss(gen, demo, temperatures=(0.0,))


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_equalize_gradient_gives_every_group_the_fields_size(geometry):
    """The ablation knob (not the paper's): the same field, each group's gradient V / mean(eta)
    instead of V / eta_d. Shrinking one channel by c then leaves every gradient as it is, and
    under chunk-wise drifting (one group, one eta) nothing changes at all."""
    gen, demo = _inputs(4)
    c = 0.1
    small_gen, small_demo = gen.copy(), demo.copy()
    small_gen[..., 1] *= c
    small_demo[..., 1] *= c

    def loss_grad(g, d, equalize):
        f = lambda x: pdtd_loss(x, d, geometry=geometry, equalize_gradient=equalize)  # noqa: E731
        (loss, metrics), grad = jax.value_and_grad(f, has_aux=True)(jnp.asarray(g))
        return loss, np.asarray(grad), metrics

    loss, grad, metrics = loss_grad(gen, demo, False)
    loss_eq, grad_eq, metrics_eq = loss_grad(gen, demo, True)
    _assert_close(metrics_eq["ruler_per_group"], metrics["ruler_per_group"])  # the field is the same
    if geometry == "chunk":
        _assert_close(loss_eq, loss, rtol=1e-5)
        _assert_close(grad_eq, grad, rtol=1e-5)
    # In raw units V / mean(eta) per coordinate: shrinking channel 1 changes mean(eta) only.
    _, grad_eq_s, metrics_s = loss_grad(small_gen, small_demo, True)
    if geometry == "pdtd":
        eta = np.asarray(metrics["ruler_per_group"]) / np.sqrt(H)
        eta_s = np.asarray(metrics_s["ruler_per_group"]) / np.sqrt(H)
        _assert_close(grad_eq_s, grad_eq * eta.mean() / eta_s.mean(), rtol=1e-4)
        assert not np.allclose(grad_eq[..., 1], grad[..., 1])
