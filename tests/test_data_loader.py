"""DataLoader: batch contents, deterministic shuffle, resume, prefetch, process sharding."""

import itertools
import json

import numpy as np
import pytest

from driftjax.data import DataLoader, LeRobotDataset, compute_norm_stats, normalize, resize_image

LENGTHS = (12, 7, 20, 5)  # 44 frames
H, B, S = 6, 8, 16  # 5 batches per epoch with drop_last


@pytest.fixture(scope="module", params=["v2.1", "v3.0"])
def dataset(request, tmp_path_factory):
    from driftjax.data.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp(request.param.replace(".", "")) / "ds"
    write_synthetic_dataset(root, lengths=LENGTHS, version=request.param, image_size=24)
    return LeRobotDataset(root)


@pytest.fixture(scope="module")
def stats(dataset):
    return compute_norm_stats(dataset)


def _loader(dataset, stats, **kw):
    args = dict(batch_size=B, horizon=H, seed=3, image_size=S, norm_stats=stats, prefetch=0)
    args.update(kw)
    return DataLoader(dataset, **args)


def _take(loader, n):
    return list(itertools.islice(iter(loader), n))


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], list):
            assert a[k] == b[k], k
        else:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batch_contents(dataset, stats):
    loader = _loader(dataset, stats, num_cameras=3)
    batch = next(iter(loader))
    shapes = {k: (v.shape, v.dtype) for k, v in batch.items() if k != "prompt"}
    assert shapes == {
        "images": ((B, 3, S, S, 3), np.uint8),
        "image_mask": ((B, 3), np.bool_),
        "state": ((B, 32), np.float32),
        "state_mask": ((B, 32), np.bool_),
        "actions": ((B, H, 32), np.float32),
        "dim_mask": ((B, 32), np.bool_),
        "step_mask": ((B, H), np.bool_),
        "episode_index": ((B,), np.int64),
        "frame_index": ((B,), np.int64),
    }
    np.testing.assert_array_equal(batch["image_mask"], np.broadcast_to([True, True, False], (B, 3)))
    assert not batch["images"][:, 2].any()
    np.testing.assert_array_equal(batch["dim_mask"][0], np.arange(32) < 7)
    np.testing.assert_array_equal(batch["state_mask"][0], np.arange(32) < 8)
    assert not batch["actions"][..., 7:].any() and not batch["state"][:, 8:].any()
    actions = normalize(dataset.numeric("actions"), stats["actions"])
    state = normalize(dataset.numeric("state"), stats["state"])
    starts = np.cumsum((0,) + LENGTHS)
    for j in range(B):
        ep, fr = int(batch["episode_index"][j]), int(batch["frame_index"][j])
        row = starts[ep] + fr
        n_valid = min(H, LENGTHS[ep] - fr)
        np.testing.assert_array_equal(batch["step_mask"][j], np.arange(H) < n_valid)
        np.testing.assert_array_equal(batch["actions"][j, :n_valid, :7], actions[row : row + n_valid])
        # Steps past the end repeat the episode's last action.
        np.testing.assert_array_equal(batch["actions"][j, n_valid:, :7], np.broadcast_to(actions[row + n_valid - 1], (H - n_valid, 7)))
        np.testing.assert_array_equal(batch["state"][j, :8], state[row])
        np.testing.assert_array_equal(batch["images"][j, 1], resize_image(dataset.image("wrist_image", row), S))
        assert batch["prompt"][j] == dataset.prompt(row)


def test_episode_end_chunks_are_masked(dataset, stats):
    loader = _loader(dataset, stats, shuffle=False, drop_last=False, batch_size=44, num_epochs=1)
    (batch,) = list(loader)
    np.testing.assert_array_equal(batch["frame_index"], dataset.frame_index)
    last = np.cumsum(LENGTHS) - 1  # each episode's final frame: only step 0 is real
    np.testing.assert_array_equal(batch["step_mask"][last], np.broadcast_to(np.arange(H) == 0, (4, H)))
    assert batch["step_mask"].sum() == sum(min(H, n - t) for n in LENGTHS for t in range(n))


