"""Feature-name mapping, action chunks + step masks, padding, quantile normalization, resize."""

import json

import numpy as np
import pytest

from driftjax.data import (
    LIBERO,
    FeatureMap,
    FeatureStats,
    LeRobotDataset,
    NormStats,
    chunk_indices,
    compute_norm_stats,
    detect_feature_map,
    load_norm_stats,
    normalize,
    pad_to_dim,
    resize_image,
    save_norm_stats,
    unnormalize,
)
from driftjax.data.synthetic import synthetic_features, write_synthetic_dataset

# -- feature maps ------------------------------------------------------------------------


def test_libero_names_map():
    fm = detect_feature_map(synthetic_features("libero"))
    assert fm.name == "libero"
    assert fm.cameras == ("image", "wrist_image") and fm.state == "state" and fm.actions == "actions"


def test_lerobot_names_map():
    feats = synthetic_features("lerobot")
    feats["observation.images.side"] = dict(feats["observation.images.base"])
    feats["observation.velocity"] = {"dtype": "float32", "shape": [3]}
    fm = detect_feature_map(feats)
    assert fm.name == "lerobot"
    assert fm.cameras == ("observation.images.base", "observation.images.wrist", "observation.images.side")
    assert (fm.state, fm.actions) == ("observation.state", "action")


def test_feature_map_override_and_errors():
    feats = synthetic_features("lerobot")
    fm = detect_feature_map(feats, {"cameras": ["observation.images.wrist"], "state": "observation.state", "actions": "action"})
    assert fm.cameras == ("observation.images.wrist",) and fm.name == "custom"
    assert detect_feature_map(feats, FeatureMap("x", ("observation.images.base",), "observation.state", "action")).name == "x"
    with pytest.raises(KeyError, match=r"feature map 'libero' needs column\(s\)"):
        detect_feature_map(feats, "libero")
    with pytest.raises(KeyError, match="cannot tell which columns"):
        detect_feature_map({"joint_pos": {"dtype": "float32", "shape": [7]}})
    with pytest.raises(KeyError, match="has dtype 'float32', not image/video"):
        detect_feature_map(feats, {"cameras": ["action"], "state": "observation.state", "actions": "action"})
    assert LIBERO.check(synthetic_features("libero")) is LIBERO


# -- chunks and padding ------------------------------------------------------------------


def test_chunk_indices_at_episode_ends():
    # Two episodes: rows 0..4 and 5..7 (ends 5 and 8); H = 4.
    frame = np.array([0, 2, 4, 5, 7])
    end = np.array([5, 5, 5, 8, 8])
    rows, mask = chunk_indices(frame, end, 4)
    np.testing.assert_array_equal(
        rows, [[0, 1, 2, 3], [2, 3, 4, 4], [4, 4, 4, 4], [5, 6, 7, 7], [7, 7, 7, 7]]
    )
    np.testing.assert_array_equal(
        mask,
        [[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 1, 0], [1, 0, 0, 0]],
    )
    assert mask.dtype == bool
    with pytest.raises(ValueError):
        chunk_indices(frame, end, 0)


def test_pad_to_dim():
    x = np.arange(14, dtype=np.float32).reshape(2, 7)
    padded, mask = pad_to_dim(x, 32)
    assert padded.shape == (2, 32) and padded.dtype == np.float32 and mask.shape == (32,)
    np.testing.assert_array_equal(padded[:, :7], x)
    assert not padded[:, 7:].any()
    np.testing.assert_array_equal(mask, np.arange(32) < 7)
    chunk, mask3 = pad_to_dim(np.ones((2, 10, 7), np.float32), 32)
    assert chunk.shape == (2, 10, 32) and mask3.sum() == 7
    with pytest.raises(ValueError, match="more than the model's 32"):
        pad_to_dim(np.ones((2, 33)), 32)


# -- normalization -----------------------------------------------------------------------


def _stats(x):
    from driftjax.data.normalize import feature_stats

    return feature_stats(x)


