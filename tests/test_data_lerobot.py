"""LeRobot writer/reader: v2.1 and v3.0 round trips, validation errors, video fallback."""

import json
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from driftjax.data import DatasetError, LeRobotDataset, LeRobotWriter
from driftjax.data.synthetic import synthetic_episode, synthetic_features, write_synthetic_dataset
from driftjax.data.video import VideoBackendMissing

LENGTHS = (6, 9, 3)


def _write(root, version, naming="libero"):
    rng = np.random.default_rng(1)
    feats = synthetic_features(naming, image_size=16)
    episodes = [synthetic_episode(rng, n, feats, e) for e, n in enumerate(LENGTHS)]
    tasks = ["open the drawer", "close the drawer", "open the drawer"]
    with LeRobotWriter(root, fps=10, features=feats, robot_type="panda", version=version) as w:
        for frames, task in zip(episodes, tasks):
            w.add_episode(frames, task)
    return episodes, tasks


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_round_trip(tmp_path, version):
    episodes, tasks = _write(tmp_path / "ds", version)
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.version == version and ds.fps == 10
    assert ds.num_episodes == 3 and ds.num_frames == sum(LENGTHS)
    assert ds.tasks == ["open the drawer", "close the drawer"]
    assert [(e.index, e.length, e.start, e.task) for e in ds.episodes] == [
        (0, 6, 0, tasks[0]), (1, 9, 6, tasks[1]), (2, 3, 15, tasks[2])
    ]
    for key in ("state", "actions"):
        np.testing.assert_array_equal(ds.numeric(key), np.concatenate([e[key] for e in episodes]))
        assert ds.numeric(key).dtype == np.float32
    for key in ("image", "wrist_image"):
        want = np.concatenate([e[key] for e in episodes])
        for i in range(ds.num_frames):
            np.testing.assert_array_equal(ds.image(key, i), want[i])
    np.testing.assert_array_equal(ds.frame_index, np.concatenate([np.arange(n) for n in LENGTHS]))
    np.testing.assert_array_equal(ds.episode_index, np.repeat(np.arange(3), LENGTHS))
    assert [ds.prompt(i) for i in (0, 6, 15)] == tasks
    np.testing.assert_array_equal(ds.episode_end, np.repeat([6, 15, 18], LENGTHS))

    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["codebase_version"] == version and info["total_frames"] == 18 and info["chunks_size"] == 1000
    assert info["features"]["state"] == {"dtype": "float32", "shape": [8], "names": ["state"]}
    assert info["features"]["image"]["shape"] == [16, 16, 3]
    for col in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert col in info["features"]
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    np.testing.assert_allclose(stats["actions"]["mean"], ds.numeric("actions").mean(0), rtol=1e-5, atol=1e-6)
    assert np.array(stats["image"]["mean"]).shape == (3, 1, 1)


def test_v21_file_layout(tmp_path):
    _write(tmp_path / "ds", "v2.1")
    root = tmp_path / "ds"
    for name in ("info.json", "episodes.jsonl", "tasks.jsonl", "stats.json", "episodes_stats.jsonl"):
        assert (root / "meta" / name).is_file(), name
    t = pq.read_table(root / "data/chunk-000/episode_000001.parquet")
    assert t.schema.field("image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert t.column("image")[0].as_py()["bytes"][:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(t.column("index").to_numpy(), np.arange(6, 15))
    np.testing.assert_allclose(t.column("timestamp").to_numpy(), np.arange(9) / 10, rtol=1e-6)
    eps = [json.loads(line) for line in (root / "meta/episodes.jsonl").read_text().splitlines()]
    assert eps[1] == {"episode_index": 1, "tasks": ["close the drawer"], "length": 9}


def test_v30_file_layout(tmp_path):
    _write(tmp_path / "ds", "v3.0")
    root = tmp_path / "ds"
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0, 1], "task": ["open the drawer", "close the drawer"]}
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["dataset_from_index"] == [0, 6, 15] and eps["dataset_to_index"] == [6, 15, 18]
    assert eps["length"] == list(LENGTHS) and eps["data/file_index"] == [0, 0, 0]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.num_rows == 18


