"""benchmarks/amplitude_probe.py: the per-channel factors and the rescaled actions."""

import jax.numpy as jnp
import numpy as np
import pytest

from driftjax.data import FeatureStats, normalize, unnormalize
from tests.benchmark_scripts import load_benchmark

probe = load_benchmark("amplitude_probe")
RATIO = [0.5, 0.25, 1.0, 2.0, 1.0, 0.1, 1.0]


def test_factors_apply_the_power_to_the_named_channels_only():
    assert probe.channel_factors(RATIO, ["dx", "dy"], -1.0) == pytest.approx([2, 4, 1, 1, 1, 1, 1])
    assert probe.channel_factors(RATIO, probe.CHANNELS, 1.0) == pytest.approx(RATIO)
    assert probe.channel_factors(RATIO, ["daz"], 0.0) == pytest.approx([1] * 7)
    with pytest.raises(ValueError, match="unknown channels"):
        probe.channel_factors(RATIO, ["dq"], -1.0)
    with pytest.raises(ValueError, match="7 positive numbers"):
        probe.channel_factors([1.0] * 6, ["dx"], -1.0)
    with pytest.raises(ValueError, match="7 positive numbers"):
        probe.channel_factors([0.0] + [1.0] * 6, ["dx"], -1.0)


@pytest.mark.parametrize("as_jax", [False, True])
def test_actions_are_rescaled_about_the_mean_action_and_nothing_else_changes(as_jax):
    rng = np.random.default_rng(0)
    mean = rng.normal(size=8).astype(np.float32)
    actions = FeatureStats(mean=mean, std=np.ones(8, np.float32), q01=mean - 2, q99=mean + 3)
    state = FeatureStats(mean=mean, std=np.ones(8, np.float32), q01=mean - 1, q99=mean + 1)
    factors = probe.channel_factors(RATIO, ["dx", "dy", "daz"], -1.0)
    wrapped = probe.rescaled_unnormalize(unnormalize, actions, factors)
    raw = rng.normal(size=(3, 5, 8)).astype(np.float32)
    y = normalize(raw, actions)
    if as_jax:
        y = jnp.asarray(y)
    out = np.asarray(wrapped(y, actions))
    np.testing.assert_allclose(out[..., :7], mean[:7] + factors * (raw[..., :7] - mean[:7]), atol=1e-5)
    np.testing.assert_allclose(out[..., 7], raw[..., 7], atol=1e-5)  # past the seven channels
    plain = np.asarray(unnormalize(y, actions))
    kept = factors == 1
    assert np.array_equal(out[..., :7][..., kept], plain[..., :7][..., kept])  # bit for bit at factor 1
    np.testing.assert_allclose(np.asarray(wrapped(y, state)), np.asarray(unnormalize(y, state)))  # other stats
    # the mean action is a fixed point
    np.testing.assert_allclose(np.asarray(wrapped(normalize(mean[None], actions), actions))[0], mean, atol=1e-5)