def test_deterministic_shuffle(dataset, stats):
    a = [b["frame_index"] * 100 + b["episode_index"] for b in _take(_loader(dataset, stats), 10)]
    b = [b["frame_index"] * 100 + b["episode_index"] for b in _take(_loader(dataset, stats), 10)]
    c = [b["frame_index"] * 100 + b["episode_index"] for b in _take(_loader(dataset, stats, seed=4), 10)]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert not np.array_equal(np.stack(a), np.stack(c))
    # Each epoch is a permutation (5 batches of 8 out of 44 frames, none repeated),
    # and the two epochs' orders differ.
    ep0, ep1 = np.concatenate(a[:5]), np.concatenate(a[5:])
    assert len(set(ep0.tolist())) == 40 and len(set(ep1.tolist())) == 40
    assert not np.array_equal(ep0, ep1)
    full = DataLoader(dataset, batch_size=B, horizon=H, seed=3, image_size=S, norm_stats=stats,
                      drop_last=False, num_epochs=1, prefetch=0)
    sizes = [len(x["prompt"]) for x in full]
    assert sizes == [8, 8, 8, 8, 8, 4] and len(full) == 6


@pytest.mark.parametrize("prefetch", [0, 3])
def test_resume_yields_identical_batches(dataset, stats, prefetch):
    reference = _take(_loader(dataset, stats, prefetch=prefetch, num_workers=2), 9)
    first = _loader(dataset, stats, prefetch=prefetch, num_workers=2)
    it = iter(first)
    for _ in range(4):
        next(it)
    state = json.loads(json.dumps(first.state_dict()))  # goes through a JSON checkpoint
    assert state["epoch"] == 0 and state["index"] == 4
    next(it)  # the interrupted run goes on a bit: must not matter
    resumed = _loader(dataset, stats, prefetch=prefetch)
    resumed.load_state_dict(state)
    for want, got in zip(reference[4:], _take(resumed, 5)):  # crosses into epoch 1
        _same(want, got)
    assert resumed.state_dict()["epoch"] == 1 and resumed.state_dict()["index"] == 4


def test_state_dict_checks_compatibility(dataset, stats):
    loader = _loader(dataset, stats)
    state = loader.state_dict()
    with pytest.raises(ValueError, match="saved with seed=3, this loader has 5"):
        _loader(dataset, stats, seed=5).load_state_dict(state)
    with pytest.raises(ValueError, match="saved with batch_size=8"):
        _loader(dataset, stats, batch_size=4).load_state_dict(state)
    loader.load_state_dict({**state, "index": 5})  # end of epoch 0 == start of epoch 1
    assert loader.state_dict()["epoch"] == 1 and loader.state_dict()["index"] == 0


def test_prefetch_matches_no_prefetch(dataset, stats):
    plain = _take(_loader(dataset, stats, prefetch=0), 7)
    fetched = _take(_loader(dataset, stats, prefetch=2, num_workers=3), 7)
    for a, b in zip(plain, fetched, strict=True):
        _same(a, b)
    # Cached images equal freshly decoded ones (plain: cache_images "auto" -> on, so
    # compare against a loader without the cache as well).
    for a, b in zip(plain, _take(_loader(dataset, stats, cache_images=False), 7), strict=True):
        _same(a, b)
    again = _loader(dataset, stats, cache_images=True)
    for a, b in zip(plain, _take(again, 7)):  # first pass fills the cache
        _same(a, b)
    again.load_state_dict({"epoch": 0, "index": 0})
    for a, b in zip(plain, _take(again, 7)):  # second pass reads from it
        _same(a, b)
    assert again._cached.any()