def test_lerobot_naming_round_trip(tmp_path):
    write_synthetic_dataset(tmp_path / "ds", lengths=(4, 5), naming="lerobot", version="v3.0", image_size=8)
    ds = LeRobotDataset(tmp_path / "ds")
    assert ds.camera_keys == ["observation.images.base", "observation.images.wrist"]
    assert ds.numeric("observation.state").shape == (9, 8) and ds.numeric("action").shape == (9, 7)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_the_writer_records_its_source_and_only_when_given(tmp_path, version):
    from driftjax.data.lerobot import read_info, source_of

    feats = synthetic_features("libero", image_size=8)
    frames = synthetic_episode(np.random.default_rng(0), 4, feats)
    for name, source in (("with", {"generator": "test", "demonstrator": 7}), ("without", None)):
        with LeRobotWriter(tmp_path / name, fps=10, features=feats, robot_type="panda", version=version,
                           source=source) as w:
            w.add_episode(frames, "t")
        assert source_of(read_info(tmp_path / name)) == source
        assert LeRobotDataset(tmp_path / name).num_frames == 4  # readers ignore the extra key
    with pytest.raises(TypeError):  # not JSON-able: refused when the writer is made, not at close
        LeRobotWriter(tmp_path / "bad", fps=10, features=feats, robot_type="panda", source={"f": object()})


def test_writer_rejects_bad_frames(tmp_path):
    feats = synthetic_features("libero", image_size=8)
    w = LeRobotWriter(tmp_path / "ds", fps=10, features=feats, robot_type="panda")
    frames = synthetic_episode(np.random.default_rng(0), 4, feats)
    with pytest.raises(ValueError, match="missing keys"):
        w.add_episode({k: v for k, v in frames.items() if k != "state"}, "t")
    with pytest.raises(ValueError, match="shape"):
        w.add_episode({**frames, "actions": frames["actions"][:, :6]}, "t")
    bad = frames["state"].copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        w.add_episode({**frames, "state": bad}, "t")


# -- bad data: each case names the file and the problem ----------------------------------


@pytest.fixture(scope="module")
def good_v21(tmp_path_factory):
    root = tmp_path_factory.mktemp("good") / "ds"
    write_synthetic_dataset(root, lengths=(5, 8, 4), image_size=8)
    return root


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _rewrite(path, fn):
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


def _set_column(t, name, values):
    return t.set_column(t.schema.get_field_index(name), name, values)


EP1 = "data/chunk-000/episode_000001.parquet"


def _drop_state(t):
    return t.drop_columns(["state"])


def _short_state(t):
    x = np.stack(t.column("state").to_pylist())[:, :7]
    return _set_column(t, "state", pa.array(list(x), pa.list_(pa.float32())))


def _nan_actions(t):
    x = np.stack(t.column("actions").to_pylist())
    x[3, 2] = np.inf
    return _set_column(t, "actions", pa.array(list(x), pa.list_(pa.float32())))


def _drop_last_rows(t):
    return t.slice(0, t.num_rows - 2)


def _ragged_actions(t):
    rows = t.column("actions").to_pylist()
    rows[1] = rows[1][:5]
    return _set_column(t, "actions", pa.array(rows, pa.list_(pa.float32())))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (_drop_state, r"missing column\(s\) \['state'\]"),
        (_short_state, r"'state' has per-frame shape \[7\], declared \[8\]"),
        (_ragged_actions, r"'actions' has rows of different lengths"),
        (_nan_actions, r"'actions' has NaN or inf in 1 frame\(s\), first at episode 1 frame 3"),
        (_drop_last_rows, r"episode 1 has 6 frames but the episode metadata declares 8 \(episode shorter"),
    ],
    ids=["missing-column", "wrong-shape", "ragged", "nan", "short-episode"],
)
def test_bad_data_names_file_and_problem(good_v21, tmp_path, mutate, message):
    root = _copy(good_v21, tmp_path / "bad")
    _rewrite(root / EP1, mutate)
    with pytest.raises(DatasetError, match=message) as err:
        LeRobotDataset(root)
    assert str(root / EP1) in str(err.value)


def test_bad_image_shape(good_v21, tmp_path):
    root = _copy(good_v21, tmp_path / "bad")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["wrist_image"]["shape"] = [16, 16, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"'wrist_image' holds \[8, 8, 3\] frames, declared \[16, 16, 3\]") as err:
        LeRobotDataset(root)
    assert "episode_000000.parquet" in str(err.value)


def test_missing_data_file(good_v21, tmp_path):
    root = _copy(good_v21, tmp_path / "bad")
    (root / "data/chunk-000/episode_000002.parquet").unlink()
    with pytest.raises(DatasetError, match=r"episode_000002\.parquet: file is missing"):
        LeRobotDataset(root)


def test_episode_shorter_than_required_minimum(good_v21):
    with pytest.raises(DatasetError, match=r"episode_000002\.parquet: episode 2 has 4 frames, shorter than the required minimum of 5"):
        LeRobotDataset(good_v21, min_episode_length=5)
    assert LeRobotDataset(good_v21, min_episode_length=4).num_frames == 17