def test_normalize_maps_quantiles_and_round_trips():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(2000, 5)).astype(np.float32) * np.arange(1, 6)
    st = _stats(x)
    np.testing.assert_allclose(st.q01, np.quantile(x, 0.01, axis=0), rtol=1e-5)
    np.testing.assert_allclose(st.q99, np.quantile(x, 0.99, axis=0), rtol=1e-5)
    np.testing.assert_allclose(st.mean, x.mean(0), rtol=1e-4)
    np.testing.assert_allclose(normalize(st.q01, st), -np.ones(5), atol=1e-5)
    np.testing.assert_allclose(normalize(st.q99, st), np.ones(5), atol=1e-5)
    y = normalize(x, st)
    assert y.dtype == np.float32
    # (x - q01) / (q99 - q01) * 2 - 1, written out.
    np.testing.assert_allclose(y, (x - st.q01) / (st.q99 - st.q01) * 2 - 1, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(unnormalize(y, st), x, rtol=1e-5, atol=1e-4)
    # Padding dims past the stats' width are dropped by unnormalize.
    padded, _ = pad_to_dim(y, 32)
    np.testing.assert_allclose(unnormalize(padded, st), x, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="array has 6 dims but the stats cover 5"):
        normalize(np.ones((3, 6)), st)


def test_normalize_constant_dimension_is_safe():
    x = np.stack([np.linspace(-1, 1, 100), np.full(100, 0.7)], 1).astype(np.float32)
    st = _stats(x)
    assert st.q01[1] == st.q99[1]
    y = normalize(x, st)
    assert np.all(np.isfinite(y))
    np.testing.assert_array_equal(y[:, 1], 0.0)
    np.testing.assert_allclose(unnormalize(y, st), x, atol=1e-6)
    np.testing.assert_allclose(unnormalize(np.array([[0.0, 0.25]]), st)[0, 1], 0.95, atol=1e-6)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("norm") / "ds"
    write_synthetic_dataset(root, lengths=(30, 20), image_size=8)
    return LeRobotDataset(root)


def test_compute_save_load_norm_stats(dataset, tmp_path):
    stats = compute_norm_stats(dataset)
    assert set(stats.features) == {"state", "actions"}
    assert stats["state"].dim == 8 and stats["actions"].dim == 7
    np.testing.assert_allclose(stats["actions"].q99, np.quantile(dataset.numeric("actions"), 0.99, axis=0), rtol=1e-5)
    path = save_norm_stats(stats, tmp_path / "assets" / "norm_stats.json")
    body = json.loads(path.read_text())
    assert set(body["norm_stats"]["state"]) == {"mean", "std", "q01", "q99"}  # openpi's layout
    back = load_norm_stats(path)
    for key in ("state", "actions"):
        for f in ("mean", "std", "q01", "q99"):
            np.testing.assert_array_equal(getattr(back[key], f), getattr(stats[key], f))
    with pytest.raises(KeyError, match="no norm stats for 'wrench'"):
        back["wrench"]
    (tmp_path / "bad.json").write_text('{"norm_stats": {"state": {"mean": [1]}}}')
    with pytest.raises(ValueError, match="bad.json: not a norm stats file"):
        load_norm_stats(tmp_path / "bad.json")


def test_norm_stats_json_shape_mismatch():
    with pytest.raises(ValueError, match="differ in length"):
        NormStats.from_json({"norm_stats": {"s": {"mean": [0, 1], "std": [1, 1], "q01": [0], "q99": [1]}}})
    assert FeatureStats.from_json({"mean": [0], "std": [1], "q01": [0], "q99": [1]}).dim == 1


# -- resize ------------------------------------------------------------------------------


def test_resize_image():
    img = np.random.default_rng(0).integers(0, 256, (40, 40, 3), dtype=np.uint8)
    out = resize_image(img, 20)
    assert out.shape == (20, 20, 3) and out.dtype == np.uint8
    # Bilinear (antialiased) resizing keeps flat colours and the mean of a ramp.
    flat = np.full((40, 40, 3), (10, 120, 250), np.uint8)
    np.testing.assert_array_equal(resize_image(flat, 17), np.full((17, 17, 3), (10, 120, 250), np.uint8))
    ramp = np.repeat(np.linspace(0, 255, 40)[None, :, None], 40, 0).repeat(3, 2).astype(np.uint8)
    small = resize_image(ramp, 10).astype(float)
    assert np.all(np.diff(small[5, :, 0]) > 0) and abs(small.mean() - ramp.mean()) < 2
    assert np.array_equal(resize_image(img, 40), img)
    wide = np.full((10, 40, 3), 200, np.uint8)
    padded = resize_image(wide, 20)  # 10x40 -> 5x20 content, centred, black bars
    assert padded.shape == (20, 20, 3)
    assert padded[:7].max() == 0 and padded[13:].max() == 0 and padded[8:12].min() == 200
    assert resize_image(wide, 20, pad=False).min() == 200


def test_normalize_under_jit_matches_numpy():
    import jax
    import jax.numpy as jnp

    x = np.random.default_rng(1).normal(size=(50, 4)).astype(np.float32)
    x[:, 3] = 2.0  # a constant dim too
    st = _stats(x)
    y = jax.jit(lambda v: normalize(v, st))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y), normalize(x, st), rtol=1e-6, atol=1e-6)
    back = jax.jit(lambda v: unnormalize(jnp.pad(v, ((0, 0), (0, 28))), st))(y)
    assert back.shape == (50, 4)
    np.testing.assert_allclose(np.asarray(back), x, rtol=1e-5, atol=1e-5)