def test_process_sharding_partitions_the_global_batch(dataset, stats):
    single = _take(_loader(dataset, stats), 3)
    shards = [_take(_loader(dataset, stats, process_index=p, process_count=2), 3) for p in range(2)]
    for step in range(3):
        for k, v in single[step].items():
            parts = [shards[p][step][k] for p in range(2)]
            if isinstance(v, list):
                assert parts[0] + parts[1] == v
            else:
                assert parts[0].shape[0] == B // 2
                np.testing.assert_array_equal(np.concatenate(parts), v, err_msg=k)
    # Positions count global batches: a 2-process run resumes on 1 process (and back).
    shard = _loader(dataset, stats, process_index=1, process_count=2)
    _take(shard, 3)
    single_resumed = _loader(dataset, stats)
    single_resumed.load_state_dict(shard.state_dict())
    _same(_take(single_resumed, 1)[0], _take(_loader(dataset, stats), 4)[3])
    with pytest.raises(ValueError, match="does not split over 3 processes"):
        _loader(dataset, stats, process_count=3)


def test_loader_rejects_tiny_dataset(dataset, stats):
    with pytest.raises(ValueError, match="fewer than one batch of 64"):
        _loader(dataset, stats, batch_size=64)


def test_prepare_observation_matches_loader(dataset, stats):
    from driftjax.data import prepare_observation

    batch = next(iter(_loader(dataset, stats, num_cameras=3)))
    ep, fr = int(batch["episode_index"][2]), int(batch["frame_index"][2])
    row = int(np.cumsum((0,) + LENGTHS)[ep] + fr)
    obs = prepare_observation(
        [dataset.image("image", row), dataset.image("wrist_image", row)],
        dataset.numeric("state")[row],
        dataset.prompt(row),
        norm_stats=stats,
        image_size=S,
        num_cameras=3,
    )
    for key in ("images", "image_mask", "state", "state_mask"):
        np.testing.assert_array_equal(obs[key][0], batch[key][2], err_msg=key)
        assert obs[key].dtype == batch[key].dtype
    assert obs["prompt"] == [batch["prompt"][2]]


def test_libero_and_lerobot_names_give_the_same_batches(tmp_path):
    from driftjax.data.synthetic import write_synthetic_dataset

    batches = {}
    for naming, version in (("libero", "v2.1"), ("lerobot", "v3.0")):
        root = write_synthetic_dataset(tmp_path / naming, lengths=(9, 6), naming=naming, version=version, image_size=8)
        ds = LeRobotDataset(root)
        loader = DataLoader(ds, batch_size=4, horizon=3, seed=0, image_size=8, prefetch=0)
        assert loader.feature_map.name == naming
        batches[naming] = _take(loader, 2)
    for a, b in zip(batches["libero"], batches["lerobot"], strict=True):
        _same(a, b)


def test_corrupt_image_surfaces_through_prefetch(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from driftjax.data import DatasetError
    from driftjax.data.synthetic import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "ds", lengths=(6, 6), image_size=8)
    path = root / "data/chunk-000/episode_000001.parquet"
    t = pq.read_table(path)
    rows = t.column("image").to_pylist()
    rows[3] = {"bytes": b"\x89PNG not really", "path": None}  # frame 0 stays valid: opens fine
    i = t.schema.get_field_index("image")
    pq.write_table(t.set_column(i, "image", pa.array(rows, t.schema.field(i).type)), path)
    ds = LeRobotDataset(root)
    loader = DataLoader(ds, batch_size=4, horizon=2, seed=0, image_size=8, shuffle=False, prefetch=2)
    it = iter(loader)
    next(it), next(it)  # rows 0..7 are fine
    with pytest.raises(DatasetError, match=r"episode_000001\.parquet: image column 'image' has undecodable bytes"):
        next(it)  # rows 8..11 hold episode 1 frame 3
    assert loader.state_dict()["index"] == 2


def test_norm_stats_must_match_the_data(dataset, stats):
    from driftjax.data import NormStats

    wrong = NormStats({"state": stats["actions"], "actions": stats["actions"]})  # 7 dims for an 8-dim state
    with pytest.raises(ValueError, match="state has 8 dims but the norm stats have 7"):
        _loader(dataset, wrong)