def test_v30_short_episode(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", lengths=(5, 6), version="v3.0", image_size=8)
    path = root / "data/chunk-000/file-000.parquet"
    _rewrite(path, lambda t: t.slice(0, 9))  # episode 1 loses its last two frames
    with pytest.raises(DatasetError, match="episode 1 has 4 frames but the episode metadata declares 6") as err:
        LeRobotDataset(root)
    assert str(path) in str(err.value)


def test_missing_video_library_is_a_clear_error(good_v21, tmp_path, monkeypatch):
    root = _copy(good_v21, tmp_path / "video")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.top"] = {"dtype": "video", "shape": [8, 8, 3], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    # A None entry in sys.modules makes `import av` raise ImportError, whatever is installed.
    monkeypatch.setitem(sys.modules, "av", None)
    monkeypatch.setitem(sys.modules, "imageio", None)
    with pytest.raises(VideoBackendMissing) as err:
        LeRobotDataset(root)
    msg = str(err.value)
    assert "'observation.images.top'" in msg and "'av'" in msg and "imageio" in msg
    assert "episode_000000.mp4" in msg


def test_video_columns_decode(tmp_path):
    """Video-backed cameras (v2.1 layout) decode to the encoded frames (needs PyAV to
    write the test video; it is in the test extra)."""
    import av
    root = write_synthetic_dataset(tmp_path / "ds", lengths=(4, 6), image_size=16)
    yy, xx = np.mgrid[:16, :16]
    frames = np.stack(
        [np.stack([(xx * 16 + 20 * i) % 256, yy * 16, np.full_like(xx, 25 * i)], -1) for i in range(10)]
    ).astype(np.uint8)
    for ep, imgs in ((0, frames[:4]), (1, frames[4:])):
        path = root / f"videos/chunk-000/observation.images.top/episode_{ep:06d}.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libx264", rate=10)
            stream.width = stream.height = 16
            stream.pix_fmt, stream.options = "yuv444p", {"crf": "0"}
            for img in imgs:
                for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.top"] = {"dtype": "video", "shape": [16, 16, 3], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    ds = LeRobotDataset(root)
    for i in range(10):
        assert np.abs(ds.image("observation.images.top", i).astype(int) - frames[i]).mean() < 3, i


def test_load_a_subset_of_features(good_v21, tmp_path):
    root = _copy(good_v21, tmp_path / "subset")
    _rewrite(root / EP1, _drop_state)  # broken column, but not one we load
    ds = LeRobotDataset(root, keys=["image", "actions"])
    assert list(ds.features) == ["image", "actions"] and ds.camera_keys == ["image"]
    with pytest.raises(KeyError, match="not a numeric feature"):
        ds.numeric("state")
    with pytest.raises(DatasetError, match=r"no feature\(s\) \['depth'\]"):
        LeRobotDataset(root, keys=["depth"])


def test_v30_tasks_written_as_a_pandas_index(tmp_path):
    """LeRobot writes meta/tasks.parquet from a pandas frame indexed by the task string."""
    root = write_synthetic_dataset(tmp_path / "ds", lengths=(3, 4), version="v3.0", image_size=8)
    table = pa.table({"task_index": [1, 0], "__index_level_0__": ["put the bowl on the plate", "pick up the red cube"]})
    meta = {b"pandas": json.dumps({"index_columns": ["__index_level_0__"], "columns": []}).encode()}
    pq.write_table(table.replace_schema_metadata(meta), root / "meta/tasks.parquet")
    ds = LeRobotDataset(root)
    assert ds.tasks == ["pick up the red cube", "put the bowl on the plate"]
    assert ds.prompt(5) == "put the bowl on the plate"


def test_open_dataset_skips_unused_columns(good_v21, tmp_path, monkeypatch):
    from driftjax.data import open_dataset

    root = _copy(good_v21, tmp_path / "extra")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.top"] = {"dtype": "video", "shape": [8, 8, 3], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    monkeypatch.setitem(sys.modules, "av", None)
    monkeypatch.setitem(sys.modules, "imageio", None)
    ds, fm = open_dataset(root)  # the video column is not LIBERO's: never decoded
    assert fm.name == "libero" and "observation.images.top" not in ds.features
    assert ds.num_frames == 17


def test_cli_check_and_stats(good_v21, tmp_path, capsys):
    from driftjax.data.__main__ import main
    from driftjax.data import load_norm_stats

    assert main(["check", str(good_v21)]) == 0
    out = capsys.readouterr().out
    assert "LeRobot v2.1" in out and "3 episodes, 17 frames" in out and "feature map 'libero'" in out
    assert main(["stats", str(good_v21), "--out", str(tmp_path / "ns.json")]) == 0
    assert load_norm_stats(tmp_path / "ns.json")["actions"].dim == 7
    bad = _copy(good_v21, tmp_path / "bad")
    _rewrite(bad / EP1, _drop_last_rows)
    assert main(["check", str(bad)]) == 1
    assert "episode_000001.parquet: episode 1 has 6 frames" in capsys.readouterr().err
