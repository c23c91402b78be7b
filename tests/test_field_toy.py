"""benchmarks/field_toy.py: the objective-only test of a drifting geometry's calibration."""

import argparse

import jax
import numpy as np

from tests.benchmark_scripts import load_benchmark

ft = load_benchmark("field_toy")


def _args(**overrides):
    args = dict(steps=300, batch=64, siblings=8, horizon=10, dims=4, observed=2, obs_noise=0.0, spike=0.0,
                init_scale=1.0, lr=3e-3, hidden=0, seed=0)
    args.update(overrides)
    return argparse.Namespace(**args)


def test_synthetic_demos_have_the_documented_law():
    """Trajectories a + b t with a, b ~ N(0, 1): per-step variance 1 + t^2; with a spike p,
    a fraction p of the channel trajectories is exactly zero."""
    demo, coeffs = ft.sample_conditions(jax.random.PRNGKey(0), 20000, 5, 3)
    t = np.linspace(-1, 1, 5)
    np.testing.assert_allclose(np.asarray(demo).var(axis=0), np.broadcast_to((1 + t**2)[:, None], (5, 3)), rtol=0.06)
    demo, _ = ft.sample_conditions(jax.random.PRNGKey(1), 20000, 5, 3, spike=0.75)
    zero = np.all(np.asarray(demo) == 0.0, axis=1)  # (B, D)
    assert abs(zero.mean() - 0.75) < 0.02


def test_pdtd_reproduces_a_gaussian_marginal_and_learns_what_it_sees():
    """On Gaussian demos the PDTD generator keeps the marginal spread on the channels it
    cannot see (neither collapsed nor inflated) and fits the ones it sees. A field whose
    attraction or repulsion is wrong fails one side of this."""
    args = _args()
    result = ft.run("pdtd", args, pool=None)
    unseen, seen = result["unobserved"], result["observed"]
    assert 0.8 < unseen["sibling_std"] / unseen["demo_marginal_std"] < 1.2, unseen
    assert seen["sibling_mean_error"] < 0.1 * seen["demo_marginal_std"], seen
    assert len(result["per_channel"]["sibling_std"]) == args.dims


def test_demo_pool_reads_full_normalized_chunks(tmp_path):
    """The real-data mode loads (N, H, D) normalized chunks through the training loader and
    keeps only chunks that lie inside their episode."""
    from driftjax.data.synthetic import write_synthetic_dataset  # noqa: PLC0415

    data = write_synthetic_dataset(tmp_path / "demos", lengths=(30, 25, 40), image_size=8, action_dim=6)
    pool = ft.load_demo_pool(data, None, horizon=4, count=64)
    assert pool.shape == (64, 4, 6)
    assert np.all(np.isfinite(pool)) and np.abs(pool).max() > 0.1
    assert len(ft.load_demo_pool(data, None, horizon=4, count=1000)) < 95  # 95 frames, some chunks cut
